"""experiments/validate_stop_model.py (and sdf_stops.py on its output) end to end on the C engine,
at a tiny size.

The scripts run in this process through their ``main(argv)``: every run here builds a problem of
the same sizes, so they share one compilation (a fresh interpreter per run compiled it again:
most of this file's time). Their command-line refusals are argparse's ``SystemExit(2)`` with the
message on stderr, read here through ``capsys``."""

from __future__ import annotations

import dataclasses
import importlib
import json
import pathlib
import sys

import numpy as np
import pytest

from nbpe import execute
from nbpe.episode import EpisodeConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"


def _script(name: str):
    if str(EXP) not in sys.path:
        sys.path.insert(0, str(EXP))
    return importlib.import_module(name)


def _run(args: list[str], capsys: pytest.CaptureFixture | None = None,
         script: str = "validate_stop_model") -> tuple[int, str]:
    """``script``'s exit status (``main``'s return or its ``SystemExit``) and stderr."""
    if capsys is not None:
        capsys.readouterr()
    try:
        code = _script(script).main([str(a) for a in args])
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 1
    err = capsys.readouterr().err if capsys is not None else ""
    return int(code or 0), err


SMALL = ["--pairs", "1000", "--hypotheses", "3", "--candidates", "8", "--waypoints", "8",
         "--gain-q-thres", "8"]  # --pairs above A * H: every pair once


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One C-engine validation at a tiny size that also saves its problem (shared)."""
    folder = tmp_path_factory.mktemp("validate")
    out, npz = folder / "v.json", folder / "p.npz"
    code, _ = _run([*SMALL, "--save-problem", npz, "--out", out])
    assert code == 0
    return dict(result=json.loads(out.read_text()), npz=npz, folder=folder)


def test_c_engine_validation_writes_agreement_and_variants(saved_run: dict) -> None:
    res = saved_run["result"]
    assert res["engine"] == "c" and res["sphere_margin"] == EpisodeConfig.sphere_margin
    n = res["sizes"]["pairs"]
    assert n == res["sizes"]["actions"] * 3  # every pair
    row = res["agreement"]["all"]
    assert row["pairs"] == n == len(res["pairs_detail"]["physics_stop"])
    assert row["both_stop"] + row["physics_only"] + row["fast_only"] + row["neither"] == n
    assert 0.0 <= row["agreement"] <= 1.0
    assert res["rollout"]["platform"] == "mujoco-c" and res["rollout"]["steps_per_s"] > 0
    assert res["problem"] == {"file": str(saved_run["npz"]), "loaded": False}
    # The paper's model and the other margins are scored on the same physics.
    # The other margins than the run's own (the default's, 5 mm) are variants.
    assert {"joint_offset_no_margin", "finger_touch_margin_0mm", "finger_touch_margin_2.5mm"} \
        <= set(res["agreement_variants"])
    assert "finger_touch_margin_5mm" not in res["agreement_variants"]
    assert all(0.0 <= v["all"]["agreement"] <= 1.0 for v in res["agreement_variants"].values())


def test_bad_margin_is_one_clear_error(tmp_path: pathlib.Path, capsys) -> None:
    code, err = _run(["--sphere-margin", "0.5", "--out", tmp_path / "x.json"], capsys)
    assert code == 2 and "--sphere-margin" in err
    assert not (tmp_path / "x.json").exists()


def test_saved_problem_is_the_one_validated(saved_run: dict, tmp_path: pathlib.Path,
                                           capsys) -> None:
    """--problem with the saved hypotheses reversed: the C engine's stop of (a, h) is the
    saving run's of (a, H - 1 - h); a saved problem of other sizes or another seed (which
    draws the pairs) is one clear error, before any work."""
    flipped, again = tmp_path / "flipped.npz", tmp_path / "b.json"
    with np.load(saved_run["npz"]) as data:
        arrays = dict(data)
    arrays["poses"] = arrays["poses"][::-1]
    with open(flipped, "wb") as fh:
        np.savez(fh, **arrays)
    code, err = _run([*SMALL, "--problem", flipped, "--out", again], capsys)
    assert code == 0, err[-2000:]
    a, b = saved_run["result"], json.loads(again.read_text())
    assert b["problem"] == {"file": str(flipped), "loaded": True}
    n_act, n_hyp = a["sizes"]["actions"], 3
    assert b["sizes"]["actions"] == n_act and len(a["pairs_detail"]["pairs"]) == n_act * n_hyp

    def table(res: dict) -> dict:
        det = res["pairs_detail"]
        return {tuple(p): (s, r) for p, s, r in zip(det["pairs"], det["physics_stop"],
                                                      det["reason"], strict=True)}

    ta, tb = table(a), table(b)
    assert {(i, h): tb[(i, n_hyp - 1 - h)] for i, h in ta} == ta
    code, err = _run([*SMALL[:2], "--hypotheses", "4", *SMALL[4:], "--problem", saved_run["npz"],
                      "--out", tmp_path / "c.json"], capsys)
    assert code == 2 and "4 asked" in err
    assert not (tmp_path / "c.json").exists()
    code, err = _run([*SMALL, "--seed", "1", "--problem", saved_run["npz"],
                      "--out", tmp_path / "d.json"], capsys)
    assert code == 2 and "--seed 1 asked" in err
    assert not (tmp_path / "d.json").exists()


def test_sdf_stops_reads_the_validation_and_its_problem(saved_run: dict, tmp_path: pathlib.Path,
                                                       capsys) -> None:
    """experiments/sdf_stops.py on the saved tiny validation: one stop per recorded pair in
    [0, T] per variant, agreement tables beside the recorded fast model's; a malformed variant
    is one clear error."""
    out = tmp_path / "sdf.json"
    code, err = _run([saved_run["folder"] / "v.json", "--problem", saved_run["npz"],
                      "--variant", "covering:1.25:2:0", "--variant", "inscribed:1.25:0:2",
                      "--cell", "0.004", "--out", out], capsys, script="sdf_stops")
    assert code == 0, err[-2000:]
    res = json.loads(out.read_text())
    n = len(saved_run["result"]["pairs_detail"]["pairs"])
    assert set(res["sdf_stop"]) == {"sdf_covering_1.25_arm2_+0mm", "sdf_inscribed_1.25_arm0_+2mm"}
    for stops in res["sdf_stop"].values():
        assert len(stops) == n and 0 <= min(stops) and max(stops) <= 8
    for tab in res["results"].values():
        assert 0.0 <= tab["all"]["agree_1"] <= 1.0 and tab["all"]["pairs"] == n
    assert res["spheres"]["sdf_covering_1.25_arm2_+0mm"] > res["spheres"][
        "sdf_inscribed_1.25_arm0_+2mm"]
    code, err = _run([saved_run["folder"] / "v.json", "--variant", "covering:1.25"], capsys,
                     script="sdf_stops")
    assert code == 2 and "cover:spacing:arm_links:margin_mm" in err


def test_cross_check_of_an_engine_with_itself_is_exact(tmp_path: pathlib.Path, capsys) -> None:
    """--c-workers: the engine's rollouts against the C engine's in spawned processes, pair for
    pair (here C against C, so every pair must be equal). The problem's sizes are the file's,
    so its compilation is shared."""
    out = tmp_path / "v.json"
    code, err = _run(["--engine", "c", "--c-workers", "2", "--pairs", "5", *SMALL[2:8],
                      "--gain-q-thres", "--no-gentle", "--out", out], capsys)
    assert code == 0, err[-2000:]
    res = json.loads(out.read_text())
    # --no-gentle: the fixed ExecConfig, which the spawned C workers run too
    assert res["config"] == dataclasses.asdict(execute.ExecConfig())
    cc, detail = res["c_engine_cross_check"], res["pairs_detail"]
    n = res["sizes"]["pairs"]
    assert cc["pairs"] == n == len(detail["c_stop"]) and cc["workers"] == 2
    assert detail["c_stop"] == detail["physics_stop"] and detail["c_reason"] == detail["reason"]
    assert cc["stop_equal"] == cc["reason_equal"] == cc["first_contact_equal"] == n
    assert cc["mismatches"] == [] and cc["physics_steps"] == res["rollout"]["physics_steps"]
    assert sum(p["pairs"] for p in cc["by_primitive"].values()) == n
    tp = res["throughput"]
    assert tp["physics_steps"] == res["rollout"]["physics_steps"] and tp["steps_per_s"] > 0


def test_physics_stops_under_the_loops_executor(saved_run: dict) -> None:
    """By default the validated physics is the loop's executor: the episode's object-aware
    wrench threshold, speed limit and lead-in (``nbpe.gentle``, as ``Pipeline.from_scene``
    sets them for the mug), below the fixed 3 N; ``--no-gentle`` runs the fixed
    ``ExecConfig`` (every validation before session 28; checked on the cross-check's run)."""
    from nbpe.pipeline import Pipeline
    from nbpe.scene import Scene

    loop = Pipeline.from_scene(Scene(), EpisodeConfig(n_points=80), seed=0).config.execute
    cfg = saved_run["result"]["config"]
    assert cfg["wrench_threshold"] == pytest.approx(loop.wrench_threshold)
    assert cfg["wrench_threshold"] < execute.ExecConfig.wrench_threshold
    assert cfg["max_speed"] == pytest.approx(loop.max_speed) and cfg["lead_in"] == loop.lead_in


def test_a_setting_names_the_scene_of_the_evaluation(tmp_path: pathlib.Path, capsys) -> None:
    """``--setting``: the scene of an ``experiments/evaluate.py`` setting (the own objects with
    their mass and scale, as evaluated), which ``kinematic_stops.py`` / ``sdf_stops.py``
    rebuild from the recorded sizes; naming it beside ``--object``, or an unknown one, is one
    clear error before any work."""
    vsm = _script("validate_stop_model")
    evaluate = _script("evaluate")
    tall = vsm.scene_for("mug", "tall_bottle")
    assert tall == evaluate.scene_of("tall_bottle") and tall.mass == pytest.approx(0.15)
    assert vsm.scene_for("bottle").object == "bottle" and vsm.scene_for("bottle").mass is None
    code, err = _run(["--setting", "tall_bottle", "--object", "bottle",
                      "--out", tmp_path / "x.json"], capsys)
    assert code == 2 and "give one" in err
    code, err = _run(["--setting", "no_such", "--out", tmp_path / "y.json"], capsys)
    assert code == 2 and "no_such" in err and "tall_bottle" in err
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "y.json").exists()
