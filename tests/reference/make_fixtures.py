#!/usr/bin/env python
"""Write the seeded checkpoints and golden inputs/outputs the Rust tests compare against.

    /work/pyref/bin/python tests/reference/make_fixtures.py            # tests/fixtures/{tiny,tiny_frame,resize}
    /work/pyref/bin/python tests/reference/make_fixtures.py --real     # paper sizes -> --out (not committed)

Deterministic: fixed seeds, CPU, float32. See tests/reference/README.md for every file.
"""
import argparse
import copy
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from safetensors.torch import save_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # surgscene_ref and the `data.vocab` stand-in

from surgscene_ref import cbs, checkpoints, frame_resnet, perturb  # noqa: E402
from surgscene_ref.beam import beam_search  # noqa: E402
from surgscene_ref.caption import CaptionModel  # noqa: E402
from surgscene_ref.graph import AGRNN, readout_pairs  # noqa: E402
from surgscene_ref.caption import pad_regions  # noqa: E402
from surgscene_ref.pipeline import crop_features, crops_for, frame_features, heads  # noqa: E402
from surgscene_ref.resize import resize_linear, resize_linear_formula, to_tensor_input  # noqa: E402
from surgscene_ref.resnet_cbs import ResNetCBS, SupConHead  # noqa: E402
from surgscene_ref.sizes import REAL, TINY, Sizes, native_config  # noqa: E402
from surgscene_ref.spatial import spatial_features  # noqa: E402
from surgscene_ref.vocab import EOS_IDX, INTERACTIONS, NODE_CLASSES, VOCAB, encode  # noqa: E402

REPO = HERE.parent.parent
SEED = 20261213
FRAME_W, FRAME_H = 320, 256

# Inclusive (xmin, ymin, xmax, ymax), tissue first (SPEC §9.30).
FRAME_A = {
    "boxes": [[10, 20, 300, 240], [40, 16, 263, 239], [150, 30, 319, 130], [200, 150, 260, 255]],
    "labels": [0, 1, 4, 2],
    "tf_caption": "<bos> bipolar forceps and prograsp forceps are grasping tissue monopolar curved scissors "
                  "is cutting tissue <eos>",
}
FRAME_B = {
    "boxes": [[0, 0, 319, 255], [12, 40, 251, 239], [100, 100, 131, 160], [5, 150, 234, 250],
              [200, 10, 310, 240], [60, 20, 90, 35], [150, 120, 300, 200]],
    "labels": [0, 3, 6, 9, 10, 7, 1],
    # trailing <pad>s as in a padded training batch: exercises the pad masks of teacher forcing
    "tf_caption": "<bos> suction is suctioning blood maryland dissector is retracting tissue <eos> <pad> <pad>",
}

KERNEL_TABLE_2D = [1.0, 0.59049, 0.348678]
KERNEL_TABLE_1D = [0.739136, 0.695776, 0.455705]


def smooth_frame(rng: np.random.Generator, w: int, h: int, noise: float = 4.0) -> np.ndarray:
    """A smooth colourful image (sinusoids + blobs) plus a little noise, uint8 [h, w, 3]."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        for _ in range(3):
            fx, fy = rng.uniform(0.5, 3.0, 2) * 2 * np.pi
            ph = rng.uniform(0, 2 * np.pi)
            img[:, :, c] += np.sin(fx * x / w + fy * y / h + ph)
        for _ in range(2):
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            r = rng.uniform(0.1, 0.3) * w
            img[:, :, c] += 1.5 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * r * r))
    img = (img - img.min()) / (img.max() - img.min()) * 235 + 10
    img += rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def mosaic(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Rectangles of random colour with random sides of 1–16 px, uint8 [h, w, 3]: full-range
    steps at irregular positions for the resize tests, and zlib-compressible for git."""
    def cuts(n):
        edges = np.cumsum(rng.integers(1, 17, n))
        return np.searchsorted(edges, np.arange(n), side="right")

    ry, rx = cuts(h), cuts(w)
    palette = rng.integers(0, 256, (ry.max() + 1, rx.max() + 1, 3), dtype=np.uint8)
    return palette[ry[:, None], rx[None, :]]


