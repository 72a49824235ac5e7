"""One crop-and-flip that moves images, depth maps, lanes and boxes together (enhance.augment),
and the shard datasets that draw it from (seed, epoch, index)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from enhance.augment import CropFlip, Window, apply_to_labels, crop_size
from enhance.data import PairDataset
from enhance.tasks import BoxLabelIndex, TaskShardDataset, build_task
from enhance.tasks.boxes import write_voc_xml

pytestmark = pytest.mark.usefixtures("one_thread")

H, W = 40, 60
BOX = (20, 10, 30, 18)  # x1, y1, x2, y2 px: marker pixels [10:18, 20:30]
BOX_RGB = (255, 0, 0)
LANE_Y, LANE_X, LANE_RGB = 25, 45, (0, 255, 0)
DEPTH_Y, DEPTH_X, DEPTH_RGB, DEPTH_M = 30, 12, (0, 0, 255), 7.0


def marked_frame():
    """An image with three markers and the labels that point at them: a box, one lane point at
    row ``LANE_Y`` (other rows empty), one valid depth pixel (the rest 0 = none)."""
    img = np.zeros((H, W, 3), np.uint8)
    x1, y1, x2, y2 = BOX
    img[y1:y2, x1:x2] = BOX_RGB
    img[LANE_Y, LANE_X] = LANE_RGB
    img[DEPTH_Y, DEPTH_X] = DEPTH_RGB
    rows = torch.arange(5, H, 5, dtype=torch.int64)  # 5, 10, ..., 35
    lanes = torch.full((2, len(rows)), -2, dtype=torch.int64)
    lanes[0, rows == LANE_Y] = LANE_X
    depth = torch.zeros(1, H, W)
    depth[0, DEPTH_Y, DEPTH_X] = DEPTH_M
    labels = {
        "boxes": {
            "boxes": torch.tensor([BOX], dtype=torch.float32),
            "labels": torch.tensor([3]),
            "iscrowd": torch.tensor([False]),
        },
        "lanes": lanes,
        "h_samples": rows,
        "image_width": W,
        "depth_gt": depth,
    }
    return img, labels


KINDS = {"boxes": "boxes", "lanes": "lanes", "image_width": "width", "depth_gt": "mask"}


def where(img: np.ndarray, rgb) -> np.ndarray:
    return np.all(img == np.array(rgb, np.uint8), axis=-1)


def test_crop_and_flips_move_every_label_with_the_content_it_marks():
    img, labels = marked_frame()
    t = CropFlip((24, 36), hflip=True, vflip=True)
    seen = {"box": 0, "lane": 0, "depth": 0, "hflip": 0, "vflip": 0}
    for seed in range(60):
        p = t.get_params(np.random.default_rng(seed), img.shape)
        out = t.apply(img, p)
        lab = apply_to_labels(labels, KINDS, p)
        assert out.shape == (24, 36, 3) and lab["image_width"] == 36
        seen["hflip"] += p.hflip
        seen["vflip"] += p.vflip
        # the box covers exactly the marker pixels left in the window (clipped to it)
        marker = where(out, BOX_RGB)
        b = lab["boxes"]
        if marker.any():
            seen["box"] += 1
            assert b["labels"].tolist() == [3] and b["iscrowd"].tolist() == [False]
            x1, y1, x2, y2 = (int(v) for v in b["boxes"][0])
            inside = np.zeros_like(marker)
            inside[y1:y2, x1:x2] = True
            assert np.array_equal(inside, marker), (seed, p)
        else:
            assert len(b["boxes"]) == len(b["labels"]) == len(b["iscrowd"]) == 0
        # the lane point lands on its marker; rows outside the window become padding
        ys = lab["h_samples"]
        valid = ys >= 0
        assert torch.all((ys[valid] >= 0) & (ys[valid] < 24))
        assert torch.all(lab["lanes"][:, ~valid] == -2)
        pts = [
            (int(ys[j]), int(lab["lanes"][0, j])) for j in range(len(ys)) if lab["lanes"][0, j] >= 0
        ]
        if where(out, LANE_RGB).any():
            seen["lane"] += 1
            assert len(pts) == 1 and where(out, LANE_RGB)[pts[0]], (seed, p)
        else:
            assert pts == []
        # the depth pixel keeps its value at its marker; everything else stays invalid
        d = lab["depth_gt"][0].numpy()
        assert d.shape == (24, 36)
        assert np.array_equal(d == DEPTH_M, where(out, DEPTH_RGB)) and set(np.unique(d)) <= {0, 7}
        seen["depth"] += bool((d > 0).any())
    assert all(v > 5 for v in seen.values()), seen


def test_boxes_clip_to_the_window_and_drop_what_leaves_it_with_their_entries():
    target = {
        "boxes": torch.tensor([[0, 0, 10, 10], [8, 2, 30, 12], [40, 0, 50, 5], [19.5, 0, 25, 9]]),
        "labels": torch.tensor([0, 1, 2, 3]),
        "iscrowd": torch.tensor([False, True, False, False]),
    }
    p = Window(y=1, x=5, height=10, width=15, cropped=True, hflip=False, vflip=False)
    out = CropFlip.apply_to_boxes(target, p)
    # [0,0,10,10] -> [0,0,5,9]; [8,2,30,12] -> [3,1,15,10]; [40..] falls out; the last keeps
    # 0.5 px of width (19.5 -> 14.5, clipped at 15): under 1 px, dropped
    assert out["boxes"].tolist() == [[0, 0, 5, 9], [3, 1, 15, 10]]
    assert out["labels"].tolist() == [0, 1] and out["iscrowd"].tolist() == [False, True]
    flipped = CropFlip.apply_to_boxes(target, Window(1, 5, 10, 15, True, True, False))
    assert flipped["boxes"].tolist() == [[10, 0, 15, 9], [0, 1, 12, 10]]  # x1' = w - x2


def test_lanes_shift_mark_points_outside_invalid_and_flip():
    lanes = torch.tensor([[2, 10, 30, -2], [-2, 19, 21, 25]])
    rows = torch.tensor([3, 6, 9, 12])
    p = Window(y=4, x=10, height=7, width=12, cropped=True, hflip=False, vflip=False)
    got, ys = CropFlip.apply_to_lanes(lanes, rows, p)
    assert ys.tolist() == [-2, 2, 5, -2]  # y 3 and 12 leave the window [4, 11): padding
    assert got.tolist() == [[-2, 0, -2, -2], [-2, 9, 11, -2]]  # x 30 -> 20 >= 12: none
    got, _ = CropFlip.apply_to_lanes(lanes, rows, Window(4, 10, 7, 12, True, True, False))
    assert got.tolist() == [[-2, 11, -2, -2], [-2, 2, 0, -2]]  # x -> w - 1 - x


def test_crop_size_is_the_one_full_frame_rule(shards):
    assert crop_size(None) is None and crop_size(0) is None
    assert crop_size(32) == (32, 32) and crop_size((16, 40)) == (16, 40)
    # what enhance train --crop 0 hands the datasets: full frames
    assert PairDataset(shards, "train", crop=0)[0][0].shape[-2:] == (32, 64)
    task = TaskShardDataset(shards, build_task("lane", hidden=32), "train", crop=0)
    assert task[0]["clean"].shape[-2:] == (32, 64)


def test_same_seed_epoch_index_same_draw_and_one_draw_for_both_datasets(shards):
    task = build_task("depth")
    ds = TaskShardDataset(shards, task, "train", crop=(16, 40), flip=True, seed=4)
    again = TaskShardDataset(shards, task, "train", crop=(16, 40), flip=True, seed=4)
    for key in [(0, 0), (1, 0), (3, 5)]:
        a, b = ds[key], again[key]
        for k in ("clean", "degraded", "depth_gt"):
            assert torch.equal(a[k], b[k]), (key, k)
    epochs = {ds.draw(e, 0, (32, 64, 3)) for e in range(8)}
    assert len(epochs) > 1  # a new window / flip each epoch
    # no flips: the task dataset cuts the very window the pair dataset cuts for that triple
    crop_only = TaskShardDataset(shards, task, "train", crop=(16, 40), seed=4)
    pairs = PairDataset(shards, "train", crop=(16, 40), seed=4)
    for key in [(0, 1), (2, 7)]:
        assert torch.equal(crop_only[key]["clean"], pairs[key][1])
        assert torch.equal(crop_only[key]["degraded"], pairs[key][0])


def test_task_items_are_the_full_items_cut_at_the_drawn_window(shards):
    task = build_task("depth")
    full = TaskShardDataset(shards, task, "train", limit=6)
    ds = TaskShardDataset(shards, task, "train", limit=6, crop=(16, 40), flip=True, seed=1)
    flipped = 0
    for i in range(6):
        a, b = ds[(2, i)], full[(2, i)]
        p = ds.draw(2, b["index"], (32, 64, 3))
        flipped += p.hflip
        for k in ("clean", "degraded", "depth_gt"):
            want = b[k][..., p.y : p.y + 16, p.x : p.x + 40]
            assert torch.equal(a[k], want.flip(-1) if p.hflip else want), (i, k)
    assert 0 < flipped < 6


def test_lane_windows_keep_the_full_width(shards):
    lane = build_task("lane", hidden=32)
    full = TaskShardDataset(shards, lane, "train", limit=4)
    ds = TaskShardDataset(shards, lane, "train", limit=4, crop=20, flip=True, seed=2)
    assert ds.crop == (20, 64)  # 20 rows of the full 64 px width
    for i in range(4):
        a, b = ds[(0, i)], full[(0, i)]
        p = ds.draw(0, b["index"], (32, 64, 3))
        assert a["clean"].shape[-2:] == (20, 64) and a["image_width"] == 64
        # same R rows: those in the window shifted up by its top, the others padding
        inside = (b["h_samples"] >= p.y) & (b["h_samples"] < p.y + 20)
        assert torch.equal(a["h_samples"], torch.where(inside, b["h_samples"] - p.y, -2))
        want = torch.where(inside[None], b["lanes"], -2)
        want = torch.where((want >= 0) & p.hflip, 63 - want, want)
        assert torch.equal(a["lanes"], want)
    # the head takes the cropped batch: one target per row, cells of the input's width
    from enhance.tasks import collate

    batch = collate([ds[(0, i)] for i in range(2)])
    out = lane(batch["clean"])
    assert out["logits"].shape[2] == batch["lanes"].shape[-1]
    assert torch.isfinite(lane.loss(out, batch))


def test_detection_boxes_follow_the_crop(shards, tmp_path):
    plain = TaskShardDataset(shards, build_task("depth"), "train")
    for i in plain.indices[:8]:
        src = plain.source(i)
        (tmp_path / src).parent.mkdir(parents=True, exist_ok=True)
        write_voc_xml(
            (tmp_path / src).with_suffix(".xml"), src, (64, 32), [("car", (10, 8, 40, 30), False)]
        )
    det = build_task("detection", fpn_channels=32)
    full = TaskShardDataset(shards, det, "train", boxes=BoxLabelIndex(tmp_path))
    ds = TaskShardDataset(
        shards, det, "train", crop=(16, 24), flip=True, seed=0, boxes=BoxLabelIndex(tmp_path)
    )
    for i in range(len(ds)):
        a, b = ds[(0, i)], full[(0, i)]
        p = ds.draw(0, b["index"], (32, 64, 3))
        want = CropFlip.apply_to_boxes(b["boxes"], p)
        assert torch.equal(a["boxes"]["boxes"], want["boxes"])
        assert torch.equal(a["boxes"]["labels"], want["labels"])
        assert a["clean"].shape[-2:] == (16, 24)
