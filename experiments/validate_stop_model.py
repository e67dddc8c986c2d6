"""Validate the fast stop model (``nbpe.gain``) against physics (MJX or the C engine).

For ``N`` (action, hypothesis) pairs on a scene (default: the paper's mug), the object's free
joint is placed at the hypothesis pose and the action is rolled out with the executor's
controller and stopping rule (``nbpe.execute``): batched in MJX (``--engine mjx``, for GPUs)
or pair by pair in the C executor itself (``--engine c``, the default on CPU: no compilation,
about 9,000 physics steps/s on one core); the physics stop waypoint is compared with the
fast model's ``s(a, i)``: the planner's default (a finger's first touch stops; spheres grown by
``--sphere-margin``), plus the paper's joint-offset model and other margins on the same
physics. Agreement = both stop within +-``--window`` waypoints, or neither
stops; reported per primitive with the stop / no-stop confusion.

Hypotheses: the true pose, plus ``H - 1`` poses upright on the table with uniformly random yaw
about the object's axis and ``--xy-noise`` position noise (the handle ambiguity of the paper's
Fig. 1). Candidates: ``nbpe.actions.sample_candidates`` around the hypotheses' occupancy
posterior with the camera's grid, valid ones only. Pairs are drawn uniformly over (valid
action, hypothesis); the table also reports the pairs where either side stops.

    python experiments/validate_stop_model.py --pairs 400 --hypotheses 16 --candidates 64  # CPU
    python experiments/validate_stop_model.py --pairs 4096 --batch 1024 --warmup
    python experiments/validate_stop_model.py --engine mjx --pairs 4096 --c-workers 14

Physics runs the loop's executor by default (``--gentle``: ``nbpe.gentle``'s object-aware
wrench threshold, per-action speed limit and lead-in; both engines replay it, MJX with one
compiled program per substep count, ``nbpe.execute.make_mjx_rollout``); ``--no-gentle`` runs
the fixed 3 N executor of the validations before session 28.

With ``--c-workers N`` the same pairs are also rolled out in the C engine by ``N``
spawned CPU processes while MJX compiles and runs, and the two engines are compared pair for
pair (stop waypoint, reason, first contact). The MJX rollout's compile time is read from JAX's
compile events, so the throughput excluding compilation is reported without a warm-up call.
Across machines, ``--save-problem P.npz`` on one and ``--problem P.npz`` on the other validate
the same hypotheses and actions (candidate sampling depends on the machine's JAX: the GPU and
the CPU draw different valid candidates from one seed), so their pairs compare one to one.

Prints a table and writes JSON (machine, device, versions, sizes, throughput, agreement) to
``experiments/results/validate_stop_model_<platform>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import io
import multiprocessing
import os
import pathlib
import platform
import sys
import time

# No process-wide XLA flags here: the CPU-only compile options MJX needs are applied per compile
# by nbpe.execute.make_mjx_rollout, and only on the CPU backend (jaxlib 0.11 on a GPU machine
# rejects CPU flags in XLA_FLAGS at start).
import jax

# MJX programs take minutes to compile: keep them across runs (the tests' cache folder).
from nbpe.compile_cache import enable_compile_cache  # noqa: E402

enable_compile_cache(min_compile_secs=1.0)
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from _timing import CompileClock  # noqa: E402

from nbpe import (  # noqa: E402
    actions,
    belief,
    execute,
    gain,
    robot,
    se3,
    validation,
)
from nbpe.episode import EpisodeConfig  # noqa: E402
from nbpe.gentle import GentleConfig  # noqa: E402
from nbpe.io import atomic_write_bytes, atomic_write_json  # noqa: E402
from nbpe.pipeline import Pipeline  # noqa: E402
from nbpe.scene import Scene  # noqa: E402


@dataclasses.dataclass
class Problem:
    """Everything the validation and the calibration share."""

    scene: Scene
    model: mujoco.MjModel
    geom: robot.RobotGeometry
    params: robot.SynergyParams
    poses: np.ndarray  # [H, 7]
    actions: object  # Actions [A]
    fast_stop: np.ndarray  # [A, H] at config.q_thres
    n_candidates: int
    config: execute.ExecConfig
    belief: belief.Belief
    log_odds: object  # [G]

    def fast_stops(self, q_thres: float, *, finger_touch: bool = False,
                   margin: float = 0.0) -> np.ndarray:
        """``[A, H]`` the fast model's stop times with the gain's ``q_thres``; with
        ``finger_touch`` a finger's first touch stops (``EpisodeConfig.finger_stop =
        "touch"``, the planner's default) instead of its joint offset (the paper's eq. 10);
        ``margin`` grows the hand's spheres (``EpisodeConfig.sphere_margin``)."""
        spec = self.scene.grid()
        scorer = gain.make_scorer(spec, gain.GainConfig(
            q_thres=q_thres, max_radius=gain.GainConfig.max_radius + margin),
            sweep_fn=robot.SweepModel(rigid_hand=finger_touch, margin=margin),
            sweep_args=(self.geom, self.params),
            q_weights=self.config.q_weights(self.params))
        return np.asarray(scorer(self.belief, self.log_odds, self.actions).stop_time)


