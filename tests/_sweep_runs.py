"""Kill-and-resume runs of the experiment scripts (their resume tests share this).

:func:`run_until_first_trial` kills a real process after its first trial (its own test is in
``tests/test_experiments.py``). The scripts' resume tests start from the log such a kill
leaves, made in this process (:func:`first_trial_only`: a run of the sweep's first trial
alone, whose log holds that trial's one line, as a kill during the second trial leaves it;
``nbpe.trials`` appends a trial's line whole or not at all, which ``tests/test_trials.py``
checks), and test each script's own resume path from it, without a second interpreter's
start-up and compile, nor a run of the second trial that the resume then repeats.

The tests wait on events (a trial line in the log, the process's exit), never on a fixed time;
the limits only catch a hang, so they are generous: a cold compile cache on a loaded 2-core
machine takes many minutes for the first trial. ``NBPE_TEST_WAIT_S`` overrides them. Hitting a
limit fails the test with a message that says it was the limit.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence

import pytest

WAIT_S = float(os.environ.get("NBPE_TEST_WAIT_S", "1800"))
"""Default limit (s) of each wait: for the first trial, and for a rerun to finish."""

_POLL_S = 0.05  # the kill follows the first trial line within this: the next trial is mid-run


def log_lines(path: pathlib.Path) -> list[str]:
    """The complete JSON lines of a trial log (none if it does not exist yet)."""
    if not path.exists():
        return []
    text = path.read_text()
    return text.splitlines() if text.endswith("\n") else text.splitlines()[:-1]


def run_until_first_trial(cmd: Sequence[str], log: pathlib.Path, *, cwd: os.PathLike,
                          env: Mapping[str, str], timeout: float | None = None
                          ) -> tuple[list[str], str]:
    """Start ``cmd``, kill it (SIGKILL) as soon as ``log`` holds a finished trial, so the next
    trial is killed mid-run; returns ``(the log's lines then, the process's output)``.

    If the process exits first, returns what the log holds then (the caller's assertion shows
    the output). If no trial is logged within ``timeout`` s (default :data:`WAIT_S`) while the
    process still runs, the test fails saying the limit was reached.
    """
    limit = WAIT_S if timeout is None else timeout
    with tempfile.TemporaryFile() as output:  # a pipe could fill and stall the child
        proc = subprocess.Popen(list(cmd), cwd=cwd, env=dict(env), stdout=output,
                                stderr=subprocess.STDOUT)
        start = time.monotonic()
        try:
            while not log_lines(log) and proc.poll() is None \
                    and time.monotonic() - start < limit:
                time.sleep(_POLL_S)
            first = log_lines(log)
            running = proc.poll() is None
        finally:
            proc.kill()
            proc.wait()
        output.seek(0)
        stdout = output.read().decode(errors="replace")
    if not first and running:
        pytest.fail(f"no trial line in {log} within the {limit:.0f} s limit (the process was "
                    "still running: a loaded machine or a cold compile cache; raise "
                    f"NBPE_TEST_WAIT_S); output:\n{stdout[-3000:]}")
    return first, stdout


def run_to_end(cmd: Sequence[str], *, cwd: os.PathLike, env: Mapping[str, str],
               timeout: float | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` to its end (text output captured); fails the test, saying it was the limit,
    if it takes longer than ``timeout`` s (default :data:`WAIT_S`)."""
    limit = WAIT_S if timeout is None else timeout
    try:
        return subprocess.run(list(cmd), cwd=cwd, env=dict(env), capture_output=True,
                              text=True, timeout=limit)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode(errors="replace") if isinstance(exc.stdout, bytes) else ""
        pytest.fail(f"{' '.join(map(str, cmd[:3]))} ... did not finish within the {limit:.0f} s "
                    f"limit (a loaded machine or a cold compile cache; raise "
                    f"NBPE_TEST_WAIT_S); output:\n{out[-3000:]}")


def first_trial_only(main, argv: Sequence[str], log: pathlib.Path,
                     only_first: Sequence[str]) -> list[str]:
    """Run ``main(argv + only_first)`` in this process to its end, ``only_first`` the script's
    flags that keep the sweep's first trial alone (its condition, e.g. ``--hands soft``): the
    log a process killed during its second trial leaves (the trial's one line: the scripts'
    setting stamp and trial ids name neither the other conditions nor the sweep's length).
    Returns that line (in a list); fails the test unless the run logged exactly one trial."""
    assert main([*argv, *only_first]) == 0
    lines = log_lines(log)
    if len(lines) != 1:
        pytest.fail(f"{log} holds {len(lines)} trial(s) after a run of the first trial alone "
                    f"({' '.join(only_first)}); the resume test needs exactly one")
    return lines
