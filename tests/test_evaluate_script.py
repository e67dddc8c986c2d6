"""experiments/evaluate.py: its --quick run end to end (log, summary, figure, resume) and the
success bookkeeping against hand-made curves."""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest
from _tiny import GROUP, TINY_SCRIPT

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"


def _load():
    sys.path.insert(0, str(EXP))
    try:
        import evaluate
    finally:
        sys.path.remove(str(EXP))
    return evaluate


def test_quick_run_writes_log_summary_and_figure_and_resumes(tmp_path: pathlib.Path,
                                                            capsys, monkeypatch) -> None:
    out = tmp_path / "eval"
    # --quick at the suite's tiny sizes (tests/_tiny.py), run by main in this process: the
    # worker group has compiled that loop once already, and a fresh interpreter would compile
    # it again (most of this test's time).
    # Without the view's free space: at these sizes it leaves one hypothesis standing and the
    # stop rule ends each episode before a touch, where this test reads the actions' records.
    argv = ["--quick", *TINY_SCRIPT, "--out", str(out), "--no-progress", "--no-view-free-space"]
    ev = _load()
    monkeypatch.setitem(ev._STATE, "trials_run", 0)  # this run's first trial is the first
    assert ev.main(argv) == 0, capsys.readouterr().err[-3000:]
    log = (out / "trials.jsonl").read_text().splitlines()
    assert len(log) == 2
    records = [json.loads(x) for x in log]
    assert sorted(r["params"]["seed"] for r in records) == [0, 1]
    for r in records:
        k = r["n_actions"]
        assert 1 <= k <= 2
        for key in ("entropy", "position_error", "rotation_error_deg", "true_mass", "ess"):
            assert len(r[key]) == k + 1 and all(np.isfinite(r[key])), key
        assert all(0.0 <= m <= 1.0 + 1e-6 for m in r["true_mass"])
        assert r["success"] in (0.0, 1.0) and r["wall_s"] > 0
        assert r["success"] == float(r["position_error_final"] < 0.01
                                     and r["rotation_error_deg_final"] < 15.0)
        assert (r["actions_to_success"] is None) == (not r["success"])
        assert r["mean_displacement"] == pytest.approx(np.mean(r["displacement"]))
        assert len(r["motion_detected"]) == k  # the second look is on by default
        assert all(m in (True, False) for m in r["motion_detected"])
    assert [r["first_in_process"] for r in records] == [True, False]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_seeds"] == 2
    assert summary["n_success"] == sum(int(r["success"]) for r in records)
    text = (out / "summary.md").read_text()
    assert f"within 1 cm and 15 deg: **{summary['n_success']}/2**" in text
    assert "mean object displacement per action" in text
    assert "second look: pushes above 5 mm detected" in text
    assert text.count("\n| 0 |") == 1 and text.count("\n| 1 |") == 1
    assert (out / "curves.png").stat().st_size > 0

    # Rerun: both seeds are in the log, nothing is run again.
    capsys.readouterr()
    assert ev.main(argv + ["--no-figures"]) == 0, capsys.readouterr()
    assert (out / "trials.jsonl").read_text().splitlines() == log
    assert "within 1 cm and 15 deg" in capsys.readouterr().out  # the summary was written again

    # Other sizes into the same folder are refused (one line, exit 2).
    assert ev.main(argv + ["--hypotheses", "12"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert (out / "trials.jsonl").read_text().splitlines() == log


def test_actions_to_success_is_the_first_step_that_stays_solved() -> None:
    ev = _load()
    bounds = dict(max_pos=0.01, max_rot_deg=15.0)
    pos = [0.002, 0.002, 0.002, 0.002]
    assert ev.actions_to_success(pos, [5.0, 40.0, 10.0, 12.0], **bounds) == 2
    assert ev.actions_to_success(pos, [5.0, 5.0, 5.0, 5.0], **bounds) == 0
    assert ev.actions_to_success(pos, [5.0, 5.0, 5.0, 20.0], **bounds) is None
    assert ev.actions_to_success([0.002, 0.02, 0.002], [5.0, 5.0, 5.0], **bounds) == 2


def test_tilt_error_ignores_turns_about_the_vertical() -> None:
    """Against scipy: a true pose tilted about a random horizontal axis by ``a`` and turned
    about the vertical is ``a`` off its upright estimate, however either is turned."""
    from scipy.spatial.transform import Rotation

    ev = _load()
    rng = np.random.default_rng(0)

    def pose(rot: Rotation) -> np.ndarray:
        x, y, z, w = rot.as_quat()
        return np.array([0.1, 0.2, 0.05, w, x, y, z])

    for a in (0.0, 3.0, 40.0, 170.0):
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = Rotation.from_rotvec(np.radians(a) * axis / np.linalg.norm(axis))
        turn_t, turn_e = (Rotation.from_euler("z", d, degrees=True) for d in rng.uniform(
            -180, 180, 2))
        body = Rotation.from_euler("xyz", rng.uniform(-180, 180, 3), degrees=True)
        got = ev.tilt_error_deg(pose(turn_e * body), pose(tilt * turn_t * body))
        assert got == pytest.approx(a, abs=1e-6)


def test_true_mass_counts_weight_within_the_bounds() -> None:
    ev = _load()
    half = np.radians(20.0) / 2  # a 20 degree turn about z: outside 15 degrees
    poses = np.array([[0, 0, 0, 1, 0, 0, 0],
                      [0.005, 0, 0, 1, 0, 0, 0],
                      [0.02, 0, 0, 1, 0, 0, 0],
                      [0, 0, 0, np.cos(half), 0, 0, np.sin(half)],
                      [0, 0, 0, -1, 0, 0, 0]], np.float64)  # -q: the identity again
    w = np.array([0.1, 0.2, 0.3, 0.15, 0.25])
    got = ev._true_mass(poses, np.log(w), np.array([0, 0, 0, 1.0, 0, 0, 0]), max_pos=0.01,
                        max_rot_deg=15.0)
    assert got == pytest.approx(0.1 + 0.2 + 0.25)


def test_a_belief_is_confident_only_where_its_model_explains_the_view() -> None:
    from types import SimpleNamespace

    from nbpe import episode
    from nbpe.view_fit import ViewFit

    ev = _load()
    cfg = episode.EpisodeConfig()
    sure = SimpleNamespace(entropy=0.1, position_spread=1.0, rotation_spread_deg=90.0)
    tight = SimpleNamespace(entropy=3.0, position_spread=0.001, rotation_spread_deg=1.0)
    unsure = SimpleNamespace(entropy=3.0, position_spread=0.001, rotation_spread_deg=30.0)

    def fit(explained: bool) -> ViewFit:
        return ViewFit(n_points=500, far_fraction=0.0 if explained else 0.2, median=0.001,
                       p95=0.003, explained=explained)

    assert ev.is_confident(sure, cfg, None) and ev.is_confident(tight, cfg, fit(True))
    assert not ev.is_confident(unsure, cfg, None)
    assert not ev.is_confident(sure, cfg, fit(False))
    assert not ev.is_confident(tight, cfg, fit(False))


def test_weight_by_error_bins_the_weight_by_its_rotation_error_modulo_symmetries() -> None:
    from scipy.spatial.transform import Rotation

    from nbpe import se3

    ev = _load()

    def pose(deg: float, axis: str = "z", shift: float = 0.0) -> list[float]:
        x, y, z, w = Rotation.from_euler(axis, deg, degrees=True).as_quat()
        return [shift, 0.0, 0.0, w, x, y, z]

    poses = np.array([pose(2), pose(10), pose(30), pose(90, "x"), pose(170, "y"),
                      pose(0, shift=0.02), pose(180)], np.float64)
    w = np.array([0.3, 0.1, 0.05, 0.15, 0.2, 0.12, 0.08])
    truth = np.array(pose(0))
    none = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0]]), axis=None, center=(0.0, 0.0, 0.0))
    got = ev.weight_by_error(poses, np.log(w), truth, none)
    # 0-5, 5-15, 15-45, 45-135, 135-180 deg; the shifted identity counts at 0 deg and > 1 cm.
    assert got["by_rotation"] == pytest.approx([0.3 + 0.12, 0.1, 0.05, 0.15, 0.2 + 0.08])
    assert got["position_over_1cm"] == pytest.approx(0.12)
    assert sum(got["by_rotation"]) == pytest.approx(1.0)
    # A half turn about z as a symmetry: the 180 deg hypothesis is the truth again, and the
    # 170 deg turn about y stays far (10 deg from no copy of the truth).
    half = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 1]]), axis=None,
                        center=(0.0, 0.0, 0.0))
    got = ev.weight_by_error(poses, np.log(w), truth, half)
    assert got["by_rotation"][0] == pytest.approx(0.3 + 0.12 + 0.08)
    assert got["by_rotation"][4] == pytest.approx(0.2)


