import os
from pathlib import Path

import numpy as np
import pytest

from weathergen.camera import Camera

REPO = Path(__file__).resolve().parents[1]

# a small ours33 (one recursive stage, two short HBlocks): CPU steps of ~0.1 s
TINY = {"stages": 1, "n_layers": [4, 2], "growth": [8, 16]}
TINY_ARGS = [a for k, v in TINY.items() for a in ("--model-arg", f"{k}={v}".replace(" ", ""))]

# One torch / OpenMP thread per process, subprocesses (CLI runs, DDP ranks) included: on a shared
# 2-core machine two spin-waiting threads ran small convolutions ~5-15x slower than one.
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    import torch

    torch.set_num_threads(1)


def tiny_config(shards, out, **kw):
    """A TrainConfig of the tiny ours33 on ``shards`` writing to ``out``: the CLI's defaults
    (lr 1e-4, flips, channels_last, seed 0), 32 x 32 crops, batch 4, no workers, no progress
    bar; ``kw`` overrides any field."""
    from enhance.train import TrainConfig

    base = dict(
        shards=str(shards),
        model="ours33",
        model_kwargs=TINY,
        out=str(out),
        crop=32,
        batch_size=4,
        workers=0,
        progress=False,
    )
    base.update(kw)
    return TrainConfig(**base)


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


def _demo(tmp_path_factory, name: str, size: tuple[int, int], **kw) -> Path:
    from weathergen.pipeline import SynthConfig, run

    out = tmp_path_factory.mktemp(name)
    cfg = SynthConfig(
        dataset="demo", size=size, shard_size=4, dataset_options={"n_frames": 4}, **kw
    )
    run(cfg, out, progress=False)
    return out


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> Path:
    """4 train + 4 test demo frames at 64 x 32 in shards of 4 (16 pairs per split).  Shared by
    the whole session: read it, never write into it."""
    return _demo(tmp_path_factory, "demo_shards_64", (64, 32), limit=4)


@pytest.fixture(scope="session")
def demo_shards(tmp_path_factory) -> Path:
    """4 + 4 procedural demo frames at 128 x 64 (16 train / 16 test pairs).  Shared by the whole
    session: read it, never write into it."""
    return _demo(tmp_path_factory, "demo_shards_128", (128, 64))


def tiny_synth_config(**kw):
    """A SynthConfig of 2 demo frames at 64 x 32 in shards of 2 (``kw`` overrides)."""
    from weathergen.pipeline import SynthConfig

    base = dict(
        dataset="demo", size=(64, 32), shard_size=2, limit=2, dataset_options={"n_frames": 2}
    )
    base.update(kw)
    return SynthConfig(**base)


def files_bytes(d: Path) -> dict[str, bytes]:
    """Every shard of folder ``d`` by name: its bytes (to compare two runs byte for byte)."""
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.h5"))}
