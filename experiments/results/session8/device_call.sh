#!/usr/bin/env bash
# Session 8, device call (one H100/H200 + 16 CPUs), from the project root with the wheels of
# ../shared/device/wheels.sh in .whl/. Everything lands in $OUT/r.
#   CPU: two experiments/eval_pool.py runs side by side (pinned from CPU 2), JAX on the CPU at
#     the CPU default sizes, seeds 0-19: pool "a" of settings $SA (default $S) with $WA workers
#     (default $W) and evaluate.py arguments $A, pool "b" likewise ($SB, $WB, $B); empty
#     arguments: nbpe run's defaults. (Session 9 added the per-pool settings and workers.)
#   GPU, meanwhile (CPUs 0-1): bench_gain at A=4096, H=1024, T=64; the MJX stop-model
#     validation on 4096 pairs (seed 4, the pairs of
#     ../validate_stop_model/cpu_c_seed4_4096pairs.json); nbpe run at the accelerator
#     defaults. GPU=0 skips them. RESUME_A / RESUME_B: an earlier call's r/a, r/b to resume
#     (eval_pool.py keeps their finished trials).
# (It replaces session 7's device_call1.sh, which no device ever ran: one pool there.)
# WHEELS: the wheel folder (default .whl; .whl_min, without mujoco-studio, glfw and pyopengl,
# keeps the tree under the tool's 64 MiB). Session 10: the device tool brings back at most 8
# files, two folders down, so everything is written to /tmp/r and packed into $OUT/r.tgz at
# the end, or by a watchdog at CALL_LIMIT seconds if the call runs long (tar xzf r.tgz: r/...).
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS=
T0=$(date +%s)
left() { echo $(( ${CALL_LIMIT:-570} - ($(date +%s) - T0) )); }
budget() { local l; l=$(left); (( l < 5 )) && l=5; (( l < $1 )) && echo "$l" || echo "$1"; }
[ -n "${NO_WHEELS:-}" ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site "${WHEELS:-.whl}"/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep "$(left)"; pack ) > /dev/null 2>&1 &
WATCH=$!
log() { echo "[s8 $(( $(date +%s) - T0 )) s] $*" | tee -a "$R/parts.log"; }
nvidia-smi > "$R/nvidia_smi.txt" 2>&1; nproc > "$R/nproc.txt"; lscpu > "$R/lscpu.txt" 2>&1
git log --oneline -1 > "$R/commit.txt" 2>&1
log "start"
for p in a b; do
  v=RESUME_${p^^}; [ -n "${!v:-}" ] && [ -d "${!v}" ] && cp -r "${!v}" "$R/$p"
done
W=${W:-7}; WA=${WA:-$W}; WB=${WB:-$W}
pool() {  # name, settings, workers, cpu offset, evaluate.py arguments
  JAX_PLATFORMS=cpu python3 experiments/eval_pool.py --settings "$2" --seeds 20 \
    --deadline "${DEADLINE:-400}" --workers "$3" --cpu-offset "$4" --out "$R/$1" \
    ${5:+-- $5} > "$R/$1.log" 2>&1; log "pool $1 rc=$?"
}
pool a "${SA:-${S:-default}}" "$WA" 2 "${A:-}" &
PA=$!
pool b "${SB:-${S:-default}}" "$WB" $(( 2 + WA )) "${B:-}" &
PB=$!
if [ "${GPU:-1}" = 1 ]; then
  G="taskset -c 0,1"
  timeout "$(budget 70)" $G python3 experiments/bench_gain.py --actions 4096 --hypotheses 1024 \
    --timesteps 64 --grid 96 --naive-actions 2 --out "$R/bench_gain_a4096.json" \
    > "$R/bench_a4096.log" 2>&1; log "bench a4096 rc=$?"
  NBPE_JAX_CACHE=/tmp/jc_val timeout "$(budget 260)" $G python3 \
    experiments/validate_stop_model.py --engine mjx --no-gentle --pairs 4096 --hypotheses 64 \
    --candidates 256 --seed 4 --batch 4096 --out "$R/validate_stop_model_mjx_4096.json" \
    > "$R/validate.log" 2>&1; log "validate rc=$?"
  NBPE_JAX_CACHE=/tmp/jc_run timeout "$(budget 200)" $G python3 -m nbpe.cli run --out "$R/run" \
    > "$R/run_stdout.log" 2> "$R/run_stderr.log"; log "nbpe run rc=$?"
fi
wait "$PA" "$PB"
tail -n 4 "$R/a.log" "$R/b.log"
if [ "${GPU:-1}" = 1 ]; then
  tail -n 20 "$R/validate.log"; tail -n 8 "$R/bench_a4096.log"; grep -h "nbpe\]" "$R/run_stderr.log" | tail -n 12
fi
log "end"
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