class Models:
    """Seeded reference init (SPEC §1.1, §4.4, §5.6), BN calibrated and perturbed, zero-init
    parameters perturbed, all weights but the CBS kernels rounded to the bf16 grid (perturb.py)."""

    def __init__(self, s: Sizes, rng: np.random.Generator, caption_frames, caption_tries: int):
        self.s = s
        torch.manual_seed(SEED + 1)
        self.extractor = ResNetCBS(s.base_width, use_cbs=True)
        self.extractor.set_sigma(s.sigma_extractor)
        self.head = SupConHead(s.feature_dim, s.supcon_dim)  # PyTorch default init
        torch.manual_seed(SEED + 3)
        self.graph = AGRNN(s.feature_dim, s.word_dim, 16, s.readout_hidden, s.num_interactions, 0.3, use_cbs=True)
        self.graph.set_sigma(s.sigma_graph)
        torch.manual_seed(SEED + 4)
        self.trunk = frame_resnet.FrameResNet18(s.base_width)

        calib = smooth_frame(rng, FRAME_W, FRAME_H)
        calib_boxes = [[0, 0, 319, 255], [20, 10, 200, 180], [120, 60, 310, 250], [60, 100, 120, 160]]
        x = to_tensor_input(crops_for(calib, calib_boxes, s.crop_size))
        gen = torch.Generator().manual_seed(SEED + 5)
        perturb.calibrate_batchnorm(self.extractor, [x])
        perturb.batchnorm_stats(self.extractor, gen)
        fw, fh = s.frame_frame_size
        perturb.calibrate_batchnorm(self.trunk, [to_tensor_input(resize_linear(calib, fw, fh)[None])])
        perturb.batchnorm_stats(self.trunk, gen)
        for m in (self.extractor, self.head, self.graph, self.trunk):
            perturb.round_to_bf16_grid(m)
            m.eval()

        # word vectors of the 11 class names + "tissue" (word2vec.json); table row c = class c
        grid = lambda v: torch.tensor(v, dtype=torch.float32).to(torch.bfloat16).to(torch.float32).tolist()
        self.word2vec = {name: grid(rng.normal(0, 0.15, s.word_dim)) for name in NODE_CLASSES + ["tissue"]}
        self.word_table = torch.tensor([self.word2vec[n] for n in NODE_CLASSES], dtype=torch.float32)
        self.caption, self.caption_seed = self._choose_caption(caption_frames, caption_tries)

    def _build_caption(self, seed: int) -> CaptionModel:
        s = self.s
        torch.manual_seed(seed)
        cap = CaptionModel(len(VOCAB), s.feature_dim, s.d_model, s.heads, s.d_ff, s.encoder_layers,
                           s.decoder_layers, s.max_len, s.regions, use_cbs=True)
        perturb.zero_init_params(cap, torch.Generator().manual_seed(seed + 1))
        cap.encoder.set_sigma(s.sigma_caption)
        perturb.round_to_bf16_grid(cap)
        return cap.eval()

    def _choose_caption(self, frames, tries: int):
        """First caption seed whose beam search exercises <eos>: frame A's best beam ends with
        <eos> between steps 3 and 18 (so the frozen beam's token 0 follows it), and in frame B
        some beam finishes early while the best caption still has at least two words. Random weights rarely pick <eos>; the search keeps the
        finished-beam logic of SPEC §4.6 under test without hand-editing weights."""
        regions = []
        for frame, spec in frames:
            _, feats = crop_features(self.extractor, frame, spec["boxes"], self.s.crop_size)
            regions.append(pad_regions(feats, self.s.regions))
        first = None
        for k in range(tries):
            seed = SEED + 100 + 2 * k
            cap = self._build_caption(seed)
            first = first or (cap, seed)
            res_a = beam_search(cap, regions[0], EOS_IDX)
            toks = res_a.tokens[0].tolist()
            trace = []
            res_b = beam_search(cap, regions[1], EOS_IDX, trace=trace)
            toks_b = res_b.tokens[0].tolist()
            a_ok = EOS_IDX in toks and 2 <= toks.index(EOS_IDX) <= 17
            b_words = toks_b.index(EOS_IDX) if EOS_IDX in toks_b else len(toks_b)
            b_ok = b_words >= 2 and any(bool((w == EOS_IDX).any()) for w in trace[:-2])
            if a_ok and b_ok:
                print(f"  caption seed {seed} (try {k})")
                return cap, seed
        print("  no caption seed exercised <eos>; using the first")
        return first


