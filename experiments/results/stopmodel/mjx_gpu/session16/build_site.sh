#!/usr/bin/env bash
# How .whl_min/site.tar.xz (the device call's Python packages) was made, on the CPU machine.
# Run from this folder (experiments/results/stopmodel/mjx_gpu/session16).
set -eu
mkdir -p /tmp/whl_dl /tmp/site_stage
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d /tmp/whl_dl \
  mujoco==4.2.0 mujoco-core==4.2.0 mujoco-mjx==4.2.0 trimesh==5.2.5 rtree==1.4.1 etils==1.15.0 absl-py==2.5.1
cd /tmp/site_stage
for w in /tmp/whl_dl/*.whl; do unzip -q -o "$w"; done
rm -rf mujoco/mjx/test_data mujoco/doc mujoco/mjx/third_party mujoco/mjx/integration_test mujoco/plugin mujoco/usd
rm -f mujoco/_simulate.*.so mujoco/_rollout.*.so mujoco/_batch.*.so
find . -name LICENSES_THIRD_PARTY.md -delete; find . -name '*_test.py' -delete
mkdir -p coacd && cp "$OLDPWD/coacd_standin.py" coacd/__init__.py && cp "$OLDPWD/coacd_standin_precomputed.npz" coacd/precomputed.npz
find . -type f | sort > /tmp/all
tar cf - -T /tmp/all | xz --x86 --lzma2=preset=9e,dict=64MiB -T1 > "$OLDPWD/../../../../../.whl_min/site.tar.xz"
