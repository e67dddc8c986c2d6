"""Which robot geom touches first where the hand-only cell-free stop is late (mug, seed 7,
MJX's stops, session 14's problem): for every grasp pair whose hand-only SDF stop (covering
0.75, -1 mm) comes more than a waypoint after physics', pose the robot at the planned joints
of physics' stop waypoint with the object at the hypothesis and list the robot geoms MuJoCo's
collision test finds penetrating the object.

    python experiments/results/stopmodel/session16/which_geom.py
"""

from __future__ import annotations

import collections
import pathlib
import sys

import jax
import mujoco
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))  # experiments/

from kinematic_stops import load_validation  # noqa: E402
from sdf_stops import pair_stops  # noqa: E402

from nbpe import robot, sdf  # noqa: E402
from nbpe.execute.model import model_addresses  # noqa: E402

GPU = HERE.parent / "mjx_gpu" / "session14"
val = load_validation(GPU / "validate_mjx_mug_seed7.json", GPU / "problem_mug_seed7.npz")
prob, t_n = val.prob, val.t_n
field = sdf.object_sdf(prob.scene.load_objects()[0], cell=0.0025)
hand = robot.RobotGeometry.from_mjmodel(prob.model, sphere_cover="covering",
                                        sphere_spacing=0.75)
s = pair_stops(field, hand, prob, val.pairs, -0.001)
grasp = val.primitive == 1
late = np.flatnonzero(grasp & (s < t_n) & (val.physics < t_n) & (s > val.physics + 1))
never = np.flatnonzero(grasp & (s == t_n) & (val.physics < t_n))
both = (s < t_n) & (val.physics < t_n)
agree = np.where(both, np.abs(s - val.physics) <= 1, (s == t_n) == (val.physics == t_n))
print(f"grasp pairs {grasp.sum()}: hand-only SDF disagrees (+-1) on {np.sum(grasp & ~agree)}, "
      f"{late.size} of them late, {never.size} never")
model = prob.model
lay = model_addresses(model, prob.config)
data = mujoco.MjData(model)
poses = np.asarray(prob.poses, np.float64)
count: collections.Counter = collections.Counter()
for i in np.concatenate([late, never]):
    a, h = val.pairs[i]
    q_arm = np.asarray(jax.tree.map(lambda x, a=a: np.asarray(x)[a], prob.actions).q_arm)
    sigma_hand = robot.hand_posture(prob.params, np.asarray(prob.actions.primitive)[a],
                                    np.asarray(prob.actions.sigma)[a])
    t = int(val.physics[i])
    data.qpos[:] = model.qpos0
    data.qpos[list(lay.idx.arm_qpos)] = q_arm[t]
    data.qpos[list(lay.idx.hand_qpos)] = np.asarray(sigma_hand)[t]
    data.qpos[lay.obj_qpos:lay.obj_qpos + 7] = poses[h]
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    names = set()
    for c in data.contact[:data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        for r, o in ((g1, g2), (g2, g1)):
            if lay.robot_geom[r] and lay.object_geom[o] and c.dist < 0:
                names.add(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, r))
    count.update(names or {"(none at the planned joints)"})
print("robot geoms penetrating the object at physics' stop (pairs):")
for name, n in count.most_common():
    print(f"  {name}: {n}")
