"""enhance.threads: the CLI default uses the idle cores, an explicit count wins."""

from __future__ import annotations

import torch

from enhance import threads


def test_auto_threads_counts_idle_cores(monkeypatch):
    monkeypatch.setattr(threads, "usable_cpus", lambda: 8)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (2.6, 0.0, 0.0))
    assert threads.auto_threads() == 5  # 8 cores, ~3 busy
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (11.0, 0.0, 0.0))
    assert threads.auto_threads() == 1  # overloaded: never 0


def test_set_threads_explicit_wins_and_restores():
    before = torch.get_num_threads()
    try:
        assert threads.set_threads(3) == 3 and torch.get_num_threads() == 3
        n = threads.set_threads(None)
        assert 1 <= n <= threads.usable_cpus() and torch.get_num_threads() == n
    finally:
        torch.set_num_threads(before)
