#!/usr/bin/env bash
# Session 23, after vm_runs.sh (ed15fc9, the signature on by default): the hidden objects'
# seeds 3-9 and the own objects' seeds 1-4 on the 2-core VM, two workers.
set -u
cd "$(dirname "$0")/../../../.."
OUT=experiments/results/evaluate/session23/vm
P="python3 experiments/eval_pool.py --workers 2"
$P --settings bottle_hidden,box_hidden,bowl_hidden,drill_hidden --first-seed 3 --seeds 7 \
  --out $OUT/hidden_3_9 -- --no-progress
$P --settings d_puck_hidden,notched_box_hidden,l_bracket,thin_plate,tall_bottle --first-seed 1 \
  --seeds 4 --out $OUT/own_1_4 -- --no-progress
