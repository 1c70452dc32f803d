"""Waiting on what a child process does, with a bounded timeout (a state, not a fixed sleep)."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable


def wait_for(condition: Callable[[], bool], timeout: float, process: subprocess.Popen | None = None,
             what: str = "the condition") -> None:
    """Return once `condition()` holds; fail after `timeout` seconds, or as soon as `process` exits before it does."""
    deadline = time.monotonic() + timeout
    while not condition():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"the process exited ({process.returncode}) before {what}: {process.communicate()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout} s")
        time.sleep(0.1)
