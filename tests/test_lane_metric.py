"""TuSimple lane metric (official evaluate/lane.py LaneEval.bench) on hand-computed cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from enhance.cli.task import task_commands
from enhance.tasks.lane import assign_slots, bench, bench_one_submit, get_angle, lane_metrics

# 10 rows; lanes are vertical (angle 0, threshold exactly 20 px) unless said otherwise
Y = list(range(200, 300, 10))
NONE = [-2] * 10


def vertical(x: float, rows: slice = slice(None)) -> list:
    lane = [-2] * 10
    for i in range(10)[rows]:
        lane[i] = x
    return lane


GT2 = [vertical(100), vertical(300)]


def test_perfect_prediction():
    assert bench(GT2, GT2, Y) == (1.0, 0.0, 0.0)


def test_lane_shifted_beyond_threshold():
    # lane 2 shifted by 25 px > 20: no point correct -> best accuracy of that gt lane is what the
    # other prediction gets on it: rows both leave empty (none here) -> 0
    pred = [vertical(100), vertical(325)]
    acc, fp, fn = bench(pred, GT2, Y)
    assert acc == pytest.approx((1.0 + 0.0) / 2)
    assert fp == pytest.approx(1 / 2)  # 2 predictions, 1 matched
    assert fn == pytest.approx(1 / 2)
    # within the threshold (19 px) everything is correct
    assert bench([vertical(100), vertical(319)], GT2, Y) == (1.0, 0.0, 0.0)
    # exactly 20 px is not "< 20"
    assert bench([vertical(100), vertical(320)], GT2, Y)[2] == pytest.approx(0.5)


def test_partial_lane_and_empty_rows_count():
    # gt lane labelled on rows 0-5 only; the prediction leaves rows 6-9 empty as well -> 10/10
    gt = [vertical(100, slice(0, 6))]
    assert bench([vertical(100, slice(0, 6))], gt, Y) == (1.0, 0.0, 0.0)
    # a prediction that runs on over rows 6-9 gets 6/10 = 0.6 < 0.85 -> missed
    acc, fp, fn = bench([vertical(100)], gt, Y)
    assert acc == pytest.approx(0.6) and fp == 1.0 and fn == 1.0
    # 9 of 10 right (one row off by 30 px): 0.9 >= 0.85 -> matched
    p = vertical(100, slice(0, 6))
    p[2] = 130
    assert bench([p], gt, Y) == (pytest.approx(0.9), 0.0, 0.0)


def test_extra_lane():
    pred = GT2 + [vertical(500)]
    acc, fp, fn = bench(pred, GT2, Y)
    assert acc == 1.0 and fn == 0.0
    assert fp == pytest.approx(1 / 3)


def test_missing_lane():
    acc, fp, fn = bench([vertical(100)], GT2, Y)
    # gt lane 2's best accuracy against the lane-1 prediction: 0 rows (both have points, 200 apart)
    assert acc == pytest.approx(0.5)
    assert fp == 0.0
    assert fn == pytest.approx(0.5)


def test_empty_frame():
    assert bench([], [], Y) == (0.0, 0.0, 0.0)  # official: sum([]) / max(min(4, 0), 1) = 0
    assert bench([vertical(100)], [], Y) == (0.0, 1.0, 0.0)
    # no prediction on a frame with lanes: everything missed
    assert bench([], GT2, Y) == (0.0, 0.0, 1.0)


def test_more_than_gt_plus_two_predictions_scores_zero():
    pred = GT2 + [vertical(500), vertical(600)]  # 4 = gt + 2: still scored
    assert bench(pred, GT2, Y)[0] == 1.0
    pred.append(vertical(700))  # 5 > gt + 2
    assert bench(pred, GT2, Y) == (0.0, 0.0, 1.0)
    assert bench(GT2, GT2, Y, running_time=201) == (0.0, 0.0, 1.0)


def test_more_than_four_gt_lanes_drop_the_worst():
    gt = [vertical(100 * k) for k in range(1, 6)]
    pred = gt[:4]  # the fifth missed: it is dropped from the sum and one FN forgiven
    assert bench(pred, gt, Y) == (1.0, 0.0, 0.0)
    pred = gt[:3]  # two missed: one forgiven, accuracy (3 + 0) / 4
    acc, fp, fn = bench(pred, gt, Y)
    assert acc == pytest.approx(3 / 4) and fp == 0.0 and fn == pytest.approx(1 / 4)
    # all five matched: no FN to forgive, so FN stays 0 (LaneEval: fn -= 1 only when fn > 0);
    # the worst of five perfect lanes dropped, (5 - 1) / 4 = 1
    assert bench(gt, gt, Y) == (1.0, 0.0, 0.0)
    res = lane_metrics([gt, GT2], [gt, GT2], [Y, Y], [1280, 1280])
    assert (res["accuracy"], res["fp"], res["fn"]) == (1.0, 0.0, 0.0)


def test_angle_dependent_threshold():
    # x = y: 45 degrees -> threshold 20 / cos(45) = 28.28 px
    gt = [[float(y) for y in Y]]
    assert get_angle(np.array(gt[0]), np.array(Y)) == pytest.approx(math.pi / 4)
    assert bench([[y + 28.0 for y in Y]], gt, Y) == (1.0, 0.0, 0.0)
    assert bench([[y + 28.5 for y in Y]], gt, Y)[2] == 1.0
    # with fewer than 2 labelled points the angle is 0
    assert get_angle(np.array(vertical(5, slice(0, 1))), np.array(Y)) == 0.0


def test_bad_lane_length_raises():
    with pytest.raises(ValueError):
        bench([[1, 2, 3]], GT2, Y)


def test_scaled_threshold_and_mean_over_images():
    # at width 128 the 20 px threshold becomes 2 px
    gt = [vertical(50)]
    res = lane_metrics([[vertical(51.5)], [vertical(52.5)]], [gt, gt], [Y, Y], [128, 128])
    assert res["accuracy"] == pytest.approx(0.5)
    assert res["fn"] == pytest.approx(0.5) and res["fp"] == pytest.approx(0.5)


def test_assign_slots_left_right_of_centre():
    hs = np.array(Y)
    lanes = np.array([vertical(300), vertical(50), vertical(900), vertical(700), NONE])
    slots = assign_slots(lanes, hs, width=1280)
    # left of x = 640: slots 2, 1, 0 from the centre outward; right: slots 3, 4, 5
    assert [int(s[0]) for s in slots] == [-2, 50, 300, 700, 900, -2]
    # a slanted lane is placed by its extrapolated bottom x (here 700 -> right)
    slanted = np.array([[600 + 10 * i for i in range(10)]])
    assert int(assign_slots(slanted, hs, 1280)[3][0]) == 600


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_lane_eval_files_and_cli(tmp_path):
    gt_rows = [
        {"raw_file": "a.jpg", "lanes": GT2, "h_samples": Y},
        {"raw_file": "b.jpg", "lanes": GT2, "h_samples": Y},
    ]
    pred_rows = [
        {"raw_file": "a.jpg", "lanes": GT2, "run_time": 10},
        {"raw_file": "b.jpg", "lanes": [vertical(100)], "run_time": 10},
    ]
    _write(tmp_path / "gt.json", gt_rows)
    _write(tmp_path / "pred.json", pred_rows)
    res = bench_one_submit(tmp_path / "pred.json", tmp_path / "gt.json")
    assert res == {"Accuracy": pytest.approx(0.75), "FP": 0.0, "FN": pytest.approx(0.25)}
    out = CliRunner().invoke(
        task_commands, ["lane-eval", str(tmp_path / "pred.json"), str(tmp_path / "gt.json")]
    )
    assert out.exit_code == 0, out.output
    assert out.stdout.split() == ["Accuracy", "0.750000", "FP", "0.000000", "FN", "0.250000"]
    assert "lanes at 1280 px wide: threshold 20 px" in out.stderr  # official files: no width
    # files that record their width must agree with each other, row by row
    for name, rows in (("w64.json", pred_rows), ("w32.json", pred_rows), ("mixed.json", pred_rows)):
        width = {"w64.json": [64, 64], "w32.json": [32, 32], "mixed.json": [64, None]}[name]
        _write(
            tmp_path / name,
            [
                dict(r, **({"image_width": w} if w else {}))
                for r, w in zip(rows, width, strict=True)
            ],
        )
    _write(tmp_path / "gt64.json", [dict(r, image_width=64) for r in gt_rows])
    cases = {
        ("w32.json", "gt64.json"): "holds lanes at 32 px wide",
        ("mixed.json", "gt.json"): "written at different image widths (64, none)",
    }
    for (pred, gt), message in cases.items():
        out = CliRunner().invoke(
            task_commands, ["lane-eval", str(tmp_path / pred), str(tmp_path / gt)]
        )
        assert out.exit_code == 1 and message in out.output, out.output
    out = CliRunner().invoke(
        task_commands, ["lane-eval", str(tmp_path / "w64.json"), str(tmp_path / "gt.json")]
    )
    assert out.exit_code == 0 and "lanes at 64 px wide: threshold 1 px" in out.stderr
    # a missing image is an error, as in the official script
    _write(tmp_path / "short.json", pred_rows[:1])
    out = CliRunner().invoke(
        task_commands, ["lane-eval", str(tmp_path / "short.json"), str(tmp_path / "gt.json")]
    )
    assert out.exit_code != 0 and "all the test tasks" in out.output