@pytest.mark.parametrize("argv", [["--seeds", "0"], ["--first-seed", "-1"],
                                  ["--hypotheses", "0"], ["--entropy-threshold", "-1"],
                                  ["--contact-window", "-1"], ["--collision-scale", "1.5"],
                                  ["--finger-stop", "never"], ["--prior-overlap", "loop"],
                                  ["--physics-planning", "8"], ["--physics-planning", "8,0"],
                                  ["--physics-planning", "8,kinematic,stops"],
                                  ["--physics-planning", "8,16,both"],
                                  ["--mode-planning", "-1"], ["--mode-planning", "nan"],
                                  ["--mode-planning", "1,0"], ["--mode-planning", "1,30,0"],
                                  ["--mode-planning", "1,30,4,2"]])
def test_bad_flags_are_rejected(argv: list[str]) -> None:
    ev = _load()
    with pytest.raises(SystemExit):
        ev._parse(argv)


def test_full_sizes_are_the_cpu_defaults_of_nbpe_run() -> None:
    from nbpe import episode

    ev = _load()
    cfg = episode.auto_config(backend="cpu")
    full = ev.SIZES["full"]
    for name, value in full.items():
        assert getattr(cfg, name) == value, name


def test_prior_overlap_flag_reaches_the_prior_and_keeps_its_sizes() -> None:
    ev = _load()
    sizes = ev.sizes_of(ev._parse(["--prior-overlap", "fused", "--prior-steps", "7"]))
    assert sizes["prior_overlap"] == "fused"
    cfg = ev.config_of(sizes, 0.3).prior_config()
    assert (cfg.overlap_form, cfg.n_steps) == ("fused", 7)
    assert ev.config_of(ev.sizes_of(ev._parse([])), 0.3).prior_config().overlap_form == "matmul"


