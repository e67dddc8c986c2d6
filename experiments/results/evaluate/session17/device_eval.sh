#!/usr/bin/env bash
# Session 17, one device call (one H100/H200 + 16 CPUs), from the project root, on the machine
# the stop-model calls left warm (/tmp/site holds their packages: ../../stopmodel/mjx_gpu/
# session17/build_site.sh): the default scene at the accelerator sizes of nbpe run
# (H = 1024, 500 points, A = 4096, 300 prior steps), 4 eval_pool workers sharing the GPU,
# each pinned to one CPU for its C-engine executor; no trial starts after DEADLINE seconds.
# Results land in /tmp/r/accel_default, packed into $OUT/r.tgz at the end or by a watchdog.
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS= XLA_PYTHON_CLIENT_MEM_FRACTION=0.2
T0=$(date +%s)
LIMIT=${CALL_LIMIT:-570}
[ -f /tmp/site/mujoco/__init__.py ] || { echo "no packages in /tmp/site: not the warm machine"; exit 3; }
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep $(( LIMIT - ($(date +%s) - T0) )); pack ) > /dev/null 2>&1 &
WATCH=$!
{ git log --oneline -1; git status --short; nvidia-smi -L; } > "$R/eval_machine.txt" 2>&1
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 20 > "$R/eval_gpu_mon.csv" 2>&1 &
MON=$!
timeout $(( LIMIT - 15 - ($(date +%s) - T0) )) python3 experiments/eval_pool.py --settings default \
  --seeds "${SEEDS:-8}" --workers 4 --deadline "${DEADLINE:-300}" --out "$R/accel_default" -- \
  --hypotheses 1024 --points 500 --candidates 4096 --prior-steps 300 --no-progress \
  > "$R/accel_default.log" 2>&1
echo "eval_pool rc=$? wall $(( $(date +%s) - T0 )) s" | tee -a "$R/accel_default.log"
kill "$MON" 2>/dev/null
tail -n 30 "$R/accel_default.log"
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
