"""The episode sweeps resume after a kill: no finished trial lost, repeated or rerun.

Runs ``experiments/ablate_planners.py`` at its hidden ``--tiny`` sizes (2 trials) in a
subprocess, kills it as soon as the first trial is in the log, reruns it, and checks the final
log. Also checks the flag validation and the trial grid of ``ablate_primitives.py`` in-process.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

import pytest

from nbpe.compile_cache import compile_cache_environ

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _sweep_runs import (  # noqa: E402
    first_trial_only,
    log_lines,
    run_to_end,
    run_until_first_trial,
)
from _tiny import GROUP, TINY_SCRIPT  # noqa: E402

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"


def _env(tmp_path: pathlib.Path) -> dict[str, str]:
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["MPLBACKEND"] = "Agg"
    # The same persistent compile cache as conftest, so the rerun compiles little.
    env.update(compile_cache_environ())
    return env


def test_planner_sweep_resumes_after_kill(tmp_path: pathlib.Path) -> None:
    """From the log a run killed during its second trial leaves (its first trial's line:
    ``_sweep_runs``), the rerun keeps the first trial's line and appends the other."""
    out = tmp_path / "sweep"
    # --tiny's one action per trial at the suite's tiny sizes, compiled once in the group.
    cmd = [sys.executable, str(EXP / "ablate_planners.py"), "--tiny", *TINY_SCRIPT, "--seeds", "1",
           "--out", str(out), "--no-progress"]
    log = out / "trials.jsonl"
    # That log from the --tiny grid's first condition run alone (the resume runs the other).
    first = first_trial_only(_load("ablate_planners").main, cmd[2:] + ["--no-figures"], log,
                             ["--conditions", "information_gain/free_space"])
    assert json.loads(first[0])["params"]["planner"] == "information_gain"
    assert _load("ablate_planners").main(cmd[2:]) == 0
    final = log_lines(log)
    assert len(final) == 2
    # The finished trial was kept byte for byte (not rerun, not rewritten), the other appended.
    assert final[0] == first[0]
    records = [json.loads(x) for x in final]
    ids = [r["trial_id"] for r in records]
    assert len(set(ids)) == 2
    assert {r["params"]["planner"] for r in records} == {"information_gain", "random"}
    for r in records:
        assert len(r["entropy"]) == r["n_actions"] + 1
        assert all(e == e for e in r["entropy"])  # no NaN
    summary = json.loads((out / "summary.json").read_text())
    assert sum(row["n"] for row in summary["rows"]) == 2
    assert (out / "summary.md").read_text().count("\n| ") >= 2
    assert (out / "curves.png").stat().st_size > 0
    assert (out / "displacement.png").stat().st_size > 0


def _load(name: str):
    sys.path.insert(0, str(EXP))
    try:
        import importlib

        return importlib.import_module(name)
    finally:
        sys.path.remove(str(EXP))


def test_primitive_grid_is_complete_and_unique() -> None:
    mod = _load("ablate_primitives")
    from nbpe.trials import trial_id

    args = mod._parse(["--objects", "mug", "box", "--masses", "0.1", "1.0", "--scales", "1.0",
                       "--occlusions", "none", "full", "--seeds", "3"])
    trials = mod.trials_of(args)
    assert len(trials) == 2 * 2 * 1 * 2 * len(mod.PRIMITIVE_SETS) * 3
    assert len({trial_id(t) for t in trials}) == len(trials)
    # Full grid by default: 5 objects x 3 masses x 3 sizes x 3 occlusions x 4 sets x 5 seeds.
    assert len(mod.trials_of(mod._parse([]))) == 5 * 3 * 3 * 3 * 4 * 5


@pytest.mark.parametrize("argv", [["--primitive-sets", "spring+kick"], ["--masses", "-1"],
                                  ["--scales", "0"], ["--seeds", "0"]])
def test_primitive_flags_rejected(argv: list[str]) -> None:
    mod = _load("ablate_primitives")
    with pytest.raises((SystemExit, ValueError)):
        mod.trials_of(mod._parse(argv))


@pytest.mark.parametrize("scale", [0.8, 1.0, 1.2])
def test_make_scene_grid_covers_every_object(scale: float) -> None:
    from nbpe.objects import BUILTIN_OBJECTS

    sweep = _load("_sweep")
    for name in BUILTIN_OBJECTS:
        s = sweep.make_scene(object=name, mass=0.2, scale=scale, occlusion="none")
        assert (s.object, s.mass, s.scale) == (name, 0.2, scale)
        assert tuple(s.camera.position) == sweep.OCCLUSION_CAMERAS["none"]
        lo, hi = s.load_object().mesh.bounds  # object frame = world frame (pose at the origin)
        assert (lo >= s.grid_lower).all() and (hi <= s.grid_upper).all(), (name, lo, hi)


def test_make_scene_rejects_bad_input() -> None:
    sweep = _load("_sweep")
    with pytest.raises(ValueError, match="occlusion"):
        sweep.make_scene(occlusion="some")
    with pytest.raises(ValueError, match="scale"):
        sweep.make_scene(scale=0.0)


