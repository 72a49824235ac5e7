"""Task networks (depth, lane, detection): interface, metrics, label readers, checkpoints, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from enhance.cli.task import task_commands
from enhance.tasks import (
    BoxFolderDataset,
    BoxLabelIndex,
    TaskShardDataset,
    build_task,
    collate,
    freeze,
    list_tasks,
    load_task,
    save_task,
)
from enhance.tasks.boxes import ClassMap, read_coco_json, read_kitti_labels, write_voc_xml
from enhance.tasks.depth import depth_metrics, monodepth2_state_dict
from enhance.tasks.detection import (
    AnchorGenerator,
    DetectionTask,
    batched_nms,
    box_iou,
    coco_map,
    convert_torchvision_keys,
    default_anchor_sizes,
    nms,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_registry():
    assert list_tasks() == ["depth", "detection", "lane"]
    with pytest.raises(KeyError):
        build_task("segmentation")


# ------------------------------------------------------------------------------------ depth


def numpy_depth_errors(gt, pred, median=False):
    """A direct NumPy restatement of Monodepth2's evaluation (per image, then the mean)."""
    rows = []
    for g, p in zip(gt, pred, strict=True):
        h, w = g.shape
        m = (g > 1e-3) & (g < 80)
        crop = np.zeros_like(m)
        crop[
            int(0.40810811 * h) : int(0.99189189 * h), int(0.03594771 * w) : int(0.96405229 * w)
        ] = 1
        m &= crop
        gv, pv = g[m], p[m]
        if median:
            pv = pv * np.median(gv) / np.median(pv)
        pv = np.clip(pv, 1e-3, 80)
        r = np.maximum(gv / pv, pv / gv)
        rows.append(
            [
                np.mean(np.abs(gv - pv) / gv),
                np.mean((gv - pv) ** 2 / gv),
                np.sqrt(np.mean((gv - pv) ** 2)),
                np.sqrt(np.mean((np.log(gv) - np.log(pv)) ** 2)),
                np.mean(r < 1.25),
                np.mean(r < 1.25**2),
                np.mean(r < 1.25**3),
            ]
        )
    return np.mean(rows, axis=0)


@pytest.mark.parametrize("median", [False, True])
def test_depth_metrics_match_numpy(median):
    rng = np.random.default_rng(0)
    gt = [rng.uniform(1, 100, (37, 123)) * (rng.random((37, 123)) < 0.3) for _ in range(3)]
    pred = [np.clip(g * rng.uniform(0.7, 1.4, g.shape) + 0.5, 0.01, 120) for g in gt]
    got = depth_metrics(pred, gt, crop="garg", median_scaling=median)
    ref = numpy_depth_errors(gt, pred, median)
    keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
    np.testing.assert_allclose([got[k] for k in keys], ref, rtol=1e-10)
    assert got["n_images"] == 3
    perfect = depth_metrics(gt, gt)
    assert perfect["rmse"] == 0 and perfect["a1"] == 1


def test_depth_task_forward_loss_predict(shards):
    task = build_task("depth")
    ds = TaskShardDataset(shards, task, "train", limit=2)
    batch = collate([ds[0], ds[1]])
    # demo shards have no LiDAR: the dense depth is the ground truth, +inf sky -> 0 (none)
    s = ds.shards.sample(0)
    assert "depth_gt" not in s
    gt = batch["depth_gt"][0, 0].numpy()
    assert np.array_equal(gt > 0, np.isfinite(s["depth"]))
    x = batch["clean"].requires_grad_(True)
    out, f = task.last_features(x)
    assert [d.shape[-2:] for d in out["disp"]] == [(32, 64), (16, 32), (8, 16), (4, 8)]
    assert f.shape == (2, 16, 32, 64) and task.feature_channels == 16
    loss = task.loss(out, batch)
    assert torch.isfinite(loss)
    loss.backward()
    assert x.grad is not None and next(task.network.parameters()).grad is not None
    preds = task.predict(out, batch)
    res = task.metric([preds], [task.labels_only(batch)])
    assert res["n_images"] == 2 and np.isfinite(res["rmse"])


