"""The state folder: round trip, validation, and crash safety of an update."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from nbpe import episode, state
from nbpe import scene as scene_mod


def _make(tmp_path, h=4, g=10):
    cfg = episode.EpisodeConfig(n_hypotheses=h, n_points=20)
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(h, 7)).astype(np.float32)
    log_w = np.log(np.full(h, 1.0 / h, np.float32))
    return state.create(tmp_path / "s", scene_dict=scene_mod.scene_to_dict(
        scene_mod.default_scene()), config_dict=state.config_to_dict(cfg), seed=5,
        world_from_table=[0, 0, 0, 1, 0, 0, 0], poses=poses, log_w=log_w,
        log_odds=rng.normal(size=g).astype(np.float32), estimate={"note": "x"})


def test_config_round_trip():
    cfg = episode.EpisodeConfig(n_hypotheses=7, primitives=("poke", "grasp"), hand="rigid",
                                execute=dataclasses.replace(episode.EpisodeConfig().execute,
                                                            q_thres=5.0))
    back = state.config_from_dict(episode.EpisodeConfig, state.config_to_dict(cfg))
    assert back == cfg and hash(back) == hash(cfg)
    with pytest.raises(state.StateError, match="unknown keys"):
        state.config_from_dict(episode.EpisodeConfig, {"n_hypothesis": 3})


def test_create_load_round_trip(tmp_path):
    s = _make(tmp_path)
    back = state.load(s.folder)
    assert back.step == 0 and back.seed == 5 and back.pending_plan is None
    np.testing.assert_array_equal(back.poses, s.poses)
    np.testing.assert_array_equal(back.log_odds, s.log_odds)
    assert back.config() == episode.EpisodeConfig(n_hypotheses=4, n_points=20)
    assert back.scene() == scene_mod.default_scene()
    with pytest.raises(state.StateError, match="already holds a state"):
        _make(tmp_path)


def _edit(folder, fn):
    path = folder / state.STATE_FILE
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(version=99), "format version 99"),
    (lambda m: m["config"].update(n_hypotheses=5), "fingerprint"),
    (lambda m: m.update(seed=6), "fingerprint"),
    (lambda m: m.update(format="other"), "not an nbpe state"),
    (lambda m: m.pop("belief"), "lacks 'belief'"),
])
def test_load_refuses_a_tampered_record(tmp_path, edit, match):
    s = _make(tmp_path)
    _edit(s.folder, edit)
    with pytest.raises(state.StateError, match=match):
        state.load(s.folder)


def test_load_refuses_a_damaged_belief_file(tmp_path):
    s = _make(tmp_path)
    path = s.folder / s.meta["belief"]["file"]
    data = bytearray(path.read_bytes())
    data[-30] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(state.StateError, match="SHA-256"):
        state.load(s.folder)
    with pytest.raises(state.StateError, match="no state.json"):
        state.load(tmp_path / "missing")


def test_plan_then_update_advances_and_clears_the_plan(tmp_path):
    s = _make(tmp_path)
    with pytest.raises(state.StateError, match="no plan is pending"):
        state.load_plan(s)
    s = state.save_plan(s, {"plan_id": "abc", "primitive": "poke"},
                        {"q_arm": np.zeros((3, 7), np.float32)})
    doc, arrays = state.load_plan(state.load(s.folder))
    assert doc["plan_id"] == "abc" and arrays["q_arm"].shape == (3, 7)
    s2 = state.save_update(s, poses=s.poses + 1, log_w=s.log_w, log_odds=s.log_odds,
                           record={"step": 0})
    assert s2.step == 1 and s2.pending_plan is None and s2.meta["history"] == [{"step": 0}]
    np.testing.assert_array_equal(s2.poses, s.poses + 1)


def test_interrupted_update_leaves_the_previous_state(tmp_path):
    s = state.save_plan(_make(tmp_path), {"plan_id": "abc"}, {"x": np.zeros(2)})
    before = (s.folder / state.STATE_FILE).read_bytes()

    def crash():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        state.save_update(s, poses=s.poses + 1, log_w=s.log_w, log_odds=s.log_odds,
                          record={}, _before_commit=crash)
    assert (s.folder / state.STATE_FILE).read_bytes() == before
    back = state.load(s.folder)
    assert back.step == 0 and back.pending_plan["id"] == "abc"
    np.testing.assert_array_equal(back.poses, s.poses)
    # The retry commits.
    assert state.save_update(back, poses=s.poses + 1, log_w=s.log_w, log_odds=s.log_odds,
                             record={}).step == 1


def test_killed_update_leaves_the_previous_state(tmp_path):
    """SIGKILL of the writing process after the new belief file, before the commit."""
    import os
    import signal
    import subprocess
    import sys

    s = state.save_plan(_make(tmp_path), {"plan_id": "abc"}, {"x": np.zeros(2)})
    before = (s.folder / state.STATE_FILE).read_bytes()
    code = (
        "import os, signal, sys\n"
        "from nbpe import state\n"
        "s = state.load(sys.argv[1])\n"
        "state.save_update(s, poses=s.poses + 1, log_w=s.log_w, log_odds=s.log_odds,\n"
        "                  record={}, _before_commit=lambda: os.kill(os.getpid(),\n"
        "                                                           signal.SIGKILL))\n")
    proc = subprocess.run([sys.executable, "-c", code, str(s.folder)], cwd=os.getcwd(),
                          capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert (s.folder / "belief-0001.npz").exists()  # written, never committed
    assert (s.folder / state.STATE_FILE).read_bytes() == before
    back = state.load(s.folder)
    assert back.step == 0 and back.pending_plan["id"] == "abc"
    np.testing.assert_array_equal(back.poses, s.poses)
