#!/bin/sh
# Ablation of the paper's additions (RESULTS.md, Tables 1/2): the variants ca, ca-vl and sa-vl
# trained with the exact settings of runs/urban-v1 (the `full` variant) to the same step budget.
# The three run side by side, one thread each.
set -e
BIN=${BIN:-depthfill}
STEPS=${STEPS:-800}
train() {
  RAYON_NUM_THREADS=1 nice -n 19 "$BIN" train --out runs/ablation/$1 --variant $1 --width 8 --size 128 \
    --steps $STEPS --lr 4e-4 --checkpoint-every 200 --synth-scenes 100 --seed 0 $RESUME \
    > runs/ablation/$1.log 2>&1
}
train ca & train ca-vl & train sa-vl & wait