def check_legacy_loads(path: Path, expect_keys):
    """The file really is the legacy (non-zip) format and torch.load reads it back."""
    with open(path, "rb") as f:
        assert f.read(2) != b"PK", f"{path} is a zip file"
    obj = torch.load(path, map_location="cpu", weights_only=False)
    sd = obj["state_dict"] if "state_dict" in obj else obj
    assert list(sd.keys()) == list(expect_keys), path


def write_authors_formats(out: Path, m: Models):
    checkpoints.save_extractor(out / "extractor.pkl", m.extractor, m.head, legacy=True)
    checkpoints.save_extractor(out / "extractor_zip.pkl", m.extractor, m.head, legacy=False)
    checkpoints.save_caption(out / "caption.pth", m.caption)
    checkpoints.save_graph(out / "graph.pth", m.graph)
    checkpoints.save_mtl(out / "mtl.pth", m.extractor, m.caption, m.graph)
    (out / "vocab.txt").write_text("\n".join(VOCAB) + "\n")
    checkpoints.save_vocab_pickle(out / "vocab.pkl", VOCAB)
    (out / "word2vec.json").write_text(json.dumps(m.word2vec, indent=1))

    ext_keys = checkpoints.extractor_state(m.extractor, m.head).keys()
    check_legacy_loads(out / "extractor.pkl", ext_keys)
    check_legacy_loads(out / "graph.pth", m.graph.state_dict().keys())
    zipped = torch.load(out / "extractor_zip.pkl", map_location="cpu", weights_only=True)
    assert list(zipped.keys()) == list(ext_keys)
    import pickle

    with open(out / "vocab.pkl", "rb") as f:
        v = pickle.load(f)
    assert type(v).__module__ == "data.vocab" and v.itos == VOCAB and v.stoi["nonsense"] == 0


