#!/usr/bin/env bash
# Trains the default model in weights/ from scratch on synthetic data (see weights/README.md).
# Usage: weights/train_default.sh [SURGSCENE_BINARY] [WORK_DIR]
# Every stage is a documented `surgscene` command; logs and per-epoch metrics go to WORK_DIR.
set -euo pipefail
S=${1:-surgscene}
W=${2:-/tmp/surgscene-default}
mkdir -p "$W"
cd "$W"
log() { echo "[$(date -u +%H:%M:%S)] $*"; }

# 1. Synthetic data, 1280x1024 PNG, the paper's sequence numbering (SD: 14 seqs, TD: 23).
[ -d sd ] || $S synth --out sd --domain source --split-like-paper --frames 40 --seed 7
[ -d td ] || $S synth --out td --domain target --split-like-paper --frames 12 --seed 7

# 2. A fresh frame-variant model: ResNet18 trunk at base width 16, input 320x256,
#    caption transformer d_model 256 (8 heads, d_ff 256), graph readout 256, word vectors random.
[ -d init ] || $S init --variant frame --base-width 16 --d-model 256 --d-ff 256 --readout-hidden 256 \
    --frame-size 320x256 --seed 1 --name surgscene-default --out init

# 3. CICL extractor: period 0 = source classes 0-8 (SD train), period 1 = novel 9-10 (TD train).
# Each stage is skipped when its output exists, so an interrupted recipe can be re-run.
log "extractor"
[ -d ext/model ] || $S train extractor --init init --data sd --split sd-train --novel-data td --novel-split td-train \
    --every 4 --epochs 3 --ft-epochs 1 --batch 8 --lr 1e-3 --seed 1 --out ext --quiet

# 4. STL heads on the frozen extractor, source domain (D1 for the graph).
log "caption (SD)"
[ -d cap-sd/model ] || $S train caption --weights ext/model --data sd --split sd-train --val-split sd-val --max-val-frames 48 \
    --epochs 7 --batch 16 --lr 5e-4 --feature-bn eval --seed 1 --out cap-sd --quiet
log "graph (D1 SD -> D2 TD)"
[ -d graph/model ] || $S train graph --weights cap-sd/caption/best_caption --data sd --split sd-train --val-split sd-val \
    --max-val-frames 24 --target-data td --target-split td-train --stages d1,d2 --epochs-d1 10 --epochs-d2 5 \
    --lr 1e-3 --replay 48 --batch 16 --feature-bn eval --seed 1 --out graph --quiet

# 5. Few-shot caption adaptation: the SD caption head fine-tuned on TD train.
log "caption (few-shot TD)"
[ -d cap-td/model ] || $S train caption --weights graph/model --data td --split td-train --val-split td-val --max-val-frames 24 \
    --epochs 5 --batch 16 --lr 2e-4 --feature-bn eval --seed 1 --out cap-td --quiet

# 6. Task-aware MTL, few-shot fine-tuning (MTL-FT) on TD train, extractor trainable.
log "mtl-ft (few-shot)"
[ -d mtl/model ] || $S train mtl --regime ta-ft --adapt few-shot --weights cap-td/model --data td --split td-train \
    --val-split td-val --max-val-frames 24 --epochs 2 --batch 4 --lr 5e-5 --seed 1 --out mtl --quiet
log "done"