@pytest.mark.parametrize("text, want", [
    ("8,16", dict(candidates=8, top_k=16, stops="physics", signature=True)),
    ("4,2,stops", dict(candidates=4, top_k=2, stops="physics", signature=False)),
    ("32,kinematic", dict(candidates=32, stops="kinematic")),
    ("0", None)])
def test_physics_planning_flag_reaches_the_episode_config(text, want) -> None:
    ev = _load()
    got = ev.config_of(ev.sizes_of(ev._parse(["--physics-planning", text])), 0.3)
    if want is None:
        assert got.physics_planning is None
    else:
        for name, value in want.items():
            assert getattr(got.physics_planning, name) == value, name


@pytest.mark.parametrize("text, want", [("2", (2.0, 30.0, 8)), ("0.5,90,4", (0.5, 90.0, 4)),
                                        ("0", None)])
def test_mode_planning_flag_reaches_the_episode_config(text, want) -> None:
    ev = _load()
    got = ev.config_of(ev.sizes_of(ev._parse(["--mode-planning", text])), 0.3)
    if want is None:
        assert got.mode_planning is None and got.gain_config().mode_weight == 0.0
    else:
        planning = got.mode_planning
        assert (planning.weight, planning.split.separation_deg,
                planning.split.max_modes) == want
        assert got.gain_config().mode_weight == want[0]


