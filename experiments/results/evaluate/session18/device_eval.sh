#!/usr/bin/env bash
# Session 18, one device call (one H100/H200 + 16 CPUs), from the project root, with the
# packages' parts carried (.whl_min/site.part.*, site.sha256: ../../stopmodel/mjx_gpu/session17/
# build_site.sh) or already in /tmp/site. Two eval_pool pools of CPU workers side by side (JAX on
# the CPU at the CPU default sizes, one CPU each, from CPU 2):
#   /tmp/r/$N1: settings $S1, seeds $FIRST1..+$SEEDS1-1, $W1 workers, evaluate.py args $A1
#   /tmp/r/$N2: the same with S2, FIRST2, SEEDS2, W2, A2 (skipped when S2 is empty)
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
{ git log --oneline -1; git status --short | head -5; nproc; lscpu | head -16;
  python3 -c "import mujoco, jax; print(mujoco.__version__, jax.__version__)"; } > "$R/machine.txt" 2>&1
run_pool() {  # name settings first seeds workers cpu-offset args
  local name=$1 settings=$2 first=$3 seeds=$4 w=$5 off=$6 args=$7
  # shellcheck disable=SC2086
  JAX_PLATFORMS=cpu timeout $(( LIMIT - 20 - ($(date +%s) - T0) )) python3 experiments/eval_pool.py \
    --settings "$settings" --first-seed "$first" --seeds "$seeds" --workers "$w" \
    --cpu-offset "$off" --deadline "${DEADLINE:-380}" --out "$R/$name" -- --no-progress $args \
    >> "$R/$name.log" 2>&1
  echo "[$name] rc=$? at $(( $(date +%s) - T0 )) s" | tee -a "$R/$name.log"
}
W1=${W1:-7}; W2=${W2:-7}
run_pool "${N1:-pool1}" "$S1" "${FIRST1:-0}" "${SEEDS1:-20}" "$W1" 2 "${A1:-}" &
P1=$!
P2=
if [ -n "${S2:-}" ]; then
  run_pool "${N2:-pool2}" "$S2" "${FIRST2:-0}" "${SEEDS2:-20}" "$W2" $(( 2 + W1 )) "${A2:-}" &
  P2=$!
fi
wait $P1 $P2
for f in "$R"/*/*/trials.jsonl; do [ -f "$f" ] && echo "$f $(wc -l < "$f")"; done
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
