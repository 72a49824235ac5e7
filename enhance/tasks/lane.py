"""Lane detection (TuSimple): a row-wise classification lane network and the official metric.

Metric: :func:`bench` is TuSimple's ``evaluate/lane.py`` ``LaneEval.bench`` line for line:

* a lane's angle is the arctan of the slope of a least-squares line x = k y + b through its
  labelled gt points (``LinearRegression().fit(ys, xs)``; 0 with fewer than 2 points);
  threshold = pixel_thresh / cos(angle), pixel_thresh = 20 px at 1280 px width;
* ``line_accuracy``: -2 (and any negative) becomes -100 in both lanes, then the fraction of ALL
  h_sample rows (not only the labelled ones) where |pred - gt| < threshold; so rows that both leave
  empty count as correct, as in the official code;
* per gt lane the best prediction's accuracy; a gt lane with best accuracy < 0.85 is a miss (FN);
  FP = predictions - matched gt lanes;
* more than len(gt) + 2 predicted lanes, or run_time > 200 ms, scores (0, 0, 1);
* with more than 4 gt lanes the worst gt lane is dropped from the sum and one FN is forgiven;
  accuracy = sum / max(min(4, len(gt)), 1), FP / len(pred) (0 without predictions),
  FN / max(min(len(gt), 4), 1);
* over a file: the sum of the per-image values / number of gt images (``bench_one_submit``).

Shards hold lanes at the output size, so the task metric scales the threshold to the image width:
pixel_thresh = 20 * W / 1280 (the angle comes from the resized coordinates), and passes
run_time = 0 (the 200 ms rule concerns the benchmark's submission, not this CPU).  ``lane-eval``
(``bench_one_submit``) keeps 20 px and the files' own run_time.

Network (UFLD-style row-wise classification, Qin et al. 2020; PINet is too heavy for this CPU): a
torchvision-layout ResNet-18 body, a 1x1 conv 512 -> 8 (f_ht_last), adaptive average pooling to a
fixed grid, an MLP to 6 lane slots x R rows x (G + 1) classes: G horizontal cells plus "no lane".
The x of a lane at a row is the softmax expectation over the cells (UFLD), absent when "no lane"
wins; slots are assigned by position: lanes left of the image centre at the bottom row fill slots
2, 1, 0 outward, right lanes slots 3, 4, 5.  Loss: cross-entropy over the G + 1 classes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .base import ResNetBody, Task, register_task

PIXEL_THRESH = 20.0
PT_THRESH = 0.85
REFERENCE_WIDTH = 1280
N_SLOTS = 6

# --------------------------------------------------------------------------------------------
# the official metric
# --------------------------------------------------------------------------------------------


def get_angle(xs: np.ndarray, y_samples: np.ndarray) -> float:
    """LaneEval.get_angle: arctan of the LS slope of x over y on the labelled points."""
    xs = np.asarray(xs, np.float64)
    y_samples = np.asarray(y_samples, np.float64)
    sel = xs >= 0
    xs, ys = xs[sel], y_samples[sel]
    if len(xs) > 1:
        yc = ys - ys.mean()
        denom = (yc * yc).sum()
        k = (yc * (xs - xs.mean())).sum() / denom if denom > 0 else 0.0
        return float(np.arctan(k))
    return 0.0


def line_accuracy(pred, gt, thresh: float) -> float:
    pred = np.array([p if p >= 0 else -100 for p in pred], np.float64)
    gt = np.array([g if g >= 0 else -100 for g in gt], np.float64)
    return float(np.sum(np.where(np.abs(pred - gt) < thresh, 1.0, 0.0)) / len(gt))


def bench(
    pred: list,
    gt: list,
    y_samples: list,
    running_time: float = 0.0,
    pixel_thresh: float = PIXEL_THRESH,
    pt_thresh: float = PT_THRESH,
) -> tuple[float, float, float]:
    """(accuracy, fp, fn) of one image, exactly as LaneEval.bench."""
    if any(len(p) != len(y_samples) for p in pred):
        raise ValueError("Format of lanes error.")
    if running_time > 200 or len(gt) + 2 < len(pred):
        return 0.0, 0.0, 1.0
    y = np.asarray(y_samples)
    angles = [get_angle(np.array(x_gts), y) for x_gts in gt]
    threshs = [pixel_thresh / np.cos(angle) for angle in angles]
    line_accs = []
    fp, fn = 0.0, 0.0
    matched = 0.0
    for x_gts, thresh in zip(gt, threshs, strict=True):
        accs = [line_accuracy(np.array(x_preds), np.array(x_gts), thresh) for x_preds in pred]
        max_acc = np.max(accs) if len(accs) > 0 else 0.0
        if max_acc < pt_thresh:
            fn += 1
        else:
            matched += 1
        line_accs.append(max_acc)
    fp = len(pred) - matched
    if len(gt) > 4 and fn > 0:
        fn -= 1
    s = sum(line_accs)
    if len(gt) > 4:
        s -= min(line_accs)
    return (
        float(s / max(min(4.0, len(gt)), 1.0)),
        float(fp / len(pred) if len(pred) > 0 else 0.0),
        float(fn / max(min(len(gt), 4.0), 1.0)),
    )


def read_json_lines(path: str | os.PathLike) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def bench_one_submit(
    pred_file: str | os.PathLike,
    gt_file: str | os.PathLike,
    pixel_thresh: float = PIXEL_THRESH,
) -> dict:
    """LaneEval.bench_one_submit: {"Accuracy", "FP", "FN"} over the gt file's images."""
    try:
        json_pred = read_json_lines(pred_file)
    except (OSError, ValueError) as e:
        raise ValueError(f"{pred_file}: fail to load json file of the prediction ({e})") from e
    json_gt = read_json_lines(gt_file)
    if len(json_gt) != len(json_pred):
        raise ValueError("We do not get the predictions of all the test tasks")
    gts = {g["raw_file"]: g for g in json_gt}
    accuracy, fp, fn = 0.0, 0.0, 0.0
    for pred in json_pred:
        if "raw_file" not in pred or "lanes" not in pred or "run_time" not in pred:
            raise ValueError("raw_file or lanes or run_time not in some predictions.")
        if pred["raw_file"] not in gts:
            raise ValueError("Some raw_file from your predictions do not exist in the test tasks.")
        gt = gts[pred["raw_file"]]
        a, p, n = bench(pred["lanes"], gt["lanes"], gt["h_samples"], pred["run_time"], pixel_thresh)
        accuracy += a
        fp += p
        fn += n
    num = len(gts)
    return {"Accuracy": accuracy / num, "FP": fp / num, "FN": fn / num}