def write_native(out: Path, m: Models, s: Sizes, extractor, variant: str, mode: str):
    nat = out / "native"
    nat.mkdir(parents=True, exist_ok=True)
    prov = {
        "generator": "tests/reference/make_fixtures.py" + (" --real" if mode == "real" else ""),
        "mode": mode,
        "seed": SEED,
        "torch": torch.__version__,
        "weights": "seeded random init (SPEC §1.1, §4.4, §5.6); BN stats calibrated then perturbed, LayerNorm "
                   "and zero biases perturbed, all but CBS kernels rounded to the bf16 grid; not trained",
        "cbs_sigma": {"extractor": s.sigma_extractor, "caption": s.sigma_caption, "graph": s.sigma_graph},
        "caption_seed": m.caption_seed,
    }
    cfg = native_config(s, variant, f"surgscene-{mode}-{variant}",
                        "seeded N(0, 0.15^2) random vectors (word2vec.json of the fixture), not word2vec", prov)
    (nat / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    tensors = checkpoints.native_tensors(extractor, m.caption, m.graph, m.word_table)
    checkpoints.save_native(nat / "model.safetensors", tensors)
    return tensors


def kernel_tables() -> dict:
    out = {}
    for sg in KERNEL_TABLE_2D:
        out[f"cbs_log2d_{sg}"] = cbs.log_2d(sg)
        out[f"cbs_gauss2d_{sg}"] = cbs.gaussian_2d(sg)
    for sg in KERNEL_TABLE_1D:
        out[f"cbs_log1d_{sg}"] = cbs.log_1d(sg)
    return out


def check_incremental_matches_teacher_forcing(cap, tokens, enc_out, enc_mask, tf_logits):
    """SPEC §4.5: stepping one token at a time gives the teacher-forced logits (pads included,
    whose positions differ but whose rows are zeroed by the pad mask anyway)."""
    state = cap.decoder.initial_state(1)
    for t in range(tokens.shape[1]):
        step, state = cap.decoder.step(tokens[:, t:t + 1], enc_out, enc_mask, state)
        if tokens[0, t] != 1:
            assert torch.allclose(step[:, 0], tf_logits[:, t], atol=1e-5), t


def frame_golden(tag: str, m: Models, s: Sizes, frame: np.ndarray, spec: dict):
    boxes, labels = spec["boxes"], spec["labels"]
    crops, feats = crop_features(m.extractor, frame, boxes, s.crop_size)
    # the crops the pipeline used are the spec's arithmetic (§11.1) and give the same features
    for b, c in zip(boxes, crops):
        x1, y1, x2, y2 = b
        assert np.array_equal(resize_linear_formula(frame[y1:y2 + 1, x1:x2 + 1], s.crop_size, s.crop_size), c)
    with torch.no_grad():
        assert torch.equal(m.extractor(to_tensor_input(crops)), feats)
        trainbn = copy.deepcopy(m.extractor).train()(to_tensor_input(crops))
    out = heads(m.caption, m.graph, m.word_table, feats, frame, boxes, labels, s.regions)
    with torch.no_grad():
        enc_out, enc_mask = m.caption.encoder(out.caption_input)
        tf_tokens = torch.tensor([encode(spec["tf_caption"])], dtype=torch.long)
        tf_logits = m.caption.decoder(tf_tokens, enc_out, enc_mask)
        check_incremental_matches_teacher_forcing(m.caption, tf_tokens, enc_out, enc_mask, tf_logits)
    spatial_fixed = spatial_features(boxes, frame.shape[1], frame.shape[0], "fixed")
    t = {
        f"{tag}_frame": torch.from_numpy(frame),
        f"{tag}_boxes": torch.tensor(boxes, dtype=torch.int64),
        f"{tag}_labels": torch.tensor(labels, dtype=torch.int64),
        f"{tag}_crops": torch.from_numpy(crops),
        f"{tag}_features": feats,
        f"{tag}_features_trainbn": trainbn,
        f"{tag}_caption_input": out.caption_input,
        f"{tag}_enc_out": enc_out,
        f"{tag}_enc_mask": enc_mask.to(torch.uint8),
        f"{tag}_tf_tokens": tf_tokens,
        f"{tag}_tf_logits": tf_logits,
        f"{tag}_beam_tokens": out.beam_tokens,
        f"{tag}_beam_logprob": out.beam_logprob.reshape(1),
        f"{tag}_spatial": out.spatial,
        f"{tag}_spatial_fixed": torch.from_numpy(spatial_fixed).to(torch.float32),
        f"{tag}_word_vectors": out.word_vectors,
        f"{tag}_graph_logits": out.graph_logits,
        f"{tag}_mtl_edge_scores": torch.softmax(out.graph_logits, -1),
    }
    meta = {
        "frame_size": [frame.shape[1], frame.shape[0]],
        "boxes": [{"box": b, "label": l, "name": NODE_CLASSES[l]} for b, l in zip(boxes, labels)],
        "readout_pairs": readout_pairs(labels),
        "caption": out.caption,
        "beam_tokens": out.beam_tokens.tolist(),
        "beam_words": [VOCAB[i] for i in out.beam_tokens.tolist()],
        "beam_logprob": float(out.beam_logprob[0]),
        "tf_caption": spec["tf_caption"],
        "predicted_interactions": [INTERACTIONS[i] for i in out.graph_logits.argmax(-1).tolist()],
        "caption_input_rows_used": min(len(boxes), s.regions),
    }
    return t, meta


def write_crop_variant(out: Path, m: Models, s: Sizes, frames, mode: str):
    out.mkdir(parents=True, exist_ok=True)
    write_authors_formats(out, m)
    write_native(out, m, s, m.extractor, "crop", mode)
    tensors, meta = kernel_tables(), {"frames": {}}
    for tag, frame, spec in frames:
        t, fm = frame_golden(tag, m, s, frame, spec)
        tensors.update(t)
        meta["frames"][tag] = fm
    meta["kernel_tables"] = {
        "log2d": {str(sg): f"cbs_log2d_{sg}" for sg in KERNEL_TABLE_2D},
        "gauss2d": {str(sg): f"cbs_gauss2d_{sg}" for sg in KERNEL_TABLE_2D},
        "log1d": {str(sg): f"cbs_log1d_{sg}" for sg in KERNEL_TABLE_1D},
        "dtype": "float64, computed from SPEC §2.1 in float64",
    }
    meta["cbs_sigma"] = {"extractor": s.sigma_extractor, "caption": s.sigma_caption, "graph": s.sigma_graph}
    meta["spatial_modes"] = {"X_spatial": "reference: (W,H)=(frame_height, frame_width)",
                             "X_spatial_fixed": "fixed: (W,H)=(frame_width, frame_height)"}
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "golden.safetensors"))
    (out / "golden.json").write_text(json.dumps(meta, indent=1) + "\n")
    return tensors, meta


