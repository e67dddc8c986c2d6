"""Draw the three action primitives next to a mug (the paper's Fig. 2 a-c).

Each primitive is one action from ``nbpe.actions.build_actions`` with a hand-picked target and
approach (roll chosen as the first of a fixed grid for which the whole path is reachable):

  (a) spring: the back of the open, slack hand sweeps against the mug's side;
  (b) grasp:  the open hand comes down on the rim next to the handle and closes;
  (c) poke:   the locked fist with the extended index pokes down into the mug.

The robot is drawn as its sphere model (``nbpe.robot.sweep``: grey = rigid, orange =
compliant finger links) at a few waypoints up to where the tool point reaches the target
(faint, then solid), with the tool
point's path as a line and the forearm at the last drawn waypoint. matplotlib only (no
OpenGL needed).

    python experiments/draw_primitives.py                   # PNGs under experiments/results/
    python experiments/draw_primitives.py --frames 6 --waypoints 32 --out-dir /tmp/prims

Prints a table (primitive, valid, IK errors, path length, final sigma) and writes
``primitives.json`` (machine, versions, sizes, per-primitive numbers) next to the PNGs
(``primitive_<name>.png`` and ``primitives.png`` with all three).
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import platform
import sys

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from nbpe import actions, robot, se3  # noqa: E402
from nbpe.io import atomic_write_bytes, atomic_write_json  # noqa: E402
from nbpe.objects import load_object  # noqa: E402

BASE = (0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--waypoints", type=int, default=32, help="waypoints T per path")
    ap.add_argument("--frames", type=int, default=3, help="waypoints drawn per primitive")
    ap.add_argument("--object", default="mug", help="object drawn next to the hand")
    ap.add_argument("--out-dir", type=pathlib.Path,
                    default=pathlib.Path(__file__).resolve().parent / "results" / "primitives")
    ap.add_argument("--dpi", type=int, default=110)
    args = ap.parse_args(argv)
    if args.waypoints < 2 or args.frames < 1:
        ap.error("--waypoints must be >= 2 and --frames >= 1")
    return args


def _scenes(mesh_bounds):
    """(target, approach) per primitive, from the object's bounding box (object at origin)."""
    lo, hi = mesh_bounds
    radius = 0.5 * (hi[1] - lo[1])
    height = hi[2]
    return {
        # side of the body, hit horizontally-ish from the robot's side
        "spring": (np.array([0.0, -radius, 0.6 * height]), np.array([0.0, 1.0, -0.25])),
        # rim next to the handle (handle along +x), from above
        "grasp": (np.array([0.6 * radius, 0.0, height]), np.array([0.0, 0.25, -1.0])),
        # into the opening, straight down
        "poke": (np.array([0.0, 0.0, height - 0.01]), np.array([0.0, 0.0, -1.0])),
    }


def _sphere_mesh(n=10):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2 + 1))
    return np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)


_VIEWS = {"spring": (20, -25), "grasp": (18, -110), "poke": (20, -60)}


def _draw(ax, mesh, sweep_one, tool_path, chain, frames, title, view):
    tri = mesh.vertices[mesh.faces]
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.add_collection3d(Poly3DCollection(tri, facecolor=(0.3, 0.55, 0.95, 0.55),
                                         edgecolor=(0.15, 0.3, 0.6, 0.25), linewidth=0.2))
    sx, sy, sz = _sphere_mesh()
    centers = np.asarray(sweep_one.centers)
    radii = np.asarray(sweep_one.radii)
    rigid = np.asarray(sweep_one.rigid)
    for k, t in enumerate(frames):
        alpha = 0.9 if k == len(frames) - 1 else 0.12
        for c, r, rg in zip(centers[t], radii, rigid, strict=True):
            color = (0.35, 0.35, 0.38) if rg else (0.95, 0.55, 0.1)
            ax.plot_surface(c[0] + r * sx, c[1] + r * sy, c[2] + r * sz, color=color,
                            alpha=alpha, linewidth=0, shade=True)
    ax.plot(*tool_path.T, color="crimson", lw=1.5, label="tool point path")
    ax.plot(*chain.T, color="k", lw=1.0, marker="o", ms=2, label="forearm (A6, A7, flange, wrist)")
    pts = np.concatenate([centers[frames].reshape(-1, 3), mesh.vertices], axis=0)
    mid = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.5 * float(np.max(pts.max(0) - pts.min(0))) + 0.02
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(max(mid[2] - half, -0.01), max(mid[2] - half, -0.01) + 2 * half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=10)
    ax.view_init(elev=view[0], azim=view[1])


