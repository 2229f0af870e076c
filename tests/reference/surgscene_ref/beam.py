"""Beam search over the incremental decoder and caption decoding (SPEC §4.6).

Reproduces the authors' procedure: a fixed number of steps, finished beams propose only
token 0 at their unchanged score (every other word -999), no length normalisation. The
top-k is a sort by (higher score, then lower flat index) so ties are deterministic (§9.26).
"""
import itertools
from dataclasses import dataclass

import numpy as np
import torch

from .caption import BOS_IDX, CaptionModel


@dataclass
class BeamResult:
    tokens: torch.Tensor  # [B, max_steps] best beam's selected words
    logprob: torch.Tensor  # [B] its total log-prob
    token_logprobs: torch.Tensor  # [B, max_steps] per-token log-probs (0 after <eos>)


def top_k_by_score_then_index(scores: torch.Tensor, k: int):
    """scores [B, M] -> (indices [B,k], values [B,k]); descending score, ties by lower index."""
    idx = []
    for row in scores.detach().cpu().numpy():
        order = np.lexsort((np.arange(row.shape[0]), -row.astype(np.float64)))
        idx.append(order[:k])
    idx = torch.as_tensor(np.stack(idx), dtype=torch.long)
    return idx, torch.gather(scores, 1, idx)


@torch.no_grad()
def beam_search(model: CaptionModel, regions: torch.Tensor, eos_idx: int, beam_size: int = 5,
                max_steps: int = 20, trace=None) -> BeamResult:
    """`trace`, if a list, receives the [B, beam] words selected at every step."""
    B = regions.shape[0]
    enc_out, mask_enc = model.encoder(regions)
    dec = model.decoder
    state = dec.initial_state(B)
    words = torch.full((B, 1), BOS_IDX, dtype=torch.long)
    seq_logprob = torch.zeros(B, 1, 1)
    seq_mask = torch.ones(B, 1, 1)
    history = []  # list of [B, beam] words
    lp_history = []  # list of [B, beam] per-token log-probs
    for t in range(max_steps):
        cur = 1 if t == 0 else beam_size
        logits, state = dec.step(words, enc_out, mask_enc, state)
        word_lp = torch.log_softmax(logits, -1).view(B, cur, -1)
        V = word_lp.shape[-1]
        cand = seq_logprob + word_lp
        if t > 0:
            alive = (words.view(B, cur) != eos_idx).float().unsqueeze(-1)
            seq_mask = seq_mask * alive
            word_lp = word_lp * seq_mask
            frozen = seq_logprob.expand_as(cand).contiguous().clone()
            frozen[:, :, 1:] = -999
            cand = seq_mask * cand + frozen * (1 - seq_mask)
        flat_idx, flat_val = top_k_by_score_then_index(cand.view(B, -1), beam_size)
        sel_beam = flat_idx // V
        sel_word = flat_idx % V
        rows = (torch.arange(B)[:, None] * cur + sel_beam).reshape(-1)
        state = state.select(rows)
        enc_out = enc_out[rows]
        mask_enc = mask_enc[rows]
        seq_logprob = flat_val.unsqueeze(-1)
        seq_mask = torch.gather(seq_mask, 1, sel_beam.unsqueeze(-1))
        history = [torch.gather(h, 1, sel_beam) for h in history] + [sel_word]
        this_lp = word_lp.gather(1, sel_beam.unsqueeze(-1).expand(B, beam_size, V)).gather(2, sel_word.unsqueeze(-1))
        lp_history = [torch.gather(h, 1, sel_beam) for h in lp_history] + [this_lp.squeeze(-1)]
        words = sel_word.reshape(-1, 1)
        if trace is not None:
            trace.append(sel_word.clone())
    final_idx, final_val = top_k_by_score_then_index(seq_logprob.squeeze(-1), 1)
    tokens = torch.stack(history, -1)  # [B, beam, T]
    lps = torch.stack(lp_history, -1)
    best = final_idx[:, 0]
    ar = torch.arange(B)
    return BeamResult(tokens[ar, best], final_val[:, 0], lps[ar, best])


def decode_caption(tokens, itos, eos_idx: int) -> str:
    """Words up to the first <eos>, consecutive duplicates collapsed, space-joined (SPEC §4.6)."""
    words = []
    for t in tokens:
        t = int(t)
        if t == eos_idx:
            break
        words.append(itos[t])
    return " ".join(k for k, _ in itertools.groupby(words))