def test_monodepth2_keys_load():
    task = build_task("depth")
    sd = task.state_dict()
    enc = {k[len("encoder.") :]: v for k, v in sd.items() if k.startswith("encoder.")}
    dec = {k[len("decoder.") :]: v for k, v in sd.items() if k.startswith("decoder.")}
    assert all(k.startswith("encoder.") for k in enc)  # Monodepth2: encoder.conv1.weight ...
    assert "decoder.0.conv.conv.weight" in dec and "decoder.13.conv.weight" in dec
    enc["encoder.fc.weight"] = torch.zeros(1000, 512)  # Monodepth2's files carry these
    enc["encoder.fc.bias"] = torch.zeros(1000)
    merged = monodepth2_state_dict({**enc, "height": 192, "width": 640}, dec)
    assert set(merged) == set(sd)
    other = build_task("depth")
    other.load_state_dict({"encoder": enc, "depth": dec})
    for k, v in other.state_dict().items():
        assert torch.equal(v, sd[k]), k


# ------------------------------------------------------------------------------------- lane


def test_lane_task_targets_and_predictions(shards):
    task = build_task("lane", hidden=32)
    ds = TaskShardDataset(shards, task, "test", limit=2)
    batch = collate([ds[0], ds[1]])
    out, f = task.last_features(batch["clean"])
    assert out["logits"].shape == (2, 6, 56, 65) and f.shape[1] == 8
    assert torch.isfinite(task.loss(out, batch))
    preds = task.predict(out, batch)
    assert all(len(lane) == 56 for p in preds for lane in p["lanes"])
    # perfect logits -> accuracy 1 through the whole predict / metric path
    tgt = task._targets(batch, 64, "cpu")
    perfect = {"logits": torch.nn.functional.one_hot(tgt, 65).float() * 50, "features": f}
    xs = task.predict(perfect, batch)
    res = task.metric([xs], [task.labels_only(batch)])
    assert res == {"accuracy": 1.0, "fp": 0.0, "fn": 0.0, "n_images": 2}


def test_flip_keeps_labels_consistent(shards):
    task = build_task("lane", hidden=32)
    ds = TaskShardDataset(shards, task, "train", limit=4, flip=True, seed=3)
    plain = TaskShardDataset(shards, task, "train", limit=4)
    flipped = 0
    for i in range(4):
        a, b = ds[i], plain[i]
        if torch.equal(a["clean"], b["clean"]):
            continue
        flipped += 1
        assert torch.equal(a["clean"], b["clean"].flip(-1))
        la, lb = a["lanes"], b["lanes"]
        assert torch.equal(la[lb >= 0], 63 - lb[lb >= 0])
    assert flipped > 0


# -------------------------------------------------------------------------------- detection


def test_retinanet_matches_torchvision_layout():
    t = DetectionTask(preset="torchvision-coco")
    assert sum(p.numel() for p in t.network.parameters()) == 34_014_999  # torchvision's count
    sd = t.network.state_dict()
    shapes = {
        "backbone.body.conv1.weight": (64, 3, 7, 7),
        "backbone.body.bn1.running_var": (64,),
        "backbone.body.layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "backbone.body.layer4.2.conv3.weight": (2048, 512, 1, 1),
        "backbone.fpn.inner_blocks.0.0.weight": (256, 512, 1, 1),
        "backbone.fpn.layer_blocks.2.0.weight": (256, 256, 3, 3),
        "backbone.fpn.extra_blocks.p6.weight": (256, 256, 3, 3),
        "backbone.fpn.extra_blocks.p7.bias": (256,),
        "head.classification_head.conv.3.0.weight": (256, 256, 3, 3),
        "head.classification_head.cls_logits.weight": (819, 256, 3, 3),
        "head.regression_head.bbox_reg.weight": (36, 256, 3, 3),
    }
    for k, s in shapes.items():
        assert tuple(sd[k].shape) == s, k
    assert not any("num_batches_tracked" in k for k in sd)
    assert len(sd) == 301
    # FrozenBatchNorm2d (torchvision's pretrained layout) <-> BatchNorm2d state dicts load both ways
    a = build_task("detection", norm="frozen", fpn_channels=32)
    b = build_task("detection", norm="batch", fpn_channels=32)
    b.load_state_dict(a.state_dict())
    a.load_state_dict(b.state_dict())
    old = {"backbone.fpn.inner_blocks.1.weight": 1, "head.regression_head.conv.6.bias": 2}
    assert convert_torchvision_keys(old) == {
        "backbone.fpn.inner_blocks.1.0.weight": 1,
        "head.regression_head.conv.3.0.bias": 2,
    }


