#!/usr/bin/env bash
# Session 30's device call (one H100/H200 + 16 CPUs), from the project root: the four held-out
# stop-model problems of sessions 28-29 in MJX under the loop's own executor (--gentle, the
# default: nbpe.gentle's wrench threshold, per-action pacing and lead-in, which
# make_mjx_rollout replays since ea17ed7), four processes side by side on the one GPU.
# The pairs are session 28's (same problem files, seeds and sizes), so the C engine's stops of
# experiments/results/stopmodel/session28/validate_c_gentle_*.json compare pair for pair.
# Carried in .whl_min/ (the tracked results tree stays behind: 99 MiB of the 64 MiB a call may
# carry): site.part.aa + site.sha256 (session 17's build_site.sh, PART=40000000), the problem
# files and this script. Everything lands in /tmp/r, packed into $OUT/r.tgz at the end or by a
# watchdog just before CALL_LIMIT (a call returns eight files at most: session 30's first run
# wrote its 13 files to $OUT and lost the JSONs; tar xzf r.tgz: r/...).
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS= XLA_PYTHON_CLIENT_PREALLOCATE=false
T0=$(date +%s)
LIMIT=${CALL_LIMIT:-570}
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep $(( LIMIT - 10 )); pack ) > /dev/null 2>&1 &
WATCH=$!
log() { echo "[s30 $(( $(date +%s) - T0 )) s] $*" | tee -a "$R/parts.log"; }
cat .whl_min/site.part.* > /tmp/site.tar.xz
[ "$(sha256sum /tmp/site.tar.xz | cut -d' ' -f1)" = "$(cat .whl_min/site.sha256)" ] || { echo "archive's SHA-256 differs"; exit 3; }
mkdir -p /tmp/site && tar xJf /tmp/site.tar.xz -C /tmp/site || exit 1
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi > "$R/nvidia_smi.txt" 2>&1; nproc > "$R/nproc.txt"
{ git log --oneline -1; git status --short | grep -v '^ D' | head; } > "$R/commit.txt" 2>&1
python3 -c "import mujoco, jax, numpy, trimesh, nbpe; from mujoco import mjx; print(mujoco.__version__, jax.__version__, numpy.__version__, jax.devices())" > "$R/versions.txt" 2>&1 || { cat "$R/versions.txt"; exit 4; }
log "start $(cat "$R/versions.txt")"
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 15 > "$R/gpu_mon.csv" 2>&1 &
MON=$!
TV=$(( LIMIT - 15 - ($(date +%s) - T0) ))
P=.whl_min/problems
val() {  # name seed scene-args...
  local name=$1 seed=$2 t=$(date +%s); shift 2
  NBPE_JAX_CACHE=/tmp/jc_$name timeout "$TV" python3 experiments/validate_stop_model.py \
    --engine mjx "$@" --pairs 4096 --hypotheses 64 --candidates 256 --seed "$seed" \
    --batch 1024 --problem "$P/problem_${name}_seed$seed.npz" \
    --out "$R/validate_mjx_gentle_${name}_seed$seed.json" > "$R/validate_${name}.log" 2>&1
  log "validate $name rc=$? wall $(( $(date +%s) - t )) s"
}
val bottle 13 --object bottle & PIDS="$!"
val knob 12 --object assets/objects/eval/knob_cylinder.stl & PIDS="$PIDS $!"
val tall_bottle 21 --setting tall_bottle & PIDS="$PIDS $!"
val l_bracket 22 --setting l_bracket & PIDS="$PIDS $!"
wait $PIDS
kill "$MON" 2>/dev/null
for n in bottle knob tall_bottle l_bracket; do echo "== $n"; tail -n 14 "$R/validate_$n.log"; done
log "end"
kill "$WATCH" 2>/dev/null; pack
