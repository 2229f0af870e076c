"""Caption model: M2-Transformer variant without memory slots (SPEC §4.2–4.5, §4.9).

Module names reproduce the authors' keys: `encoder.{fc,layer_norm,kernel1}`,
`encoder.MLencoder.layers.{i}.{mhatt.attention.fc_{q,k,v,o}, mhatt.layer_norm, pwff.fc1,
pwff.fc2, pwff.layer_norm}`, `decoder.{word_emb,pos_emb,fc}`, `decoder.layers.{i}.{self_att,
enc_att,pwff,fc_alpha1..3}`, plus the empty `running_*` state buffers of the stateful decoder.
Incremental decoding keeps its state in an explicit `DecoderState` instead of those buffers.
"""
import math
from dataclasses import dataclass
from typing import List

import torch
import torch.nn.functional as F
from torch import nn

from . import cbs

PAD_IDX = 1  # decoder padding_idx = vocab '<pad>'
BOS_IDX = 2


class ScaledDotProductAttention(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.h = heads
        self.d_k = d_model // heads
        self.fc_q = nn.Linear(d_model, d_model)
        self.fc_k = nn.Linear(d_model, d_model)
        self.fc_v = nn.Linear(d_model, d_model)
        self.fc_o = nn.Linear(d_model, d_model)
        for fc in (self.fc_q, self.fc_k, self.fc_v, self.fc_o):
            nn.init.xavier_uniform_(fc.weight)
            nn.init.zeros_(fc.bias)

    def forward(self, queries, keys, values, mask):
        """mask: bool, True = masked key, broadcast to [B, h, nq, nk]."""
        b, nq = queries.shape[:2]
        nk = keys.shape[1]
        q = self.fc_q(queries).view(b, nq, self.h, self.d_k).permute(0, 2, 1, 3)
        k = self.fc_k(keys).view(b, nk, self.h, self.d_k).permute(0, 2, 3, 1)
        v = self.fc_v(values).view(b, nk, self.h, self.d_k).permute(0, 2, 1, 3)
        att = torch.matmul(q, k) / math.sqrt(self.d_k)
        if mask is not None:
            att = att.masked_fill(mask, float("-inf"))
        att = torch.softmax(att, -1)  # no dropout on the weights (SPEC §4.3)
        out = torch.matmul(att, v).permute(0, 2, 1, 3).contiguous().view(b, nq, self.h * self.d_k)
        return self.fc_o(out)


class MultiHeadAttention(nn.Module):
    """LN(queries + Dropout(MHA(queries, keys, values)))."""

    def __init__(self, d_model: int, heads: int, dropout: float, stateful: bool = False):
        super().__init__()
        self.attention = ScaledDotProductAttention(d_model, heads)
        self.dropout = nn.Dropout(dropout)
        self.layer_norm = nn.LayerNorm(d_model)
        if stateful:
            # saved in the authors' files with these empty defaults (SPEC §4.9)
            self.register_buffer("running_keys", torch.zeros((0, d_model)))
            self.register_buffer("running_values", torch.zeros((0, d_model)))

    def forward(self, queries, keys, values, mask):
        out = self.dropout(self.attention(queries, keys, values, mask))
        return self.layer_norm(queries + out)


class PositionWiseFeedForward(nn.Module):
    def __init__(self, d_model: int, d_ff: int, dropout: float):
        super().__init__()
        self.fc1 = nn.Linear(d_model, d_ff)
        self.fc2 = nn.Linear(d_ff, d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout_2 = nn.Dropout(dropout)
        self.layer_norm = nn.LayerNorm(d_model)

    def forward(self, x):
        out = self.fc2(self.dropout_2(F.relu(self.fc1(x))))
        return self.layer_norm(x + self.dropout(out))


class EncoderLayer(nn.Module):
    def __init__(self, d_model, heads, d_ff, dropout):
        super().__init__()
        self.mhatt = MultiHeadAttention(d_model, heads, dropout)
        self.pwff = PositionWiseFeedForward(d_model, d_ff, dropout)

    def forward(self, x, mask):
        return self.pwff(self.mhatt(x, x, x, mask))


class MultiLevelEncoder(nn.Module):
    def __init__(self, layers, d_model, heads, d_ff, dropout):
        super().__init__()
        self.layers = nn.ModuleList([EncoderLayer(d_model, heads, d_ff, dropout) for _ in range(layers)])

    def forward(self, h, mask):
        outs = []
        for layer in self.layers:
            h = layer(h, mask)
            outs.append(h.unsqueeze(1))
        return torch.cat(outs, 1)


class CBSEncoder(nn.Module):
    """`MemoryAugmentedEncoder_CBS` (SPEC §4.3): X [B, regions, d_in] -> (O [B,L,regions,d], mask [B,1,1,regions])."""

    def __init__(self, d_in, d_model, heads, d_ff, layers, regions, dropout=0.1, use_cbs=True):
        super().__init__()
        self.use_cbs = use_cbs
        self.fc = nn.Linear(d_in, d_model)
        self.dropout = nn.Dropout(dropout)
        self.layer_norm = nn.LayerNorm(d_model)
        self.MLencoder = MultiLevelEncoder(layers, d_model, heads, d_ff, dropout)
        if use_cbs:
            # regions are the conv channels, the kernel runs along the feature axis (SPEC §9.6)
            self.kernel1 = cbs.depthwise_conv1d(regions)

    def set_sigma(self, sigma: float, k: int = 3):
        cbs.set_kernel(self.kernel1, cbs.log_1d(sigma, k))

    def embed(self, x):
        h = self.fc(x)
        if self.use_cbs:
            h = self.kernel1(h)
            # the same LayerNorm module twice (SPEC §4.3, §9.6)
            h = self.layer_norm(self.dropout(F.relu(self.layer_norm(h))))
        else:
            h = self.layer_norm(self.dropout(F.relu(h)))
        return h

    def forward(self, x):
        h = self.embed(x)
        # exact float test on the post-LN rows; practically never True (SPEC §4.3, §9.3)
        mask = (torch.sum(h, -1) == 0).unsqueeze(1).unsqueeze(1)
        return self.MLencoder(h, mask), mask


class MeshedDecoderLayer(nn.Module):
    def __init__(self, d_model, heads, d_ff, dropout):
        super().__init__()
        self.self_att = MultiHeadAttention(d_model, heads, dropout, stateful=True)
        self.enc_att = MultiHeadAttention(d_model, heads, dropout)
        self.pwff = PositionWiseFeedForward(d_model, d_ff, dropout)
        self.fc_alpha1 = nn.Linear(2 * d_model, d_model)
        self.fc_alpha2 = nn.Linear(2 * d_model, d_model)
        self.fc_alpha3 = nn.Linear(2 * d_model, d_model)
        for fc in (self.fc_alpha1, self.fc_alpha2, self.fc_alpha3):
            nn.init.xavier_uniform_(fc.weight)
            nn.init.zeros_(fc.bias)

    def forward(self, x, keys, enc_out, mask_pad, mask_self, mask_enc):
        """x: this layer's queries; keys: all inputs so far (= x in teacher forcing)."""
        s = self.self_att(x, keys, keys, mask_self) * mask_pad
        gated = 0
        for lvl, fc_alpha in enumerate((self.fc_alpha1, self.fc_alpha2, self.fc_alpha3)):
            o = enc_out[:, lvl]
            c = self.enc_att(s, o, o, mask_enc) * mask_pad  # one shared cross-attention
            gated = gated + torch.sigmoid(fc_alpha(torch.cat([s, c], -1))) * c
        g = gated / math.sqrt(3) * mask_pad
        return self.pwff(g) * mask_pad


@dataclass
class DecoderState:
    """Per-sample running state of incremental decoding (SPEC §4.5)."""

    layer_inputs: List[torch.Tensor]  # per layer [B, t, d]: every input seen so far
    key_mask: torch.Tensor  # [B, 1, 1, t] bool, True = that position was <pad>
    position: torch.Tensor  # [B, 1] int64 running counter

    def select(self, rows: torch.Tensor) -> "DecoderState":
        return DecoderState([x[rows] for x in self.layer_inputs], self.key_mask[rows], self.position[rows])


def sinusoid_table(rows: int, d: int) -> torch.Tensor:
    pos = torch.arange(rows, dtype=torch.float32)[:, None]
    i = torch.arange(d // 2, dtype=torch.float32)[None, :]
    angle = pos / torch.pow(10000.0, 2 * i / d)
    t = torch.zeros(rows, d)
    t[:, 0::2] = torch.sin(angle)
    t[:, 1::2] = torch.cos(angle)
    t[0] = 0
    return t


class MeshedDecoder(nn.Module):
    def __init__(self, vocab_size, max_len, layers, d_model, heads, d_ff, dropout=0.1):
        super().__init__()
        self.d_model = d_model
        self.word_emb = nn.Embedding(vocab_size, d_model, padding_idx=PAD_IDX)
        self.pos_emb = nn.Embedding.from_pretrained(sinusoid_table(max_len + 1, d_model), freeze=True)
        self.layers = nn.ModuleList([MeshedDecoderLayer(d_model, heads, d_ff, dropout) for _ in range(layers)])
        self.fc = nn.Linear(d_model, vocab_size, bias=False)
        self.register_buffer("running_mask_self_attention", torch.zeros((1, 1, 0)).bool())
        self.register_buffer("running_seq", torch.zeros((1,)).long())

    def _run(self, tokens, positions, key_mask_cols, prev_inputs, enc_out, mask_enc, causal):
        mask_pad = (tokens != PAD_IDX).unsqueeze(-1).float()
        mask_self = key_mask_cols  # [B,1,1|L,nk]
        if causal:
            L = tokens.shape[1]
            tri = torch.triu(torch.ones(L, L, dtype=torch.bool), diagonal=1)[None, None]
            mask_self = tri | mask_self
        h = self.word_emb(tokens) + self.pos_emb(positions)
        new_inputs = []
        for li, layer in enumerate(self.layers):
            keys = h if prev_inputs is None else torch.cat([prev_inputs[li], h], 1)
            new_inputs.append(keys)
            h = layer(h, keys, enc_out, mask_pad, mask_self, mask_enc)
        return self.fc(h), new_inputs

    def forward(self, tokens, enc_out, mask_enc):
        """Teacher forcing: tokens [B,L] -> logits [B,L,V] (no log-softmax, SPEC §4.4)."""
        B, L = tokens.shape
        is_pad = tokens == PAD_IDX
        positions = torch.arange(1, L + 1).view(1, -1).expand(B, -1).masked_fill(is_pad, 0)
        logits, _ = self._run(tokens, positions, is_pad[:, None, None, :], None, enc_out, mask_enc, causal=True)
        return logits

    def initial_state(self, batch: int) -> DecoderState:
        d = self.d_model
        return DecoderState([torch.zeros(batch, 0, d) for _ in self.layers],
                            torch.zeros(batch, 1, 1, 0, dtype=torch.bool), torch.zeros(batch, 1, dtype=torch.long))

    def step(self, token, enc_out, mask_enc, state: DecoderState):
        """One incremental step: token [B,1] -> (logits [B,1,V], new state). The position counter is
        incremented before use (first token at 1), even for a <pad> token (SPEC §11.3)."""
        position = state.position + 1
        key_mask = torch.cat([state.key_mask, (token == PAD_IDX)[:, None, None, :]], -1)
        logits, inputs = self._run(token, position, key_mask, state.layer_inputs, enc_out, mask_enc, causal=False)
        return logits, DecoderState(inputs, key_mask, position)


class CaptionModel(nn.Module):
    """`Transformer(<bos>, encoder, decoder)`; `caption.` prefix in MTL checkpoints."""

    def __init__(self, vocab_size, d_in, d_model=512, heads=8, d_ff=512, enc_layers=3, dec_layers=3,
                 max_len=54, regions=6, dropout=0.1, use_cbs=True):
        super().__init__()
        self.encoder = CBSEncoder(d_in, d_model, heads, d_ff, enc_layers, regions, dropout, use_cbs)
        self.decoder = MeshedDecoder(vocab_size, max_len, dec_layers, d_model, heads, d_ff, dropout)
        self.regions = regions
        self.init_weights()

    def init_weights(self):
        """SPEC §4.4: xavier-uniform on every parameter with >= 2 dims — including the frozen
        positional table and the <pad> row (done before the CBS kernels are written)."""
        for name, p in self.named_parameters():
            if p.dim() > 1 and not name.endswith("kernel1.weight"):
                nn.init.xavier_uniform_(p)

    def forward(self, regions, tokens):
        enc_out, mask = self.encoder(regions)
        return self.decoder(tokens, enc_out, mask)


def pad_regions(features: torch.Tensor, regions: int) -> torch.Tensor:
    """[N,F] -> [1, regions, F]: the first `regions` rows, zero rows appended (SPEC §4.3, §9.37)."""
    out = torch.zeros(1, regions, features.shape[1], dtype=features.dtype)
    n = min(regions, features.shape[0])
    out[0, :n] = features[:n]
    return out
