#!/usr/bin/env bash
# Session 13, device call (one H100/H200 + 16 CPUs), from the project root with the wheels in
# $WHEELS (default .whl_min: mujoco, mujoco-core and mujoco-mjx 4.2.0 as on the CPU machines,
# trimesh, rtree, coacd, etils). Everything lands in /tmp/r, packed into $OUT/r.tgz at the end
# or by a watchdog at CALL_LIMIT seconds (tar xzf r.tgz: r/...).
#   CPU (from CPU 2): experiments/eval_pool.py, settings $S, seeds $FIRST..$FIRST+$SEEDS-1, $W workers,
#     no trial started after DEADLINE s, JAX on the CPU at the CPU default sizes; RESUME: an
#     earlier call's r/pool to resume (finished trials are kept).
#   GPU (CPUs 0-1), VALIDATE=1: the MJX stop-model validation on the pairs of
#     ../stopmodel/kinematic/mug_seed5.json (seed 5, the first $PAIRS (1,024) pairs, 64 hypotheses,
#     128 candidates), for a pair-for-pair comparison with the C engine there.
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
log() { echo "[s13 $(( $(date +%s) - T0 )) s] $*" | tee -a "$R/parts.log"; }
nvidia-smi > "$R/nvidia_smi.txt" 2>&1; nproc > "$R/nproc.txt"; lscpu > "$R/lscpu.txt" 2>&1
git log --oneline -1 > "$R/commit.txt" 2>&1
python3 -c "import mujoco, jax; print(mujoco.__version__, jax.__version__)" > "$R/versions.txt" 2>&1
log "start $(cat "$R/versions.txt")"
[ -n "${RESUME:-}" ] && [ -d "$RESUME" ] && cp -r "$RESUME" "$R/pool"
( JAX_PLATFORMS=cpu python3 experiments/eval_pool.py --settings "${S:-default}" \
    --first-seed "${FIRST:-0}" --seeds "${SEEDS:-20}" --deadline "${DEADLINE:-300}" --workers "${W:-14}" --cpu-offset 2 \
    --out "$R/pool" ${A:+-- $A} > "$R/pool.log" 2>&1; log "pool rc=$?" ) &
PP=$!
if [ "${VALIDATE:-1}" = 1 ]; then
  NBPE_JAX_CACHE=/tmp/jc_val timeout "$(( $(left) - 20 ))" taskset -c 0,1 python3 \
    experiments/validate_stop_model.py --engine mjx --no-gentle --pairs "${PAIRS:-1024}" --hypotheses 64 \
    --candidates 128 --seed 5 --batch "${PAIRS:-1024}" --out "$R/validate_mjx_mug_seed5.json" \
    > "$R/validate.log" 2>&1; log "validate rc=$?"
  tail -n 12 "$R/validate.log"
fi
wait "$PP"
tail -n 6 "$R/pool.log"
log "end"
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
