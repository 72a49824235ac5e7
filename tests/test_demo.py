import numpy as np

from weathergen.datasets.demo import DemoDataset, demo_camera


def test_demo_depth_is_exact_on_the_road_and_sky_is_far():
    ds = DemoDataset("train", (256, 128), n_frames=2)
    f = ds.load(0)
    cam = f.camera
    assert f.image.shape == (128, 256, 3) and f.image.dtype == np.uint8
    assert np.isinf(f.depth[0]).mean() > 0.2  # sky on the top row
    v = 120  # bottom rows are road (buildings start >= 2 m ahead, beside the road)
    expected = cam.height_m / ((v - cam.cy) / cam.fy)
    assert f.depth[v, 128] == np.float32(expected) or abs(f.depth[v, 128] - expected) < 1e-3


def test_demo_lanes_follow_the_tusimple_format_and_converge():
    f = DemoDataset("test", (256, 128), n_frames=1).load(0)
    assert f.lanes.shape == (6, 56) and f.h_samples.shape == (56,)
    valid = f.lanes >= 0
    assert valid.any(axis=1).sum() >= 3
    assert np.all(f.lanes[~valid] == -2)
    cam = demo_camera(256, 128)
    spreads = [np.ptp(f.lanes[valid[:, k], k]) for k in range(56) if valid[:, k].sum() >= 2]
    assert spreads[0] < spreads[-1]  # lanes spread out toward the bottom of the image
    assert f.h_samples.min() >= 0 and f.h_samples.max() < 128 and cam.cy < 128


def test_demo_is_deterministic():
    a = DemoDataset("train", (128, 64), n_frames=3).load(2)
    b = DemoDataset("train", (128, 64), n_frames=3).load(2)
    np.testing.assert_array_equal(a.image, b.image)