def main(argv=None) -> int:
    args = _parse(argv)
    model = robot.load_robot_model(base_pose=BASE)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    config = actions.ActionConfig(n_waypoints=args.waypoints)
    obj = load_object(args.object)
    scenes = _scenes(obj.mesh.bounds)
    rolls = np.linspace(-math.pi, math.pi, 16, endpoint=False)

    names = list(actions.PRIMITIVES)
    prim = jnp.repeat(jnp.arange(3), len(rolls))
    target = jnp.asarray(np.repeat([scenes[n][0] for n in names], len(rolls), axis=0))
    approach = jnp.asarray(np.repeat([scenes[n][1] for n in names], len(rolls), axis=0))
    roll = jnp.asarray(np.tile(rolls, 3))
    acts = actions.build_actions(geom, params, prim, target, approach, roll, config=config)
    valid = np.asarray(acts.valid).reshape(3, len(rolls))

    sweeps = jax.jit(jax.vmap(lambda a: robot.sweep(geom, params, a)))
    chain_fn = jax.jit(jax.vmap(robot.chain_poses, in_axes=(None, 0)))
    tools = jax.vmap(lambda p: actions.tool_point(geom, params, p, config))(jnp.arange(3))
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    # Draw from the pre-action pose to the waypoint where the tool point reaches the target
    # (the path goes on ``through`` metres past it, into the object, until the action stops).
    at_target = round(config.standoff / (config.standoff + config.through) * (args.waypoints - 1))
    frames = np.unique(np.linspace(0, at_target, args.frames).round().astype(int))
    fig_all = plt.figure(figsize=(15, 5.2))
    rows, results = [], {}
    for k, name in enumerate(names):
        pick = int(np.argmax(valid[k]))  # first reachable roll (0 if none is)
        a = k * len(rolls) + pick
        one = jax.tree.map(lambda x, a=a: x[a:a + 1], acts)
        sw = jax.tree.map(lambda x: x[0], sweeps(one))
        one = jax.tree.map(lambda x: x[0], one)
        fk = np.asarray(jax.vmap(lambda q: robot.wrist_pose(geom, q))(one.q_arm))
        pos_err, rot_err = (np.asarray(e) for e in se3.pose_error(jnp.asarray(fk), one.wrist))
        tool_path = np.asarray(se3.pose_apply(one.wrist, tools[k][None]))[:, 0]
        # The forearm stub (wrist joint A6 to the hand) at the last drawn waypoint.
        chain = np.asarray(chain_fn(geom, one.q_arm[frames[-1]:frames[-1] + 1]))[0, -4:, :3]
        title = f"({'abc'[k]}) {name}" + ("" if valid[k, pick] else "  [NOT reachable]")
        for fig, ax in ((plt.figure(figsize=(6, 6)), None),
                        (fig_all, fig_all.add_subplot(1, 3, k + 1, projection="3d"))):
            ax = ax or fig.add_subplot(projection="3d")
            _draw(ax, obj.mesh, sw, tool_path, chain, frames, title, _VIEWS[name])
            if fig is not fig_all:
                ax.legend(loc="upper left", fontsize=7)
                fig.tight_layout()
                atomic_write_bytes(out_dir / f"primitive_{name}.png", _png(fig, args.dpi))
                plt.close(fig)
        length = float(np.linalg.norm(tool_path[-1] - tool_path[0]))
        results[name] = dict(valid=bool(valid[k, pick]), roll=float(rolls[pick]),
                             reachable_rolls=int(valid[k].sum()), n_rolls=len(rolls),
                             max_pos_err_m=float(pos_err.max()),
                             max_rot_err_deg=float(np.degrees(rot_err.max())),
                             path_length_m=length, sigma_end=float(one.sigma[-1]),
                             target=scenes[name][0], approach=scenes[name][1],
                             tool_point_hand=np.asarray(tools[k]))
        rows.append((name, results[name]))
    fig_all.tight_layout()
    atomic_write_bytes(out_dir / "primitives.png", _png(fig_all, args.dpi))
    plt.close(fig_all)

    print(f"{'primitive':<10}{'valid':>7}{'rolls ok':>10}{'pos err mm':>12}{'rot err deg':>13}"
          f"{'path m':>9}{'sigma end':>11}")
    for name, r in rows:
        print(f"{name:<10}{str(r['valid']):>7}{r['reachable_rolls']:>5}/{r['n_rolls']:<4}"
              f"{1e3 * r['max_pos_err_m']:>12.3f}{r['max_rot_err_deg']:>13.3f}"
              f"{r['path_length_m']:>9.3f}{r['sigma_end']:>11.2f}")
    meta = dict(
        machine=dict(node=platform.node(), machine=platform.machine(), cpu_count=os.cpu_count(),
                     python=platform.python_version()),
        device=str(jax.devices()[0]), jax=jax.__version__, mujoco=mujoco.__version__,
        matplotlib=matplotlib.__version__,
        sizes=dict(waypoints=args.waypoints, frames=[int(f) for f in frames],
                   spheres=geom.num_spheres, links=geom.num_links),
        object=args.object, robot_base=BASE, primitives=results,
        files=[f"primitive_{n}.png" for n in names] + ["primitives.png"],
    )
    path = atomic_write_json(out_dir / "primitives.json", meta)
    print(f"wrote {out_dir}/primitive_*.png, primitives.png and {path.name}")
    return 0 if all(r["valid"] for r in results.values()) else 1


def _png(fig, dpi) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


if __name__ == "__main__":
    raise SystemExit(main())
