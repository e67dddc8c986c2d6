"""The README's library example runs as written and reproduces the planner's scores."""

import pathlib
import re

import numpy as np
from _tiny import SMALL_GROUP, SMALL_SIZES

# The example's sizes are test_episode's: one compilation for both (tests/_tiny.py).
XDIST_GROUP = SMALL_GROUP
README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _block(after: str) -> str:
    text = README.read_text()
    start = text.index(after)
    m = re.search(r"```python\n(.*?)```", text[start:], flags=re.S)
    assert m, f"no python block after {after!r}"
    return m.group(1)


def test_scoring_example_reproduces_the_planner():
    env: dict = {}
    code = _block("Scoring candidates, the core of the method")
    sizes = ",".join(f"{k}={v}" for k, v in SMALL_SIZES.items())
    assert sizes in "".join(code.split()), \
        "the example's sizes are no longer tests/_tiny.py's SMALL_SIZES"
    exec(compile(code, "README", "exec"), env)
    pipe, state, cands, result = env["pipe"], env["state"], env["candidates"], env["result"]
    planner = pipe.score(state.belief, state.log_odds, cands)
    np.testing.assert_array_equal(np.asarray(result.gain), np.asarray(planner.gain))
    np.testing.assert_array_equal(np.asarray(result.stop_time), np.asarray(planner.stop_time))
    assert env["best"] == int(planner.best)