def write_frame_variant(out: Path, m: Models, s: Sizes, frame: np.ndarray, spec: dict, mode: str):
    out.mkdir(parents=True, exist_ok=True)
    write_native(out, m, s, m.trunk, "frame", mode)
    boxes, labels = spec["boxes"], spec["labels"]
    x, fmap, rois, pooled, feats = frame_features(m.trunk, frame, boxes, s.frame_frame_size, s.roi_size,
                                                  s.roi_sampling_ratio)
    fmap = fmap.detach().requires_grad_(True)
    pooled = frame_resnet.roi_align(fmap, rois, s.roi_size, 1.0 / 32, s.roi_sampling_ratio)
    gen = torch.Generator().manual_seed(SEED + 6)
    grad_w = torch.randn(pooled.shape, generator=gen)
    (grad,) = torch.autograd.grad((pooled * grad_w).sum(), fmap)
    check_against_torchvision(fmap.detach(), rois, pooled.detach(), grad_w, grad, s)
    feats = pooled.detach().mean(dim=(2, 3))
    out_h = heads(m.caption, m.graph, m.word_table, feats, frame, boxes, labels, s.regions)
    t = {
        "frame": torch.from_numpy(frame),
        "frame_input": x,
        "trunk_out": fmap.detach(),
        "boxes": torch.tensor(boxes, dtype=torch.int64),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "roi_boxes": rois,
        "roi_features": feats,
        "roi_grad_weights": grad_w,
        "roi_grad": grad,
        "spatial": out_h.spatial,
        "word_vectors": out_h.word_vectors,
        "caption_input": out_h.caption_input,
        "graph_logits": out_h.graph_logits,
        "mtl_edge_scores": torch.softmax(out_h.graph_logits, -1),
        "beam_tokens": out_h.beam_tokens,
        "beam_logprob": out_h.beam_logprob.reshape(1),
    }
    meta = {
        "frame_size": [frame.shape[1], frame.shape[0]],
        "input_size": list(s.frame_frame_size),
        "resize": "cv2.resize(frame_uint8, input_size, interpolation=INTER_LINEAR), then /255, CHW RGB",
        "roi_align": {"output_size": s.roi_size, "spatial_scale": 1 / 32, "sampling_ratio": s.roi_sampling_ratio,
                      "aligned": True},
        "boxes": [{"box": b, "label": l, "name": NODE_CLASSES[l]} for b, l in zip(boxes, labels)],
        "caption": out_h.caption,
        "beam_tokens": out_h.beam_tokens.tolist(),
        "beam_logprob": float(out_h.beam_logprob[0]),
        "predicted_interactions": [INTERACTIONS[i] for i in out_h.graph_logits.argmax(-1).tolist()],
    }
    save_file({k: v.contiguous() for k, v in t.items()}, str(out / "golden.safetensors"))
    (out / "golden.json").write_text(json.dumps(meta, indent=1) + "\n")
    return t, meta


def check_against_torchvision(fmap, rois, pooled, grad_w, grad, s: Sizes):
    """Our roi_align vs torchvision.ops.roi_align, when torchvision can be imported (it is not
    required). Set SURGSCENE_TORCHVISION=<dir> to put a torchvision install on sys.path."""
    extra = os.environ.get("SURGSCENE_TORCHVISION")
    if extra:
        sys.path.insert(0, extra)
    try:
        from torchvision.ops import roi_align as tv_roi_align
    except Exception as e:  # noqa: BLE001
        print(f"  torchvision not importable ({e}); roi_align not cross-checked")
        return False
    f = fmap.clone().requires_grad_(True)
    idx_rois = torch.cat([torch.zeros(len(rois), 1), rois], 1)
    tv = tv_roi_align(f, idx_rois, s.roi_size, 1.0 / 32, s.roi_sampling_ratio, True)
    (tv_grad,) = torch.autograd.grad((tv * grad_w).sum(), f)
    fwd = (tv - pooled).abs().max().item()
    bwd = (tv_grad - grad).abs().max().item()
    print(f"  roi_align vs torchvision: max |fwd diff| {fwd:.2e}, max |grad diff| {bwd:.2e}")
    assert fwd < 1e-5 and bwd < 1e-5
    return True


