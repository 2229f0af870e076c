#!/usr/bin/env python
"""Side-by-side timing of the same computation in surgscene and its peers (issue #8).

For each workload the SAME weights (a native surgscene folder: config.json + model.safetensors)
are read into the PyTorch reference model of tests/reference/ (written from the SPEC), the
extractor is exported to ONNX from it, and the SAME input (the tensor surgscene's own
preprocessing produced, saved by `surgscene bench model --save-io`) is run by:

  surgscene    `surgscene bench model --json --samples` (its `extractor_alone` / `extractor` / `heads` / `model_total` stages)
  surgscene-bf16  the same with `--dtype bf16` (AMX bf16 convolutions; extractor stage only)
  torch        PyTorch eager, f32 (the reference model as written: BN unfolded, NCHW)
  ort          ONNX Runtime, CPU EP, f32, all graph optimisations
  ov-f32       OpenVINO CPU, INFERENCE_PRECISION_HINT=f32
  ov-bf16      OpenVINO CPU, INFERENCE_PRECISION_HINT=bf16 (AMX where present)

on the same thread count, alternately: every round runs each engine for --iters iterations, the
order rotating between rounds, so slow drifts of the shared machine's load hit all engines alike
(surgscene in a fresh `bench model` process each round; the setup run that saves the input is
not timed).
Outputs are checked against surgscene's (max abs difference, and relative to the largest |value|)
so the timings are of the same computation. The frame variant's peers run the trunk; its features
are then pooled with the reference RoIAlign for the check (RoIAlign is < 1 % of the work and
inside surgscene's `extractor` time). `heads` (caption encoder + beam search + graph) and `whole`
(crop/resize + extractor + heads) are compared with PyTorch eager only: beam search is a loop
that does not export to a single ONNX graph.

Also measured in the same run: PyTorch f32 and bf16 matmul at 4096³ (oneDNN; bf16 uses AMX on
CPUs that have it) — the realistic "AMX bf16 matmul rate" next to surgscene's register peaks.

Usage (bench/compare.sh calls it): peers.py --surgscene BIN --weights-crop DIR --weights-frame DIR
  --workdir DIR [--threads 2] [--rounds 2] [--iters 3] [--workloads crop1,crop6,frame640,frame1280]
  [--out-md FILE] [--out-json FILE]
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REF = HERE.parent / "tests" / "reference"
sys.path.insert(0, str(REF))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from surgscene_ref import frame_resnet  # noqa: E402
from surgscene_ref.caption import CaptionModel  # noqa: E402
from surgscene_ref.graph import AGRNN  # noqa: E402
from surgscene_ref.pipeline import crops_for, frame_input, heads  # noqa: E402
from surgscene_ref.resize import to_tensor_input  # noqa: E402
from surgscene_ref.resnet_cbs import ResNetCBS  # noqa: E402

# name -> (weights key, surgscene flags, boxes)
WORKLOADS = {
    "crop1": ("crop", ["--variant", "crop"], 1, "paper crop variant, 1 crop 224x224"),
    "crop6": ("crop", ["--variant", "crop"], 6, "paper crop variant, 6 crops 224x224"),
    "frame640": ("frame", ["--variant", "frame", "--size", "640x512"], 6, "frame variant, 640x512 trunk"),
    "frame1280": ("frame", ["--variant", "frame", "--size", "1280x1024"], 6, "frame variant, 1280x1024 trunk"),
}
ENGINES = ["surgscene", "surgscene-bf16", "torch", "ort", "ov-f32", "ov-bf16"]


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def load_native(folder: Path):
    cfg = json.loads((folder / "config.json").read_text())
    t = load_file(str(folder / "model.safetensors"))
    t = {k: v.to(torch.float32) for k, v in t.items()}

    def part(prefix):
        return {k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}

    ex = cfg["extractor"]
    if cfg["variant"] == "crop":
        ext = ResNetCBS(ex["base_width"], use_cbs=ex["cbs"])
    else:
        ext = frame_resnet.FrameResNet18(ex["base_width"])
    missing, unexpected = ext.load_state_dict(part("feature_extractor."), strict=False)
    assert not unexpected and all(k.endswith("num_batches_tracked") for k in missing), (missing, unexpected)
    c = cfg["caption"]
    cap = CaptionModel(len(cfg["vocab"]), 8 * ex["base_width"], c["d_model"], c["heads"], c["d_ff"], c["encoder_layers"],
                       c["decoder_layers"], c["max_len"], c["regions"], use_cbs=c["cbs"])
    missing, unexpected = cap.load_state_dict(part("caption."), strict=False)
    assert not unexpected and all(k.split(".")[-1].startswith("running_") for k in missing), (missing, unexpected)
    g = cfg["graph"]
    graph = AGRNN(8 * ex["base_width"], g["word_dim"], 16, g["readout_hidden"], g["num_interactions"], 0.3, use_cbs=g["cbs"])
    missing, unexpected = graph.load_state_dict(part("scene_graph."), strict=False)
    assert not missing and not unexpected, (missing, unexpected)
    for m in (ext, cap, graph):
        m.eval()
    return cfg, ext, cap, graph, t["word_vectors"]


def surgscene_run(binary, weights, flags, boxes, threads, iters, warmup, extra=()):
    cmd = [binary, "bench", "model", "--weights", str(weights), *flags, "--boxes", str(boxes), "--threads", str(threads),
           "--iters", str(iters), "--warmup", str(warmup), "--json", *extra]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout), " ".join(cmd)


def diff(ref: np.ndarray, got: np.ndarray):
    ref = np.asarray(ref, dtype=np.float64)
    got = np.asarray(got, dtype=np.float64).reshape(ref.shape)
    d = float(np.abs(ref - got).max())
    scale = float(np.abs(ref).max()) or 1.0
    return {"max_abs": d, "max_rel_to_max": d / scale}


def export_onnx(module, x, path: Path):
    if path.exists():
        return
    kw = dict(input_names=["input"], output_names=["output"])
    try:
        torch.onnx.export(module, (x,), str(path), dynamo=False, opset_version=17, **kw)
    except Exception as e:  # the TorchScript exporter may be gone in newer torch
        log(f"  legacy ONNX export failed ({e}); trying the dynamo exporter")
        torch.onnx.export(module, (x,), str(path), dynamo=True, **kw)


def timed(fn, iters):
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def cpu_has_bf16():
    """Whether the CPU does bf16 arithmetic (AMX-BF16 or AVX512-BF16). Without it the bf16
    engines are not worth timing: OpenVINO ignores its bf16 hint and runs f32, surgscene's
    `--dtype bf16` falls back to f32, and a 4096³ bf16 matmul through PyTorch emulates bf16 for
    many minutes (seen on an AVX2-only AMD EPYC, 2026-12-24)."""
    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    except (OSError, StopIteration):
        return True
    return "amx_bf16" in flags or "avx512_bf16" in flags


def matmul_rates(threads, bf16, n=4096, reps=3):
    torch.set_num_threads(threads)
    res = {}
    for name, dt in (("torch_matmul_f32", torch.float32), ("torch_matmul_bf16", torch.bfloat16)):
        if dt == torch.bfloat16 and not bf16:
            res[name] = None
            continue
        a = torch.randn(n, n).to(dt)
        b = torch.randn(n, n).to(dt)
        a @ b
        best = min(timed(lambda: a @ b, reps))
        res[name] = 2 * n ** 3 / (best / 1e3) / 1e9
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surgscene", required=True)
    ap.add_argument("--weights-crop", required=True, type=Path)
    ap.add_argument("--weights-frame", required=True, type=Path)
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    # Each surgscene run is a fresh process, each peer one process warmed up once and timed over
    # every round. A fresh surgscene process still fills its buffer pools and faults in its
    # maps over its first iterations: after one warm-up, the next two ran 10-20 % slower than
    # the steady state (640x512 bf16: 40.3, 36.7, then 31.5-33.6 ms; log entry 44). Three
    # warm-ups put both sides in the steady state a server runs in.
    ap.add_argument("--surgscene-warmup", type=int, default=3,
                    help="untimed iterations inside each surgscene run (0 counts its first, cold iteration)")
    ap.add_argument("--workloads", default="crop1,crop6,frame640,frame1280")
    ap.add_argument("--engines", default=None,
                    help=f"comma-separated, of {','.join(ENGINES)} (default: all; the bf16 ones only where the CPU has bf16 arithmetic)")
    ap.add_argument("--out-md", type=Path)
    ap.add_argument("--out-json", type=Path)
    args = ap.parse_args()
    T = args.threads
    os.environ["OMP_NUM_THREADS"] = str(T)
    torch.set_num_threads(T)
    torch.set_num_interop_threads(1)
    args.workdir.mkdir(parents=True, exist_ok=True)
    bf16_hw = cpu_has_bf16()
    if args.engines is None:
        engines = [e for e in ENGINES if bf16_hw or "bf16" not in e]
    else:
        engines = [e for e in args.engines.split(",") if e]
    if not bf16_hw:
        log("this CPU has no bf16 arithmetic (no AMX-BF16, no AVX512-BF16): bf16 engines "
            + ("left out" if args.engines is None else "timed as asked, but they run f32 or emulate bf16"))
    import onnxruntime as ort
    import openvino as ov

    versions = {"torch": torch.__version__, "onnxruntime": ort.__version__, "openvino": ov.get_version(),
                "numpy": np.__version__, "python": platform.python_version()}
    load_before = os.getloadavg()

    # Peaks in the same run: surgscene's register-level peaks (its own FMA/AMX loops) and
    # oneDNN's matmul rates through PyTorch.
    log("peaks ...")
    peak_json, _ = surgscene_run(args.surgscene, args.weights_frame, ["--size", "64x64", "--frame", "64x64"], 1, T, 1, 0)
    peaks = {k: peak_json["peaks"][k]["gflops"] for k in ("fp32_fma", "fp32_matmul_candle", "amx_bf16")}
    peaks.update(matmul_rates(T, bf16_hw))
    log("  " + ", ".join(f"{k} {v:.0f}" if v else f"{k} n/a" for k, v in peaks.items()))

    results = {}
    for wl in args.workloads.split(","):
        wkey, flags, nbox, title = WORKLOADS[wl]
        weights = args.weights_crop if wkey == "crop" else args.weights_frame
        log(f"== {wl}: {title}")
        io_path = args.workdir / f"{wl}-io.safetensors"
        # surgscene's setup run saves the input/output for the peers. It is not timed: it runs
        # before the peers are built and warmed up, outside the alternation (every round below
        # runs surgscene afresh, as it runs each peer).
        first, cmd = surgscene_run(args.surgscene, weights, flags, nbox, T, 1, 0, ["--no-peaks", "--save-io", str(io_path)])
        io = load_file(str(io_path))
        cfg, ext, cap, graph, words = load_native(weights)
        x = io["input"].to(torch.float32).contiguous()
        feats_ref = io["features"].numpy()
        frame = io["frame"].numpy().astype(np.uint8)
        boxes = io["boxes"].tolist()
        labels = io["labels"].tolist()
        regions = cfg["caption"]["regions"]
        variant = cfg["variant"]
        roi = cfg["extractor"]["roi_size"], cfg["extractor"]["roi_sampling_ratio"]
        size_wh = (x.shape[3], x.shape[2])

        def to_features(out):
            """Peer output -> per-box features, for the agreement check."""
            out = torch.as_tensor(np.asarray(out, dtype=np.float32))
            if variant == "crop":
                return out.numpy()
            pooled = frame_resnet.roi_align(out, io["rois"], roi[0], 1.0 / 32, roi[1])
            return pooled.mean(dim=(2, 3)).numpy()

        onnx_path = args.workdir / f"{wkey}-{x.shape[0]}x{x.shape[2]}x{x.shape[3]}.onnx"
        export_onnx(ext, x, onnx_path)
        runners, checks = {}, {}
        xn = x.numpy()
        if "torch" in engines:
            def run_torch():
                with torch.inference_mode():
                    return ext(x)
            runners["torch"] = run_torch
        if "ort" in engines:
            so = ort.SessionOptions()
            so.intra_op_num_threads = T
            so.inter_op_num_threads = 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
            runners["ort"] = lambda: sess.run(None, {"input": xn})[0]
        core = ov.Core()
        for prec in ("f32", "bf16"):
            name = f"ov-{prec}"
            if name in engines:
                compiled = core.compile_model(core.read_model(str(onnx_path)), "CPU", {
                    "INFERENCE_PRECISION_HINT": prec, "INFERENCE_NUM_THREADS": str(T), "NUM_STREAMS": "1",
                    "PERFORMANCE_HINT": "LATENCY"})
                req = compiled.create_infer_request()

                def run_ov(req=req):
                    req.infer({0: xn})
                    return req.get_output_tensor(0).data
                runners[name] = run_ov
        if "surgscene-bf16" in engines:
            # surgscene's AMX bf16 path (`--dtype bf16`): its own setup run saves its features.
            bf16_io = args.workdir / f"{wl}-io-bf16.safetensors"
            surgscene_run(args.surgscene, weights, flags, nbox, T, 1, 0, ["--no-peaks", "--dtype", "bf16", "--save-io", str(bf16_io)])
            checks["surgscene-bf16"] = diff(feats_ref, load_file(str(bf16_io))["features"].numpy())
            log(f"  surgscene-bf16: max |diff| vs surgscene f32 {checks['surgscene-bf16']['max_abs']:.3g} "
                f"({checks['surgscene-bf16']['max_rel_to_max']:.2e} of max)")
        for name, fn in runners.items():
            checks[name] = diff(feats_ref, to_features(np.array(fn())))
            log(f"  {name}: max |diff| vs surgscene {checks[name]['max_abs']:.3g} ({checks[name]['max_rel_to_max']:.2e} of max)")

        # heads and the whole frame, PyTorch eager (needs an instrument box for the graph)
        torch_heads = torch_whole = None
        if nbox >= 2 and "torch" in engines:
            feats_t = torch.from_numpy(feats_ref)

            def run_heads():
                with torch.inference_mode():
                    return heads(cap, graph, words, feats_t, frame, boxes, labels, regions,
                                 cfg["caption"]["beam_size"], cfg["caption"]["max_steps"])

            def run_whole():
                with torch.inference_mode():
                    if variant == "crop":
                        f = ext(to_tensor_input(crops_for(frame, boxes, cfg["extractor"]["crop_size"])))
                    else:
                        fm = ext(frame_input(frame, size_wh))
                        rois = frame_resnet.inclusive_boxes_to_input(boxes, frame.shape[1], frame.shape[0], *size_wh)
                        f = frame_resnet.roi_align(fm, rois, roi[0], 1.0 / 32, roi[1]).mean(dim=(2, 3))
                    return heads(cap, graph, words, f, frame, boxes, labels, regions,
                                 cfg["caption"]["beam_size"], cfg["caption"]["max_steps"])
            h = run_heads()
            checks["torch-heads"] = {"caption_torch": h.caption, "caption_surgscene": first["caption"],
                                     "same_caption": h.caption == first["caption"]}
            log(f"  heads caption: torch {h.caption!r} / surgscene {first['caption']!r}")
            torch_heads, torch_whole = run_heads, run_whole

        samples = {e: [] for e in engines}
        samples.update({"surgscene-heads": [], "surgscene-whole": [], "torch-heads": [], "torch-whole": [],
                        "surgscene-pipeline": [], "surgscene-bf16-pipeline": []})
        # Each round's samples too: engines run back to back within a round, so a ratio of two
        # engines' medians in the same round cancels the host's slower drifts (render_md).
        by_round = {k: [[] for _ in range(args.rounds)] for k in samples}
        for name, fn in runners.items():  # warm-up once, outside the timing
            fn()
        for r in range(args.rounds):
            marks = {k: len(v) for k, v in samples.items()}
            order = engines[r % len(engines):] + engines[:r % len(engines)]
            for e in order:
                if e == "surgscene":
                    js = surgscene_run(args.surgscene, weights, flags, nbox, T, args.iters, args.surgscene_warmup,
                                       ["--no-peaks", "--samples"])[0]
                    # The extractor alone, back to back, as every peer here is timed; inside the
                    # frame pipeline (heads in between) kept beside it.
                    samples["surgscene"] += js["samples"].get("extractor_alone", js["samples"]["extractor"])
                    samples["surgscene-pipeline"] += js["samples"]["extractor"]
                    samples["surgscene-heads"] += js["samples"]["heads"]
                    samples["surgscene-whole"] += js["samples"]["model_total"]
                elif e == "surgscene-bf16":
                    js = surgscene_run(args.surgscene, weights, flags, nbox, T, args.iters, args.surgscene_warmup,
                                       ["--no-peaks", "--samples", "--dtype", "bf16"])[0]
                    samples["surgscene-bf16"] += js["samples"].get("extractor_alone", js["samples"]["extractor"])
                    samples["surgscene-bf16-pipeline"] += js["samples"]["extractor"]
                elif e in runners:
                    samples[e] += timed(runners[e], args.iters)
                    if e == "torch" and torch_heads is not None:
                        samples["torch-heads"] += timed(torch_heads, args.iters)
                        samples["torch-whole"] += timed(torch_whole, args.iters)
            for k, v in samples.items():
                by_round[k][r] = v[marks[k]:]
            log(f"  round {r + 1}/{args.rounds}: " + ", ".join(
                f"{k} {statistics.median(v):.1f}" for k, v in samples.items() if v))
        med = {k: statistics.median(v) for k, v in samples.items() if v}
        results[wl] = {"title": title, "gflop": first["extractor"]["gflop"], "boxes": nbox, "input": first["model"]["input"],
                       "medians_ms": med, "n": {k: len(v) for k, v in samples.items() if v}, "checks": checks,
                       "mins_ms": {k: min(v) for k, v in samples.items() if v},
                       "round_medians_ms": {k: [statistics.median(x) if x else None for x in rs]
                                            for k, rs in by_round.items() if samples[k]},
                       "surgscene_command": cmd}
        write(args, T, peak_json, versions, peaks, load_before, results)  # after each workload: partial runs survive
    print(write(args, T, peak_json, versions, peaks, load_before, results))


def write(args, T, peak_json, versions, peaks, load_before, results):
    out = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpu": peak_json["cpu"], "threads": T,
           "rounds": args.rounds, "iters": args.iters, "surgscene_warmup": args.surgscene_warmup, "versions": versions,
           "surgscene_version": peak_json["surgscene_version"], "peaks_gflops": peaks, "loadavg_before": load_before,
           "loadavg_after": os.getloadavg(), "bf16_hardware": cpu_has_bf16(), "workloads": results}
    md = render_md(out)
    if args.out_md:
        args.out_md.write_text(md)
    if args.out_json:
        args.out_json.write_text(json.dumps(out, indent=1) + "\n")
    return md


def fmt(v):
    return "—" if v is None else (f"{v:.1f}" if v >= 10 else f"{v:.2f}")


def render_md(o):
    p = o["peaks_gflops"]
    v = o["versions"]
    lines = [
        f"# surgscene vs peers — {o['date']}",
        "",
        f"CPU: {o['cpu']}; {o['threads']} threads for every engine; {o['rounds']} rounds × {o['iters']} iterations, "
        f"engines alternating (surgscene warm-up {o['surgscene_warmup']} per run, peers warmed up once); medians in ms. surgscene {o['surgscene_version']}, PyTorch {v['torch']}, "
        f"ONNX Runtime {v['onnxruntime']}, OpenVINO {v['openvino']}. Load average before/after: "
        f"{o['loadavg_before'][0]:.2f} / {o['loadavg_after'][0]:.2f} (shared machine: treat as upper bounds).",
        "",
        "Peaks measured in the same run (GFLOP/s): "
        + ", ".join(f"{k} {fmt(val)}" if val else f"{k} not measured" for k, val in p.items()) + ".",
        "",
    ]
    if not o.get("bf16_hardware", True):
        lines += ["This CPU has no bf16 arithmetic (no AMX-BF16, no AVX512-BF16): the bf16 columns are empty "
                  "(OpenVINO would ignore its bf16 hint and run f32; surgscene's `--dtype bf16` falls back to f32).", ""]
    lines += [
        "## Extractor (same weights, same input tensor)",
        "",
        "| workload | GFLOP | surgscene f32 | surgscene bf16 | PyTorch eager | ORT f32 | OpenVINO f32 | OpenVINO bf16 | surgscene f32 / best f32 peer | surgscene bf16 / OV bf16 | surgscene f32 effective GFLOP/s (% FMA peak) | surgscene bf16 GFLOP/s (% AMX peak) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for wl, r in o["workloads"].items():
        m = r["medians_ms"]
        peers = [m[k] for k in ("torch", "ort", "ov-f32") if k in m]
        best = min(peers) if peers else None
        s = m.get("surgscene")
        ratio = f"{s / best:.2f}×" if s and best else "—"
        sb = m.get("surgscene-bf16")
        rbf = f"{sb / m['ov-bf16']:.2f}×" if sb and "ov-bf16" in m else "—"
        gf = r["gflop"] / (s / 1e3) if s else None
        pct = f" ({100 * gf / p['fp32_fma']:.0f}%)" if gf and p.get("fp32_fma") else ""
        gfb = r["gflop"] / (sb / 1e3) if sb else None
        pctb = f" ({100 * gfb / p['amx_bf16']:.0f}%)" if gfb and p.get("amx_bf16") else ""
        lines.append(f"| {r['title']} | {r['gflop']:.1f} | {fmt(s)} | {fmt(sb)} | {fmt(m.get('torch'))} | {fmt(m.get('ort'))} | "
                     f"{fmt(m.get('ov-f32'))} | {fmt(m.get('ov-bf16'))} | {ratio} | {rbf} | {fmt(gf)}{pct} | {fmt(gfb)}{pctb} |")
    lines += ["", "surgscene's columns time the extractor alone, back to back on the same input, as the peers are "
              "timed (`bench model`'s `extractor_alone`). Inside the frame pipeline, with the heads running between "
              "two frames, the same extractor took (medians, ms): "
              + "; ".join(f"{r['title']}: f32 {fmt(r['medians_ms'].get('surgscene-pipeline'))}, bf16 "
                          f"{fmt(r['medians_ms'].get('surgscene-bf16-pipeline'))}" for r in o["workloads"].values()) + ".",
              "", "GFLOP counts every conv's multiply-adds as a direct convolution computes them. surgscene's f32 "
              "path runs the 3×3 stride-1 convs as Winograd F(2×2, 3×3), 16 products per 2×2 outputs instead of 36 "
              "(src/model/kernels/conv_winograd.rs), so its *effective* rate can approach or pass the FMA peak; "
              "the products it executes are ≈ 0.51× those GFLOP on the paper crop variant."]
    lines += ["", "### The same run read three ways", "",
              "On a shared host one engine's median can move by half between runs. Besides the ratio of medians "
              "above: the ratio of each engine's fastest iteration (best of), and the median over rounds of the "
              "ratio within each round (paired: the engines ran back to back, so drifts of the host's speed "
              "cancel). The f32 peer is the one with the lowest median.", "",
              "| workload | f32 / best f32 peer: medians | best of | paired | bf16 / OV bf16: medians | best of | paired |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for wl, r in o["workloads"].items():
        m, lo, rm = r["medians_ms"], r.get("mins_ms", {}), r.get("round_medians_ms", {})
        peers = [k for k in ("torch", "ort", "ov-f32") if k in m]
        best = min(peers, key=lambda k: m[k]) if peers else None

        def ratios(a, b):
            if a not in m or b is None or b not in m:
                return ["—"] * 3
            pairs = [x / y for x, y in zip(rm.get(a, []), rm.get(b, [])) if x and y]
            return [f"{m[a] / m[b]:.2f}×",
                    f"{lo[a] / lo[b]:.2f}×" if a in lo and b in lo else "—",
                    f"{statistics.median(pairs):.2f}×" if pairs else "—"]
        lines.append(f"| {r['title']} | " + " | ".join(ratios("surgscene", best) + ratios("surgscene-bf16", "ov-bf16")) + " |")
    lines += ["", "## Heads (caption encoder + beam search + graph) and the whole frame (crop/resize + extractor + heads), vs PyTorch eager", "",
              "The PyTorch side is the reference implementation of tests/reference/ (written for exactness: a "
              "Python loop per beam step and per graph node), so these ratios compare against an unoptimised "
              "eager program, not a tuned peer.", "",
              "| workload | surgscene heads | PyTorch heads | ratio | surgscene whole | PyTorch whole | ratio |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for wl, r in o["workloads"].items():
        m = r["medians_ms"]
        if "torch-heads" not in m:
            continue
        lines.append(f"| {r['title']} | {fmt(m.get('surgscene-heads'))} | {fmt(m['torch-heads'])} | "
                     f"{m.get('surgscene-heads', 0) / m['torch-heads']:.2f}× | {fmt(m.get('surgscene-whole'))} | "
                     f"{fmt(m['torch-whole'])} | {m.get('surgscene-whole', 0) / m['torch-whole']:.2f}× |")
    lines += ["", "## Agreement with surgscene's output (max |difference|, and as a share of the largest |value|)", "",
              "| workload | engine | max abs | relative |", "|---|---|---:|---:|"]
    for wl, r in o["workloads"].items():
        for e, c in r["checks"].items():
            if "max_abs" in c:
                lines.append(f"| {wl} | {e} | {c['max_abs']:.3g} | {c['max_rel_to_max']:.2e} |")
            else:
                lines.append(f"| {wl} | {e} | caption {'identical' if c['same_caption'] else 'DIFFERS'}: {c['caption_torch']!r} | |")
    lines += ["", "surgscene's setup run of each workload (untimed; the timed runs of every round take `--iters`, `--warmup` and `--samples` instead of `--save-io`):", ""]
    lines += [f"- `{r['surgscene_command']}`" for r in o["workloads"].values()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
