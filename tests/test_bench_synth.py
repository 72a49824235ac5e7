"""benchmarks/bench_synth.py's per-stage profile: the stage timer and the stages it wraps.

The script runs as a script, so ``benchmarks/`` goes on ``sys.path``. The profile wraps each
stage's function where the pipeline looks it up; a stage renamed or moved in weathergen must
fail here, not silently drop out of the profile (or crash the benchmark at its end).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
bench_synth = pytest.importorskip("bench_synth")


def test_every_stage_is_a_function_where_the_pipeline_looks_it_up():
    for mod_name, attr, stage in bench_synth.STAGES:
        mod_path, _, cls = mod_name.rpartition(".")
        if cls[:1].isupper():
            owner = getattr(importlib.import_module(mod_path), cls)
        else:
            owner = importlib.import_module(mod_name)
        assert callable(owner.__dict__.get(attr)), f"{mod_name}.{attr} ({stage})"
        assert stage in bench_synth.ORDER


def test_stage_timer_takes_an_inner_stage_out_of_the_outer_one(monkeypatch):
    """A clock the test advances (no timing): the outer stage runs 1 s of its own around an
    inner one of 2 s (and 0.5 s / 1 s of CPU)."""
    clock = {"wall": 0.0, "cpu": 0.0}
    fake = SimpleNamespace(perf_counter=lambda: clock["wall"], thread_time=lambda: clock["cpu"])
    monkeypatch.setattr(bench_synth, "time", fake)
    timer = bench_synth.StageTimer()

    def spend(wall, cpu):
        clock["wall"] += wall
        clock["cpu"] += cpu

    wrapped_inner = timer.wrap(lambda: spend(2.0, 1.0), "inner")

    def outer():
        spend(1.0, 0.5)
        wrapped_inner()

    timer.wrap(outer, "outer")()
    assert timer.calls == {"inner": 1, "outer": 1}
    assert timer.seconds == {"inner": 2.0, "outer": 1.0}
    assert timer.cpu == {"inner": 1.0, "outer": 0.5}


def test_stage_timer_restores_the_functions_it_wrapped():
    from weathergen.effects import compose

    before = compose.splat_streaks
    with bench_synth.StageTimer().installed():
        assert compose.splat_streaks is not before
    assert compose.splat_streaks is before


def test_mean_profile_averages_every_stage():
    runs = [
        {
            "frames": 2,
            "cpu": {"ms_per_frame": 10.0, "stages": {"a": 4.0}},
            "wall": {"ms_per_frame": 20.0, "stages": {"a": 8.0}},
        },
        {
            "frames": 2,
            "cpu": {"ms_per_frame": 30.0, "stages": {"a": 6.0, "b": 2.0}},
            "wall": {"ms_per_frame": 40.0, "stages": {"b": 4.0}},
        },
    ]
    m = bench_synth.mean_profile(runs)
    assert m["cpu"] == {"ms_per_frame": 20.0, "stages": {"a": 5.0, "b": 1.0}}
    assert m["wall"]["stages"] == {"a": 4.0, "b": 2.0} and m["rounds"] == 2