def test_anchors_like_torchvision():
    sizes = default_anchor_sizes()
    assert sizes[0] == (32, 40, 50)
    gen = AnchorGenerator(sizes, ((0.5, 1.0, 2.0),) * 5)
    assert gen.cell_anchors[0][:3].tolist() == [
        [-23.0, -11.0, 23.0, 11.0],
        [-28.0, -14.0, 28.0, 14.0],
        [-35.0, -18.0, 35.0, 18.0],
    ]
    a = gen((64, 64), [(8, 8), (4, 4), (2, 2), (1, 1), (1, 1)], "cpu", torch.float32)
    assert a.shape == (9 * (64 + 16 + 4 + 1 + 1), 4)
    assert a[9].tolist() == [-15.0, -11.0, 31.0, 11.0]  # second cell: shifted by stride 8


def test_nms_against_brute_force():
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(60, 2, generator=g) * 50
    wh = torch.rand(60, 2, generator=g) * 20 + 5
    boxes = torch.cat([xy, xy + wh], 1)
    scores = torch.rand(60, generator=g)
    keep = nms(boxes, scores, 0.3)
    order = scores.argsort(descending=True).tolist()
    ref, dead = [], set()
    iou = box_iou(boxes, boxes)
    for i in order:
        if i in dead:
            continue
        ref.append(i)
        dead |= {j for j in order if iou[i, j] > 0.3}
    assert keep.tolist() == ref
    labels = torch.arange(60) % 2
    kb = batched_nms(boxes, scores, labels, 0.3)
    for c in (0, 1):
        idx = torch.where(labels == c)[0]
        ref_c = idx[nms(boxes[idx], scores[idx], 0.3)].tolist()
        assert sorted(i for i in kb.tolist() if labels[i] == c) == sorted(ref_c)


def _det_batch():
    img = torch.rand(2, 3, 64, 64)
    boxes = [
        {
            "boxes": torch.tensor([[8.0, 10.0, 40.0, 42.0]]),
            "labels": torch.tensor([0]),
            "iscrowd": torch.tensor([False]),
        },
        {
            "boxes": torch.zeros(0, 4),
            "labels": torch.zeros(0, dtype=torch.int64),
            "iscrowd": torch.zeros(0, dtype=torch.bool),
        },
    ]
    return {"clean": img, "degraded": img, "boxes": boxes}


