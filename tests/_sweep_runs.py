"""Kill-and-resume runs of the experiment scripts (their resume tests share this)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import time
from collections.abc import Mapping, Sequence


def log_lines(path: pathlib.Path) -> list[str]:
    """The JSON lines of a trial log (none if it does not exist yet)."""
    return path.read_text().splitlines() if path.exists() else []


def run_until_first_trial(cmd: Sequence[str], log: pathlib.Path, *, cwd: os.PathLike,
                          env: Mapping[str, str], timeout: float = 300.0
                          ) -> tuple[list[str], str]:
    """Start ``cmd``, kill it as soon as ``log`` holds a finished trial (or after
    ``timeout`` s, or when it exits); returns ``(the log's lines then, its output)``."""
    proc = subprocess.Popen(list(cmd), cwd=cwd, env=dict(env), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout
        while not log_lines(log) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        first = log_lines(log)
    finally:
        proc.kill()
        stdout = proc.communicate()[0].decode(errors="replace")
    return first, stdout
