"""paper.runner.side_by_side: a failing, killed or terminated run leaves no worker behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from paper.runner import WorkerError, side_by_side

REPO = Path(__file__).resolve().parents[1]
QUIET = SimpleNamespace(log=lambda msg: None)


def _fail_soon(delay: float, after: str | None = None) -> None:
    """Fail ``delay`` s after the job writing ``after``.pid has started (so that, on a loaded
    machine, the other worker is surely running when this one fails)."""
    end = time.monotonic() + 60.0
    while after is not None and not Path(after + ".pid").exists() and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(delay)
    raise ValueError("boom in the worker")


def _sleep_then_write(seconds: float, path: str) -> str:
    Path(path + ".pid").write_text(str(os.getpid()))
    time.sleep(seconds)
    Path(path).write_text("finished")
    return "slept"


def _killed() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _gone(pid: int, within: float = 10.0) -> bool:
    """Whether process ``pid`` has exited (or is a zombie) within ``within`` seconds."""
    end = time.monotonic() + within
    while time.monotonic() < end:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return True
        if state == "Z":
            return True
        time.sleep(0.1)
    return False


@pytest.fixture
def forked(monkeypatch):
    monkeypatch.setattr("paper.runner.WORKER_START_METHOD", "fork")


def test_side_by_side_returns_the_results_in_job_order(forked, tmp_path):
    jobs = [(0.3, str(tmp_path / "a")), (0.0, str(tmp_path / "b"))]
    results, per = side_by_side(QUIET, "jobs", _sleep_then_write, jobs, [set(), set()])
    assert results == ["slept", "slept"] and per >= 1


def test_the_first_failure_stops_the_other_jobs_at_once(forked, tmp_path):
    """A job that fails 0.2 s after a job of 120 s has started: its exception comes back long
    before that job's end (with the worker's traceback as its cause) and the long job's process
    is gone, without finishing (it used to run on to its end, and the error waited for it)."""
    slow = str(tmp_path / "slow")
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="boom in the worker") as e:
        side_by_side(QUIET, "jobs", _delegate, [(0.2, slow), (120.0, slow)], [set(), set()])
    assert time.monotonic() - t0 < 60
    assert isinstance(e.value.__cause__, WorkerError)
    assert "_fail_soon" in str(e.value.__cause__)  # the worker's traceback
    assert _gone(int(Path(slow + ".pid").read_text()))
    assert not Path(slow).exists()


def _delegate(*args):
    """One picklable job function for mixed jobs: (delay, path) fails once the job of ``path``
    has started, (seconds, path) sleeps."""
    return _fail_soon(*args) if args[0] < 1 else _sleep_then_write(*args)


def _sigterm_default() -> bool:
    return signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def _ignore_sigterm_then_sleep(seconds: float, path: str) -> str:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a job that terminate() cannot end
    return _sleep_then_write(seconds, path)


def _mixed(*args):
    return _fail_soon(*args) if args[0] < 1 else _ignore_sigterm_then_sleep(*args)


def test_a_forked_worker_dies_on_terminate_not_by_the_parents_handler(forked):
    """A forked worker inherits side_by_side's own SIGTERM handler (raise SystemExit); run there,
    terminate() made the worker post a result into a queue nobody read any more, and its exit
    and the parent's join could deadlock (the test suite hung in the test above)."""
    results, _ = side_by_side(QUIET, "jobs", _sigterm_default, [(), ()], [set(), set()])
    assert results == [True, True]


def test_a_worker_stuck_after_terminate_is_killed_not_waited_for(forked, tmp_path, monkeypatch):
    monkeypatch.setattr("paper.runner.JOIN_TIMEOUT_S", 1.0)
    stuck = str(tmp_path / "stuck")
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="boom in the worker"):
        side_by_side(QUIET, "jobs", _mixed, [(0.2, stuck), (120.0, stuck)], [set(), set()])
    assert time.monotonic() - t0 < 60
    assert _gone(int(Path(stuck + ".pid").read_text()))


def test_a_killed_worker_is_an_error_naming_the_job(forked):
    with pytest.raises(WorkerError, match=r"seeds job 0 \(seeds-0\) died without a result"):
        side_by_side(QUIET, "seeds", _killed, [()], [set()])


def test_sigterm_to_the_parent_terminates_its_workers(tmp_path):
    """``kill PID`` of a Table 2 / 3 run (SIGTERM, not the terminal's Ctrl-C, which reaches the
    whole process group) used to leave the seed processes training on, orphaned, for up to the
    whole budget; now the parent ends them before it exits."""
    slow = str(tmp_path / "slow")
    script = (
        "import sys; from types import SimpleNamespace; from paper.runner import side_by_side; "
        "from tests.test_runner import _sleep_then_write; "
        f"side_by_side(SimpleNamespace(log=print), 'jobs', _sleep_then_write, [(120.0, {slow!r})]"
        ", [set()])"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env)
    try:
        pid_file = Path(slow + ".pid")
        end = time.monotonic() + 120
        while not pid_file.exists() and time.monotonic() < end and parent.poll() is None:
            time.sleep(0.1)
        assert pid_file.exists(), "the worker never started"
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=30) == 128 + signal.SIGTERM
        assert _gone(int(pid_file.read_text()))
    finally:
        parent.kill()
