import os
from pathlib import Path

import numpy as np
import pytest

from weathergen.camera import Camera

REPO = Path(__file__).resolve().parents[1]

# One torch / OpenMP thread per process, subprocesses (CLI runs, DDP ranks) included: on a shared
# 2-core machine two spin-waiting threads ran small convolutions ~5-15x slower than one.
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    import torch

    torch.set_num_threads(1)


def shared_data() -> Path:
    """The real-sample folder: $WEATHERGEN_TEST_DATA or ../shared/data beside the repo."""
    env = os.environ.get("WEATHERGEN_TEST_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture
def square_camera() -> Camera:
    """A 160 x 96 camera with square pixels, principal point at the centre."""
    return Camera(fx=120.0, fy=120.0, cx=79.5, cy=47.5, width=160, height=96)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="module")
def one_thread():
    """One torch intra-op thread for a module: on a shared 2-core machine two OpenMP threads run
    small convolutions ~10x slower (spin-waiting); restored afterwards."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """4 train + 4 test demo frames at 64 x 32 in shards of 4 (16 pairs per split)."""
    from weathergen.pipeline import SynthConfig, run

    out = tmp_path_factory.mktemp("demo_shards")
    cfg = SynthConfig(
        dataset="demo", size=(64, 32), shard_size=4, limit=4, dataset_options={"n_frames": 4}
    )
    run(cfg, out, progress=False)
    return out
