#!/usr/bin/env bash
# Session 19: experiments/bench_candidates.py on the device's GPU at nbpe run's accelerator
# sizes (one process, not pinned), the packages' parts carried as for device_eval.sh.
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS=
for p in .whl_min/site.part.*; do
  [ -f "$p" ] && bash experiments/results/stopmodel/mjx_gpu/session17/site_part.sh "$p"
done
[ -f /tmp/site/mujoco/__init__.py ] || { echo "no packages in /tmp/site"; exit 3; }
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi -L
timeout "${BENCH_LIMIT:-380}" python3 experiments/bench_candidates.py --configs "${CONFIGS:-1x1,1x4,8x1,8x4}" \
  --out "$OUT/bench_candidates_gpu.json" ${BENCH_ARGS:-} 2>&1 | grep -v "^\*\*\*\|^$" | tee "$OUT/bench_candidates_gpu.log"
