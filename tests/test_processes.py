"""No process outlives the `lift3d` command that started it: the temporary Prefect server of a command that runs flows
(flows/cli/server.py) ends with the command, whichever way the command ends. tests/test_benchmark.py and
tests/test_lift_flow.py check the same of `lift3d evaluate` killed with SIGKILL and of `lift3d lift` stopped by SIGTERM
and SIGINT."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.processes import assert_none_left, processes_of

REPO = Path(__file__).resolve().parent.parent

DRIVER = textwrap.dedent("""
    import os, signal, sys, time
    from flows.cli.server import temporary_server

    signal.signal(signal.SIGINT, signal.default_int_handler)   # a background job's parent leaves SIGINT ignored

    with temporary_server() as server:
        print(server.ready(), flush=True)
        sys.stdin.readline()                  # the test has seen the server: end now
        ending = sys.argv[1]
        if ending == "failed":
            raise RuntimeError("the command failed")
        if ending == "SIGTERM":               # the default action: killed, neither finally nor atexit runs
            os.kill(os.getpid(), signal.SIGTERM)
        if ending == "SIGINT":                # KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGINT)
        if ending in ("SIGINT", "SIGKILL", "SIGTERM"):
            time.sleep(600)
""")
ENDINGS = {"finished": 0, "failed": 1, "SIGTERM": -signal.SIGTERM, "SIGINT": -signal.SIGINT, "SIGKILL": -signal.SIGKILL}


@pytest.mark.slow
def test_the_temporary_server_ends_with_its_command_however_it_ends(own_server_env):
    """Five commands at once, each with its own server, each ending another way: returning, raising, killed by
    SIGTERM's default action, interrupted by SIGINT, killed by SIGKILL."""
    runs = {}
    for ending in ENDINGS:
        env, home = own_server_env()
        proc = subprocess.Popen([sys.executable, "-c", DRIVER, ending], cwd=REPO, env=env, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        runs[ending] = proc, home
    for ending, (proc, home) in runs.items():
        url = proc.stdout.readline().strip()           # the server answered: it is running
        assert url.startswith("http://127.0.0.1:") and url.endswith("/api"), (ending, proc.stderr.read()[-2000:])
        assert len(processes_of(home)) == 2, ending     # the command and its server
        proc.stdin.write("end\n")
        proc.stdin.flush()
        if ending == "SIGKILL":
            proc.kill()
        assert proc.wait(timeout=60) == ENDINGS[ending], (ending, proc.stderr.read()[-2000:])
    for ending, (proc, home) in runs.items():
        assert_none_left(home)

