#!/usr/bin/env bash
# One call of the lent device (one H100/H200 + 16 CPUs), run from the project root with the
# packages' parts carried (.whl_min/site.part.*, site.sha256: experiments/results/stopmodel/
# mjx_gpu/session17/build_site.sh) or already in /tmp/site. Everything is optional and runs side
# by side, results under /tmp/r, packed into $OUT/r.tgz at the end or by a watchdog at
# CALL_LIMIT s (default 570):
#   BENCH="matmul fused"  experiments/bench_candidates.py --no-score per prior overlap form
#                         (PriorConfig.overlap_form), one unpinned process each, configs
#                         CONFIGS (1x1), extra args BENCH_ARGS, limit BENCH_LIMIT s (330); no
#                         compilation cache, so setup_s is the prior's whole compile
#   WG > 0 (default 0)    eval_pool "accel": settings SETG (default: the default scene) at nbpe
#                         run's accelerator sizes (H 1024, 500 points, A 4096, 300 prior
#                         steps) on the GPU, WG workers
#                         sharing it, seeds FIRSTG..+SEEDSG-1 (or the list LISTG, "2,3,6"),
#                         extra evaluate args AG; unpinned unless ACCEL_PIN=1 (a pinned worker
#                         compiles on one CPU)
# GPU processes run with GPU_ENV (default XLA_PYTHON_CLIENT_PREALLOCATE=false: each takes the
# memory it uses, not a fixed fraction; fractions summing to 1 starved two workers once).
#   S1 / S2               eval_pool pools of settings S1 (S2) on the CPU at the CPU sizes, seeds
#                         FIRST1..+SEEDS1-1, W1 workers pinned from CPU WG on, args A1 (and
#                         FIRST2, SEEDS2, W2, A2 after them); names N1, N2
# Every pool runs the loop's defaults plus its args; no trial starts after DEADLINE s (380); a
# later call with the same /tmp/r resumes (finished trials are kept). The pools share the
# persistent compilation cache /tmp/jaxcache. A user mesh needs its convex decomposition in
# the coacd stand-in (session22/add_coacd_standin.py, then build_site.sh again), or it runs
# as its convex hull (WARNING_convex_hull_physics.txt in the results). Session 19 ran this
# script's first form (git show 09a6f94:experiments/results/evaluate/session19/device_eval.sh).
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS= NBPE_JAX_CACHE=${NBPE_JAX_CACHE:-/tmp/jaxcache}
T0=$(date +%s)
LIMIT=${CALL_LIMIT:-570}
# A warm machine keeps /tmp/site: unpack again only where it is missing (another job of the
# same call may already be running from it).
[ -f /tmp/site/mujoco/__init__.py ] || for p in .whl_min/site.part.*; do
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
GPU_ENV=${GPU_ENV:-XLA_PYTHON_CLIENT_PREALLOCATE=false}
PIDS=
for form in ${BENCH:-}; do
  # shellcheck disable=SC2086
  ( env $GPU_ENV NBPE_JAX_CACHE=off timeout "${BENCH_LIMIT:-330}" \
      python3 experiments/bench_candidates.py --configs "${CONFIGS:-1x1}" --no-score \
      --prior-overlap "$form" ${BENCH_ARGS:-} --out "$R/bench_$form.json" > "$R/bench_$form.log" 2>&1
    echo "[bench $form] rc=$? at $(( $(date +%s) - T0 )) s" | tee -a "$R/bench_$form.log" ) &
  PIDS="$PIDS $!"
done
run_pool() {  # name settings seeds workers cpu-offset pin-flag platform args
  local name=$1 settings=$2 seeds=$3 w=$4 off=$5 pin=$6 plat=$7 args=$8
  # shellcheck disable=SC2086
  env $plat timeout $(( LIMIT - 20 - ($(date +%s) - T0) )) python3 experiments/eval_pool.py \
    --settings "$settings" $seeds --workers "$w" \
    --cpu-offset "$off" $pin --deadline "${DEADLINE:-380}" --out "$R/$name" -- --no-progress $args \
    >> "$R/$name.log" 2>&1
  local rc=$?
  echo "[$name] rc=$rc at $(( $(date +%s) - T0 )) s" | tee -a "$R/$name.log"
  # Cut off by the timeout (a trial begun just before DEADLINE ran on): the pool did not merge
  # its workers' logs (session 22, call 3), so merge them here.
  [ "$rc" = 0 ] || python3 -c "import pathlib, sys; sys.path.insert(0, 'experiments'); \
import eval_pool; [print('[$name] merged', s, eval_pool.merge(pathlib.Path('$R/$name'), s)) \
for s in '$settings'.split(',')]" 2>&1 | tee -a "$R/$name.log"
}
WG=${WG:-0}; W1=${W1:-7}; W2=${W2:-4}
if [ "$WG" -gt 0 ]; then
  pin=--no-pin; [ "${ACCEL_PIN:-0}" = 1 ] && pin=
  seeds="--first-seed ${FIRSTG:-0} --seeds ${SEEDSG:-20}"
  [ -n "${LISTG:-}" ] && seeds="--seed-list $LISTG"
  run_pool accel "${SETG:-default}" "$seeds" "$WG" 0 "$pin" "$GPU_ENV" \
    "--hypotheses 1024 --points 500 --candidates 4096 --prior-steps 300 ${AG:-}" &
  PIDS="$PIDS $!"
fi
if [ -n "${S1:-}" ]; then
  run_pool "${N1:-pool1}" "$S1" "--first-seed ${FIRST1:-0} --seeds ${SEEDS1:-20}" "$W1" "$WG" "" \
    JAX_PLATFORMS=cpu "${A1:-}" &
  PIDS="$PIDS $!"
fi
if [ -n "${S2:-}" ]; then
  run_pool "${N2:-pool2}" "$S2" "--first-seed ${FIRST2:-0} --seeds ${SEEDS2:-20}" "$W2" \
    $(( WG + W1 )) "" JAX_PLATFORMS=cpu "${A2:-}" &
  PIDS="$PIDS $!"
fi
# shellcheck disable=SC2086
wait $PIDS
kill "$MON" 2>/dev/null
for f in "$R"/*/*/trials.jsonl; do [ -f "$f" ] && echo "$f $(wc -l < "$f")"; done
# A mesh the coacd stand-in has no decomposition for ran as its convex hull (session 22: the
# notched box and the L bracket), which the belief does not model: say so where it is seen.
grep -h "convex decomposition failed" "$R"/*.log "$R"/*/worker*.log 2>/dev/null | sort | uniq -c \
  | tee "$R/WARNING_convex_hull_physics.txt"
[ -s "$R/WARNING_convex_hull_physics.txt" ] || rm -f "$R/WARNING_convex_hull_physics.txt"
tail -n 5 "$R"/*.log
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
