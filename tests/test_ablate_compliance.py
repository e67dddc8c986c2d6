"""experiments/ablate_compliance.py: the --quick grid runs, resumes after a kill without losing
or repeating a finished trial, and its metrics follow from the episode records.

The --quick grid (mug, both hands) runs with one seed at the hidden tiny sizes (size flags), so
the whole test is two short episodes plus one rerun.
"""

from __future__ import annotations

import importlib
import json
import os
import pathlib
import sys
import types

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _sweep_runs import first_trial_only, log_lines  # noqa: E402
from _tiny import GROUP, TINY_SCRIPT  # noqa: E402

from nbpe.compile_cache import compile_cache_environ

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)
# The suite's tiny loop (tests/_tiny.py), compiled once in its worker group.
TINY_FLAGS = [*TINY_SCRIPT, "--max-actions", "1"]


def _load():
    sys.path.insert(0, str(EXP))
    try:
        return importlib.import_module("ablate_compliance")
    finally:
        sys.path.remove(str(EXP))


def _env() -> dict[str, str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    env.update(compile_cache_environ())
    return env


def test_grid_defaults_and_flags() -> None:
    mod = _load()
    from nbpe.objects import BUILTIN_OBJECTS
    from nbpe.trials import trial_id

    full = mod.trials_of(mod._parse([]))
    assert len(full) == len(BUILTIN_OBJECTS) * 2 * 3
    assert len({trial_id(t) for t in full}) == len(full)
    quick = mod.trials_of(mod._parse(["--quick"]))
    assert {t["object"] for t in quick} == {"mug"} and len(quick) == 2 * 2
    # Matched pairs first: the two hands of a seed and object are adjacent.
    assert [t["hand"] for t in quick[:2]] == ["soft", "rigid"]
    for bad in (["--hands", "steel"], ["--seeds", "0"], ["--objects", "teapot"]):
        with pytest.raises(SystemExit):
            mod._parse(bad)


def test_actions_to_threshold_and_record() -> None:
    mod = _load()
    assert mod.actions_to_threshold([2.0, 1.0, 0.2, 0.1], 0.3, 5) == (2, True)
    assert mod.actions_to_threshold([0.1], 0.3, 5) == (0, True)
    assert mod.actions_to_threshold([2.0, 1.0], 0.3, 5) == (5, False)

    def step(d, r, reason):
        return types.SimpleNamespace(object_displacement=d, object_rotation_deg=r,
                                     stop_reason=reason, primitive="spring", timings={},
                                     expected_gain=0.1, realised_gain=0.05)

    def snap(e):
        return types.SimpleNamespace(entropy=e, position_error=0.01, rotation_error_deg=5.0)

    result = types.SimpleNamespace(
        steps=[step(0.002, 1.0, "wrench"), step(0.004, 3.0, "joint_offset")],
        snapshots=[snap(2.0), snap(1.0), snap(0.2)], termination="t",
        config=types.SimpleNamespace(hand="rigid", max_actions=4), solved=lambda: True)
    rec = mod.compliance_record(result, entropy_threshold=0.3)
    assert rec["hand"] == "rigid"
    assert rec["displacement_mean"] == pytest.approx(0.003)
    assert rec["displacement_max"] == pytest.approx(0.004)
    assert rec["rotation_deg_mean"] == pytest.approx(2.0) and rec["rotation_deg_max"] == 3.0
    assert (rec["actions_to_threshold"], rec["reached_threshold"]) == (2, 1.0)
    assert (rec["stops_wrench"], rec["stops_joint_offset"], rec["stops_completed"]) == (1, 1, 0)
    # An episode without actions has no per-action displacement (left out of the summary).
    idle = types.SimpleNamespace(**{**vars(result), "steps": [], "snapshots": [snap(0.1)]})
    rec = mod.compliance_record(idle, entropy_threshold=0.3)
    assert rec["displacement_mean"] is None and rec["rotation_deg_max"] is None
    assert (rec["actions_to_threshold"], rec["n_actions"]) == (0, 0)


def test_quick_sweep_resumes_after_kill(tmp_path: pathlib.Path) -> None:
    """From the log a run killed during its second trial leaves (its first trial's line:
    ``_sweep_runs``), the rerun keeps the first trial's line and appends the other."""
    out = tmp_path / "sweep"
    cmd = [sys.executable, str(EXP / "ablate_compliance.py"), "--quick", "--seeds", "1",
           *TINY_FLAGS, "--out", str(out), "--no-progress"]
    log = out / "trials.jsonl"
    # That log, made by running the grid's first trial (the soft hand) alone: the line a
    # complete run logs first (its setting stamp names no hand list, its trial id only its own
    # hand), without the rigid episode a complete run would add and the resume runs again.
    first = first_trial_only(_load().main, cmd[2:] + ["--no-figures"], log,
                             ["--hands", "soft"])
    assert json.loads(first[0])["params"]["hand"] == "soft"
    assert _load().main(cmd[2:]) == 0
    final = log_lines(log)
    assert len(final) == 2 and final[0] == first[0]  # kept byte for byte, not rerun
    records = [json.loads(x) for x in final]
    assert {r["params"]["hand"] for r in records} == {"soft", "rigid"}
    assert all(r["hand"] == r["params"]["hand"] for r in records)
    for r in records:
        assert len(r["entropy"]) == r["n_actions"] + 1
        assert len(r["displacement"]) == r["n_actions"]
        assert r["displacement_max"] >= r["displacement_mean"] >= 0
        assert r["stops_wrench"] + r["stops_joint_offset"] + r["stops_completed"] == \
            r["n_actions"]
    for suffix in ("", "_by_hand"):
        summary = json.loads((out / f"summary{suffix}.json").read_text())
        assert sum(row["n"] for row in summary["rows"]) == 2
        assert {row["hand"] for row in summary["rows"]} == {"soft", "rigid"}
        for name in ("curves", "displacement"):
            assert (out / f"{name}{suffix}.png").stat().st_size > 1000
    # A rerun with every trial done runs nothing and keeps the log as it is.
    assert _load().main(cmd[2:] + ["--no-figures"]) == 0
    assert log_lines(log) == final