def lane_metrics(
    preds: list[list],
    gts: list[list],
    h_samples: list,
    widths: list[int],
    reference_width: int = REFERENCE_WIDTH,
) -> dict:
    """Mean (accuracy, fp, fn) over images, with the 20 px threshold scaled to each width."""
    acc = fp = fn = 0.0
    for p, g, y, w in zip(preds, gts, h_samples, widths, strict=True):
        a, b, c = bench(p, g, y, 0.0, PIXEL_THRESH * w / reference_width)
        acc, fp, fn = acc + a, fp + b, fn + c
    n = max(len(preds), 1)
    return {"accuracy": acc / n, "fp": fp / n, "fn": fn / n, "n_images": len(preds)}


def write_tusimple_json(path: str | os.PathLike, rows: list[dict]) -> None:
    """One JSON object per line (``lanes``, ``h_samples``, ``raw_file``, ``run_time``; this
    project adds ``image_width``, px, the width the lanes' x are at), written atomically."""
    from runkit.atomicio import atomic_write_text

    atomic_write_text(Path(path), "".join(json.dumps(r) + "\n" for r in rows))


def recorded_width(path: str | os.PathLike) -> int | None:
    """The ``image_width`` (px) a TuSimple-format file's rows record, or None where they record
    none (the official files: lanes at 1280 px).  ValueError naming the file where its rows
    disagree or only some record one."""
    widths = {r.get("image_width") for r in read_json_lines(path)}
    if widths == {None} or not widths:
        return None
    if None in widths or len(widths) > 1:
        shown = ", ".join(sorted("none" if w is None else str(w) for w in widths))
        raise ValueError(f"{path}: its rows were written at different image widths ({shown})")
    return int(widths.pop())


def scoring_width(pred: str | os.PathLike, gt: str | os.PathLike, given: int | None) -> int:
    """The image width (px) lanes of ``pred`` / ``gt`` are scored at: the one the files record
    (they must agree with each other and with ``given``, the ``--image-width``), else ``given``,
    else :data:`REFERENCE_WIDTH` (TuSimple's 1280)."""
    w_pred, w_gt = recorded_width(pred), recorded_width(gt)
    if w_pred is not None and w_gt is not None and w_pred != w_gt:
        raise ValueError(
            f"{pred} holds lanes at {w_pred} px wide, {gt} at {w_gt} px: not one image size"
        )
    recorded = w_gt if w_gt is not None else w_pred
    if given is not None and recorded is not None and given != recorded:
        source = gt if w_gt is not None else pred
        raise ValueError(
            f"--image-width {given}: {source} records its lanes at {recorded} px wide; "
            "leave --image-width out to score them at their own width"
        )
    return recorded or given or REFERENCE_WIDTH


