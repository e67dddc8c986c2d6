#!/usr/bin/env bash
# Session 14, device call (one H100/H200 + 16 CPUs), from the project root with the wheels in
# $WHEELS (default .whl_min: mujoco, mujoco-core and mujoco-mjx 4.2.0 as on the CPU machines,
# trimesh, rtree, coacd, etils). Everything lands in /tmp/r, packed into $OUT/r.tgz at the end
# or by a watchdog at CALL_LIMIT seconds (tar xzf r.tgz: r/...).
#   CPU (from CPU 2): experiments/eval_pool.py, settings $S, seeds $FIRST..$FIRST+$SEEDS-1, $W workers,
#     no trial started after DEADLINE s, JAX on the CPU at the CPU default sizes; RESUME: an
#     earlier call's r/pool to resume (finished trials are kept). S2 (SEEDS2, W2, A2, FIRST2):
#     a second pool beside it in r/pool2, on the CPUs after the first's.
#   GPU, VALIDATE=1: the MJX stop-model validation (mug, seed $VSEED (7), $PAIRS (4,096) pairs,
#     64 hypotheses, $CAND (256) candidates) with the same pairs in the C engine ($CW processes)
#     and then the kinematic stop on them: MJX, C and kinematic pair for pair.
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS=
T0=$(date +%s)
left() { echo $(( ${CALL_LIMIT:-570} - ($(date +%s) - T0) )); }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site "${WHEELS:-.whl_min}"/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep "$(left)"; pack ) > /dev/null 2>&1 &
WATCH=$!
log() { echo "[s14 $(( $(date +%s) - T0 )) s] $*" | tee -a "$R/parts.log"; }
nvidia-smi > "$R/nvidia_smi.txt" 2>&1; nproc > "$R/nproc.txt"; lscpu > "$R/lscpu.txt" 2>&1
git log --oneline -1 > "$R/commit.txt" 2>&1
python3 -c "import mujoco, jax; print(mujoco.__version__, jax.__version__)" > "$R/versions.txt" 2>&1
log "start $(cat "$R/versions.txt")"
[ -n "${RESUME:-}" ] && [ -d "$RESUME" ] && cp -r "$RESUME" "$R/pool"
( JAX_PLATFORMS=cpu python3 experiments/eval_pool.py --settings "${S:-default}" \
    --first-seed "${FIRST:-0}" --seeds "${SEEDS:-20}" --deadline "${DEADLINE:-300}" --workers "${W:-14}" --cpu-offset 2 \
    --out "$R/pool" ${A:+-- $A} > "$R/pool.log" 2>&1; log "pool rc=$?" ) &
PP=$!
# A second pool beside the first (S2, SEEDS2, W2, A2), on the CPUs after the first's.
PP2=
if [ -n "${S2:-}" ]; then
  ( JAX_PLATFORMS=cpu python3 experiments/eval_pool.py --settings "$S2" \
      --first-seed "${FIRST2:-0}" --seeds "${SEEDS2:-10}" --deadline "${DEADLINE:-300}" \
      --workers "${W2:-7}" --cpu-offset "$(( 2 + ${W:-14} ))" \
      --out "$R/pool2" ${A2:+-- $A2} > "$R/pool2.log" 2>&1; log "pool2 rc=$?" ) &
  PP2=$!
fi
if [ "${VALIDATE:-1}" = 1 ]; then
  # The MJX stop-model validation on a problem no choice was made on (mug, seed ${VSEED:-7}),
  # the same pairs in the C engine on ${CW:-14} CPU processes, the problem saved for the
  # kinematic stop and for CPUs elsewhere; then the kinematic stop on the same pairs.
  NBPE_JAX_CACHE=/tmp/jc_val timeout "$(( $(left) - 60 ))" python3 \
    experiments/validate_stop_model.py --engine mjx --no-gentle --pairs "${PAIRS:-4096}" --hypotheses 64 \
    --candidates "${CAND:-256}" --seed "${VSEED:-7}" --batch 1024 --c-workers "${CW:-14}" \
    --save-problem "$R/problem_mug_seed${VSEED:-7}.npz" \
    --out "$R/validate_mjx_mug_seed${VSEED:-7}.json" > "$R/validate.log" 2>&1; log "validate rc=$?"
  tail -n 30 "$R/validate.log"
  NBPE_JAX_CACHE=/tmp/jc_val timeout "$(( $(left) - 15 ))" python3 experiments/kinematic_stops.py \
    "$R/validate_mjx_mug_seed${VSEED:-7}.json" --problem "$R/problem_mug_seed${VSEED:-7}.npz" \
    --out "$R/kinematic_mug_seed${VSEED:-7}.json" > "$R/kinematic.log" 2>&1; log "kinematic rc=$?"
  tail -n 20 "$R/kinematic.log"
fi
wait "$PP"
tail -n 6 "$R/pool.log"
[ -n "$PP2" ] && wait "$PP2" && tail -n 6 "$R/pool2.log"
log "end"
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
