"""Table 2's report: per-seed rows, standings against the input and the baselines, and whether
the ranking is stable across seeds (pure formatting on a hand-made result document)."""

from __future__ import annotations

from enhance.reproduce import MODELS, format_table2, plan, ranking, standings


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
    md = format_table2(doc)
    assert "ours (cpu, seed 0)" in md and "ours (cpu, seed 1)" in md
    assert "18.00/0.8500" in md and "18.10/0.8500" in md


def test_standings_flag_a_ranking_that_changes_with_the_seed():
    seed1 = dict(SEED0, prenet=(18.5, 0.86))  # PReNet first with seed 1
    text = "\n".join(standings(_doc({0: SEED0, 1: seed1}), list(MODELS)))
    assert "NOT the same across seeds" in text
    assert "-0.50 dB (-0.0100) vs PReNet" in text  # ours71 against PReNet, seed 1


def test_scales_plan(tmp_path):
    smoke, _, _ = plan("smoke", tmp_path)
    cpu, plans, _ = plan("cpu", tmp_path)
    assert smoke.seeds == (0,) and cpu.seeds == (0, 1)
    assert smoke.budget_s <= 20 * 60 and cpu.budget_s <= 2 * 3600
    assert plans[0].key == "demo"