def test_ambiguity_line_counts_the_seeds_another_mode_explains() -> None:
    ev = _load()
    recs = [dict(ambiguous=a, ambiguous_nats=2.0, success_tight=s)
            for a, s in ((True, 0.0), (True, 1.0), (False, 1.0), (False, 0.0))]
    (line,) = ev._ambiguity_line(recs)
    assert "**2/4** seeds, 1 of them not within" in line
    assert "1 of the 2 seeds not within 5 mm / 5 deg flagged" in line
    assert ev._ambiguity_line([dict(ambiguous=None, success_tight=1.0)]) == []


def _record(seed: int, tight: dict | None) -> dict:
    rec = dict(params={"seed": seed}, displacement=[0.001, 0.006], motion_detected=[False, True],
               expected_gain=[0.5, 0.5], realised_gain=[0.25, 0.0], stop_outside=[False, True],
               wall_s=10.0 + seed, first_in_process=seed == 0, success_tight_prior=0.0,
               success_tight=1.0, success_prior=1.0, success=1.0, confident_wrong=0.0,
               confident=0.0, n_actions=2, entropy=[3.0, 2.5, 2.0],
               rotation_error_deg_final=2.0 + seed, position_error_final=0.002)
    if tight is not None:
        rec["success_tight_by_estimator"] = tight
    return rec


def test_eval_table_pools_actions_and_counts_each_estimator() -> None:
    sys.path.insert(0, str(EXP))
    try:
        import eval_table
    finally:
        sys.path.remove(str(EXP))
    recs = [_record(0, {"best": 1.0, "densest": 0.0, "mode_mean": 1.0}),
            _record(1, {"best": 0.0, "densest": 0.0, "mode_mean": 1.0})]
    c = eval_table.column(recs)
    assert c["tight_by_estimator"] == {"best": 1, "densest": 0, "mode_mean": 2}
    assert c["gain_ratio"] == pytest.approx(0.25)  # pooled: 0.5 of 2.0 expected nats
    assert c["stops_outside"] == "2/4" and c["pushes_over_5mm_detected"] == "2/2"
    assert c["wall_s"] == pytest.approx(11.0)  # the first episode of a process is left out
    text = eval_table.table({"a": c, "b": eval_table.column([_record(0, None)])})
    row = next(line for line in text.splitlines() if "by estimator" in line)
    assert row.endswith("| 1 / 0 / 2 | - / - / - |")
    assert eval_table._seeds("2-4") == {2, 3, 4}
    assert eval_table._seeds("0-2,7, 9") == {0, 1, 2, 7, 9}
    assert eval_table._seeds(None) is None


def test_snapshot_true_mass_is_the_weight_near_the_pose_now() -> None:
    """The episode's snapshot counts the weight within the success bounds of the pose it is
    given (where the object is now), as the brute-force count does without symmetries."""
    from nbpe import belief as belief_mod
    from nbpe import episode, se3
    from nbpe.occupancy import GridSpec
    from nbpe.types import SurfaceModel

    ev = _load()
    rng = np.random.default_rng(0)
    poses = np.concatenate([rng.normal(scale=0.01, size=(40, 3)),
                            np.tile([1.0, 0, 0, 0], (40, 1))], 1)
    poses[:, 3:] += rng.normal(scale=0.1, size=(40, 4))
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    log_w = np.asarray(belief_mod.log_normalize(rng.normal(size=40)), np.float64)
    surf = SurfaceModel(points=np.zeros((1, 3), np.float32),
                        normals=np.array([[0, 0, 1.0]], np.float32))
    spec = GridSpec(lower=(-0.2, -0.2, -0.2), cell=0.05, shape=(8, 8, 8))
    b = belief_mod.make_belief(poses.astype(np.float32), log_w.astype(np.float32), surf, spec)
    sym = se3.Symmetry(quats=np.array([[1.0, 0, 0, 0]]), axis=None, center=(0.0, 0.0, 0.0))
    for shift in (0.0, 0.012):  # the object where it was, and pushed 12 mm
        now = np.array([shift, 0, 0, 1.0, 0, 0, 0])
        snap = episode.snapshot(b, now, sym, near=(0.01, 15.0))
        want = ev._true_mass(poses, np.asarray(b.log_w, np.float64), now, max_pos=0.01,
                             max_rot_deg=15.0)
        assert snap.true_mass == pytest.approx(want, abs=1e-5)
        assert 0.0 < want < 1.0  # some weight in, some out (the test can fail)
    assert np.isnan(episode.snapshot(b, now, sym).true_mass)


