#!/usr/bin/env bash
# surgscene vs PyTorch eager, ONNX Runtime and OpenVINO (f32 and bf16) on the same extractor,
# heads and whole frame: same weights, same input tensors, same thread count, run alternately.
# Writes bench/results/compare-<date>.{md,json} and prints the table. See docs/PERFORMANCE.md.
#
#   bench/compare.sh [--threads 2] [--rounds 2] [--iters 3] [--workloads crop1,crop6,frame640,frame1280]
#
# Environment:
#   PYTHON    interpreter with torch, numpy, safetensors, opencv-python-headless, onnx,
#             onnxruntime, openvino (default: /work/pyref/bin/python if present, else
#             bench/.venv/bin/python, created on first use with
#             `python3 -m venv bench/.venv && bench/.venv/bin/pip install -r bench/requirements.txt`).
#   SURGSCENE the binary (default: built here with `cargo build --release`).
#   WORKDIR   scratch for weights, ONNX files and saved inputs (default: /tmp/surgscene-compare).
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x /work/pyref/bin/python ]]; then
    PYTHON=/work/pyref/bin/python
  else
    if [[ ! -x bench/.venv/bin/python ]]; then
      python3 -m venv bench/.venv
      bench/.venv/bin/pip install -r bench/requirements.txt
    fi
    PYTHON=bench/.venv/bin/python
  fi
fi
if [[ -z "${SURGSCENE:-}" ]]; then
  cargo build --release --quiet
  SURGSCENE="${CARGO_TARGET_DIR:-target}/release/surgscene"
fi
WORKDIR="${WORKDIR:-/tmp/surgscene-compare}"
mkdir -p "$WORKDIR"

# The paper's widths, randomly initialised (reference initialisation), seed 1, and both sides
# read these exact files (AMX products run faster on zeros, so the values matter a little).
[[ -f "$WORKDIR/crop/model.safetensors" ]] || "$SURGSCENE" init --variant crop --seed 1 --out "$WORKDIR/crop"
[[ -f "$WORKDIR/frame/model.safetensors" ]] || "$SURGSCENE" init --variant frame --seed 1 --out "$WORKDIR/frame"

stamp="$(date -u +%Y-%m-%d-%H%M)"
"$PYTHON" bench/peers.py --surgscene "$SURGSCENE" --weights-crop "$WORKDIR/crop" --weights-frame "$WORKDIR/frame" \
  --workdir "$WORKDIR" --out-md "bench/results/compare-$stamp.md" --out-json "bench/results/compare-$stamp.json" "$@"
echo "wrote bench/results/compare-$stamp.md" >&2
