#!/usr/bin/env bash
# Session 23's runs on the 2-core VM after the signature became the default (3843109), in
# order, two workers each: the default scene's seeds 0-1 with and without it (the same
# machine, the same load: its cost), the knob's seeds 12-19, the hidden objects' seeds 1-2.
set -u
cd "$(dirname "$0")/../../../.."
OUT=experiments/results/evaluate/session23/vm
P="python3 experiments/eval_pool.py --workers 2"
$P --settings default --seeds 2 --out $OUT/default_0_1 -- --no-progress
$P --settings default --seeds 2 --out $OUT/default_0_1_off -- --no-progress --check-signature 0
$P --settings knob_hidden --first-seed 12 --seeds 8 --out $OUT/knob_12_19 -- --no-progress
$P --settings bottle_hidden,box_hidden,bowl_hidden,drill_hidden --first-seed 1 --seeds 2 \
  --out $OUT/hidden_1_2 -- --no-progress
