#!/usr/bin/env bash
# Issue #8's GPU check, for a machine with an NVIDIA GPU:
#   1. build surgscene and the parity test with `--features cuda` (or use binaries built
#      elsewhere: SURGSCENE_BIN and PARITY_BIN, e.g. from `bench/gpu.sh --build-only`);
#   2. CUDA against the CPU, tests/cuda_parity.rs: features and edge logits within 1e-3 of
#      their scale, the default model's captions identical;
#   3. `bench model --device cuda` on compare.sh's workloads (paper widths, random init, seed 1)
#      and the default model, the per-stage table of each, and the target: the paper crop
#      variant with 6 crops within one 60 Hz frame, model p99 <= 16.7 ms.
# Writes bench/results/gpu-<date>.{txt,jsonl} (or under OUT).
#
#   bench/gpu.sh [--iters 100] [--build-only]
#
# Environment:
#   CUDA_COMPUTE_CAP  for the build (default: read off nvidia-smi, e.g. 90 for an H100)
#   FEATURES          cargo features of the build (default: cuda; cudnn for cuDNN's convolutions)
#   SURGSCENE_BIN, PARITY_BIN   prebuilt binaries: skip the build (a machine without cargo)
#   DEVICE            the device to bench (default: cuda:0)
#   OUT               folder for the results (default: bench/results)
set -euo pipefail
cd "$(dirname "$0")/.."

iters=100
build_only=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --iters) iters="$2"; shift 2 ;;
    --build-only) build_only=1; shift ;;
    *) echo "bench/gpu.sh: unknown argument $1 (expected --iters N or --build-only)" >&2; exit 2 ;;
  esac
done

if [[ -z "${CUDA_COMPUTE_CAP:-}" ]] && command -v nvidia-smi > /dev/null; then
  CUDA_COMPUTE_CAP="$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d '. ')"
  export CUDA_COMPUTE_CAP
fi
FEATURES="${FEATURES:-cuda}"

if [[ -z "${SURGSCENE_BIN:-}" || -z "${PARITY_BIN:-}" ]]; then
  command -v nvcc > /dev/null || { echo "bench/gpu.sh: the CUDA build needs nvcc on PATH" >&2; exit 2; }
  [[ -n "${CUDA_COMPUTE_CAP:-}" ]] || { echo "bench/gpu.sh: no GPU visible; set CUDA_COMPUTE_CAP (e.g. 90) to build" >&2; exit 2; }
  target="${CARGO_TARGET_DIR:-target}/cuda"
  cargo build --release --features "$FEATURES" --target-dir "$target" --bin surgscene
  SURGSCENE_BIN="$target/release/surgscene"
  PARITY_BIN="$(cargo test --release --features "$FEATURES" --target-dir "$target" --test cuda_parity --no-run --message-format=json \
    | python3 -c 'import json,sys; print([m["executable"] for m in map(json.loads, sys.stdin) if m.get("executable") and m["target"]["name"] == "cuda_parity"][-1])')"
  if [[ $build_only == 1 ]]; then
    mkdir -p bench/gpu-bin
    cp "$SURGSCENE_BIN" bench/gpu-bin/surgscene
    cp "$PARITY_BIN" bench/gpu-bin/cuda_parity
    echo "built bench/gpu-bin/{surgscene,cuda_parity} (compute capability $CUDA_COMPUTE_CAP, features $FEATURES)"
    exit 0
  fi
fi

command -v nvidia-smi > /dev/null || { echo "bench/gpu.sh: no NVIDIA GPU here (nvidia-smi missing)" >&2; exit 2; }
OUT="${OUT:-bench/results}"
DEVICE="${DEVICE:-cuda:0}"
mkdir -p "$OUT"
stamp="$(date -u +%Y-%m-%d-%H%M)"
txt="$OUT/gpu-$stamp.txt"
jsonl="$OUT/gpu-$stamp.jsonl"
: > "$jsonl"
{
  echo "# bench/gpu.sh, $stamp"
  nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv,noheader
  echo "binary: $SURGSCENE_BIN ($("$SURGSCENE_BIN" --version)), features $FEATURES, device $DEVICE, $iters iterations"
} | tee "$txt"

echo "## CUDA against the CPU (tests/cuda_parity.rs)" | tee -a "$txt"
# The test reads the default model from ./weights (the repository root).
"$PARITY_BIN" --test-threads 1 --nocapture 2>&1 | tee -a "$txt"

work="${WORKDIR:-/tmp/surgscene-gpu}"
mkdir -p "$work"
[[ -f "$work/crop/model.safetensors" ]] || "$SURGSCENE_BIN" init --variant crop --seed 1 --out "$work/crop" > /dev/null
[[ -f "$work/frame/model.safetensors" ]] || "$SURGSCENE_BIN" init --variant frame --seed 1 --out "$work/frame" > /dev/null

# name | weights | flags (as bench/peers.py's WORKLOADS)
workloads=(
  "crop1|$work/crop|--variant crop --boxes 1"
  "crop6|$work/crop|--variant crop --boxes 6"
  "frame640|$work/frame|--variant frame --size 640x512 --boxes 6"
  "frame1280|$work/frame|--variant frame --size 1280x1024 --boxes 6"
  "default|weights|--boxes 3"
)
for w in "${workloads[@]}"; do
  IFS='|' read -r name weights flags <<< "$w"
  echo "## $name: bench model --weights $weights $flags --device $DEVICE" | tee -a "$txt"
  # shellcheck disable=SC2086
  "$SURGSCENE_BIN" bench model --weights "$weights" $flags --device "$DEVICE" --iters "$iters" --warmup 10 --no-peaks | tee -a "$txt"
  # shellcheck disable=SC2086
  "$SURGSCENE_BIN" bench model --weights "$weights" $flags --device "$DEVICE" --iters "$iters" --warmup 10 --no-peaks --json \
    | python3 -c 'import json,sys; r=json.load(sys.stdin); r["workload"]=sys.argv[1]; print(json.dumps(r))' "$name" >> "$jsonl"
done

echo "## Summary (ms; model = the model's own total, total = decode to serialised JSON)" | tee -a "$txt"
python3 - "$jsonl" << 'PY' | tee -a "$txt"
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print(f"{'workload':10} {'extractor p50':>13} {'model p50':>9} {'model p99':>9} {'total p50':>9} {'total p99':>9} {'frames/s':>8}")
for r in rows:
    s = r["stages"]
    print(f"{r['workload']:10} {s['extractor']['p50']:13.2f} {s['model_total']['p50']:9.2f} {s['model_total']['p99']:9.2f} "
          f"{s['total']['p50']:9.2f} {s['total']['p99']:9.2f} {r['frames_per_s']:8.1f}")
crop6 = next(r for r in rows if r["workload"] == "crop6")
p99 = crop6["stages"]["model_total"]["p99"]
print(f"target (paper crop variant, 6 crops, one 60 Hz frame): model p99 {p99:.2f} ms {'<=' if p99 <= 16.7 else '>'} 16.7 ms: "
      f"{'met' if p99 <= 16.7 else 'NOT met'}")
PY
echo "wrote $txt and $jsonl" >&2
