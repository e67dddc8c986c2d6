"""experiments/validate_stop_model.py end to end on the C engine, at a tiny size."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from nbpe.episode import EpisodeConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "validate_stop_model.py"


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


SMALL = ["--pairs", "1000", "--hypotheses", "3", "--candidates", "8", "--waypoints", "8",
         "--gain-q-thres", "8"]  # --pairs above A * H: every pair once


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One C-engine validation at a tiny size that also saves its problem (shared)."""
    folder = tmp_path_factory.mktemp("validate")
    out, npz = folder / "v.json", folder / "p.npz"
    done = _run([*SMALL, "--save-problem", str(npz), "--out", str(out)])
    assert done.returncode == 0, done.stderr[-2000:]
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


def test_bad_margin_is_one_clear_error(tmp_path: pathlib.Path) -> None:
    done = _run(["--sphere-margin", "0.5", "--out", str(tmp_path / "x.json")])
    assert done.returncode == 2 and "--sphere-margin" in done.stderr
    assert not (tmp_path / "x.json").exists()


def test_saved_problem_is_the_one_validated(saved_run: dict, tmp_path: pathlib.Path) -> None:
    """--problem with the saved hypotheses reversed: the C engine's stop of (a, h) is the
    saving run's of (a, H - 1 - h); a saved problem of other sizes or another seed (which
    draws the pairs) is one clear error, before any work."""
    flipped, again = tmp_path / "flipped.npz", tmp_path / "b.json"
    with np.load(saved_run["npz"]) as data:
        arrays = dict(data)
    arrays["poses"] = arrays["poses"][::-1]
    with open(flipped, "wb") as fh:
        np.savez(fh, **arrays)
    done = _run([*SMALL, "--problem", str(flipped), "--out", str(again)])
    assert done.returncode == 0, done.stderr[-2000:]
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
    bad = _run([*SMALL[:2], "--hypotheses", "4", *SMALL[4:], "--problem", str(saved_run["npz"]),
                "--out", str(tmp_path / "c.json")])
    assert bad.returncode == 2 and "4 asked" in bad.stderr
    assert not (tmp_path / "c.json").exists()
    bad = _run([*SMALL, "--seed", "1", "--problem", str(saved_run["npz"]),
                "--out", str(tmp_path / "d.json")])
    assert bad.returncode == 2 and "--seed 1 asked" in bad.stderr
    assert not (tmp_path / "d.json").exists()


def test_sdf_stops_reads_the_validation_and_its_problem(saved_run: dict,
                                                       tmp_path: pathlib.Path) -> None:
    """experiments/sdf_stops.py on the saved tiny validation: one stop per recorded pair in
    [0, T] per variant, agreement tables beside the recorded fast model's; a malformed variant
    is one clear error."""
    script = ROOT / "experiments" / "sdf_stops.py"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = tmp_path / "sdf.json"
    done = subprocess.run([sys.executable, str(script), str(saved_run["folder"] / "v.json"),
                           "--problem", str(saved_run["npz"]), "--variant", "covering:1.25:2:0",
                           "--variant", "inscribed:1.25:0:2", "--cell", "0.004", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads(out.read_text())
    n = len(saved_run["result"]["pairs_detail"]["pairs"])
    assert set(res["sdf_stop"]) == {"sdf_covering_1.25_arm2_+0mm", "sdf_inscribed_1.25_arm0_+2mm"}
    for stops in res["sdf_stop"].values():
        assert len(stops) == n and 0 <= min(stops) and max(stops) <= 8
    for tab in res["results"].values():
        assert 0.0 <= tab["all"]["agree_1"] <= 1.0 and tab["all"]["pairs"] == n
    assert res["spheres"]["sdf_covering_1.25_arm2_+0mm"] > res["spheres"][
        "sdf_inscribed_1.25_arm0_+2mm"]
    bad = subprocess.run([sys.executable, str(script), str(saved_run["folder"] / "v.json"),
                          "--variant", "covering:1.25"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    assert bad.returncode == 2 and "cover:spacing:arm_links:margin_mm" in bad.stderr
