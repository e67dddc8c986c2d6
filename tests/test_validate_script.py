"""experiments/validate_stop_model.py end to end on the C engine, at a tiny size."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

from nbpe.episode import EpisodeConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "validate_stop_model.py"


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def test_c_engine_validation_writes_agreement_and_variants(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "v.json"
    done = _run(["--pairs", "6", "--hypotheses", "3", "--candidates", "12", "--waypoints", "8",
                 "--gain-q-thres", "8", "--out", str(out)])
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["engine"] == "c" and res["sphere_margin"] == EpisodeConfig.sphere_margin
    n = res["sizes"]["pairs"]
    row = res["agreement"]["all"]
    assert row["pairs"] == n == len(res["pairs_detail"]["physics_stop"])
    assert row["both_stop"] + row["physics_only"] + row["fast_only"] + row["neither"] == n
    assert 0.0 <= row["agreement"] <= 1.0
    assert res["rollout"]["platform"] == "mujoco-c" and res["rollout"]["steps_per_s"] > 0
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
