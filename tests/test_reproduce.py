"""The paper's reproduction (``paper``): Table 2's report (per-seed rows, standings against the
input and the baselines, whether the ranking is stable across seeds: pure formatting on a
hand-made result document), the scales, the runner's cached jobs and budget, the one table
writer, and the ``reproduce`` click group (table4 end to end: no training)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from enhance.engine import lr_at
from enhance.train import TrainConfig
from paper.cli import reproduce
from paper.data import datasets
from paper.runner import Budget, Context, cached, stamp
from paper.scales import get_scale
from paper.table2 import MODELS, csv_rows, format_table2, ranking, standings
from paper.tables import Table, write_table


def _doc(scores: dict[int, dict[str, tuple[float, float]]]) -> dict:
    res = [
        {
            "seed": seed,
            "dataset": "demo",
            "model": m,
            "psnr": p,
            "ssim": s,
            "identity_psnr": 15.0,
            "identity_ssim": 0.80,
            "eval_images": 4,
            "train_steps": 10,
            "train_seconds": 1.0,
            "first_loss": 0.2,
            "final_loss": 0.1,
            "loss": "charbonnier",
            "eval_seconds": 1.0,
        }
        for seed, row in scores.items()
        for m, (p, s) in row.items()
    ]
    return {
        "scale": "cpu",
        "size": [256, 128],
        "train": {"lr": 5e-4},
        "seeds": sorted(scores),
        "budget_s": 600,
        "eval_limit": None,
        "eval_amp": "bf16",
        "datasets": [
            {"key": "demo", "label": "demo", "note": "n", "pairs": {"train": 4, "test": 4}}
        ],
        "notes": [],
        "hardware": {"cpu": "x", "cpu_count": 2, "torch_threads": 1, "gpu": None, "torch": "t"},
        "wall_seconds": 1.0,
        "results": res,
    }


SEED0 = {
    "rescan": (16.0, 0.81),
    "deraindrop": (15.5, 0.79),
    "prenet": (17.0, 0.83),
    "ours33": (17.5, 0.84),
    "ours71": (18.0, 0.85),
}


def test_ranking_and_standings_same_across_seeds():
    seed1 = {m: (p + 0.1, s) for m, (p, s) in SEED0.items()}
    doc = _doc({0: SEED0, 1: seed1})
    assert ranking(doc["results"], 0, "demo", list(MODELS)) == [
        "ours71",
        "ours33",
        "prenet",
        "rescan",
        "deraindrop",
    ]
    text = "\n".join(standings(doc, list(MODELS)))
    assert "+3.00 dB (+0.0500) vs the input" in text  # ours71, seed 0
    assert "+1.00 dB (+0.0200) vs PReNet" in text
    assert "the same for every seed" in text
    assert text.splitlines()[-1] == (
        "- demo, mean of the 2 seeds: ranking Ours (71-layer) 18.05 > Ours (33-layer) 17.55 > "
        "PReNet 17.05 > RESCAN 16.05 > DeRaindrop 15.55 dB; seed-to-seed PSNR spread (max - min) "
        "RESCAN 0.10, DeRaindrop 0.10, PReNet 0.10, Ours (33-layer) 0.10, Ours (71-layer) 0.10 dB."
    )
    md = format_table2(doc)
    assert "ours (cpu, seed 0)" in md and "ours (cpu, seed 1)" in md
    assert "18.00/0.8500" in md and "18.10/0.8500" in md


def test_standings_flag_a_ranking_that_changes_with_the_seed():
    seed1 = dict(SEED0, prenet=(18.5, 0.86))  # PReNet first with seed 1
    text = "\n".join(standings(_doc({0: SEED0, 1: seed1}), list(MODELS)))
    assert "NOT the same across seeds" in text
    assert "-0.50 dB (-0.0100) vs PReNet" in text  # ours71 against PReNet, seed 1
    # the pairs that swap, with their gaps per seed (ours71 > ours33 holds for both seeds)
    assert text.splitlines()[-2].endswith(
        "NOT the same across seeds: Ours (71-layer) vs PReNet: +1.00 / -0.50 dB (seeds 0 / 1); "
        "Ours (33-layer) vs PReNet: +0.50 / -1.00 dB (seeds 0 / 1)."
    )
    # the seeds' mean ranks PReNet (17.75) between the ours nets; both swaps are within its
    # spread of 1.50 dB
    assert text.splitlines()[-1] == (
        "- demo, mean of the 2 seeds: ranking Ours (71-layer) 18.00 > PReNet 17.75 > "
        "Ours (33-layer) 17.50 > RESCAN 16.00 > DeRaindrop 15.50 dB; seed-to-seed PSNR spread "
        "(max - min) RESCAN 0.00, DeRaindrop 0.00, PReNet 1.50, Ours (33-layer) 0.00, "
        "Ours (71-layer) 0.00 dB; 2 of the 2 pairs that swap are closer than the larger spread "
        "of their two models."
    )


def test_scales_plan(tmp_path):
    smoke, cpu = get_scale("smoke"), get_scale("cpu")
    plans, _ = datasets(cpu, tmp_path)
    assert smoke.seeds == (0,) and cpu.seeds == (0, 1)
    assert smoke.budget_s <= 20 * 60 and cpu.budget_s <= 2 * 3600
    assert plans[0].key == "demo"
    assert smoke.tasks is not None and not smoke.tasks.side_by_side
    # Tables 3 / 5 at cpu: every test pair in fp32, the tasks side by side, under 2 hours each
    assert cpu.tasks.eval_n is None and cpu.tasks.eval_amp == "none" and cpu.tasks.side_by_side
    assert cpu.tasks.budget_s <= 2 * 3600 and cpu.tasks.td_init_from_plain
    assert cpu.tasks.td_train["max_steps"] > smoke.tasks.td_train["max_steps"]
    assert get_scale("full").tasks.td_init_from_plain is False
    # cpu anneals every model's lr at 70 / 90% of its planned steps; smoke keeps epoch milestones
    for m in MODELS:
        c = TrainConfig(shards="x", **cpu.train_for(m))
        assert (c.milestone_unit, c.milestones) == ("percent", (70, 90)), m
        assert lr_at(c, 0, 139, 200) == c.lr and lr_at(c, 0, 199, 200) == pytest.approx(c.lr / 25)
        assert TrainConfig(shards="x", **smoke.train_for(m)).milestone_unit == "epoch", m
    with pytest.raises(ValueError):
        get_scale("huge")


def test_csv_rows_input_row_then_models_then_paper():
    rows = csv_rows(_doc({0: SEED0}))
    assert rows[0][4] == "bad weather input" and rows[0][5] == "15.0000"
    assert [r[4] for r in rows[1:6]] == list(MODELS)
    assert rows[-1][:2] == ["paper", ""]


def test_budget_share():
    b = Budget(None)
    assert math.isinf(b.left()) and b.share(1, 2, lo=10, hi=600) == 600
    b = Budget(100.0, t0=b.t0)
    assert 0 < b.share(1, 4, reserve=20) <= 20  # (100 - 20 - elapsed) / 4
    assert b.share(1, 1, reserve=1e9, lo=10) == 10


def test_cached_job_reused_only_with_the_same_stamp(tmp_path):
    ctx = Context("t", get_scale("smoke"), tmp_path, tmp_path, "cpu", Budget(None))
    calls = []

    def run():
        calls.append(1)
        (tmp_path / "job").mkdir(exist_ok=True)
        (tmp_path / "job" / "out.txt").write_text("x")
        return {"value": len(calls)}

    rec, key = tmp_path / "job" / "record.json", stamp({"a": 1})
    needs = (tmp_path / "job" / "out.txt",)
    assert ctx.job(rec, key, run, needs=needs, clear=tmp_path / "job") == (
        {"stamp": key, "value": 1},
        False,
    )
    assert ctx.job(rec, key, run, needs=needs)[1] is True and len(calls) == 1
    assert cached(rec, stamp({"a": 2})) is None
    ctx.job(rec, stamp({"a": 2}), run, clear=tmp_path / "job")  # another stamp: runs again
    assert len(calls) == 2 and json.loads(rec.read_text())["value"] == 2
    ctx.job(rec, None, run)  # no stamp: always runs
    assert len(calls) == 3


def test_writer_keeps_the_table_when_a_figure_fails(tmp_path, capsys):
    def broken():
        raise RuntimeError("no plot")

    t = Table("tableX", {"a": 1}, "# X\n", ["a"], [[1]], {"x.png": broken})
    paths = write_table(t, tmp_path, log=print)
    assert [p.name for p in paths] == ["tableX.json", "tableX.csv", "tableX.md"]
    assert json.loads((tmp_path / "tableX.json").read_text()) == {"a": 1}
    assert (tmp_path / "tableX.csv").read_bytes() == b"a\r\n1\r\n"  # as csv.writer
    assert "x.png failed" in capsys.readouterr().out


def test_cli_lists_the_five_subcommands():
    res = CliRunner().invoke(reproduce, ["--help"])
    assert res.exit_code == 0, res.output
    for cmd in ("table2", "table3", "table4", "table5", "figure1"):
        assert cmd in res.output


def test_cli_table4_writes_markdown_json_csv(tmp_path):
    res = CliRunner().invoke(reproduce, ["table4", "--out", str(tmp_path), "--threads", "1"])
    assert res.exit_code == 0, res.output
    md = (tmp_path / "table4.md").read_text()
    assert md.startswith("# Table 4: model cost") and "| ours71 |" in md
    rows = json.loads((tmp_path / "table4.json").read_text())
    assert [r["model"] for r in rows] == ["rescan", "deraindrop", "prenet", "ours33", "ours71"]
    assert all(r["gflops"] == 2 * r["gmacs"] for r in rows)
    assert (tmp_path / "table4.csv").read_text().startswith("model,params,")


def test_cli_errors_and_usage(tmp_path):
    r = CliRunner()
    res = r.invoke(reproduce, ["figure1", "--out", str(tmp_path)])  # no table2.json yet
    assert res.exit_code == 1 and "table2.json not found" in res.output
    assert r.invoke(reproduce, ["table3", "--scale", "huge"]).exit_code == 2
    assert r.invoke(reproduce, ["table2", "--scale", "huge"]).exit_code == 2
    res = r.invoke(reproduce, ["table3", "--help"], env={"SCALE": "full"})
    assert res.exit_code == 0 and "--device" in res.output


def test_cli_figure1_from_table2_json(tmp_path):
    doc = _doc({0: SEED0})
    (tmp_path / "table2.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(reproduce, ["figure1", "--out", str(tmp_path), "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "figure1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# Table 2's time shares: fake seconds per step (ours71 twice as slow as ours33; none in the
# proportions of the bf16 fallback constants)
FAKE_SPS = {"rescan": 1.5, "deraindrop": 2.6, "prenet": 2.0, "ours33": 1.7, "ours71": 3.4}


def _fake_table2(
    tmp_path,
    monkeypatch,
    calibrate_fails: bool = False,
    scale: str = "smoke",
    slower=None,
    test_pairs=None,
):
    """Table 2 with synthesis, training and evaluation stubbed: calibration's ``train`` writes a
    log.csv at FAKE_SPS (its first step 10x slower: warm-up); a run trains at FAKE_SPS (times
    ``slower[model]``: slower in the runs than calibrated) until its max_steps or max_time, then
    evaluates ``test_pairs[dataset]`` images (4 by default) at the first guess's seconds per
    image (``_fake_eval_s``), and "takes" that long (the budget's clock is moved on).  Shares:
    (dataset, model, seconds)."""
    import paper.table2 as t2
    from paper.data import DatasetPlan

    plans = [DatasetPlan(k, k, {}, "n") for k in ("demo", "kitti")]
    monkeypatch.setattr(t2, "datasets", lambda sc, work: (plans, []))
    monkeypatch.setattr(t2, "synthesise", lambda ctx, p: tmp_path / p.key)
    # imported before open_shards is stubbed: enhance.data binds it at import (enhance.train
    # imports it), and a first import under the stub kept the fake for every later test
    import enhance.train  # noqa: F401

    pairs = {"demo": 4, "kitti": 4, **(test_pairs or {})}
    monkeypatch.setattr(
        "weathergen.shards.open_shards", lambda path, split: [0] * pairs[Path(path).name]
    )

    def fake_train(cfg):
        if calibrate_fails:
            raise RuntimeError("no AVX")
        out = Path(cfg.out)
        assert tmp_path / "calibrate" in (out.parent, out.parent.parent)  # [seedN/]model
        assert out.name == cfg.model and cfg.max_steps == t2.CALIBRATION_STEPS
        assert (cfg.crop, cfg.batch_size) == (64, 4)  # the scale's settings
        out.mkdir(parents=True, exist_ok=True)
        sps = FAKE_SPS[cfg.model]
        rows = [10 * sps + i * sps for i in range(cfg.max_steps)]
        (out / "log.csv").write_text(
            "step,elapsed_s\n" + "".join(f"{i + 1},{e}\n" for i, e in enumerate(rows))
        )
        return {}

    monkeypatch.setattr("enhance.train.train", fake_train)
    ctx = Context("table2", get_scale(scale), tmp_path, tmp_path, "cpu", Budget(3000.0))
    shares = []

    def fake_run(ctx_, shards, run_dir, seed, name, tkw):
        sps = FAKE_SPS[name] * (slower or {}).get(name, 1.0)
        steps = min(tkw.get("max_steps", 10**9), int(tkw["max_time"] / sps))
        shares.append((shards.name, name, steps * sps))
        images = min(pairs[shards.name], ctx_.scale.eval_limit or pairs[shards.name])
        eval_s = images * _fake_eval_s(ctx_.scale, name)
        ctx_.budget.t0 -= steps * sps + eval_s  # the run and its evaluation took this long
        ident = {"psnr": 15.0, "ssim": 0.8}
        return {
            "model": {"psnr": 16.0, "ssim": 0.81},
            "identity": ident,
            "images": images,
            "summary": {"steps": steps, "first_loss": 0.2, "recent_mean_loss": 0.1, "loss": "x"},
            "batch_size": 4,
            "train_seconds": steps * sps,
            "eval_seconds": eval_s,
            "seconds_per_step": sps,
        }

    monkeypatch.setattr(t2, "train_and_evaluate", fake_run)
    return t2.table2(ctx), shares


def _fake_eval_s(sc, name: str) -> float:
    """Seconds per evaluated image of ``name`` in the fakes: what table2's first guess gives (a
    full-frame forward = EVAL_FORWARD_SHARE of a training step per as many pixels)."""
    import paper.table2 as t2

    t = sc.train_for(name)
    frame = sc.size[0] * sc.size[1]
    return FAKE_SPS[name] * t2.EVAL_FORWARD_SHARE * frame / (t["batch_size"] * t["crop"] ** 2)


def test_table2_shares_the_budget_by_the_measured_step_costs(tmp_path, monkeypatch):
    table, shares = _fake_table2(tmp_path, monkeypatch)
    sc = table.doc["step_cost"]
    assert sc["method"] == "measured"
    for m, v in FAKE_SPS.items():  # the warm-up step excluded
        assert sc["calibration"][m] == pytest.approx(v) and sc["runs"][m] == pytest.approx(v)
    t = {(d, m): s for d, m, s in shares}
    for d in ("demo", "kitti"):  # twice as slow: twice the time; the baselines in proportion
        assert t[d, "ours71"] / t[d, "ours33"] == pytest.approx(2.0, rel=0.02)
        assert t[d, "deraindrop"] / t[d, "rescan"] == pytest.approx(2.6 / 1.5, rel=0.02)
    steps = [r["train_steps"] for r in table.doc["results"]]
    assert max(steps) - min(steps) <= 1 and min(steps) > 50  # the same number of steps
    md = table.markdown
    assert "about 100 steps" not in md
    assert f"({min(steps)}-{max(steps)} steps of 4 crops of 64 x 64" in md or (
        f"({min(steps)} steps of 4 crops" in md
    )
    assert "calibration rescan 1.50, deraindrop 2.60, prenet 2.00, ours33 1.70, ours71 3.40" in md
    assert f"ours71 {steps[4]} / {steps[9]}" in md  # steps per model, per dataset
    assert not (tmp_path / "calibrate" / "ours71").exists()  # calibration runs removed


def test_table2_trains_every_model_the_same_steps_when_one_is_slower_than_calibrated(
    tmp_path, monkeypatch
):
    """A model slower in its runs than its calibration said (PReNet 1.5x) still trains the
    steps every other model of its dataset trains (a time share gave it 2/3 of them; planning
    every run anew gave the models after it ~13% fewer); the next dataset's steps pay for it,
    and the budget holds."""
    table, _ = _fake_table2(tmp_path, monkeypatch, slower={"prenet": 1.5})
    res = table.doc["results"]
    steps = {d: [r["train_steps"] for r in res if r["dataset"] == d] for d in ("demo", "kitti")}
    assert len(set(steps["demo"])) == 1 and len(set(steps["kitti"])) == 1
    assert steps["kitti"][0] < steps["demo"][0]
    spent = sum(r["train_seconds"] + r["eval_seconds"] for r in res)
    assert 0.9 * 3000 < spent <= 3000


def test_table2_reserves_each_evaluation_by_its_images_and_model(tmp_path, monkeypatch):
    """SCALE=cpu (two seeds in turn, every test pair scored), a dataset with 24x the test
    images of the next (demo's 96 against KITTI's 4) and evaluations that cost in proportion to
    the model's step: the first run trains the steps of the rest.  (Reserving the mean of the
    evaluations so far, 20 s before any, gave the first run 58 steps and later ones 5-22.)"""
    import paper.table2 as t2

    monkeypatch.setattr(t2, "worker_cpus", lambda ctx, n: [None])
    table, _ = _fake_table2(tmp_path, monkeypatch, scale="cpu", test_pairs={"demo": 96})
    res = table.doc["results"]
    steps = [r["train_steps"] for r in res]
    assert max(steps) - min(steps) <= 1
    spent = sum(r["train_seconds"] + r["eval_seconds"] for r in res)
    assert 0.97 * 3000 < spent <= 3000


def test_table2_falls_back_to_the_constants_when_measuring_fails(tmp_path, monkeypatch):
    table, shares = _fake_table2(tmp_path, monkeypatch, calibrate_fails=True)
    sc = table.doc["step_cost"]
    assert sc["method"] == "fallback" and "no AVX" in sc["error"]
    assert sc["calibration"] == {
        "rescan": 1.0,
        "deraindrop": 1.0,
        "prenet": 1.0,
        "ours33": 2.0,
        "ours71": 5.0,
    }
    t = {(d, m): s for d, m, s in shares}
    # in the constants' proportion (the measured one is 2.27); the evaluations, shorter than
    # their first guess of 20 s each, leave the later runs ~6% more
    assert t["demo", "ours71"] / t["demo", "rescan"] == pytest.approx(5.0, rel=0.1)
    # once every model has a finished run, its measured seconds per step
    assert t["kitti", "ours71"] / t["kitti", "rescan"] == pytest.approx(3.4 / 1.5, rel=0.02)
    assert "the step-cost measurement failed (RuntimeError: no AVX)" in table.markdown


@pytest.mark.parametrize("side_by_side", [False, True])
def test_table2_cpu_seeds_side_by_side_each_get_the_whole_budget(
    tmp_path, monkeypatch, side_by_side
):
    """SCALE=cpu's two seeds: in one process in turn they share the budget; side by side (one
    process per core; forked here so the stubs carry over) each seed's runs share all of it,
    each seed calibrates in its own folder, and the results come back in seed order."""
    import paper.table2 as t2

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    workers = [set(cpus[:1]), set(cpus[:1])] if side_by_side else [None]
    monkeypatch.setattr(t2, "worker_cpus", lambda ctx, n: workers)
    monkeypatch.setattr("paper.runner.WORKER_START_METHOD", "fork")
    table, _ = _fake_table2(tmp_path, monkeypatch, scale="cpu")
    res = table.doc["results"]
    assert [r["seed"] for r in res] == [0] * 10 + [1] * 10
    steps = [r["train_steps"] for r in res]
    assert max(steps) - min(steps) <= 1
    # 3000 s, less the evaluations (4 images each), for the 2 datasets x 5 models of each seed:
    # in turn shared by both seeds' 20 runs, side by side by each seed's 10
    runs = 10 if side_by_side else 20
    evals = runs / 5 * 4 * sum(_fake_eval_s(get_scale("cpu"), m) for m in FAKE_SPS)
    expect = (3000 - evals) / (runs / 5 * sum(FAKE_SPS.values()))
    assert min(steps) == pytest.approx(expect, abs=2)
    par = table.doc["seeds_side_by_side"]
    md = table.markdown
    if side_by_side:
        assert par == {"processes": 2, "threads_each": max(1, torch.get_num_threads() // 2)}
        assert len(table.doc["step_cost"]["by_seed"]) == 2
        assert "seeds trained side by side" in md and "side by side, one core each" in md
    else:
        assert par is None and "side by side" not in md


def test_task_table_standings_rank_and_compare_ours_with_the_input():
    """Tables 3 / 5: columns ranked in each metric's direction (lane FP: lower is better), each
    ours column against the bad-weather input, and a count of the cells where it is better."""
    from paper.tasks import table3_standings, table5_standings

    lane = {
        "degraded": {"accuracy": 0.90, "fp": 0.05, "fn": 0.05},
        "prenet": {"accuracy": 0.91, "fp": 0.06, "fn": 0.05},
        "ours33": {"accuracy": 0.92, "fp": 0.04, "fn": 0.05},
        "ours71": {"accuracy": 0.89, "fp": 0.03, "fn": 0.04},
        "ours33_td": {"accuracy": 0.93, "fp": 0.04, "fn": 0.04},
        "ours71_td": {"accuracy": 0.95, "fp": 0.02, "fn": 0.03},
        "clean": {"accuracy": 0.99, "fp": 0.0, "fn": 0.0},
    }
    depth = {"degraded": {"rmse": 7.0, "rmse_log": 0.3}, "ours33": {"rmse": 6.0, "rmse_log": 0.4}}
    doc = {"tasks": ["lane", "depth"], "results": {"lane": lane, "depth": depth}}
    lines = table3_standings(doc)
    acc = next(x for x in lines if "Acc (%)" in x)
    assert acc.startswith(
        "- Lane detection, Acc (%): ranking Ours71 (task-driven) > Ours33 (task-driven) > "
        "Ours33 (plain) > PReNet > Bad weather > Ours71 (plain)"
    )
    assert "Clean input" not in acc
    assert "Ours33 (plain) +2.00 (better)" in acc and "Ours71 (plain) -1.00 (WORSE)" in acc
    fp = next(x for x in lines if "FP (%)" in x)
    assert "ranking Ours71 (task-driven) > Ours71 (plain) > " in fp and fp.endswith(
        "Bad weather > PReNet; vs Bad weather: Ours33 (plain) -1.00 (better), Ours71 (plain) "
        "-2.00 (better), Ours33 (task-driven) -1.00 (better), Ours71 (task-driven) -3.00 (better)."
    )
    fn = next(x for x in lines if "FN (%)" in x)
    assert "Ours33 (plain) +0.00 (equal)" in fn
    rmse = next(x for x in lines if "RMSE (m)" in x)
    assert "ranking Ours33 (plain) > Bad weather" in rmse and "-1.000 (better)" in rmse
    # the weather's cost where the clean input was scored (lane), none where not (depth)
    room = [x for x in lines if "what the weather costs" in x]
    assert len(room) == 1 and room[0].startswith("- Lane detection, ")
    assert room[0].endswith("Acc (%) 90.00 -> 99.00, FP (%) 5.00 -> 0.00, FN (%) 5.00 -> 0.00.")
    # the best of ours against each baseline, per metric (here PReNet only; FN: a tie)
    i = lines.index(acc)
    assert lines[i + 1] == (
        "  - best of ours, Ours71 (task-driven) 95.00, against PReNet +4.00 (better)."
    )
    assert lines[lines.index(fn) + 1].endswith("against PReNet -2.00 (better).")
    assert not lines[lines.index(rmse) + 1].startswith("  - best of ours")  # no baseline scored
    # lane 4 + 4 + 4 cells (1 worse, 1 equal), depth rmse better, rmse_log worse
    assert lines[-2] == (
        "- Ours (plain or task-driven) is better than the bad-weather input in 11 of 14 cells; "
        "not better in 3."
    )
    assert lines[-1] == (
        "- The best of ours beats every baseline (RESCAN, DeRaindrop, PReNet) in 3 of 3 metrics."
    )
    t5 = {
        "depth": {
            m: {
                "a": {"rmse": 7.0, "rmse_log": 0.3},
                "b": {"rmse": 9.0, "rmse_log": 0.5},
                "c": {"rmse": 6.5, "rmse_log": 0.3},
                "c2": {"rmse": 6.0, "rmse_log": 0.29},
                "d": {"rmse": 5.5, "rmse_log": 0.28},
            }
            for m in ("ours33", "ours71")
        }
    }
    lines5 = table5_standings({"tasks": ["depth"], "results": t5})
    r = next(x for x in lines5 if "ours71, RMSE (m)" in x)
    assert (
        "ranking (d) +FIE (ours) > (c') +EN joint w/o FIE > (c) +EN trained (plain) > (a) HLT" in r
    )
    assert r.endswith("(d) +FIE (ours) -1.500 (better).")
    assert lines5[-1].endswith("in 10 of 12 cells; not better in 2.")  # (c) rmse_log equal x2


def test_tables_3_5_plain_runs_use_table2s_per_model_recipe_and_equal_steps(tmp_path, monkeypatch):
    """A missing plain run (no Table 2 run to reuse) trains with Table 2's smoke recipe and its
    per-model overrides (ours at the paper's lr 1e-4, the baselines at 5e-4), every model for
    the same steps, under the time cap."""
    from paper.runner import Budget, Context
    from paper.tasks import TaskSetup, _plain_run

    sc = get_scale("smoke")
    ctx = Context("table3", sc, tmp_path, tmp_path, "cpu", Budget(None))
    s = TaskSetup(ctx, sc.tasks, {}, [], {})
    seen = {}

    def fake_train(cfg):
        seen[cfg.model] = cfg
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        (Path(cfg.out) / "last.pt").write_bytes(b"x")
        return {"steps": cfg.max_steps, "seconds": 1.0}

    monkeypatch.setattr("enhance.train.train", fake_train)
    for m in ("prenet", "ours71"):
        assert _plain_run(s, tmp_path / "demo", m)["steps"] == sc.tasks.plain_steps
    assert seen["ours71"].lr == 1e-4 and seen["prenet"].lr == 5e-4
    for cfg in seen.values():
        assert cfg.max_steps == sc.tasks.plain_steps == 24
        assert cfg.max_time == sc.tasks.plain_max_time and (cfg.crop, cfg.batch_size) == (64, 4)


def test_tables_3_5_task_driven_runs_use_the_per_model_lr(tmp_path, monkeypatch):
    """The task-driven fine-tune of ours runs at Table 2's per-model lr (the paper's 1e-4), not
    the baselines' 5e-4 of the scale's shared recipe."""
    import paper.tasks as tasks
    from paper.runner import Budget, Context

    sc = get_scale("smoke")
    ctx = Context("table3", sc, tmp_path, tmp_path, "cpu", Budget(None))
    s = tasks.TaskSetup(ctx, sc.tasks, {"lane": tmp_path / "demo"}, ["lane"], {})
    s.task_ckpt["lane"] = tmp_path / "task.pt"
    s.task_ckpt["lane"].write_bytes(b"t")
    plain = tmp_path / "plain.pt"
    plain.write_bytes(b"p")
    s.plain[str(tmp_path / "demo")] = {"ours71": {"ckpt": plain}}
    seen = []

    def fake_td(cfg, resume=False):
        seen.append((cfg, cfg.task))
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "last.pt").write_bytes(b"x")
        (out / "log.json").write_text(json.dumps({"steps": [{"loss": 0.1}]}))
        keys = ("steps", "seconds", "stopped", "loss", "alpha", "beta", "first_loss")
        return {**dict.fromkeys(keys, 0), "final_loss": 0.0, "loss": "charbonnier"}

    monkeypatch.setattr("enhance.train.train", fake_td)
    tasks.td_run(s, "lane", "ours71", True, 1)
    ((cfg, opts),) = seen
    assert cfg.lr == 1e-4 and sc.tasks.td_train["lr"] == 5e-4
    assert cfg.max_steps == sc.tasks.td_train["max_steps"] == 8
    assert opts.init == str(plain)  # fine-tuned from the plain run


def test_merged_step_costs_of_side_by_side_seeds():
    """Both seeds measured: the per-model means; one seed's calibration failed: that seed's
    fallback constants and error (never the other seed's seconds labelled as a fallback)."""
    from paper.table2 import merge_step_costs

    a = {"method": "measured", "steps": 3, "seconds": 50.0, "calibration": {"x": 1.0, "y": 3.0}}
    b = {**a, "seconds": 52.0, "calibration": {"x": 2.0, "y": 5.0}}
    a["runs"], b["runs"] = {"x": 1.5}, {"x": 2.5}
    m = merge_step_costs([a, None, b])
    assert m["method"] == "measured" and m["calibration"] == {"x": 1.5, "y": 4.0}
    assert m["runs"] == {"x": 2.0} and m["seconds"] == 52.0 and m["by_seed"] == [a, b]
    bad = {**b, "method": "fallback", "calibration": {"x": 1.0, "y": 5.0}, "error": "E: no"}
    m = merge_step_costs([a, bad])
    assert (m["method"], m["calibration"], m["error"]) == ("fallback", bad["calibration"], "E: no")
    assert merge_step_costs([None]) is None


def test_tables_3_5_at_cpu_reuse_table2s_seed0_runs(tmp_path):
    """SCALE=cpu Tables 3 / 5 take Table 2's cpu run of seed 0 (OUT/work-cpu/runs/seed0/...)
    for the shards they use, also when OUT was moved since Table 2 ran (the run's recorded
    paths are under the old OUT), and neither another seed's run nor a run on other shards."""
    from paper.runner import Budget, Context
    from paper.tasks import TaskSetup, _plain_run, _table2_run

    sc = get_scale("cpu")
    work = tmp_path / "new" / "work-cpu"
    data = work / "shards" / "demo"

    def table2_run(seed: int, old_out: Path, shards: Path) -> Path:
        d = work / "runs" / f"seed{seed}" / "demo" / "ours71"
        d.mkdir(parents=True, exist_ok=True)
        (d / "last.pt").write_bytes(b"x")
        out = old_out / "work-cpu" / d.relative_to(work)
        (d / "config.json").write_text(json.dumps({"shards": str(shards), "out": str(out)}))
        (d / "log.json").write_text(json.dumps({"steps": [{}] * (100 + seed)}))
        return d

    ctx = Context(
        "table3", sc, tmp_path / "new", tmp_path / "new" / "work-tasks-cpu", "cpu", Budget(None)
    )
    s = TaskSetup(ctx, sc.tasks, {}, [], {})
    table2_run(1, tmp_path / "new", data)
    for old_out, shards in (
        (tmp_path / "new", data),  # where Table 2 ran
        (tmp_path / "old", tmp_path / "old" / "work-cpu" / "shards" / "demo"),  # OUT moved
    ):
        d = table2_run(0, old_out, shards)
        got = _plain_run(s, data, "ours71")
        assert got["ckpt"] == d / "last.pt" and got["steps"] == 100
    table2_run(0, tmp_path / "old", tmp_path / "elsewhere" / "demo")  # other shards
    assert _table2_run(s, data, "ours71") is None


def test_tables_3_5_side_by_side_make_each_tasks_stages_in_its_own_process(tmp_path, monkeypatch):
    """With ``side_by_side`` (cpu) each task's net and task-driven runs are made in a process of
    its own, and the table's own pass finds them cached instead of making them again."""
    import paper.runner as runner
    import paper.tasks as tasks
    from paper.runner import Budget, Context

    sc = get_scale("cpu")
    ctx = Context("table5", sc, tmp_path, tmp_path, "cpu", Budget(3000.0))
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    monkeypatch.setattr(tasks, "worker_cpus", lambda ctx, n: [set(cpus[:1])] * n)
    monkeypatch.setattr(runner, "WORKER_START_METHOD", "fork")
    monkeypatch.setattr(
        tasks, "setup", lambda ctx: tasks.TaskSetup(ctx, sc.tasks, {}, ["lane", "depth"], {})
    )
    monkeypatch.setattr(tasks, "plain_runs", lambda s: None)

    def fake_pretrain(s):
        for t in s.tasks:
            s.ctx.job(tmp_path / f"net-{t}.json", t, lambda: {"pid": os.getpid()})

    def fake_td(s, task, model, fie, runs_left):
        rec = tmp_path / f"td-{task}-{model}-{fie}.json"
        return s.ctx.job(rec, "k", lambda: {"pid": os.getpid(), "task": task})[0]

    monkeypatch.setattr(tasks, "pretrain_tasks", fake_pretrain)
    monkeypatch.setattr(tasks, "td_run", fake_td)
    s, td = tasks.start(ctx, (True, False))
    assert len(td) == 2 * 2 * 2 and "side_by_side_s" in s.timings
    pids = {t: {r["pid"] for r in td.values() if r["task"] == t} for t in ("lane", "depth")}
    nets = {t: json.loads((tmp_path / f"net-{t}.json").read_text())["pid"] for t in pids}
    assert all(len(p) == 1 for p in pids.values())  # one process per task ...
    assert pids["lane"] != pids["depth"] and os.getpid() not in pids["lane"] | pids["depth"]
    assert {t: {n} for t, n in nets.items()} == pids  # ... which also made its task net


@pytest.mark.parametrize("scale", ["smoke", "cpu"])
def test_task_table_header_states_the_recipe_ours_trained_with(tmp_path, scale):
    """The header of Tables 3 / 5 gives the task-driven recipe with ours' per-model lr (1e-4, not
    the baselines' 5e-4 of the shared recipe) and says which test pairs were scored."""
    from paper.runner import Budget, Context
    from paper.tasks import TaskSetup, _header, common_doc

    sc = get_scale(scale)
    s = TaskSetup(
        Context("table3", sc, tmp_path, tmp_path, "cpu", Budget(None)), sc.tasks, {}, [], {}
    )
    doc = {**common_doc(s, "table3"), "wall_seconds": 1.0, "timings": {}}
    doc["eval_images"] = {"depth": 96}
    text = "\n".join(_header(doc, "Table 3"))
    assert "lr=0.0001" in text and "lr=0.0005" not in text
    every = "every degraded variant of every test frame"
    assert (every in text) == (scale == "cpu")
    assert ("one degraded variant per test frame" in text) == (scale == "smoke")
    assert ("CPU run" in text) == (scale == "cpu") and ("Smoke run" in text) == (scale == "smoke")
