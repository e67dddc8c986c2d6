"""experiments/validate_stop_model.py --c-workers: the engine's rollouts against the C engine's
in spawned processes, pair for pair (here C against C, so every pair must be equal)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "validate_stop_model.py"


def test_cross_check_of_an_engine_with_itself_is_exact(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "v.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, str(SCRIPT), "--engine", "c", "--c-workers", "2",
                           "--pairs", "5", "--hypotheses", "3", "--candidates", "12",
                           "--waypoints", "8", "--gain-q-thres", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads(out.read_text())
    cc, detail = res["c_engine_cross_check"], res["pairs_detail"]
    n = res["sizes"]["pairs"]
    assert cc["pairs"] == n == len(detail["c_stop"]) and cc["workers"] == 2
    assert detail["c_stop"] == detail["physics_stop"] and detail["c_reason"] == detail["reason"]
    assert cc["stop_equal"] == cc["reason_equal"] == cc["first_contact_equal"] == n
    assert cc["mismatches"] == [] and cc["physics_steps"] == res["rollout"]["physics_steps"]
    assert sum(p["pairs"] for p in cc["by_primitive"].values()) == n
    tp = res["throughput"]
    assert tp["physics_steps"] == res["rollout"]["physics_steps"] and tp["steps_per_s"] > 0