RESIZE_SIZES = [  # (h, w) of the source; dst is always 224x224
    (448, 448),  # exact 2x down: OpenCV switches to INTER_AREA, same bytes as the linear formula
    (1, 1), (1, 5), (3, 2), (223, 225), (600, 500), (100, 37), (224, 224),
]


def write_resize_cases(out: Path, rng: np.random.Generator):
    out.mkdir(parents=True, exist_ok=True)
    sizes = list(RESIZE_SIZES) + [tuple(int(v) for v in rng.integers(2, 160, 2)) for _ in range(4)]
    t, meta = {}, []
    for k, (h, w) in enumerate(sizes):
        if h * w < 64:  # tiny sources: full-range random bytes
            src = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        elif h * w > 40000:  # large sources: mosaic (keeps the committed file small)
            src = mosaic(rng, w, h)
        else:
            src = smooth_frame(rng, w, h, noise=6.0)
        dst = resize_linear(src, 224, 224)
        assert np.array_equal(dst, resize_linear_formula(src, 224, 224)), (h, w)
        t[f"src_{k}"] = torch.from_numpy(src)
        t[f"dst_{k}"] = torch.from_numpy(dst)
        meta.append({"case": k, "src_hw": [h, w]})
    save_file(t, str(out / "cases.safetensors"))
    (out / "cases.json").write_text(json.dumps({"opencv": cv2.__version__, "interpolation": "INTER_LINEAR",
                                                "dst_hw": [224, 224], "cases": meta}, indent=1) + "\n")
    return len(sizes)


def check_paper_parameter_counts(m: Models):
    """At the real sizes the modules must have SPEC §10.1's parameter counts exactly."""
    def count(module, keep):
        return sum(p.numel() for n, p in module.named_parameters() if keep(n))

    fixed = lambda n: "kernel" in n or "pos_emb" in n  # noqa: E731
    got = {
        "extractor": count(m.extractor, lambda n: not fixed(n)),
        "extractor_kernels": count(m.extractor, fixed),
        "supcon_head": count(m.head, lambda n: True),
        "caption_encoder": count(m.caption.encoder, lambda n: not fixed(n)),
        "caption": count(m.caption, lambda n: not fixed(n)),
        "caption_fixed": count(m.caption, fixed),
        "graph": count(m.graph, lambda n: not fixed(n)),
    }
    want = {"extractor": 11_168_832, "extractor_kernels": 35_136, "supcon_head": 328_320,
            "caption_encoder": 4_997_632, "caption": 17_651_712, "caption_fixed": 28_178, "graph": 2_393_691}
    assert got == want, (got, want)
    print(f"  parameter counts match SPEC §10.1: {got}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", action="store_true", help="paper sizes (base width 64, d_model 512, word 300)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output root (default tests/fixtures; with --real /work/scratch/real_fixtures)")
    args = ap.parse_args()
    # one thread: on a shared 2-core machine more threads make small ops ~40x slower
    torch.set_num_threads(int(os.environ.get("SURGSCENE_THREADS", "1")))
    s, mode = (REAL, "real") if args.real else (TINY, "tiny")
    root = args.out or (Path("/work/scratch/real_fixtures") if args.real else REPO / "tests" / "fixtures")
    rng = np.random.default_rng(SEED)
    frame_a = smooth_frame(rng, FRAME_W, FRAME_H)
    frame_b = smooth_frame(rng, FRAME_W, FRAME_H)
    # the real sizes are ~100x slower per beam search: a short search, else the first seed
    models = Models(s, rng, [(frame_a, FRAME_A), (frame_b, FRAME_B)], 6 if args.real else 150)
    if args.real:
        check_paper_parameter_counts(models)
    n = write_resize_cases(root / "resize", np.random.default_rng(SEED + 7))
    print(f"resize: {n} cases")
    _, meta = write_crop_variant(root / mode, models, s, [("a", frame_a, FRAME_A), ("b", frame_b, FRAME_B)], mode)
    for tag, fm in meta["frames"].items():
        print(f"{mode} frame {tag}: caption {fm['caption']!r}, beam logprob {fm['beam_logprob']:.5f}")
    _, fmeta = write_frame_variant(root / f"{mode}_frame", models, s, frame_a, FRAME_A, mode)
    print(f"{mode}_frame: caption {fmeta['caption']!r}")
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    print(f"wrote {root} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