# --------------------------------------------------------------------------------------------
# labels <-> slots
# --------------------------------------------------------------------------------------------


def gt_lane_list(lanes: np.ndarray, min_points: int = 1) -> list[list[int]]:
    """The labelled lanes of an (L, R) array (-2 = none) as lists, dropping empty ones."""
    lanes = np.asarray(lanes)
    return [[int(x) for x in lane] for lane in lanes if int((lane >= 0).sum()) >= min_points]


def assign_slots(lanes: np.ndarray, h_samples: np.ndarray, width: int, n_slots: int = N_SLOTS):
    """(n_slots, R) lane x per slot: left lanes (bottom x < W/2) in slots n/2-1 .. 0 outward,
    right lanes in slots n/2 .. n-1 outward; bottom x from a linear fit, at the last row."""
    lanes = np.asarray(lanes)
    y = np.asarray(h_samples, np.float64)
    out = np.full((n_slots, lanes.shape[-1]), -2, np.int64)
    left, right = [], []
    ybot = y.max() if len(y) else 0.0
    for lane in lanes:
        sel = lane >= 0
        if sel.sum() == 0:
            continue
        if sel.sum() == 1:
            xb = float(lane[sel][0])
        else:
            k, b = np.polyfit(y[sel], lane[sel].astype(np.float64), 1)
            xb = k * ybot + b
        (left if xb < width / 2 else right).append((xb, lane))
    half = n_slots // 2
    left.sort(key=lambda t: -t[0])  # nearest the centre first
    right.sort(key=lambda t: t[0])
    for j, (_, lane) in enumerate(left[:half]):
        out[half - 1 - j] = lane
    for j, (_, lane) in enumerate(right[: n_slots - half]):
        out[half + j] = lane
    return out


# --------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------


class LaneNet(nn.Module):
    """ResNet body -> 1x1 conv to ``reduce`` ch (f_ht_last) -> pool to ``pool`` -> MLP ->
    logits N x slots x rows x (grid + 1)."""

    def __init__(
        self,
        n_rows: int = 56,
        grid: int = 64,
        slots: int = N_SLOTS,
        backbone: int = 18,
        reduce: int = 8,
        pool: tuple[int, int] = (4, 8),
        hidden: int = 256,
    ):
        super().__init__()
        self.n_rows, self.grid, self.slots = n_rows, grid, slots
        self.body = ResNetBody(backbone)
        self.reduce = nn.Conv2d(self.body.channels[-1], reduce, 1)
        self.pool = nn.AdaptiveAvgPool2d(tuple(pool))
        self.cls = nn.Sequential(
            nn.Linear(reduce * pool[0] * pool[1], hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, slots * n_rows * (grid + 1)),
        )
        self.feature_channels = reduce
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x: Tensor) -> dict:
        feat = self.reduce(self.body((x - self.mean) / self.std)[-1])
        logits = self.cls(self.pool(feat).flatten(1))
        logits = logits.view(-1, self.slots, self.n_rows, self.grid + 1)
        return {"logits": logits, "features": feat}


def decode_lanes(logits: Tensor, width: int) -> np.ndarray:
    """N x slots x R x (G+1) logits -> N x slots x R x-positions (float, -2 = none)."""
    g = logits.shape[-1] - 1
    lg = logits.detach().float()
    absent = lg.argmax(-1) == g
    prob = lg[..., :g].softmax(-1)
    loc = (prob * torch.arange(g, dtype=prob.dtype, device=prob.device)).sum(-1)
    x = (loc + 0.5) * width / g
    x = torch.where(absent, torch.full_like(x, -2.0), x)
    return x.cpu().numpy()


