#!/usr/bin/env bash
# Session 6, device call 1: main's defaults (the physics check, the transported belief), 20
# seeds of the issue-15 settings (default, mug_visible, tall_bottle, thin_plate, knob_hidden)
# and of the four other built-in objects with their feature hidden (issue 14), on the device
# machine's CPUs (JAX on the CPU: the CPU default sizes), 15 pinned workers dealt seed-major.
# Results in $OUT/r/main; a rerun with the same folder carried back resumes (RESUME=path).
set -u
source "$(dirname "$0")/../session5/_prelude.sh"
S=default,mug_visible,tall_bottle,thin_plate,knob_hidden,bottle_hidden,box_hidden,bowl_hidden,drill_hidden
if [ -n "${RESUME:-}" ]; then cp -r "$RESUME" "$R/main"; fi
python3 experiments/eval_pool.py --settings "$S" --seeds "${SEEDS:-20}" \
  --deadline "${DEADLINE:-450}" --workers 15 --cpu-offset 1 --out "$R/main" > "$R/main.log" 2>&1
tail -n 3 "$R/main.log"
