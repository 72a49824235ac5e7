import os
from pathlib import Path

import numpy as np
import pytest

from weathergen.camera import Camera

REPO = Path(__file__).resolve().parents[1]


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
