#!/usr/bin/env bash
# Session 19, one device call (one H100/H200 + 16 CPUs), from the project root, with the
# packages' parts carried (.whl_min/site.part.*, site.sha256: ../../stopmodel/mjx_gpu/session17/
# build_site.sh) or already in /tmp/site. Three eval_pool pools side by side:
#   /tmp/r/accel:  the default scene at nbpe run's accelerator sizes (H 1024, 500 points, A 4096,
#                  300 prior steps) on the GPU, $WG workers (CPUs 0..WG-1), seeds $FIRSTG..+$SEEDSG-1
#   /tmp/r/$N1:    settings $S1 on the CPU (CPU default sizes), seeds $FIRST1..+$SEEDS1-1, $W1 workers
#   /tmp/r/$N2:    the same with S2 (skipped when empty)
# Every pool uses the loop's defaults (the sweep proposal) plus its args A1 / A2 / AG.
# No trial starts after DEADLINE s; a later call with the same /tmp/r resumes (finished trials
# are kept). Results are packed into $OUT/r.tgz at the end or by a watchdog at CALL_LIMIT s.
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS=
T0=$(date +%s)
LIMIT=${CALL_LIMIT:-570}
for p in .whl_min/site.part.*; do
  [ -f "$p" ] && bash experiments/results/stopmodel/mjx_gpu/session17/site_part.sh "$p"
done
[ -f /tmp/site/mujoco/__init__.py ] || { echo "no packages in /tmp/site"; exit 3; }
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep $(( LIMIT - ($(date +%s) - T0) )); pack ) > /dev/null 2>&1 &
WATCH=$!
{ git log --oneline -1; git status --short | head -5; nproc; lscpu | head -16; nvidia-smi -L;
  python3 -c "import mujoco, jax; print(mujoco.__version__, jax.__version__, jax.devices())"; } > "$R/machine.txt" 2>&1
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 20 > "$R/gpu_mon.csv" 2>&1 &
MON=$!
run_pool() {  # name settings first seeds workers cpu-offset platform args
  local name=$1 settings=$2 first=$3 seeds=$4 w=$5 off=$6 plat=$7 args=$8
  # shellcheck disable=SC2086
  env $plat timeout $(( LIMIT - 20 - ($(date +%s) - T0) )) python3 experiments/eval_pool.py \
    --settings "$settings" --first-seed "$first" --seeds "$seeds" --workers "$w" \
    --cpu-offset "$off" --deadline "${DEADLINE:-380}" --out "$R/$name" -- --no-progress $args \
    >> "$R/$name.log" 2>&1
  echo "[$name] rc=$? at $(( $(date +%s) - T0 )) s" | tee -a "$R/$name.log"
}
WG=${WG:-4}; W1=${W1:-7}; W2=${W2:-4}
PIDS=
if [ "$WG" -gt 0 ]; then
  run_pool accel default "${FIRSTG:-0}" "${SEEDSG:-20}" "$WG" 0 \
    "XLA_PYTHON_CLIENT_MEM_FRACTION=${MEMG:-0.2}" \
    "--hypotheses 1024 --points 500 --candidates 4096 --prior-steps 300 ${AG:-}" &
  PIDS="$PIDS $!"
fi
if [ -n "${S1:-}" ]; then
  run_pool "${N1:-pool1}" "$S1" "${FIRST1:-0}" "${SEEDS1:-20}" "$W1" "$WG" JAX_PLATFORMS=cpu "${A1:-}" &
  PIDS="$PIDS $!"
fi
if [ -n "${S2:-}" ]; then
  run_pool "${N2:-pool2}" "$S2" "${FIRST2:-0}" "${SEEDS2:-20}" "$W2" $(( WG + W1 )) JAX_PLATFORMS=cpu "${A2:-}" &
  PIDS="$PIDS $!"
fi
# shellcheck disable=SC2086
wait $PIDS
kill "$MON" 2>/dev/null
for f in "$R"/*/*/trials.jsonl; do [ -f "$f" ] && echo "$f $(wc -l < "$f")"; done
tail -n 5 "$R"/*.log
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