@register_task("lane")
class LaneTask(Task):
    """TuSimple lanes.  kwargs: n_rows (56), grid (64), backbone (18), hidden (256), pool,
    min_points (2: predicted lanes with fewer points are dropped)."""

    name = "lane"
    label_keys = ("lanes", "h_samples")
    label_targets = {"lanes": "lanes", "image_width": "width"}
    default_alpha = 0.01
    main_metric = "accuracy"
    metric_directions = {"accuracy": True, "fp": False, "fn": False}

    def __init__(
        self,
        n_rows: int = 56,
        grid: int = 64,
        backbone: int = 18,
        hidden: int = 256,
        pool: tuple[int, int] | list[int] = (4, 8),
        min_points: int = 2,
    ):
        pool = tuple(int(p) for p in pool)
        kwargs = dict(
            n_rows=n_rows,
            grid=grid,
            backbone=backbone,
            hidden=hidden,
            pool=list(pool),
            min_points=min_points,
        )
        net = LaneNet(n_rows, grid, N_SLOTS, backbone, pool=pool, hidden=hidden)
        super().__init__(net, kwargs)
        self.grid, self.min_points = grid, min_points

    def _targets(self, batch: dict, width: int, device) -> Tensor:
        lanes = batch["lanes"].cpu().numpy()
        hs = batch["h_samples"].cpu().numpy()
        cls = np.empty((len(lanes), N_SLOTS, lanes.shape[-1]), np.int64)
        for i in range(len(lanes)):
            slots = assign_slots(lanes[i], hs[i], width)
            c = np.floor(slots * self.grid / width).clip(0, self.grid - 1).astype(np.int64)
            cls[i] = np.where(slots >= 0, c, self.grid)
        return torch.from_numpy(cls).to(device)

    def loss(self, outputs: dict, batch: dict) -> Tensor:
        logits = outputs["logits"]
        width = _batch_width(batch, outputs)
        target = self._targets(batch, width, logits.device)
        return F.cross_entropy(logits.float().reshape(-1, self.grid + 1), target.reshape(-1))

    def predict(self, outputs: dict, batch: dict | None = None) -> list[dict]:
        width = _batch_width(batch, outputs)
        xs = decode_lanes(outputs["logits"], width)
        hs = batch["h_samples"].cpu().numpy() if batch is not None else None
        out = []
        for i, lanes in enumerate(xs):
            keep = [
                [round(float(v), 2) if v >= 0 else -2 for v in lane]
                for lane in lanes
                if int((lane >= 0).sum()) >= self.min_points
            ]
            out.append(
                {
                    "lanes": keep,
                    "h_samples": hs[i].tolist() if hs is not None else None,
                    "width": width,
                }
            )
        return out

    def targets(self, batch: dict) -> list[dict]:
        lanes = batch["lanes"].cpu().numpy()
        hs = batch["h_samples"].cpu().numpy()
        w = _batch_width(batch, None)
        return [
            {"lanes": gt_lane_list(lanes[i]), "h_samples": hs[i].tolist(), "width": w}
            for i in range(len(lanes))
        ]

    def reduce(self, records: list) -> dict:
        return self.score([r[0] for r in records], [r[1] for r in records])

    def score(self, predictions: list, targets: list) -> dict:
        return lane_metrics(
            [p["lanes"] for p in predictions],
            [t["lanes"] for t in targets],
            [t["h_samples"] for t in targets],
            [t["width"] for t in targets],
        )

    def sample_labels(self, sample: dict, **context) -> dict:
        if "lanes" not in sample:
            raise ValueError("the lane task needs shards with 'lanes' (TuSimple or demo)")
        w = int(sample["clean"].shape[1])
        return {
            "lanes": torch.from_numpy(sample["lanes"].astype(np.int64)),
            "h_samples": torch.from_numpy(sample["h_samples"].astype(np.int64)),
            "image_width": w,
        }

    def crop_window(self, crop: tuple[int, int], frame: tuple[int, int]) -> tuple[int, int]:
        """Lane windows keep the full frame width: a requested (h, w) ``crop`` of (H, W) frames
        cuts (h, W) windows.  The head's x classes are cells of its input's width and its slots
        split the lanes at the input's centre, so a narrower window moves every lane to other
        cells and slots; its fixed rows take a shorter window (rows outside it become padding,
        -2, so every item keeps the R rows the head predicts).  Measured with
        ``benchmarks/bench_lane_crops.py`` (a lane net trained on full 64 x 32 demo frames, its
        loss on windows of the clean test frames): full frames 1.00; full-width windows 28 / 24 /
        16 rows high 1.35 / 1.63 / 1.97; full-height windows 56 / 48 / 32 px wide 3.06 / 4.09 /
        2.93 (at 128 x 64: 0.94; 1.42 / 1.81 / 1.64; 3.64 / 4.59 / 4.08)."""
        return crop[0], frame[1]


def _batch_width(batch: dict | None, outputs: dict | None) -> int:
    if batch is not None:
        w = batch.get("image_width")
        if isinstance(w, Tensor):
            return int(w.reshape(-1)[0])
        if isinstance(w, list | tuple):
            return int(w[0])
        if w is not None:
            return int(w)
        for key in ("clean", "degraded"):
            if isinstance(batch.get(key), Tensor):
                return int(batch[key].shape[-1])
    if outputs is not None:
        return int(outputs["features"].shape[-1] * 32)
    raise ValueError("cannot tell the image width from the batch")