def test_retinanet_forward_loss_predict():
    torch.manual_seed(0)
    task = build_task("detection", fpn_channels=64, score_thresh=0.0)
    batch = _det_batch()
    out, f = task.last_features(batch["clean"])
    n_anchor = 9 * (64 + 16 + 4 + 1 + 1)
    assert out["cls_logits"].shape == (2, n_anchor, 6)
    assert out["bbox_regression"].shape == (2, n_anchor, 4)
    assert f.shape == (2, 64, 8, 8)
    loss = task.loss(out, batch)
    # focal loss at the prior 0.01 and an untrained regressor: finite, positive
    assert torch.isfinite(loss) and loss > 0
    loss.backward()
    assert task.network.head.regression_head.bbox_reg.weight.grad.abs().sum() > 0
    preds = task.predict(out, batch)
    assert len(preds) == 2 and len(preds[0]["boxes"]) <= 300
    assert preds[0]["boxes"].shape[1] == 4 and (preds[0]["labels"] < 6).all()
    # a step of Adam lowers the loss on this batch
    opt = torch.optim.Adam(task.network.parameters(), lr=1e-3)
    opt.step()
    assert task.loss(task(batch["clean"]), batch) < loss


def test_map_of_perfect_predictions_is_one():
    targets = [
        {
            "boxes": np.array([[10, 10, 50, 60], [70, 20, 90, 40.0]]),
            "labels": np.array([0, 2]),
            "iscrowd": np.array([False, False]),
        },
        {
            "boxes": np.array([[5, 5, 30, 30.0]]),
            "labels": np.array([1]),
            "iscrowd": np.array([False]),
        },
    ]
    perfect = [
        {"boxes": t["boxes"], "labels": t["labels"], "scores": np.ones(len(t["labels"]))}
        for t in targets
    ]
    res = coco_map(perfect, targets, 3)
    assert res["map"] == pytest.approx(1.0) and res["map50"] == pytest.approx(1.0)
    shifted = [dict(p, boxes=p["boxes"] + 6) for p in perfect]
    worse = coco_map(shifted, targets, 3)
    assert worse["map"] < 0.9
    assert (
        coco_map([{"boxes": np.zeros((0, 4)), "labels": [], "scores": []}] * 2, targets, 3)["map"]
        == 0.0
    )


def test_map_of_a_ranked_list_with_a_known_answer():
    """One class, two cars; detections ranked TP (0.9), FP (0.8), TP (0.7) -> precision 1, 1/2,
    2/3 at recall 1/2, 1/2, 1.  COCO interpolates (the best precision at any recall >= r) over
    101 recall points: 51 points at 1, 50 at 2/3, AP = (51 + 100/3) / 101 at every IoU for
    exact boxes.  With the second car's box cut to IoU 0.62 it is a hit only at IoU 0.5, 0.55
    and 0.6; at the 7 stricter thresholds AP = 51/101 (recall stops at 1/2)."""
    gt = [{"boxes": np.array([[0, 0, 40, 40], [100, 0, 200, 100.0]]), "labels": [0, 0]}]
    gt[0]["iscrowd"] = np.array([False, False])
    fp = [300, 300, 340, 340.0]
    for second, ap50, ap in (
        ([100, 0, 200, 100.0], (51 + 100 / 3) / 101, (51 + 100 / 3) / 101),
        ([100, 0, 200, 62.0], (51 + 100 / 3) / 101, (3 * (51 + 100 / 3) + 7 * 51) / 1010),
    ):
        pred = [
            {
                "boxes": np.array([[0, 0, 40, 40.0], fp, second]),
                "scores": np.array([0.9, 0.8, 0.7]),
                "labels": np.array([0, 0, 0]),
            }
        ]
        res = coco_map(pred, gt, 1)
        assert res["map50"] == pytest.approx(ap50, abs=1e-6)
        assert res["map"] == pytest.approx(ap, abs=1e-6)