def test_planner_trials_cover_every_condition() -> None:
    mod = _load("ablate_planners")
    from nbpe.episode import PLANNERS
    from nbpe.trials import trial_id

    trials = mod.trials_of(mod._parse(["--seeds", "2"]))
    assert len(trials) == len(mod.CONDITIONS) * 2
    assert len({trial_id(t) for t in trials}) == len(trials)
    assert {t["planner"] for t in trials} == set(PLANNERS)
    with pytest.raises(SystemExit):
        mod._parse(["--conditions", "greedy/free_space"])


@pytest.mark.parametrize("argv", [["--hypotheses", "0"], ["--candidates", "64", "64"],
                                  ["--budget", "0"], ["--batch", "0"]])
def test_scale_flags_rejected(argv: list[str]) -> None:
    mod = _load("scale")
    with pytest.raises(SystemExit):
        mod._parse(argv)


def test_scale_defaults_span_the_issue_sizes() -> None:
    args = _load("scale")._parse([])
    assert (args.candidates[0], args.candidates[-1]) == (64, 65536)
    assert (args.hypotheses[0], args.hypotheses[-1]) == (128, 8192)


@pytest.mark.parametrize("argv", [["--configs", "8"], ["--configs", "0x4"], ["--configs", "ax2"],
                                  ["--configs", "8x4x2"], ["--repeat", "0"],
                                  ["--compare-overlap", "-1"]])
def test_bench_candidates_flags_rejected(argv: list[str]) -> None:
    with pytest.raises(SystemExit):
        _load("bench_candidates")._parse(argv)


def test_bench_candidates_configs_parse() -> None:
    args = _load("bench_candidates")._parse(["--configs", "1x1,8X4"])
    assert args.pairs == [(1, 1), (8, 4)] and args.prior_overlap == "matmul"
    assert _load("bench_candidates")._parse(["--prior-overlap", "fused"]).prior_overlap == "fused"


def test_sweep_refuses_a_log_of_other_sizes(tmp_path: pathlib.Path) -> None:
    mod = _load("ablate_planners")
    sweep = _load("_sweep")
    from nbpe.trials import TrialLog

    args = mod._parse(["--tiny", "--out", str(tmp_path), "--no-progress", "--no-figures"])
    trials = mod.trials_of(args)
    other = {**sweep.sizes_of(args), "n_hypotheses": 999, "entropy_threshold": 0.3}
    TrialLog(tmp_path / "trials.jsonl").append({"trial_id": "x", "params": trials[0],
                                                "setting": other})
    with pytest.raises(ValueError, match="other sizes"):
        sweep.run_sweep(trials, args, group_by=("planner",), title="t")


def test_scale_estimate_recovers_a_linear_cost_model() -> None:
    est = _load("scale")._estimate
    alpha, beta = 0.01, 2e-5  # s per action, s per action per hypothesis
    cost = [(h, a, a * (alpha + beta * h)) for h in (128, 512) for a in (64, 256)]
    for h, a in [(2048, 1024), (8192, 65536), (128, 64)]:
        assert est(cost, h, a) == pytest.approx(1.2 * a * (alpha + beta * h), rel=1e-6)
    assert est([], 8192, 65536) == 0.0
    # One H measured: per-action time taken proportional to H above it (an upper bound).
    assert est(cost[:2], 1024, 64) == pytest.approx(1.2 * 64 * (alpha + beta * 128) * 8)


def _fake_sweep(tmp_path: pathlib.Path, body: str) -> list[str]:
    script = tmp_path / "fake.py"
    script.write_text("import pathlib, sys, time\nlog = pathlib.Path(sys.argv[1])\n" + body)
    return [sys.executable, str(script), str(tmp_path / "trials.jsonl")]


def test_wait_kills_right_after_the_first_trial(tmp_path: pathlib.Path) -> None:
    """The kill comes mid-way through the second trial (which would take 60 s), not after."""
    import time

    cmd = _fake_sweep(tmp_path, 'log.write_text("{}\\n")\ntime.sleep(60)\n'
                                'log.write_text("{}\\n{}\\n")\n')
    t0 = time.monotonic()
    first, _ = run_until_first_trial(cmd, tmp_path / "trials.jsonl", cwd=tmp_path,
                                     env=os.environ)
    assert first == ["{}"] and time.monotonic() - t0 < 50


def test_wait_limit_fails_saying_it_was_the_limit(tmp_path: pathlib.Path) -> None:
    cmd = _fake_sweep(tmp_path, "time.sleep(60)\n")
    with pytest.raises(pytest.fail.Exception, match="within the 1 s limit"):
        run_until_first_trial(cmd, tmp_path / "trials.jsonl", cwd=tmp_path, env=os.environ,
                              timeout=1)
    with pytest.raises(pytest.fail.Exception, match="within the 1 s limit"):
        run_to_end(cmd, cwd=tmp_path, env=os.environ, timeout=1)


def test_wait_returns_when_the_process_exits_first(tmp_path: pathlib.Path) -> None:
    cmd = _fake_sweep(tmp_path, "print('broken'); sys.exit(3)\n")
    first, out = run_until_first_trial(cmd, tmp_path / "trials.jsonl", cwd=tmp_path,
                                       env=os.environ)
    assert first == [] and "broken" in out
