#!/usr/bin/env bash
# Session 5, device call 1: the loop without the physics check (A) and at main's defaults (B:
# the physics check, the transported belief after a detected motion), five settings, on the
# device machine's CPUs (JAX on the CPU: the CPU default sizes), pinned workers; results in
# $OUT/r. From the project root, with the wheels in .whl/ (carry [".whl"]).
set -u
source "$(dirname "$0")/_prelude.sh"
S=knob_hidden,mug_visible,tall_bottle,thin_plate,bottle_hidden
P="python3 experiments/eval_pool.py --settings $S --seeds ${SEEDS:-10} --deadline ${DEADLINE:-380}"
$P --workers 7 --cpu-offset 1 --out "$R/A_no_physics_check" -- --no-physics-check \
  > "$R/A.log" 2>&1 &
$P --workers 8 --cpu-offset 8 --out "$R/B_main" > "$R/B.log" 2>&1 &
wait
tail -n 2 "$R"/*.log
