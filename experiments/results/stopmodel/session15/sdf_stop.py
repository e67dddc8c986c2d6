"""A cell-free stop model, prototyped against the MJX stops recorded on the session-14 problem
(mug, seed 7, 4,096 pairs; no physics rerun): the first waypoint at which a robot sphere (grown
by a margin) reaches the object's surface, the distance taken from the object's signed distance
field (trimesh, on a 1.5 mm grid in the object frame, interpolated trilinearly) at the sphere
centres moved into each hypothesis' frame, instead of the planner's cell test of 300 model
points. Agreement within +-1 waypoint, all / spring / grasp / poke, and the mean offset.

    python experiments/results/stopmodel/session15/sdf_stop.py
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import jax
import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial.transform import Rotation

HERE = pathlib.Path(__file__).resolve().parent
GPU = HERE.parent / "mjx_gpu" / "session14"
sys.path.insert(0, str(HERE.parents[2]))  # experiments/

import validate_stop_model as V  # noqa: E402

from nbpe import execute, robot  # noqa: E402
from nbpe.scene import Scene  # noqa: E402

T_N = 32
rec = json.loads((GPU / "validate_mjx_mug_seed7.json").read_text())
sizes = rec["sizes"]
config = execute.ExecConfig(**{k: v for k, v in rec["config"].items()
                               if k in execute.ExecConfig.__dataclass_fields__})
scene = Scene(object=sizes["object"])
prob = V.build_problem(scene, config, n_hypotheses=64, n_candidates=sizes["candidates"],
                       n_waypoints=T_N, xy_noise=0.005, seed=7, finger_touch=True,
                       margin=0.005, saved=GPU / "problem_mug_seed7.npz")
det = rec["pairs_detail"]
pairs = np.asarray(det["pairs"])
phys = np.asarray(det["physics_stop"])
prim = np.asarray(det["primitive"])

mesh = scene.load_objects()[0].mesh
t0 = time.perf_counter()
CACHE = pathlib.Path("/tmp/sdf_mug.npz")
step = 0.0015
lo, hi = mesh.bounds[0] - 0.03, mesh.bounds[1] + 0.03
axes = [np.arange(a, b + step, step) for a, b in zip(lo, hi, strict=True)]
if CACHE.exists():
    sdf = np.load(CACHE)["sdf"]
else:
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = mesh.contains(grid)
    from scipy.spatial import cKDTree

    surf, _ = __import__("trimesh").sample.sample_surface_even(mesh, 200000, seed=0)
    dist, _ = cKDTree(surf).query(grid)
    sdf = np.where(inside, -dist, dist).reshape([len(a) for a in axes])
    np.savez(CACHE, sdf=sdf)
field = RegularGridInterpolator(axes, sdf, bounds_error=False, fill_value=1.0)
print(f"sdf grid {sdf.shape} in {time.perf_counter() - t0:.1f} s", flush=True)

sweep = jax.jit(jax.vmap(robot.SweepModel(rigid_hand=True, margin=0.0), in_axes=(None, None, 0)))
poses = np.asarray(prob.poses, np.float64)


def set_geometry(geom: robot.RobotGeometry) -> None:
    global centers, radii
    sw = sweep(geom, prob.params, prob.actions)
    centers = np.asarray(sw.centers, np.float64)  # [A, T, S, 3]
    radii = np.asarray(sw.radii, np.float64)  # [A, S] (0: inactive)


def stops(margin: float) -> np.ndarray:
    out = np.empty(len(pairs), np.int64)
    for k, (a, h) in enumerate(pairs):
        w, x, y, z = poses[h, 3:]
        rot = Rotation.from_quat([x, y, z, w])
        c = rot.inv().apply(centers[a].reshape(-1, 3) - poses[h, :3]).reshape(T_N, -1, 3)
        d = field(c.reshape(-1, 3)).reshape(T_N, -1)
        hit = np.any((d < radii[a][None] + margin) & (radii[a][None] > 0), axis=1)
        out[k] = int(np.argmax(hit)) if hit.any() else T_N
    return out


def agree(fast: np.ndarray) -> list[float]:
    both = (fast < T_N) & (phys < T_N)
    ok = np.where(both, np.abs(fast - phys) <= 1, (fast >= T_N) == (phys >= T_N))
    return ([round(float(ok.mean()), 3)] + [round(float(ok[prim == p].mean()), 3)
                                            for p in range(3)]
            + [round(float((fast - phys)[both].mean()), 2)])


print("fast model (recorded):", agree(np.asarray(det["fast_stop"])), flush=True)
for cover, spacing in (("inscribed", 1.25), ("inscribed", 0.5), ("covering", 1.25),
                       ("covering", 0.5)):
    geom = robot.RobotGeometry.from_mjmodel(prob.model, sphere_spacing=spacing,
                                            sphere_cover=cover)
    set_geometry(geom)
    print(f"spheres {cover}, spacing {spacing}: {geom.num_spheres}", flush=True)
    for margin in ((-0.002, 0.0, 0.001, 0.002) if cover == "covering" else (0.0, 0.002, 0.0035)):
        t0 = time.perf_counter()
        print(f"  sdf, margin {margin * 1000:.1f} mm: all/spring/grasp/poke, late:",
              agree(stops(margin)), f"({time.perf_counter() - t0:.0f} s)", flush=True)

# The same with the robot posed as physics moves it where nothing is touched (the kinematic
# stop's contact-free run, nbpe.kinematic_stop.contact_free_motion) instead of the planned
# arm path and the synergy model's fingers: what of the rest is the hand's timing.
from nbpe import kinematic_stop  # noqa: E402
from nbpe.robot.kinematics import sphere_centers  # noqa: E402

geom = robot.RobotGeometry.from_mjmodel(prob.model, sphere_spacing=0.5, sphere_cover="covering")
set_geometry(geom)
fk = jax.jit(jax.vmap(sphere_centers, in_axes=(None, 0, 0)))
t0 = time.perf_counter()
for a in sorted(set(pairs[:, 0].tolist())):
    one = jax.tree.map(lambda x, a=a: np.asarray(x)[a], prob.actions)
    q_arm, q_hand, _ = kinematic_stop.contact_free_motion(prob.model, geom, prob.params, one,
                                                          exec_config=config)
    ok = np.all(np.isfinite(q_arm), axis=1) & np.all(np.isfinite(q_hand), axis=1)
    c = np.asarray(fk(geom, np.nan_to_num(q_arm), np.nan_to_num(q_hand)), np.float64)
    c[~ok] = 1e3  # after the contact-free run stopped: out of reach
    centers[a] = c
print(f"contact-free runs in {time.perf_counter() - t0:.0f} s", flush=True)
for margin in (-0.002, -0.001, 0.0, 0.001):
    print(f"  executed posture, covering 0.5, sdf, margin {margin * 1000:.1f} mm: "
          "all/spring/grasp/poke, late:", agree(stops(margin)), flush=True)