def test_box_readers(tmp_path):
    (tmp_path / "kitti").mkdir()
    (tmp_path / "kitti" / "000001.txt").write_text(
        "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n"
        "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n"
        "Pedestrian 0.00 0 0.21 423.17 173.67 433.17 224.03 1.60 0.38 0.30 -5.86 1.71 23.55 -0.04\n"
    )
    lab = read_kitti_labels(tmp_path / "kitti" / "000001.txt")
    assert lab.names == ["car", "pedestrian"] and lab.size is None
    cm = ClassMap()
    t = cm.target(lab)
    assert t["labels"].tolist() == [0, 1]  # pedestrian -> person
    idx = BoxLabelIndex(tmp_path / "kitti")
    got = idx.lookup("training/image_2/000001.png", (621, 375))
    np.testing.assert_allclose(got.boxes[0], [293.505, 173.33, 307.06, 200.12], rtol=1e-5)
    assert idx.lookup("training/image_2/000002.png") is None

    (tmp_path / "voc").mkdir()
    write_voc_xml(
        tmp_path / "voc" / "a.xml",
        "a.jpg",
        (200, 100),
        [("motorbike", (10, 20, 50, 60), False), ("car", (0, 0, 20, 10), True)],
    )
    v = BoxLabelIndex(tmp_path / "voc").lookup("x/a.png", (100, 50))
    np.testing.assert_allclose(v.boxes, [[5, 10, 25, 30], [0, 0, 10, 5]])
    assert v.ignore.tolist() == [False, True]
    assert cm.target(v)["labels"].tolist() == [4, 0]

    coco = {
        "images": [{"id": 7, "file_name": "dir/b.jpg", "width": 64, "height": 32}],
        "annotations": [{"image_id": 7, "category_id": 3, "bbox": [1, 2, 10, 20], "iscrowd": 0}],
        "categories": [{"id": 3, "name": "car"}],
    }
    (tmp_path / "c.json").write_text(json.dumps(coco))
    assert read_coco_json(tmp_path / "c.json")["dir/b.jpg"].boxes.tolist() == [[1, 2, 11, 22]]
    c = BoxLabelIndex(tmp_path / "c.json").lookup("root/dir/b.png", (128, 64))
    assert c.boxes.tolist() == [[2, 4, 22, 44]]


# --------------------------------------------------------------- freezing and checkpoints


def test_freeze_passes_gradient_to_input_only():
    task = freeze(build_task("lane", hidden=32))
    x = torch.rand(1, 3, 64, 128, requires_grad=True)
    out, f = task.last_features(x)
    (out["logits"].sum() + f.sum()).backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in task.network.parameters())
    task.train()
    assert not task.network.training  # a frozen network stays in eval mode


def test_task_checkpoint_and_plain_state_dict(tmp_path):
    task = build_task("lane", hidden=32)
    save_task(task, tmp_path / "t.pt")
    obj = torch.load(tmp_path / "t.pt", weights_only=True)
    assert obj["format"] == "enhance-task-1"
    again = load_task(tmp_path / "t.pt")
    assert again.kwargs == task.kwargs
    torch.save(task.state_dict(), tmp_path / "plain.pt")
    plain = load_task(tmp_path / "plain.pt", "lane", hidden=32)
    for k, v in plain.state_dict().items():
        assert torch.equal(v, task.state_dict()[k])
    with pytest.raises(ValueError):
        load_task(tmp_path / "plain.pt")  # a plain state dict needs the task name


def test_a_corrupt_task_checkpoint_is_refused_naming_the_file(tmp_path):
    """Task checkpoints carry a SHA-256 (enhance.engine.checkpoint's reader checks it, as for
    training checkpoints): a changed weight is an error naming the file, not a silently
    different task network."""
    task = build_task("lane", hidden=32)
    path = tmp_path / "t.pt"
    save_task(task, path)
    obj = torch.load(path, weights_only=True)
    assert isinstance(obj["sha256"], str) and len(obj["sha256"]) == 64
    key = next(k for k, v in obj["state_dict"].items() if v.is_floating_point())
    obj["state_dict"][key] += 1.0
    torch.save(obj, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"bad\.pt: checksum mismatch"):
        load_task(tmp_path / "bad.pt", "lane")
    del obj["sha256"]  # a task checkpoint written before the digest: read as before
    torch.save(obj, tmp_path / "old.pt")
    assert load_task(tmp_path / "old.pt").name == "lane"


