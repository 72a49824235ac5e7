"""weathergen.transforms: the weather as a transform (issue 28, part 3).

The transform is the shard path's sampling and renderer, so for the same parameters it must give
the bytes ``weathergen synth`` stored; it is deterministic given a seed; the online dataset draws
new weather each epoch and the same weather for the same (seed, epoch, index) wherever it runs.
"""

from __future__ import annotations

import pickle
from dataclasses import replace

import numpy as np
import pytest

from weathergen.datasets.demo import DemoDataset
from weathergen.depth.monocular import monocular_depth
from weathergen.sampling import SamplingConfig, from_row
from weathergen.shards import open_shards
from weathergen.transforms import (
    FrameList,
    OnlineWeather,
    ShardFrames,
    WeatherTransform,
    default_camera,
    params_dict,
)


@pytest.fixture(scope="module")
def frame():
    return DemoDataset("test", (128, 64), n_frames=1).load(0)


def test_transform_reproduces_every_shard_image_bit_for_bit(demo_shards):
    """Each stored params row, rendered by the transform on the shard's clean frame, depth and
    camera, is the degraded image synth wrote: exactly (no tolerance), since both run the same
    FrameRenderer on the same float32 depth. And the shard's frame seed gives back its rows."""
    frames = ShardFrames(demo_shards, "test")
    transform = frames.transform()
    pairs = open_shards(demo_shards, "test")
    assert len(frames) == pairs.n_clean == 4 and transform.variants == 4
    seen = set()
    for i in range(len(pairs)):
        s = pairs.sample(i)
        params = from_row(s["params"])
        image, depth, camera = frames.frame(s["clean_id"])
        np.testing.assert_array_equal(image, s["clean"])
        out = transform.apply(image, depth, camera, params)
        np.testing.assert_array_equal(out, s["degraded"], err_msg=f"sample {i}")
        seed = frames.shards.clean_frame(s["clean_id"])["frame_seed"]
        assert transform.params_for(seed, params.variant, camera) == params
        seen.add(params.variant)
    assert seen == {0, 1, 2, 3}


def test_transform_is_deterministic_given_a_seed(frame):
    t = WeatherTransform()
    a, pa = t(frame.image, frame.depth, frame.camera, seed=7)
    b, pb = t(frame.image, frame.depth, frame.camera, seed=7)
    c, pc = t(frame.image, frame.depth, frame.camera, seed=8)
    assert pa == pb and pa != pc
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).max() > 20
    # a transform built with a seed draws the same sequence; the split gives the same image
    s1, s2 = WeatherTransform(seed=3), WeatherTransform(seed=3)
    draws = [s1(frame.image, frame.depth, frame.camera)[1] for _ in range(3)]
    assert draws == [s2(frame.image, frame.depth, frame.camera)[1] for _ in range(3)]
    assert len({d.seed for d in draws}) == 3
    params = t.get_params(np.random.default_rng(7), camera=frame.camera)
    assert params == pa
    # the lens is drawn for the camera: focus at its hyperfocal distance
    wide = replace(frame.camera, fx=frame.camera.fx / 2, fy=frame.camera.fy / 2)
    assert t.get_params(np.random.default_rng(7), camera=wide).optics != params.optics
    np.testing.assert_array_equal(t.apply(frame.image, frame.depth, frame.camera, params), a)
    # every effect is there (paper protocol) and the log dict is the shards' row
    assert pa.haze and pa.rain and pa.drops
    logged = params_dict(pa)
    assert logged["beta"] == pa.haze.beta and logged["rain_preset"] in ("light", "heavy")
    assert not np.array_equal(a, frame.image)


def test_fixed_variant_and_single_effect_protocol(frame):
    t = WeatherTransform(variant=3)
    assert {t.get_params(np.random.default_rng(s)).variant for s in range(6)} == {3}
    assert t.get_params(np.random.default_rng(0)).rain.preset == "heavy"
    with pytest.raises(ValueError, match="variant"):
        WeatherTransform(variant=4)
    haze_only = WeatherTransform(SamplingConfig(protocol="haze", n_variants=1))
    p = haze_only.get_params(np.random.default_rng(0))
    assert p.haze is not None and p.rain is None and p.drops is None


def test_without_depth_or_camera_the_monocular_prior_and_a_dash_camera(frame):
    t = WeatherTransform(camera_height_m=1.65)
    params = t.get_params(np.random.default_rng(1))
    out = t.apply(frame.image, None, None, params)
    camera = default_camera(128, 64)
    assert (camera.fx, camera.cx, camera.cy) == (0.8 * 128, 63.5, 31.5)
    prior, _ = monocular_depth(frame.image, camera, 1.65)
    np.testing.assert_array_equal(out, t.apply(frame.image, prior, camera, params))
    with pytest.raises(ValueError, match="depth"):
        t.apply(frame.image, frame.depth[:10], frame.camera, params)


