"""SIGTERM (a batch scheduler, ``kill``, ``timeout``, ``docker stop``) stops the long commands as
Ctrl-C does: clean-up runs, finished files stay, the exit status is 128 + the signal."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runkit.interrupt import Interrupted, signal_of, sigterm_interrupts

REPO = Path(__file__).resolve().parents[1]


def test_sigterm_raises_interrupted_while_installed_only():
    caught: list[int] = []

    def outer(signum, frame):  # stands for the default action, which would end pytest
        caught.append(signum)

    before = signal.signal(signal.SIGTERM, outer)
    try:
        with pytest.raises(Interrupted) as info, sigterm_interrupts():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)  # the handler runs at the next bytecode; never reached
        assert signal_of(info.value) == signal.SIGTERM and str(info.value) == "SIGTERM"
        assert signal.getsignal(signal.SIGTERM) is outer and not caught  # restored, not reached
    finally:
        signal.signal(signal.SIGTERM, before)
    assert signal_of(KeyboardInterrupt()) == signal.SIGINT


@pytest.mark.slow
def test_synth_with_a_worker_pool_stops_cleanly_on_sigterm_and_resumes(tmp_path):
    out = tmp_path / "shards"
    args = [sys.executable, "-m", "weathergen.cli", "synth", "--dataset", "demo", "--out", str(out)]
    args += ["--demo-frames", "120", "--size", "512x256", "--shard-size", "4", "--workers", "2"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [*args, "--quiet"], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    deadline = time.monotonic() + 120
    while not list(out.glob("*.h5")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    text = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == 128 + signal.SIGTERM, text
    # the pool was closed, not left writing into a dead pipe (one traceback per worker)
    assert "Traceback" not in text and "leaked" not in text, text
    assert "run the same command again to resume" in text, text
    kept = sorted(p.name for p in out.glob("*.h5"))  # finished shards stay
    assert kept
    res = subprocess.run([*args, "--quiet"], env=env, cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr  # the folder lock was released
    assert " 0 frames resumed" not in res.stdout, res.stdout
    assert set(kept) <= {p.name for p in out.glob("*.h5")}


def test_every_command_of_a_cli_group_runs_its_clean_up_on_sigterm_and_exits_143():
    """``enhance apply`` writing a video, ``eval``, ``merge``...: the command's ``finally`` (its
    temporary file removed) runs as for Ctrl-C, where SIGTERM's default would skip it."""
    import click
    from click.testing import CliRunner

    from runkit.clitypes import CLIGroup

    cleaned: list[bool] = []

    @click.group(cls=CLIGroup)
    def cli():
        pass

    @cli.command()
    def work():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(2)  # the handler runs at the next bytecode; never reached
        finally:
            cleaned.append(True)

    def outer(signum, frame):  # stands for the default action, which would end pytest
        pass

    before = signal.signal(signal.SIGTERM, outer)
    try:
        res = CliRunner().invoke(cli, ["work"])
        assert signal.getsignal(signal.SIGTERM) is outer
    finally:
        signal.signal(signal.SIGTERM, before)
    assert res.exit_code == 128 + signal.SIGTERM, res.output
    assert cleaned == [True] and "interrupted (SIGTERM)" in res.output
