"""ShardWriter: what it writes reads back as given, whatever the writer's buffering (the small
datasets' rows staged a chunk at a time, no chunk cache), and its bytes do not depend on it."""

import hashlib
import json

import h5py
import numpy as np
import pytest

import weathergen.shards as shards
from weathergen.boxes import BOX_DTYPE
from weathergen.pipeline import SynthConfig, run
from weathergen.sampling import PARAMS_DTYPE
from weathergen.shards import ShardWriter, check_shard, open_shard

SIZE = (16, 8)  # W, H: tiny images, so that many frames cross the 256-row chunks quickly
VARIANTS = 4
LANES = (6, 5)


def frames(n: int, seed: int = 0) -> list[dict]:
    """``n`` frames of :meth:`ShardWriter.add_frame` arguments: random pixels and depth (some
    of it +inf), a varying number of boxes (0 to 3, so that their rows cross chunk boundaries
    anywhere) and lanes."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    out = []
    for i in range(n):
        depth = rng.uniform(1, 80, (h, w)).astype(np.float32)
        depth[0] = np.inf
        params = np.zeros(VARIANTS, PARAMS_DTYPE)
        params["variant"] = np.arange(VARIANTS)
        params["seed"] = rng.integers(0, 2**32, VARIANTS)
        boxes = np.zeros(i % 4, BOX_DTYPE)
        boxes["bbox"] = rng.uniform(0, 8, (len(boxes), 4))
        boxes["type"] = b"Car"
        out.append(
            dict(
                clean=rng.integers(0, 256, (h, w, 3), np.uint8),
                depth=depth,
                intrinsics=(10.0 + i, 11.0, 8.0, 4.0),
                source=f"frames/{i:05d}.png",
                frame_index=i,
                frame_seed=int(rng.integers(0, 2**63)),
                degraded=[rng.integers(0, 256, (h, w, 3), np.uint8) for _ in range(VARIANTS)],
                params=params,
                depth_gt=np.where(rng.random((h, w)) < 0.1, depth, 0).astype(np.float32),
                lanes=rng.integers(-2, w, LANES, np.int32),
                h_samples=rng.integers(-2, h, LANES[1], np.int32),
                boxes=boxes,
                depth_record={"depth_source": "lidar", "horizon_v": float(i)},
            )
        )
    return out


def write(path, rows: list[dict], compression: str = "zstd") -> None:
    attrs = {
        "split": "train",
        "dataset": "demo",
        "size": np.array(SIZE, np.int64),
        "camera": "{}",
        "config": "{}",
        "version": "test",
    }
    w = ShardWriter(
        path,
        SIZE,
        attrs,
        lanes_shape=LANES,
        with_depth_gt=True,
        compression=compression,
        with_boxes=True,
    )
    for r in rows:
        w.add_frame(**r)
    w.close()


N = 300  # past the first 256-row chunk of every per-frame dataset, and of params at 64 frames


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_every_row_reads_back_as_written_across_chunk_boundaries(tmp_path, compression):
    rows = frames(N)
    path = tmp_path / "train-00000.h5"
    write(path, rows, compression)
    assert check_shard(path, chunks=True) == []
    with open_shard(path) as f:
        assert f["clean"].shape[0] == N and f["degraded"].shape[0] == N * VARIANTS
        np.testing.assert_array_equal(f["clean"][()], np.stack([r["clean"] for r in rows]))
        np.testing.assert_array_equal(
            f["degraded"][()], np.concatenate([np.stack(r["degraded"]) for r in rows])
        )
        for name in ("depth", "depth_gt", "lanes", "h_samples", "intrinsics"):
            want = np.stack([np.asarray(r[name]) for r in rows])
            assert f[name][()].tobytes() == want.astype(f[name].dtype).tobytes(), name
        assert f["frame_index"][()].tolist() == list(range(N))
        assert f["frame_seed"][()].tolist() == [r["frame_seed"] for r in rows]
        assert [s.decode() for s in f["source"][()]] == [r["source"] for r in rows]
        assert f["depth_record"]["horizon_v"].tolist() == [float(i) for i in range(N)]
        assert f["clean_index"][()].tolist() == [i for i in range(N) for _ in range(VARIANTS)]
        params = f["params"][()]
        want = np.concatenate([r["params"] for r in rows])
        assert params["seed"].tolist() == want["seed"].tolist()
        assert params["clean_index"].tolist() == f["clean_index"][()].tolist()
        boxes = f["boxes"][()]
        assert len(boxes) == sum(len(r["boxes"]) for r in rows)
        assert boxes["clean_index"].tolist() == [i for i in range(N) for _ in range(i % 4)]
        want = np.concatenate([r["boxes"]["bbox"] for r in rows])
        np.testing.assert_array_equal(boxes["bbox"], want)


def test_the_bytes_do_not_depend_on_the_chunk_cache(tmp_path, monkeypatch):
    """The writer keeps no chunk cache (speed only): with HDF5's default one, large enough to
    hold every chunk of these tiny images, the file comes out byte for byte the same, because
    each append is flushed to the file at once."""
    rows = frames(70)
    write(tmp_path / "a-00000.h5", rows)
    monkeypatch.setattr(shards, "WRITE_CHUNK_CACHE", 8 << 20)
    write(tmp_path / "b-00000.h5", rows)
    assert (tmp_path / "a-00000.h5").read_bytes() == (tmp_path / "b-00000.h5").read_bytes()


def test_dense_depth_is_stored_shuffled_and_sparse_depth_as_it_is(tmp_path):
    """The byte shuffle before the codec: dense depth compresses ~3.4x instead of ~2.2x; the
    sparse LiDAR depth_gt (97% zeros) compresses better without it (27x against 20x on the
    KITTI sample), so it goes without."""
    write(tmp_path / "train-00000.h5", frames(3))
    with h5py.File(tmp_path / "train-00000.h5") as f:
        assert f["depth"].shuffle and not f["depth_gt"].shuffle
        assert f["depth"].fletcher32 and f["depth_gt"].fletcher32


def test_the_manifest_sha256_is_the_files_and_its_digest_the_shards(tmp_path):
    cfg = SynthConfig(
        dataset="demo", size=(64, 32), shard_size=3, limit=3, dataset_options={"n_frames": 3}
    )
    run(cfg, tmp_path, progress=False)
    doc = json.loads((tmp_path / "manifest.json").read_text())
    assert doc["shards"]
    for e in doc["shards"]:
        path = tmp_path / e["file"]
        assert e["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert e["bytes"] == path.stat().st_size
        with h5py.File(path) as f:
            assert e["content_sha256"] == f.attrs["content_sha256"]
        assert check_shard(path, e) == []


@pytest.mark.parametrize(
    "field, bad, message",
    [
        ("degraded", "one small", r"degraded image 2 is \(7, 16, 3\), the shard's \(8, 16, 3\)"),
        ("clean", "grey", r"clean image is \(8, 16\), the shard's \(8, 16, 3\)"),
        ("depth", "wide", r"depth is \(8, 17\), the shard's \(8, 16\)"),
        ("params", "short", "3 parameter rows for 4 degraded images"),
    ],
)
def test_a_frame_of_the_wrong_shape_is_refused_before_anything_is_written(
    tmp_path, field, bad, message
):
    first, frame = frames(2)
    if field == "degraded":
        frame["degraded"][2] = frame["degraded"][2][:7]
    elif field == "clean":
        frame["clean"] = frame["clean"][..., 0]
    elif field == "depth":
        frame["depth"] = np.pad(frame["depth"], ((0, 0), (0, 1)))
    else:
        frame["params"] = frame["params"][:3]
    w = ShardWriter(
        tmp_path / "s.h5",
        SIZE,
        {"split": "train"},
        lanes_shape=LANES,
        with_depth_gt=True,
        with_boxes=True,
    )
    w.add_frame(**first)
    with pytest.raises(ValueError, match=message) as err:
        w.add_frame(**frame)
    assert str(tmp_path / "s.h5") in str(err.value) or "s.h5" in str(err.value)
    assert w.n_clean == 1 and w.f["clean"].shape[0] == 1 and w.f["degraded"].shape[0] == 4
    w.abort()