def hypotheses(true_pose: np.ndarray, n: int, *, xy_noise: float, seed: int) -> np.ndarray:
    """``[n, 7]``: the true pose, then upright poses with random yaw and xy noise."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, n)
    yaw[0] = 0.0
    q_yaw = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    quat = np.asarray(se3.quat_mul(jnp.asarray(q_yaw, jnp.float32),
                                   jnp.asarray(true_pose[3:], jnp.float32)))
    pos = np.tile(true_pose[:3], (n, 1))
    pos[1:, :2] += rng.normal(0.0, xy_noise, (n - 1, 2))
    return np.concatenate([pos, quat], axis=1).astype(np.float32)


_ACTION_FIELDS = ("primitive", "wrist", "sigma", "q_arm", "valid")


def save_problem(prob: Problem, path: pathlib.Path, *, seed: int) -> None:
    """Write the problem's hypotheses, kept candidate actions and ``seed`` (which draws the
    pairs) to ``path`` (``.npz``, atomically), so that another machine or engine replays
    exactly these pairs: candidate sampling runs on the validating machine's JAX, and the valid
    candidates differ between a GPU and a CPU build of the same seed."""
    arrays = {f"action_{f}": np.asarray(getattr(prob.actions, f)) for f in _ACTION_FIELDS}
    buf = io.BytesIO()
    np.savez(buf, poses=np.asarray(prob.poses), seed=np.int64(seed), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_problem_arrays(path: pathlib.Path, n_hypotheses: int, n_waypoints: int, seed: int
                        ) -> tuple[np.ndarray, object]:
    """``(poses [H, 7], Actions [A])`` from :func:`save_problem`'s file, checked against the
    sizes and seed asked for; a clear ``SystemExit`` otherwise."""
    from nbpe.types import Actions

    try:
        with np.load(path) as data:
            poses = np.asarray(data["poses"], np.float32)
            acts = Actions(**{f: jnp.asarray(data[f"action_{f}"]) for f in _ACTION_FIELDS})
            saved_seed = int(data["seed"])
    except (OSError, KeyError, ValueError) as err:  # missing, not an npz, other fields
        raise SystemExit(f"--problem {path}: not a saved problem ({err})") from None
    if saved_seed != seed:
        raise SystemExit(f"--problem {path}: saved with --seed {saved_seed}, --seed {seed} "
                         "asked (the seed draws the pairs)")
    if poses.shape != (n_hypotheses, 7):
        raise SystemExit(f"--problem {path}: {poses.shape[0]} hypotheses saved, "
                         f"--hypotheses {n_hypotheses} asked")
    if acts.wrist.shape[1] != n_waypoints:
        raise SystemExit(f"--problem {path}: {acts.wrist.shape[1]} waypoints saved, "
                         f"--waypoints {n_waypoints} asked")
    return poses, acts


def build_problem(scene: Scene, config: execute.ExecConfig, *, n_hypotheses: int,
                  n_candidates: int, n_waypoints: int, xy_noise: float, seed: int,
                  points: int = 300, finger_touch: bool = False, margin: float = 0.0,
                  saved: pathlib.Path | None = None, gentle: bool = False) -> Problem:
    """Model, hypotheses, valid candidate actions and the fast model's stop times (the paper's
    joint-offset model by default; ``finger_touch`` / ``margin`` as in
    :meth:`Problem.fast_stops`); ``saved``: the hypotheses and actions of
    :func:`save_problem`'s file instead of drawn ones (the view, grid and fast stops are this
    machine's). ``gentle``: the problem's executor settings (``Problem.config``) are
    ``config`` with the episode's object-aware wrench threshold, speed limit and lead-in
    (``nbpe.gentle``, ``EpisodeConfig.gentle``'s default), as the loop executes; otherwise
    ``config`` as given (a recorded run's effective settings)."""
    # The pipeline's world (physics model, robot, grid, collision model) and its view; the
    # beliefs here are chosen poses, not the prior, so the rest is built below.
    episode = EpisodeConfig(n_points=points, execute=config,
                            gentle=GentleConfig() if gentle else None)
    pipe = Pipeline.from_scene(scene, episode, seed=seed)
    config = pipe.config.execute
    world = pipe.world
    model, geom, params, spec = world.model, world.geom, world.params, world.spec
    key = jax.random.PRNGKey(seed)
    k_view, k_cand = jax.random.split(key)
    log_odds, _ = pipe.integrate(pipe.capture(world.new_data(), key=k_view))
    collision = world.collisions[0]
    if saved is not None:
        poses, acts = load_problem_arrays(saved, n_hypotheses, n_waypoints, seed)
    else:
        poses = hypotheses(np.asarray(scene.object_pose, np.float64), n_hypotheses,
                           xy_noise=xy_noise, seed=seed)
    b = belief.make_belief(poses, np.zeros(n_hypotheses, np.float32), collision, spec)
    if saved is None:
        post = belief.occupancy_posterior(b, log_odds)
        cands = actions.sample_candidates(geom, params, key=k_cand, n=n_candidates,
                                          posterior=post, measured_log_odds=log_odds, spec=spec,
                                          config=actions.ActionConfig(n_waypoints=n_waypoints))
        keep = np.nonzero(np.asarray(cands.valid))[0]
        if keep.size == 0:
            raise SystemExit("no valid candidate action; raise --candidates")
        acts = jax.tree.map(lambda x: x[keep], cands)
    prob = Problem(scene=scene, model=model, geom=geom, params=params, poses=poses,
                   actions=acts, fast_stop=np.zeros((0, 0), np.int32),
                   n_candidates=n_candidates, config=config, belief=b, log_odds=log_odds)
    return dataclasses.replace(prob, fast_stop=prob.fast_stops(
        config.q_thres, finger_touch=finger_touch, margin=margin))


def scene_for(object_: str, setting: str | None = None) -> Scene:
    """The validated scene: the default one with ``object_`` (a built-in name or a mesh path),
    or, with ``setting``, an ``experiments/evaluate.py`` setting's scene (its object with its
    mass and scale, camera and grid: the objects of ``eval_objects.py`` as evaluated)."""
    if setting is None:
        return Scene(object=object_)
    import evaluate  # the settings' scenes; imported only where one is asked for

    if setting not in evaluate.SETTINGS:
        raise SystemExit(f"--setting {setting!r}: not one of {sorted(evaluate.SETTINGS)}")
    return evaluate.scene_of(setting)


def draw_pairs(n_actions: int, n_hyp: int, n_pairs: int, seed: int) -> np.ndarray:
    """``[N, 2]`` (action, hypothesis): every pair once if ``N >= A * H``, else a random subset
    without repeats."""
    total = n_actions * n_hyp
    rng = np.random.default_rng(seed + 1)
    flat = np.arange(total) if n_pairs >= total else rng.choice(total, n_pairs, replace=False)
    return np.stack([flat // n_hyp, flat % n_hyp], axis=1)


def _c_rollout_part(model: mujoco.MjModel, config: execute.ExecConfig, acts: object,
                    pair_action: np.ndarray, poses: np.ndarray) -> dict:
    """One worker's share of the C-engine rollouts (runs in a spawned CPU process)."""
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    rollout = validation.make_c_rollout(model, geom, params, config)
    res = rollout(acts, pair_action, poses)
    return dict(stop_time=np.asarray(res.stop_time), reason=np.asarray(res.reason),
                contact=np.asarray(res.contact), steps=int(rollout.stats["physics_steps"]))


def start_c_cross_check(prob: Problem, pairs: np.ndarray, workers: int
                        ) -> tuple[concurrent.futures.ProcessPoolExecutor, list, float]:
    """Submit the C-engine rollouts of ``pairs`` to ``workers`` spawned processes (JAX on the
    CPU there, whatever the parent's backend); returns the pool, the futures (in pair order)
    and the start time."""
    acts = jax.tree.map(np.asarray, prob.actions)
    poses = np.asarray(prob.poses, np.float64)[pairs[:, 1]]
    parts = np.array_split(np.arange(len(pairs)), min(len(pairs), 4 * workers))
    old = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"  # read by the children at spawn, not by this process
    try:
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        t0 = time.perf_counter()
        futures = [pool.submit(_c_rollout_part, prob.model, prob.config, acts,
                               pairs[idx, 0], poses[idx]) for idx in parts]
    finally:
        if old is None:
            os.environ.pop("JAX_PLATFORMS", None)
        else:
            os.environ["JAX_PLATFORMS"] = old
    return pool, futures, t0


def finish_c_cross_check(pool: concurrent.futures.ProcessPoolExecutor, futures: list,
                         t0: float, val: validation.StopValidation, workers: int, window: int
                         ) -> dict:
    """Wait for the C rollouts and compare them with the MJX ones pair for pair."""
    outs = [f.result() for f in futures]
    wall = time.perf_counter() - t0
    pool.shutdown()
    t_n = int(np.shape(val.rollout.contact)[1])
    c_stop = np.concatenate([o["stop_time"] for o in outs])
    c_reason = np.concatenate([o["reason"] for o in outs])
    contact = np.concatenate([o["contact"] for o in outs])
    c_first = np.where(contact.any(axis=1), np.argmax(contact, axis=1), t_n)
    steps = sum(o["steps"] for o in outs)
    m_stop, m_reason, m_first = val.physics_stop, val.physics_reason, val.first_contact
    equal = c_stop == m_stop
    bad = np.flatnonzero(~equal)
    by_prim = {}
    for k, name in enumerate(actions.PRIMITIVES):
        sel = val.primitive == k
        by_prim[name] = dict(pairs=int(sel.sum()), stop_equal=int((equal & sel).sum()))
    return dict(
        workers=workers, wall_s=wall, physics_steps=steps,
        steps_per_s=steps / wall if wall > 0 else float("nan"),
        pairs=len(c_stop), stop_equal=int(equal.sum()), stop_equal_fraction=float(equal.mean()),
        # The pairs the closed loop would run: its executor refuses a blocked start.
        stop_equal_unblocked=(None if val.rollout.start_blocked is None else int(
            equal[~np.asarray(val.rollout.start_blocked)].sum())),
        pairs_unblocked=(None if val.rollout.start_blocked is None else int(
            (~np.asarray(val.rollout.start_blocked)).sum())),
        stop_within_window=int((np.abs(c_stop - m_stop) <= window).sum()),
        reason_equal=int((c_reason == m_reason).sum()),
        first_contact_equal=int((c_first == m_first).sum()), by_primitive=by_prim,
        agreement_with_fast_model=validation.stop_agreement(c_stop, val.fast_stop, val.primitive,
                                                            t_n, window=window),
        mismatches=[dict(action=int(val.pairs[i, 0]), hypothesis=int(val.pairs[i, 1]),
                         mjx_stop=int(m_stop[i]), c_stop=int(c_stop[i]),
                         mjx_reason=execute.REASONS[int(m_reason[i])],
                         c_reason=execute.REASONS[int(c_reason[i])]) for i in bad[:50]],
        c_stop=c_stop, c_reason=c_reason)


def machine_info() -> dict:
    dev = jax.devices()[0]
    return dict(machine=platform.node(), processor=platform.processor() or platform.machine(),
                cpu_count=os.cpu_count(), platform=dev.platform,
                device=getattr(dev, "device_kind", str(dev)), n_devices=jax.device_count(),
                jax=jax.__version__, mujoco=mujoco.__version__, python=platform.python_version())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=64, help="(action, hypothesis) pairs N")
    ap.add_argument("--hypotheses", type=int, default=16, help="hypotheses H")
    ap.add_argument("--candidates", type=int, default=64, help="candidates sampled (valid kept)")
    ap.add_argument("--waypoints", type=int, default=32, help="waypoints T per action")
    ap.add_argument("--object", default="mug", help="built-in object or mesh path")
    ap.add_argument("--setting", default=None, metavar="NAME",
                    help="instead of --object: the scene of an experiments/evaluate.py setting "
                         "(e.g. tall_bottle, l_bracket: the own objects with their mass and "
                         "scale)")
    ap.add_argument("--substeps", type=int, default=execute.ExecConfig.substeps)
    ap.add_argument("--reference", choices=("twin", "synergy"), default="twin")
    ap.add_argument("--engine", choices=("auto", "mjx", "c"), default="auto",
                    help="physics: MJX rollouts (batched; for GPUs) or MuJoCo's C executor one "
                         "pair at a time (no compilation; for CPUs). auto: c on CPU")
    ap.add_argument("--sphere-margin", type=float, default=EpisodeConfig.sphere_margin,
                    help="the planner model's sphere margin (m; EpisodeConfig.sphere_margin)")
    ap.add_argument("--batch", type=int, default=64, help="lanes per compiled MJX call")
    ap.add_argument("--devices", type=int, default=1, help="local devices to shard pairs over")
    ap.add_argument("--window", type=int, default=2, help="agreement window (waypoints)")
    ap.add_argument("--gentle", action=argparse.BooleanOptionalAction, default=True,
                    help="physics stops under the loop's object-aware wrench threshold, speed "
                         "limit and lead-in (nbpe.gentle; EpisodeConfig.gentle's default); "
                         "--no-gentle: the fixed ExecConfig.wrench_threshold (3 N), as every "
                         "validation before session 28 ran")
    ap.add_argument("--xy-noise", type=float, default=0.005, help="hypothesis xy noise (m)")
    ap.add_argument("--gain-q-thres", type=float, nargs="*", default=[0.5, 1.0, 2.0, 3.0, 5.0, 8.0],
                    help="also report agreement for these fast-model q_thres values")
    ap.add_argument("--c-workers", type=int, default=0,
                    help="also roll the same pairs out in the C engine on this many CPU "
                         "processes and compare with the engine's pair for pair (0: off)")
    ap.add_argument("--warmup", action="store_true",
                    help="one throwaway call first, so the timing excludes compilation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-problem", type=pathlib.Path, default=None, metavar="NPZ",
                    help="write the hypotheses and candidate actions here, for --problem on "
                         "another machine or engine (pair for pair)")
    ap.add_argument("--problem", type=pathlib.Path, default=None, metavar="NPZ",
                    help="validate the hypotheses and actions of a --save-problem file "
                         "(--hypotheses, --waypoints and --seed must match the saving run; "
                         "no candidates are drawn)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON path")
    args = ap.parse_args(argv)
    if args.problem is not None:
        try:  # the saved sizes against the asked ones, before any work
            load_problem_arrays(args.problem, args.hypotheses, args.waypoints, args.seed)
        except SystemExit as err:
            ap.error(str(err))
    for name in ("pairs", "hypotheses", "candidates", "waypoints", "substeps", "batch",
                 "devices"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if args.waypoints < 2:
        ap.error("--waypoints must be >= 2")
    if args.c_workers < 0:
        ap.error("--c-workers must be >= 0")
    if args.devices > jax.local_device_count():
        ap.error(f"--devices {args.devices} but only {jax.local_device_count()} local devices")

    if not 0.0 <= args.sphere_margin <= 0.02:
        ap.error("--sphere-margin must lie in [0, 0.02] m")
    engine = args.engine if args.engine != "auto" else (
        "c" if jax.default_backend() == "cpu" else "mjx")
    if args.setting is not None and args.object != ap.get_default("object"):
        ap.error("--object and --setting name the scene twice: give one")
    try:
        scene = scene_for(args.object, args.setting)
    except SystemExit as err:
        ap.error(str(err))
    t0 = time.perf_counter()
    # The validated fast model is the planner's default: a finger's first touch stops, spheres
    # grown by the margin (EpisodeConfig.finger_stop, .sphere_margin).
    prob = build_problem(scene, execute.ExecConfig(substeps=args.substeps,
                                                   reference=args.reference),
                         n_hypotheses=args.hypotheses,
                         n_candidates=args.candidates, n_waypoints=args.waypoints,
                         xy_noise=args.xy_noise, seed=args.seed, finger_touch=True,
                         margin=args.sphere_margin, saved=args.problem, gentle=args.gentle)
    config = prob.config  # the executor physics runs: the loop's (with --gentle) or 3 N fixed
    if args.save_problem is not None:
        save_problem(prob, args.save_problem, seed=args.seed)
    setup_s = time.perf_counter() - t0
    a_n = int(np.shape(prob.actions.q_arm)[0])
    pairs = draw_pairs(a_n, args.hypotheses, args.pairs, args.seed)
    if engine == "mjx":
        rollout = execute.make_mjx_rollout(prob.model, prob.params, config,
                                           batch_size=args.batch,
                                           devices=jax.local_devices()[:args.devices])
    else:
        rollout = validation.make_c_rollout(prob.model, prob.geom, prob.params, config)
    cross = start_c_cross_check(prob, pairs, args.c_workers) if args.c_workers else None
    compile_s = float("nan")
    if args.warmup and engine == "mjx":  # compile (and run one chunk) first: time pure rollouts
        t0 = time.perf_counter()
        validation.validate_stop_model(rollout, prob.actions, prob.poses, prob.fast_stop,
                                       pairs[:1], window=args.window)
        compile_s = time.perf_counter() - t0
    clock = CompileClock()
    clock.active = True
    val = validation.validate_stop_model(rollout, prob.actions, prob.poses, prob.fast_stop, pairs,
                                         window=args.window)
    clock.active = False
    rollout_compile_s = clock.total  # compilation inside the timed rollout call
    run_s = val.stats["wall_s"] - rollout_compile_s
    steps_excl = val.stats["physics_steps"] / run_s if run_s > 0 else float("nan")
    c_check = (finish_c_cross_check(*cross, val, args.c_workers, args.window)
               if cross is not None else None)
    t_n = args.waypoints
    either = (val.physics_stop < t_n) | (val.fast_stop < t_n)
    relevant = validation.stop_agreement(val.physics_stop[either], val.fast_stop[either],
                                         val.primitive[either], t_n, window=args.window)
    touched = val.first_contact < t_n
    diag = dict(
        physics_stops=int((val.physics_stop < t_n).sum()),
        physics_stops_without_contact=int(((val.physics_stop < t_n) &
                                           (val.first_contact > val.physics_stop)).sum()),
        physics_contact_without_stop=int((touched & (val.physics_stop == t_n)).sum()),
        fast_stops_without_physics_contact=int(((val.fast_stop < t_n) & ~touched &
                                                (val.physics_stop == t_n)).sum()),
        fast_minus_physics_mean=float(np.mean((val.fast_stop - val.physics_stop)[
            (val.fast_stop < t_n) & (val.physics_stop < t_n)])) if np.any(
            (val.fast_stop < t_n) & (val.physics_stop < t_n)) else float("nan"),
        reasons={r: int((val.physics_reason == i).sum()) for i, r in
                 enumerate(execute.REASONS)},
        nonfinite_rollouts=int((~np.asarray(val.rollout.finite)).sum()),
        # Starts inside the object at every lead-in tried: the loop refuses these actions.
        start_blocked=(None if val.rollout.start_blocked is None else
                       int(np.asarray(val.rollout.start_blocked).sum())),
        disp_at_stop_mm_mean=float(np.mean(np.asarray(val.rollout.disp_pos_at_stop)) * 1e3),
        disp_at_stop_mm_max=float(np.max(np.asarray(val.rollout.disp_pos_at_stop)) * 1e3),
    )

    print(f"engine {engine}  device {jax.devices()[0]}  pairs {len(pairs)}  actions {a_n}  "
          f"hypotheses {args.hypotheses}  T {t_n}  substeps {args.substeps}  "
          f"batch {val.stats['chunk']}  devices {val.stats['devices']}")
    if "substeps" in val.stats:  # MJX: pairs per substep count and per lead-in
        print(f"pairs per substep count {val.stats['substeps']}, per lead-in (segments) "
              f"{val.stats['lead_in']}")
    print(f"setup {setup_s:.1f} s, warm-up (compile) {compile_s:.1f} s, rollouts "
          f"{val.stats['wall_s']:.1f} s ({'excl.' if args.warmup else 'incl.'} compilation), "
          f"{val.stats['steps_per_s']:.3g} physics steps/s (twin lanes included); compile "
          f"inside it {rollout_compile_s:.1f} s, {steps_excl:.3g} steps/s without it")
    if c_check is not None:
        print(f"C engine ({args.c_workers} processes, {c_check['wall_s']:.1f} s, "
              f"{c_check['steps_per_s']:.3g} steps/s): stop waypoint equal to MJX in "
              f"{c_check['stop_equal']}/{c_check['pairs']} pairs, within the window in "
              f"{c_check['stop_within_window']}, reason equal in {c_check['reason_equal']}, "
              f"first contact equal in {c_check['first_contact_equal']}")
    hdr = (f"{'primitive':<10}{'pairs':>7}{'agree':>8}{'both':>7}{'phys':>7}{'fast':>7}"
           f"{'none':>7}{'|dt|':>7}   (where either stops: pairs, agree)")
    print(hdr)
    for name in ("all", *actions.PRIMITIVES):
        r, q = val.table[name], relevant[name]
        print(f"{name:<10}{r['pairs']:>7}{r['agreement']:>8.3f}{r['both_stop']:>7}"
              f"{r['physics_only']:>7}{r['fast_only']:>7}{r['neither']:>7}"
              f"{r['mean_abs_diff']:>7.2f}   {q['pairs']:>5} {q['agreement']:.3f}")
    print("diagnostics:", diag)
    by_q = {}  # the paper's joint-offset model (no margin) at several thresholds
    for qt in args.gain_q_thres:
        fs = prob.fast_stops(qt)[val.pairs[:, 0], val.pairs[:, 1]]
        by_q[str(qt)] = validation.stop_agreement(val.physics_stop, fs, val.primitive, t_n,
                                                  window=args.window)
    if by_q:
        print("agreement vs the fast model's q_thres (physics fixed):")
        print(f"{'q_thres':>8}" + "".join(f"{n:>9}" for n in ("all", *actions.PRIMITIVES)))
        for qt, tab in by_q.items():
            print(f"{qt:>8}" + "".join(f"{tab[n]['agreement']:>9.3f}"
                                       for n in ("all", *actions.PRIMITIVES)))

    # The same physics against other fast models: only the fast side changes, so no rollout
    # is repeated.
    variants = {"joint_offset_no_margin": dict(finger_touch=False)}  # the paper's model
    for mm in (0.0, 2.5, 5.0, 7.5):
        if abs(mm * 1e-3 - args.sphere_margin) > 1e-9:
            variants[f"finger_touch_margin_{mm:g}mm"] = dict(finger_touch=True, margin=mm * 1e-3)
    by_variant = {}
    for name, kw in variants.items():
        fs = prob.fast_stops(config.q_thres, **kw)[val.pairs[:, 0], val.pairs[:, 1]]
        tab = validation.stop_agreement(val.physics_stop, fs, val.primitive, t_n,
                                        window=args.window)
        both = (fs < t_n) & (val.physics_stop < t_n)
        tab["fast_minus_physics_mean"] = (float(np.mean((fs - val.physics_stop)[both]))
                                          if both.any() else float("nan"))
        by_variant[name] = tab
    print("agreement of other fast models with the same physics:")
    for name, tab in by_variant.items():
        print(f"  {name:<28}" + "".join(f"{n} {tab[n]['agreement']:.3f}  "
                                        for n in ("all", *actions.PRIMITIVES))
              + f"late {tab['fast_minus_physics_mean']:+.2f}")

    out = args.out or (pathlib.Path(__file__).resolve().parent / "results" /
                       f"validate_stop_model_{jax.devices()[0].platform}.json")
    atomic_write_json(out, dict(
        **machine_info(), engine=engine, seed=args.seed, sphere_margin=args.sphere_margin,
        problem=None if (args.problem or args.save_problem) is None else dict(
            file=str(args.problem or args.save_problem),
            loaded=args.problem is not None),
        fast_model=(f"a finger's first touch stops; spheres grown by {args.sphere_margin} m "
                    f"(EpisodeConfig default {EpisodeConfig.sphere_margin} m)"),
        sizes=dict(pairs=len(pairs), actions=a_n, candidates=args.candidates,
                                     hypotheses=args.hypotheses, waypoints=t_n,
                                     substeps=args.substeps, batch=val.stats["chunk"],
                                     devices=val.stats["devices"], object=str(scene.object),
                                     setting=args.setting),
        config=dataclasses.asdict(config), window=args.window, setup_s=setup_s,
        compile_s=compile_s, timing_includes_compile=not args.warmup, rollout=val.stats,
        throughput=dict(engine=engine, device=machine_info()["device"], batch=val.stats["chunk"],
                        lanes=val.stats["lanes"], physics_steps=val.stats["physics_steps"],
                        wall_s=val.stats["wall_s"], compile_in_call_s=rollout_compile_s,
                        steps_per_s=val.stats["steps_per_s"],
                        steps_per_s_excluding_compile=steps_excl),
        agreement=val.table,
        agreement_where_either_stops=relevant, diagnostics=diag,
        agreement_joint_offset_by_q_thres=by_q, agreement_variants=by_variant,
        c_engine_cross_check=None if c_check is None else {
            k: v for k, v in c_check.items() if k not in ("c_stop", "c_reason")},
        pairs_detail=dict(pairs=val.pairs, physics_stop=val.physics_stop,
                          fast_stop=val.fast_stop, reason=val.physics_reason,
                          first_contact=val.first_contact, primitive=val.primitive,
                          **({} if val.rollout.start_blocked is None else dict(
                              start_blocked=np.asarray(val.rollout.start_blocked))),
                          **({} if c_check is None else dict(c_stop=c_check["c_stop"],
                                                              c_reason=c_check["c_reason"])))))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
