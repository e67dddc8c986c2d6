#!/usr/bin/env bash
# How .whl_min/site_a.tar.xz and site_b.tar.xz (the device calls' Python packages) were made,
# on the CPU machine, from this folder. Session 16's single site.tar.xz (5.5 MB) no longer fit
# beside the 62.8 MB tracked tree under a call's 64 MiB, so session 17 (a) leaves out what the
# device image already has (absl-py, etils) and what nbpe never imports (mujoco's headers,
# renderers, viewer, sysid, test data; trimesh's viewer and export templates), strips rtree's
# library, and (b) splits the one archive into parts of PART bytes (.whl_min/site.part.aa,
# ab, ...): each device call carries one part and appends it to /tmp/site.tar.xz on the
# still-warm machine; the last unpacks it into /tmp/site. coacd is session 16's stand-in
# (../session16).
set -eu
S16="$(cd ../session16 && pwd)"
OUTDIR="$(cd ../../../../.. && pwd)/.whl_min"
mkdir -p /tmp/whl_dl /tmp/site_stage "$OUTDIR"
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d /tmp/whl_dl \
  mujoco==4.2.0 mujoco-core==4.2.0 mujoco-mjx==4.2.0 trimesh==5.2.5 rtree==1.4.1
cd /tmp/site_stage
for w in /tmp/whl_dl/mujoco*.whl /tmp/whl_dl/trimesh*.whl /tmp/whl_dl/rtree*.whl; do unzip -q -o "$w"; done
rm -rf mujoco/mjx/test_data mujoco/doc mujoco/mjx/third_party mujoco/mjx/integration_test \
  mujoco/plugin mujoco/usd mujoco/include mujoco/sysid mujoco/testdata mujoco/rendering \
  mujoco/cgl mujoco/egl mujoco/glfw mujoco/osmesa trimesh/viewer trimesh/resources/templates
rm -f mujoco/_simulate.*.so mujoco/_rollout.*.so mujoco/_batch.*.so mujoco/_render.*.so \
  mujoco/viewer.py mujoco/renderer.py mujoco/gl_context.py mujoco/minimize.py mujoco/msh2obj.py
find . -name LICENSES_THIRD_PARTY.md -delete; find . -name '*_test.py' -delete
find . -name __pycache__ -prune -exec rm -rf {} +
strip --strip-unneeded rtree.libs/*.so   # rtree finds it through its RECORD: keep RECORDs
mkdir -p coacd && cp "$S16/coacd_standin.py" coacd/__init__.py && cp "$S16/coacd_standin_precomputed.npz" coacd/precomputed.npz
find . -type f | sort > /tmp/site_all
rm -f "$OUTDIR"/site.part.* "$OUTDIR"/site_a.tar.xz "$OUTDIR"/site_b.tar.xz
tar cf - -T /tmp/site_all | xz --x86 --lzma2=preset=9e,dict=64MiB -T1 > /tmp/site_all.tar.xz
split -b "${PART:-2600000}" /tmp/site_all.tar.xz "$OUTDIR/site.part."
sha256sum /tmp/site_all.tar.xz | cut -d' ' -f1 > "$OUTDIR/site.sha256"
ls -l "$OUTDIR"