def test_online_weather_new_each_epoch_same_per_seed_epoch_index(frame):
    frames = FrameList([(frame.image, frame.depth, frame.camera)] * 2)
    ds = OnlineWeather(frames, seed=5)
    assert len(ds) == 8  # 2 frames x the paper's 4 variants
    a = ds[(1, 6)]
    other = OnlineWeather(frames, seed=5)
    _ = other[(0, 2)]  # order and earlier draws do not matter
    b = other[(1, 6)]
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], frame.image)
    # what a DataLoader worker gets is a pickled copy: the same weather there
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(ds))[(1, 6)][0], a[0])
    # new weather in another epoch, for another seed and for another index of the same frame
    assert ds.params(1, 6) != ds.params(2, 6)
    assert ds.params(1, 6) != OnlineWeather(frames, seed=6).params(1, 6)
    assert not np.array_equal(ds[(2, 6)][0], a[0])
    # draw j of a frame is variant j mod 4: each epoch holds the protocol's mix
    assert [ds.params(0, i).variant for i in range(8)] == [0, 1, 2, 3] * 2
    # plain indices use set_epoch's epoch
    ds.set_epoch(1)
    np.testing.assert_array_equal(ds[6][0], a[0])
    s = ds.sample(1, 6)
    assert s["frame"] == 1 and s["params"] == ds.params(1, 6)
    with pytest.raises(IndexError):
        ds[(0, 8)]
    # draws that are no multiple of the variants pick one at random
    three = OnlineWeather(frames, seed=5, draws_per_frame=3)
    assert len(three) == 6 and len({three.params(e, 0).variant for e in range(12)}) > 1


def test_online_weather_from_shards_follows_their_sampling(demo_shards):
    ds = OnlineWeather(ShardFrames(demo_shards, "train"), seed=0)
    pairs = open_shards(demo_shards, "train")
    assert len(ds) == len(pairs) == 16
    s = ds.sample(0, 5)
    np.testing.assert_array_equal(s["clean"], pairs.clean_frame(1)["clean"])
    assert s["degraded"].shape == s["clean"].shape == (64, 128, 3)
    # none of the stored images: new draws
    stored = {pairs.pair(i)[0].tobytes() for i in range(len(pairs))}
    assert s["degraded"].tobytes() not in stored


def test_albumentations_adapter_in_a_compose(frame):
    A = pytest.importorskip("albumentations")
    from weathergen.transforms import AlbumentationsWeather, albumentations_transform

    weather = WeatherTransform()

    def pipeline(seed):
        return A.Compose(
            [albumentations_transform(weather), A.HorizontalFlip(p=1.0)],
            seed=seed,
            save_applied_params=True,
        )

    mask = (frame.depth > 20).astype(np.uint8)
    out = pipeline(4)(image=frame.image, mask=mask, depth=frame.depth, camera=frame.camera)
    again = pipeline(4)(image=frame.image, mask=mask, depth=frame.depth, camera=frame.camera)
    other = pipeline(5)(image=frame.image, mask=mask, depth=frame.depth, camera=frame.camera)
    np.testing.assert_array_equal(out["image"], again["image"])
    assert not np.array_equal(out["image"], other["image"])
    np.testing.assert_array_equal(out["mask"], mask[:, ::-1])  # image-only: the mask only flips
    name, applied = out["applied_transforms"][0]
    assert name == "AlbumentationsWeather"
    expected = weather.apply(frame.image, frame.depth, frame.camera, applied["weather"])
    np.testing.assert_array_equal(out["image"], expected[:, ::-1])
    # a DataLoader worker started by spawn / forkserver gets it pickled
    copy = pickle.loads(pickle.dumps(pipeline(4)))
    np.testing.assert_array_equal(
        copy(image=frame.image, depth=frame.depth, camera=frame.camera)["image"], out["image"]
    )
    # p = 0: untouched
    off = A.Compose([AlbumentationsWeather(weather, p=0.0)])(image=frame.image)
    np.testing.assert_array_equal(off["image"], frame.image)


def test_albumentations_missing_is_one_clear_error(monkeypatch):
    import sys

    import weathergen.transforms as transforms

    monkeypatch.setattr(transforms, "_ALBUMENTATIONS_CLASS", None)
    monkeypatch.setitem(sys.modules, "albumentations", None)  # import fails
    with pytest.raises(ImportError, match=r"optional extra.*\[albumentations\]"):
        transforms.albumentations_transform()