def test_eval_task_cli_with_plain_state_dict_and_enhancer(shards, tmp_path):
    from enhance.models import build

    task = build_task("lane", hidden=32)
    torch.save(task.state_dict(), tmp_path / "lane_sd.pt")
    enh = build("ours33", stages=1)
    torch.save(
        {"model": "ours33", "model_kwargs": {"stages": 1}, "state_dict": enh.state_dict()},
        tmp_path / "enh.pt",
    )
    out = tmp_path / "res.json"
    args = [
        "eval-task",
        str(shards),
        "--task",
        "lane",
        "--task-checkpoint",
        str(tmp_path / "lane_sd.pt"),
        "--task-kwargs",
        '{"hidden": 32}',
        "--limit",
        "2",
        "--input",
        "degraded",
        "--input",
        "clean",
        "--enhancer",
        str(tmp_path / "enh.pt"),
        "--out",
        str(out),
        "--lane-json",
        str(tmp_path / "lj"),
    ]
    r = CliRunner().invoke(task_commands, args)
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert list(doc["rows"]) == ["degraded", "clean", "ours33 (enh.pt)"]
    assert all(row["n"] == 2 for row in doc["rows"].values())
    assert "| clean |" in out.with_suffix(".md").read_text()
    # the official-format files re-score to the same numbers, at the width they record (64 px:
    # lane-eval scored them at 1280 px unless told, 0.7498 against eval-task's 0.7057)
    files = [str(tmp_path / "lj" / "pred_clean.json"), str(tmp_path / "lj" / "gt.json")]
    for extra in ([], ["--image-width", "64"]):
        r = CliRunner().invoke(task_commands, ["lane-eval", *files, *extra])
        assert r.exit_code == 0, r.output
        assert "lanes at 64 px wide: threshold 1 px" in r.stderr
        scores = dict(line.split() for line in r.stdout.splitlines())
        for key, metric in (("Accuracy", "accuracy"), ("FP", "fp"), ("FN", "fn")):
            assert float(scores[key]) == pytest.approx(doc["rows"]["clean"][metric], abs=1e-6)
    r = CliRunner().invoke(task_commands, ["lane-eval", *files, "--image-width", "1280"])
    assert r.exit_code == 1
    assert "--image-width 1280:" in r.output and "records its lanes at 64 px wide" in r.output


def test_detection_needs_boxes_and_rid_folder(shards, tmp_path, monkeypatch):
    r = CliRunner().invoke(
        task_commands,
        ["pretrain-task", str(shards), "--task", "detection", "--out", str(tmp_path / "run")],
    )
    assert r.exit_code != 0 and "--boxes" in r.output
    # an RID-style folder: real images + VOC XML, no clean pair
    from weathergen.imageio import write_png

    root = tmp_path / "rid"
    (root / "JPEGImages").mkdir(parents=True)
    (root / "Annotations").mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        write_png(root / "JPEGImages" / f"{i}.png", rng.integers(0, 255, (40, 60, 3), np.uint8))
        write_voc_xml(
            root / "Annotations" / f"{i}.xml",
            f"{i}.png",
            (60, 40),
            [("car", (5, 5, 40, 30), False)],
        )
    ds = BoxFolderDataset(root, size=(64, 64))
    item = ds[0]
    assert item["degraded"].shape == (3, 64, 64) and "clean" not in item
    np.testing.assert_allclose(
        item["boxes"]["boxes"][0].numpy(), [5 * 64 / 60, 8, 40 * 64 / 60, 48], rtol=1e-5
    )
    task = build_task("detection", fpn_channels=32)
    torch.save(task.state_dict(), tmp_path / "det.pt")
    args = [
        "eval-task",
        str(root),
        "--task",
        "detection",
        "--task-checkpoint",
        str(tmp_path / "det.pt"),
        "--task-kwargs",
        '{"fpn_channels": 32}',
        "--out",
        str(tmp_path / "rid.json"),
    ]
    # predictions with a known answer: image 0's car found (score 0.9); image 1's found
    # (0.5) behind a false alarm (0.95).  Ranked: FP, TP, TP -> precision 0, 1/2, 2/3 at recall
    # 0, 1/2, 1; interpolated, 2/3 at every recall: AP = 2/3 at every IoU threshold.
    from enhance.tasks.detection import DetectionTask

    def known(self, outputs, batch=None):
        out = []
        for t in self.targets(batch):
            i = len(known.seen)
            known.seen.append(i)
            boxes, scores = t["boxes"], [0.9]
            if i == 1:
                boxes, scores = np.concatenate([[[44.0, 50, 60, 62]], boxes]), [0.95, 0.5]
            out.append({"boxes": boxes, "scores": np.array(scores), "labels": [0] * len(boxes)})
        return out

    known.seen = []
    monkeypatch.setattr(DetectionTask, "predict", known)
    r = CliRunner().invoke(task_commands, args)
    assert r.exit_code == 0, r.output
    row = json.loads((tmp_path / "rid.json").read_text())["rows"]["degraded"]
    assert row["n_gt"] == 2 and known.seen == [0, 1]
    assert row["map"] == pytest.approx(2 / 3) and row["map50"] == pytest.approx(2 / 3)