def test_eval_pool_skips_seeds_any_earlier_worker_logged(tmp_path: pathlib.Path) -> None:
    """A rerun deals the trials again, maybe to other workers: a seed logged by any worker
    (or merged) is not run again."""
    sys.path.insert(0, str(EXP))
    try:
        import eval_pool
    finally:
        sys.path.remove(str(EXP))
    for folder, seeds in (("w0", [0, 3]), ("w1", [5]), ("", [7])):
        log = tmp_path / "default" / folder / "trials.jsonl"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("".join(json.dumps({"trial_id": f"scene=default,seed={k}",
                                           "params": {"scene": "default", "seed": k}}) + "\n"
                               for k in seeds))
    assert eval_pool.finished_seeds(tmp_path, "default") == {0, 3, 5, 7}
    assert eval_pool.finished_seeds(tmp_path, "other") == set()
    # what is left is dealt over every worker, not where the first run put it
    done = {"default": eval_pool.finished_seeds(tmp_path, "default")}
    hands = eval_pool.deal(["default", "other"], range(8), 3, done=done)
    left = [("default", k) for k in (1, 2, 4, 6)] + [("other", k) for k in range(8)]
    assert sorted(i for h in hands for i in h) == sorted(left)
    assert [len(h) for h in hands] == [4, 4, 4]


@pytest.mark.parametrize("no_pin", [False, True])
def test_eval_pool_pins_each_worker_unless_told_not_to(no_pin, tmp_path, monkeypatch) -> None:
    sys.path.insert(0, str(EXP))
    try:
        import eval_pool
    finally:
        sys.path.remove(str(EXP))
    if not hasattr(eval_pool.os, "sched_setaffinity"):
        pytest.skip("no CPU affinity on this platform")
    calls = []
    monkeypatch.setattr(eval_pool.os, "sched_setaffinity", lambda pid, cpus: calls.append(cpus))
    argv = ["--settings", "default", "--out", str(tmp_path), "--worker", "1", "--items", "",
            "--cpu-offset", "0", *(["--no-pin"] if no_pin else [])]
    args, extra = eval_pool._parse(argv)
    assert eval_pool._worker(args, extra) == 0
    if no_pin:
        assert calls == []
    else:
        assert len(calls) == 1 and len(calls[0]) == 1  # one CPU


def test_eval_pool_seed_list_names_the_seeds_to_run() -> None:
    sys.path.insert(0, str(EXP))
    try:
        import eval_pool
    finally:
        sys.path.remove(str(EXP))
    args, extra = eval_pool._parse(["--settings", "default", "--out", "/tmp/x",
                                    "--seed-list", "31,20,27,20", "--", "--quick"])
    assert args.seed_values == [20, 27, 31] and extra == ["--quick"]
    args, _ = eval_pool._parse(["--settings", "default", "--out", "/tmp/x", "--first-seed", "3",
                                "--seeds", "2"])
    assert args.seed_values == [3, 4]
    for bad in ("a,b", "-1", ","):
        with pytest.raises(SystemExit):
            eval_pool._parse(["--settings", "default", "--out", "/tmp/x", "--seed-list", bad])
