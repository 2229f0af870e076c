#!/usr/bin/env bash
# The exact recipe of the default model in weights/ (see weights/README.md for data, scores and
# caveats). Usage: weights/train_default.sh [SURGSCENE_BINARY] [WORK_DIR]
# Every stage is a documented `surgscene` command; each one's per-epoch metrics are in
# WORK_DIR/<stage>/metrics.jsonl. Stages are skipped when their output exists (re-runnable).
set -euo pipefail
S=${1:-surgscene}
W=${2:-/tmp/surgscene-default}
mkdir -p "$W"
cd "$W"
log() { echo "[$(date -u +%H:%M:%S)] $*"; }

# 1. Synthetic data (1280x1024 PNG). The paper's sequence numbering for the extractor stage
#    (SD: 14 sequences x 40 frames, TD: 23 x 12) ...
[ -d sd ] || $S synth --out sd --domain source --split-like-paper --frames 40 --seed 7
[ -d td ] || $S synth --out td --domain target --split-like-paper --frames 12 --seed 7
#    ... and many short sequences for the heads (diversity generalises better than length),
#    with held-out test sets from other seeds.
[ -d sd-train ] || $S synth --out sd-train --domain source --sequences 60 --frames 8 --seed 11
[ -d sd-test ]  || $S synth --out sd-test  --domain source --sequences 12 --frames 8 --seed 12
[ -d td-train ] || $S synth --out td-train --domain target --sequences 16 --frames 6 --seed 13
[ -d td-test ]  || $S synth --out td-test  --domain target --sequences 12 --frames 6 --seed 14

# 2. A fresh frame-variant model: ResNet18 trunk at base width 16 on a 320x256 input, caption
#    transformer d_model 256 (8 heads, d_ff 256), graph readout 256, word vectors random (seeded).
[ -d init ] || $S init --variant frame --base-width 16 --d-model 256 --d-ff 256 --readout-hidden 256 \
    --frame-size 320x256 --seed 1 --name surgscene-default --out init

# 3. CICL extractor: period 0 = source classes 0-8 (SD train, every 4th frame), period 1 = the
#    novel classes 9-10 (TD train) + exemplar memory, then class-balanced fine-tuning.
log "extractor"
[ -d ext/model ] || $S train extractor --init init --data sd --split sd-train --novel-data td --novel-split td-train \
    --every 4 --epochs 3 --ft-epochs 1 --batch 8 --lr 1e-3 --seed 1 --out ext --quiet

# 4. STL caption head on the frozen extractor (source domain), best caption = max CIDEr on the
#    first 48 frames of sd-test.
log "caption (SD)"
[ -d cap2/model ] || $S train caption --weights ext/model --data sd-train --split all --val-split all \
    --val-data sd-test --max-val-frames 48 --epochs 8 --batch 16 --lr 2e-4 --feature-bn eval --seed 1 \
    --out cap2 --quiet

# 5. STL graph head: D1 on the source domain, D2 on the target with distillation from D1.
log "graph (D1 SD -> D2 TD)"
[ -d graph2/model ] || $S train graph --weights cap2/caption/best_caption --data sd-train --split all \
    --val-split all --val-data sd-test --max-val-frames 24 --target-data td-train --target-split all \
    --stages d1,d2 --epochs-d1 12 --epochs-d2 6 --lr 1e-3 --replay 48 --batch 16 --feature-bn eval \
    --seed 1 --out graph2 --quiet

# 6. Few-shot caption adaptation: the caption head fine-tuned on the target domain's training frames.
log "caption (few-shot TD)"
[ -d cap2-td/model ] || $S train caption --weights graph2/model --data td-train --split all --val-split all \
    --val-data td-test --max-val-frames 24 --epochs 4 --batch 16 --lr 2e-4 --feature-bn eval --seed 1 \
    --out cap2-td --quiet

# 7. More diverse source-domain data (many short sequences), separate validation sets for
#    checkpoint selection, and larger held-out test sets (other seeds; never trained or selected on).
[ -d sd-mtl ]     || $S synth --out sd-mtl     --domain source --sequences 160 --frames 3 --seed 31
[ -d sd-val ]     || $S synth --out sd-val     --domain source --sequences 24  --frames 2 --seed 32
[ -d sd-heldout ] || $S synth --out sd-heldout --domain source --sequences 48  --frames 3 --seed 33
[ -d td-val ]     || $S synth --out td-val     --domain target --sequences 12  --frames 2 --seed 34
[ -d td-heldout ] || $S synth --out td-heldout --domain target --sequences 36  --frames 2 --seed 35

# 8. Graph head retrained from scratch on the wider SD data (D1), then D2 on TD with 96 replayed
#    SD frames per epoch distilled from D1.
log "graph v2"
[ -d graph3/model ] || $S train graph --weights cap2-td/model --fresh --data sd-mtl --split all --mix-data sd-train --mix-split all \
    --val-split all --val-data sd-val --target-data td-train --target-split all --stages d1,d2 --epochs-d1 10 --epochs-d2 5 \
    --lr 1e-3 --replay 96 --batch 16 --feature-bn eval --seed 1 --out graph3 --quiet

# 9. Caption head: TD few-shot frames mixed with the SD data, continuing from step 6's head, so
#    it keeps the target domain and recovers the source domain it forgot in step 6. Best caption
#    = max CIDEr on sd-val. The final model is cap3/caption/best_caption.
log "caption v2 (TD + SD mix)"
[ -d cap3/model ] || $S train caption --weights graph3/model --data td-train --split all --mix-data sd-mtl --mix-split all \
    --val-split all --val-data sd-val --epochs 5 --batch 16 --lr 2e-4 --feature-bn eval --seed 1 --out cap3 --quiet

# 10. Held-out scores beside the majority-class / most-frequent-caption baselines.
M=cap3/caption/best_caption
for d in sd-heldout td-heldout sd-test td-test; do
  $S eval --weights $M --data $d --split all --baseline-split all --baseline-data ${d%%-*}-train > eval-$d.json
done
log "done: the model is $M"
