#!/usr/bin/env bash
# Session 16, one device call (one H100/H200 + 16 CPUs), from the project root.
# Two MJX stop-model validations side by side on the one GPU, each with the same pairs in the
# C engine on 7 CPU processes and its problem saved for replay elsewhere:
#   (a) the knob cylinder (assets/objects/eval/knob_cylinder.stl), seed 12
#   (b) the bottle (built-in), seed 13
# 4,096 pairs, 64 hypotheses, 256 candidates, MJX batch 1,024 each.
# Python packages the machine lacks come as .whl_min/site.tar.xz: mujoco, mujoco-core and
# mujoco-mjx 4.2.0 (cp312), trimesh 5.2.5, rtree 1.4.1, etils 1.15.0, absl-py 2.5.1, unpacked
# from their wheels with test data, docs, *_test.py, the viewer (_simulate), rollout/batch
# modules, usd, plugins and mujoco_warp left out, then tar + xz (x86 filter); see build_site.sh.
# The wheels (21 MB) and the tree (57 MiB) together were over the call's 64 MiB, and so was
# the tree with coacd's 13 MB library: coacd is a stand-in (coacd_standin.py) that returns the
# decomposition the real coacd 1.0.14 (seed 0) gave on the CPU machine for the knob cylinder
# (coacd_standin_precomputed.npz, keyed by the input's SHA-256); the bottle's parts are
# shipped with the asset. Any other input fails loudly into nbpe's convex-hull fallback.
# Everything lands in /tmp/r, packed into $OUT/r.tgz at the end or by a watchdog at
# CALL_LIMIT (560) seconds (tar xzf r.tgz: r/...).
set -u -o pipefail
export PYTHONUNBUFFERED=1 XLA_FLAGS=
# Two JAX processes share the GPU: no 75 % preallocation each.
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
T0=$(date +%s)
LIMIT=${CALL_LIMIT:-560}
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
mkdir -p /tmp/site && tar xJf .whl_min/site.tar.xz -C /tmp/site || exit 1
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/r; mkdir -p "$R"
pack() { tar czf "$OUT/r.tgz.part" -C /tmp r && mv "$OUT/r.tgz.part" "$OUT/r.tgz"; }
( sleep "$(left)"; pack ) > /dev/null 2>&1 &
WATCH=$!
log() { echo "[s16 $(( $(date +%s) - T0 )) s] $*" | tee -a "$R/parts.log"; }
nvidia-smi > "$R/nvidia_smi.txt" 2>&1; nproc > "$R/nproc.txt"; lscpu > "$R/lscpu.txt" 2>&1
{ git log --oneline -1; git status --short; } > "$R/commit.txt" 2>&1
git diff > "$R/worktree.diff" 2>&1
python3 -c "import mujoco, jax, numpy, scipy; print(mujoco.__version__, jax.__version__, numpy.__version__, scipy.__version__, jax.devices())" > "$R/versions.txt" 2>&1
log "start $(cat "$R/versions.txt")"
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 20 > "$R/gpu_mon.csv" 2>&1 &
MON=$!
TV=$(( LIMIT - 20 - ($(date +%s) - T0) ))  # each validation ends by ~540 s
val() {  # name object seed cache
  local t=$(date +%s)
  NBPE_JAX_CACHE=/tmp/jc_$4 timeout "$TV" python3 experiments/validate_stop_model.py \
    --engine mjx --no-gentle --object "$2" --pairs 4096 --hypotheses 64 --candidates 256 --seed "$3" \
    --batch 1024 --c-workers 7 --save-problem "$R/problem_$1_seed$3.npz" \
    --out "$R/validate_mjx_$1_seed$3.json" > "$R/validate_$1.log" 2>&1
  log "validate $1 rc=$? wall $(( $(date +%s) - t )) s"
}
val knob assets/objects/eval/knob_cylinder.stl 12 a &
PA=$!
val bottle bottle 13 b &
PB=$!
wait "$PA" "$PB"
kill "$MON" 2>/dev/null
for n in knob bottle; do echo "== $n"; grep -h "coacd stand-in\|convex decomposition failed" "$R/validate_$n.log"; tail -n 24 "$R/validate_$n.log"; done
log "end"
pkill -P "$WATCH" 2>/dev/null; kill "$WATCH" 2>/dev/null; pack
