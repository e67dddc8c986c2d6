#!/usr/bin/env bash
# Session 5, device call 2: main's defaults (the physics check, the transported belief) on the
# four other built-in objects with their feature hidden (seeds 0-9) and seeds 10-19 of the
# default scene, the mug with its handle in view and the knob cylinder, on the device
# machine's CPUs (JAX on the CPU: the CPU default sizes), pinned workers; results in $OUT/r.
set -u
source "$(dirname "$0")/_prelude.sh"
D=${DEADLINE:-380}
python3 experiments/eval_pool.py --settings bottle_hidden,bowl_hidden,drill_hidden,box_hidden \
  --seeds 10 --deadline "$D" --workers 8 --cpu-offset 1 --out "$R/objects" > "$R/objects.log" 2>&1 &
python3 experiments/eval_pool.py --settings default,mug_visible,knob_hidden --first-seed 10 \
  --seeds 10 --deadline "$D" --workers 7 --cpu-offset 9 --out "$R/seeds10_19" > "$R/s10.log" 2>&1 &
wait
tail -n 2 "$R"/*.log
