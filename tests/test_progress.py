"""Progress lines and stopping on request (tasks/progress.py) in this process: what a line says, that a signal asks
for a stop without raising where it lands, that the next progress call raises, and that a stopped flow body gives a
Cancelled state while one that finished keeps its result."""

from __future__ import annotations

import json
import signal
import time

import pytest

from tasks import progress
from tasks.progress import ProgressBar, StopRequested, check_stop, run_stoppable, stop_on_signals, stop_signal


def test_lines_name_the_count_rate_time_left_and_the_loss(capsys):
    bar = ProgressBar("training")
    for step in (1, 5, 10):
        bar(step, 10, {"loss": 0.25})
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3 and lines[0].startswith("training: 1/10 it, ")
    assert "it/s" in lines[1] and "left 0:0" in lines[1] and "loss 0.2500" in lines[1]
    assert lines[2].endswith("done, loss 0.2500")


def test_a_resumed_stage_counts_only_its_own_work_in_the_rate(capsys, monkeypatch):
    clock = iter([0.0, 1.0, 2.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    bar = ProgressBar("training")           # created at t = 0
    bar(101, 200)                           # t = 1: resumed at 100, one step done
    bar(121, 200)                           # t = 2: 21 steps in 2 s
    lines = capsys.readouterr().err.splitlines()
    assert "1.00 it/s" in lines[0] and "10.50 it/s" in lines[1]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_the_first_signal_asks_for_a_stop_and_the_next_progress_call_raises(signum, capfd):
    """The handler writes its line with os.write (file descriptor 2), taking no lock the interrupted thread may hold;
    the command then exits with 128 + the signal's number and says it stopped (flows/cli/common.py). A whole lift
    stopped by SIGTERM is tests/test_lift_flow.py's."""
    from flows.cli.common import stopped

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    with stop_on_signals():
        bar = ProgressBar("depth", unit="view")
        bar(1, 3)
        signal.raise_signal(signum)         # handled: nothing raised here
        assert stop_signal() == signum
        with pytest.raises(StopRequested, match="run the same command again to resume"):
            bar(2, 3)
    assert f"{signal.Signals(signum).name} received" in capfd.readouterr().err
    assert stopped("lift", "stopped on request", as_json=True) == 128 + signum
    out, err = capfd.readouterr()
    assert json.loads(out.strip().splitlines()[-1]) == {"status": "stopped", "error": "stopped on request"}
    assert "lift3d lift: stopped on request" in err
    assert {s: signal.getsignal(s) for s in before} == before          # the handlers that were there, back
    with stop_on_signals():                 # a new run in the same process starts without the old request
        check_stop()
        assert stop_signal() is None


def test_a_second_sigint_goes_to_the_handler_that_was_there():
    before = signal.signal(signal.SIGINT, signal.default_int_handler)     # Python's own, whatever ran earlier
    try:
        with stop_on_signals():
            signal.raise_signal(signal.SIGINT)
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


def test_a_stopped_body_gives_a_cancelled_state_and_a_finished_one_its_result():
    def stopped_body(steps):
        bar = ProgressBar("video", unit="frame")
        for k in range(1, steps + 1):
            if k == 2:
                signal.raise_signal(signal.SIGTERM)
            bar(k, steps)
        return "finished"

    state = run_stoppable(stopped_body, 5)
    assert state.is_cancelled() and "stopped by SIGTERM" in state.message and "resume" in state.message
    assert run_stoppable(lambda: "finished") == "finished"

    def failing_body():
        raise ValueError("a real failure")

    with pytest.raises(ValueError, match="a real failure"):
        run_stoppable(failing_body)


def test_a_stop_belongs_to_its_run_and_reaches_its_children_and_a_stop_file(tmp_path):
    import threading

    seen = {}

    def other_run():
        with stop_on_signals():               # another run in this process: a thread without the first run's context
            try:
                check_stop()
                seen["other"] = "running"
            except StopRequested:
                seen["other"] = "stopped"

    with stop_on_signals() as run:
        with stop_on_signals():               # a nested flow (a scene's lift): stopped with its parent
            run.request()
            with pytest.raises(StopRequested):
                check_stop()
        thread = threading.Thread(target=other_run)
        thread.start()
        thread.join()
    assert seen["other"] == "running"
    check_stop()                              # outside any run: nothing to stop

    stop = tmp_path / "stops" / "run.stop"    # how a benchmark reaches its scenes in other processes
    with stop_on_signals(str(stop)):
        check_stop()
        stop.parent.mkdir()
        stop.touch()
        time.sleep(0.6)                       # FILE_CHECK_SECONDS
        with pytest.raises(StopRequested):
            check_stop()