def test_pretrain_task_cli_then_eval(shards, tmp_path):
    runner = CliRunner()
    r = runner.invoke(
        task_commands,
        [
            "pretrain-task",
            str(shards),
            "--task",
            "lane",
            "--out",
            str(tmp_path / "lane"),
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--task-kwargs",
            '{"hidden": 32}',
            "--eval-limit",
            "2",
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "lane" / "metrics.md").is_file()
    ck = torch.load(tmp_path / "lane" / "task.pt", weights_only=True)
    assert ck["task"] == "lane" and json.loads(ck["task_kwargs"])["hidden"] == 32
    log = json.loads((tmp_path / "lane" / "log.json").read_text())
    assert log["n_clean_frames"] == 4  # each clean frame once, not its 4 degraded variants
    # detection on the shards with VOC boxes found by each frame's source path
    boxes = tmp_path / "boxes"
    plain = TaskShardDataset(shards, build_task("lane", hidden=32), "train")
    for i in plain.indices[:6]:
        src = plain.source(i)
        (boxes / src).parent.mkdir(parents=True, exist_ok=True)
        write_voc_xml(
            (boxes / src).with_suffix(".xml"), src, (64, 32), [("car", (10, 8, 40, 30), False)]
        )
    det = build_task("detection", fpn_channels=32)
    ds = TaskShardDataset(shards, det, "train", boxes=BoxLabelIndex(boxes))
    labelled = {plain.source(i) for i in plain.indices[:6]}
    assert len(ds) == 4 * len(labelled)  # 4 degraded variants per labelled clean frame
    assert ds[0]["boxes"]["labels"].tolist() == [0]
    with pytest.raises(ValueError, match="box labels"):
        TaskShardDataset(shards, det, "train")
    r = runner.invoke(
        task_commands,
        [
            "pretrain-task",
            str(shards),
            "--task",
            "detection",
            "--boxes",
            str(boxes),
            "--out",
            str(tmp_path / "det"),
            "--steps",
            "1",
            "--batch-size",
            "2",
            "--task-kwargs",
            '{"fpn_channels": 32}',
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "no evaluation" in r.output  # the test split has no boxes here
    r = runner.invoke(
        task_commands,
        [
            "eval-task",
            str(shards),
            "--task",
            "detection",
            "--task-checkpoint",
            str(tmp_path / "det" / "task.pt"),
            "--boxes",
            str(boxes),
            "--split",
            "train",
            "--input",
            "clean",
            "--out",
            str(tmp_path / "det.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    row = json.loads((tmp_path / "det.json").read_text())["rows"]["clean"]
    assert row["n_gt"] == len(ds)
