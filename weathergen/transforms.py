"""The weather as a transform inside a training pipeline: rendered on the fly, no shards written.

Three pieces, each a thin layer over the code that ``weathergen synth`` runs, so the physics
exists once:

- :class:`WeatherTransform`: the albumentations split. ``get_params(rng)`` draws one degraded
  variant's parameters (:func:`weathergen.sampling.sample_variants`, the same draws ``synth``
  makes for a frame seed); ``apply(image, depth, camera, params)`` renders them
  (:class:`weathergen.effects.compose.FrameRenderer`, the same renderer). Calling it does both
  and returns the degraded image plus the parameters, for logging
  (:func:`params_dict` flattens them to the shards' ``params`` row). Without depth it uses the
  monocular ground prior (:func:`weathergen.depth.monocular.monocular_depth`); without a camera
  a dash camera's (focal length 0.8 x the width, principal point at the centre, as
  ``synth --dataset folder`` assumes).
- :class:`OnlineWeather`: a map-style dataset of (degraded, clean) uint8 pairs rendered on the
  fly from clean frames plus depth (:class:`FrameList`, :class:`DatasetFrames`) or from the
  clean frames and depth of a shard folder (:class:`ShardFrames`). Sample ``(epoch, index)``
  gets its weather from (seed, epoch, index) only: new weather every epoch, and the same
  weather however often, in whatever order and in whichever DataLoader worker it is rendered.
  It needs no torch (weathergen never imports it) and a ``torch.utils.data.DataLoader`` takes
  it as it is; ``enhance.data.OnlinePairDataset`` adds crops, flips and tensors for
  ``enhance train --online``.
- :func:`albumentations_transform`: the transform as an albumentations ``ImageOnlyTransform``
  for an ``A.Compose`` (albumentations is an optional extra: ``pip install
  'weathergen-enhance[albumentations]'``); the class, :data:`AlbumentationsWeather`, exists
  only where albumentations imports.

Same parameters, same bytes: ``apply`` of a shard's stored ``params`` row (:func:`from_row`) on
that shard's clean frame, depth and camera is the degraded image ``synth`` stored, bit for bit
(``tests/test_transforms.py``), and :meth:`WeatherTransform.params_for` of a shard's
``frame_seed`` gives back its rows.

Units: depth is z-depth in metres (+inf = sky, far), as in the shards; the camera's
intrinsics are pixels at the image's size.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from weathergen.camera import Camera
from weathergen.effects.compose import FrameRenderer
from weathergen.sampling import SamplingConfig, VariantParams, from_row, sample_variants, to_row

__all__ = [
    "DatasetFrames",
    "FrameList",
    "FrameSource",
    "OnlineWeather",
    "ShardFrames",
    "WeatherTransform",
    "albumentations_transform",
    "default_camera",
    "from_row",
    "params_dict",
]

DEFAULT_FOCAL_FRACTION = 0.8  # focal length / width without calibration (synth's folder default)
SEED_BITS = 63  # frame seeds are 63-bit, as weathergen.sampling.frame_seed makes them
# mixed into every (seed, epoch, index) of OnlineWeather so its draws never coincide with the
# crop / flip draws enhance.data makes from the same triple
WEATHER_STREAM = 0x57EA7E


def default_camera(width: int, height: int) -> Camera:
    """A dash camera at ``width x height`` px: focal length 0.8 x the width (a 64 degree
    horizontal field of view), principal point at the image centre, square pixels (what
    ``synth --dataset folder`` assumes without ``--fx`` / ``--calib``)."""
    f = DEFAULT_FOCAL_FRACTION * width
    return Camera(
        fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height
    )


def params_dict(params: VariantParams, n_streaks: int = 0) -> dict[str, Any]:
    """``params`` as the flat dict of a shard's ``params`` row
    (:func:`~weathergen.sampling.to_row`): ``beta``, ``mor_m``, ``rain_rate_mm_h``, ``n_drops``,
    ...; Python scalars and strings, for a log line or a JSON file (:func:`from_row` takes the
    row back)."""
    row = to_row(params, 0, n_streaks)
    out: dict[str, Any] = {}
    for name in row.dtype.names or ():
        value = row[name].item()
        out[name] = value.decode() if isinstance(value, bytes) else value
    del out["clean_index"]
    return out


class WeatherTransform:
    """Haze, rain streaks and lens drops as a transform, with the albumentations split.

    ``sampling``: the parameter ranges and protocol (:class:`~weathergen.sampling.SamplingConfig`;
    the default is ``synth``'s: the paper's protocol, all three effects at once). ``variant``:
    which of the protocol's variants every draw takes (paper: 0..3 = light/heavy rain x two haze
    draws); None = one at random per draw. ``refine_haze``: the guided-filter transmission, as in
    ``synth`` (its ``--no-refine-haze`` is False). ``camera_height_m``: the monocular prior's
    camera height when no depth is given. ``seed``: the generator that calls without ``rng`` /
    ``seed`` draw from (so a transform built with a seed gives the same sequence of weather).

    Deterministic: the same ``rng`` state (or ``seed``) gives the same parameters, and the same
    parameters on the same image, depth and camera give the same bytes.
    """

    def __init__(
        self,
        sampling: SamplingConfig | None = None,
        variant: int | None = None,
        refine_haze: bool = True,
        camera_height_m: float = 1.65,
        seed: int | None = None,
    ):
        self.sampling = sampling if sampling is not None else SamplingConfig()
        n = self.sampling.variants_per_frame
        if variant is not None and not 0 <= variant < n:
            raise ValueError(f"variant must be in 0..{n - 1} for this protocol, got {variant}")
        self.variant = variant
        self.refine_haze = refine_haze
        self.camera_height_m = camera_height_m
        self.rng = np.random.default_rng(seed)

    @property
    def variants(self) -> int:
        """How many variants the protocol gives a frame (the paper's: 4)."""
        return self.sampling.variants_per_frame

    def params_for(
        self, frame_seed: int, variant: int, camera: Camera | None = None
    ) -> VariantParams:
        """Variant ``variant`` of the frame whose seed is ``frame_seed``: exactly the parameters
        ``synth`` draws for it seen by ``camera`` (a shard's ``frame_seed`` and camera give back
        its ``params`` rows). The lens (f-number, focus at the hyperfocal distance) is drawn for
        the camera; None: :func:`default_camera` at 1024 x 512."""
        camera = camera if camera is not None else default_camera(1024, 512)
        return sample_variants(self.sampling, int(frame_seed), camera)[variant]

    def get_params(
        self,
        rng: np.random.Generator,
        variant: int | None = None,
        camera: Camera | None = None,
    ) -> VariantParams:
        """Draw one variant's parameters from ``rng``: a frame seed, then (unless ``variant``
        or the transform's ``variant`` fixes it) which of the protocol's variants; the lens
        for ``camera`` (see :meth:`params_for`)."""
        seed = int(rng.integers(0, 2**SEED_BITS, dtype=np.uint64))
        if variant is None:
            variant = self.variant
        if variant is None:
            variant = int(rng.integers(0, self.variants))
        return self.params_for(seed, variant, camera)

    def depth_for(self, image: np.ndarray, camera: Camera) -> np.ndarray:
        """The monocular ground prior's z-depth of ``image`` (metres, +inf = sky): what a frame
        without depth is rendered with (~0.2 s at 1024 x 512; pass depth where you have it)."""
        from weathergen.depth.monocular import monocular_depth

        return monocular_depth(image, camera, self.camera_height_m)[0]

    def renderer(
        self, image: np.ndarray, depth: np.ndarray | None, camera: Camera | None
    ) -> FrameRenderer:
        """The frame's :class:`~weathergen.effects.compose.FrameRenderer` (what every variant of
        one frame shares; reuse it to render several draws of the same frame)."""
        image = np.ascontiguousarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be uint8 RGB H x W x 3, got {image.dtype} {image.shape}")
        if camera is None:
            camera = default_camera(image.shape[1], image.shape[0])
        if depth is None:
            depth = self.depth_for(image, camera)
        depth = np.asarray(depth, np.float32)
        if depth.shape != image.shape[:2]:
            raise ValueError(f"depth {depth.shape} does not match the image {image.shape[:2]}")
        return FrameRenderer(image, depth, camera, self.refine_haze)

    def apply(
        self,
        image: np.ndarray,
        depth: np.ndarray | None,
        camera: Camera | None,
        params: VariantParams,
    ) -> np.ndarray:
        """Render ``params`` on ``image`` (uint8 RGB) with z-depth ``depth`` (metres; None: the
        monocular prior) seen by ``camera`` (None: :func:`default_camera`): uint8 RGB."""
        return self.renderer(image, depth, camera).render(params)[0]

    def __call__(
        self,
        image: np.ndarray,
        depth: np.ndarray | None = None,
        camera: Camera | None = None,
        *,
        rng: np.random.Generator | None = None,
        seed: int | None = None,
    ) -> tuple[np.ndarray, VariantParams]:
        """Draw parameters (from ``rng``, else a generator of ``seed``, else the transform's
        own) and render them: (degraded uint8 RGB, the parameters)."""
        if rng is None:
            rng = np.random.default_rng(seed) if seed is not None else self.rng
        if camera is None:
            camera = default_camera(image.shape[1], image.shape[0])
        params = self.get_params(rng, camera=camera)
        return self.apply(image, depth, camera, params), params


class FrameSource(Protocol):
    """Clean frames for :class:`OnlineWeather`: ``frame(i)`` = (uint8 RGB image, z-depth in
    metres or None for the monocular prior, camera or None for :func:`default_camera`)."""

    def __len__(self) -> int: ...

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray | None, Camera | None]: ...


class FrameList:
    """Frames held in memory: a sequence of ``(image, depth, camera)`` (depth / camera may be
    None)."""

    def __init__(self, frames: Sequence[tuple[np.ndarray, np.ndarray | None, Camera | None]]):
        self.frames = list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray | None, Camera | None]:
        return self.frames[index]


class DatasetFrames:
    """The frames of a weathergen dataset adapter (``weathergen.datasets.build(...)``: KITTI,
    TuSimple, a folder, the demo), with the depth it gives them (LiDAR, stereo, a depth file,
    the prior), loaded each time (nothing cached)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray | None, Camera | None]:
        f = self.dataset.load(index)
        return f.image, f.depth, f.camera


class ShardFrames:
    """The clean frames of a shard folder's split with their stored depth and camera
    (:meth:`weathergen.shards.ShardSet.clean_frame`; no degraded image is read), plus the
    sampling configuration and haze refinement the shards were made with (:attr:`sampling`,
    :attr:`refine_haze`), so new draws follow the shards' ranges and protocol."""

    def __init__(self, shards, split: str | None = "train"):
        from weathergen.shards import ShardSet, open_shards

        # a shard folder, or a ShardSet already open (then ``split`` is its own)
        self.shards = shards if isinstance(shards, ShardSet) else open_shards(shards, split)
        config = self.shards.attrs(0).get("config") or {}
        sampling = config.get("sampling")
        self.sampling = (
            SamplingConfig.from_json(json.dumps(sampling)) if sampling else SamplingConfig()
        )
        self.refine_haze = bool(config.get("refine_haze", True))

    def __len__(self) -> int:
        return self.shards.n_clean

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray | None, Camera | None]:
        f = self.shards.clean_frame(index)
        return f["clean"], f["depth"], f["camera"]

    def transform(self, variant: int | None = None) -> WeatherTransform:
        """A :class:`WeatherTransform` with the shards' sampling and haze refinement."""
        return WeatherTransform(self.sampling, variant, self.refine_haze)


class OnlineWeather:
    """(degraded, clean) uint8 RGB pairs rendered on the fly: a map-style dataset.

    ``frames``: a :class:`FrameSource` (:class:`ShardFrames`, :class:`DatasetFrames`,
    :class:`FrameList`). ``transform``: the :class:`WeatherTransform` (default: the shards'
    sampling for :class:`ShardFrames`, else ``synth``'s defaults). ``draws_per_frame``: samples
    of each frame per epoch (sample ``index`` is draw ``index % draws_per_frame`` of frame
    ``index // draws_per_frame``); default: the protocol's variants per frame (4 for the paper),
    so an epoch is as long as the shards' split. When it is a multiple of the variants per
    frame and the transform fixes no variant, draw j of a frame is variant j mod variants (an
    epoch then holds the protocol's mix: the paper's light / heavy rain x two haze draws, each
    with fresh parameters); otherwise each draw picks a variant at random.

    The weather of sample ``(epoch, index)`` depends on (``seed``, epoch, index) only
    (:meth:`params`), so it is new each epoch and the same in every process, worker and resumed
    run. ``dataset[(epoch, index)]`` and ``dataset[index]`` (epoch :attr:`epoch`, see
    :meth:`set_epoch`) return ``(degraded, clean)``; :meth:`sample` adds the parameters.
    """

    def __init__(
        self,
        frames: FrameSource,
        transform: WeatherTransform | None = None,
        seed: int = 0,
        draws_per_frame: int | None = None,
    ):
        if transform is None:
            make = getattr(frames, "transform", None)
            transform = make() if callable(make) else WeatherTransform()
        self.frames = frames
        self.transform = transform
        self.seed = int(seed)
        self.draws = transform.variants if draws_per_frame is None else int(draws_per_frame)
        if self.draws < 1:
            raise ValueError(f"draws_per_frame must be at least 1, got {self.draws}")
        self.epoch = 0
        # the shard view, where the frames come from shards (enhance.data checks its files
        # once before handing the dataset to DataLoader workers)
        self.shards = getattr(frames, "shards", None)

    def __len__(self) -> int:
        return len(self.frames) * self.draws

    def set_epoch(self, epoch: int) -> None:
        """The epoch of plain-index access (``dataset[i]``; call before each epoch's
        DataLoader iterates: the workers get a copy of the dataset as it is then)."""
        self.epoch = int(epoch)

    def _key(self, key) -> tuple[int, int]:
        epoch, index = key if isinstance(key, tuple) else (self.epoch, key)
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        return int(epoch), index

    def params(self, epoch: int, index: int, camera: Camera | None = None) -> VariantParams:
        """The weather of sample ``(epoch, index)``, drawn from (seed, epoch, index) alone; its
        lens for ``camera``, the frame's (None: read from the frame source, which may read the
        image; nothing is rendered)."""
        epoch, index = self._key((epoch, index))
        if camera is None:
            image, _, camera = self.frames.frame(index // self.draws)
            if camera is None:
                camera = default_camera(image.shape[1], image.shape[0])
        rng = np.random.default_rng([self.seed, epoch, index, WEATHER_STREAM])
        variant = None
        if self.transform.variant is None and self.draws % self.transform.variants == 0:
            variant = (index % self.draws) % self.transform.variants
        return self.transform.get_params(rng, variant, camera)

    def sample(self, epoch: int, index: int) -> dict[str, Any]:
        """Sample ``(epoch, index)``: ``degraded``, ``clean`` (uint8 RGB), ``params`` (the
        :class:`~weathergen.sampling.VariantParams`), ``frame`` (the clean frame's number)."""
        frame = index // self.draws
        image, depth, camera = self.frames.frame(frame)
        if camera is None:
            camera = default_camera(image.shape[1], image.shape[0])
        params = self.params(epoch, index, camera)
        degraded = self.transform.apply(image, depth, camera, params)
        return {"degraded": degraded, "clean": image, "params": params, "frame": frame}

    def __getitem__(self, key) -> tuple[np.ndarray, np.ndarray]:
        epoch, index = self._key(key)
        s = self.sample(epoch, index)
        return s["degraded"], s["clean"]


def __getattr__(name: str):
    if name == "AlbumentationsWeather":
        return _albumentations_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_ALBUMENTATIONS_CLASS: Any = None


def _albumentations_class():
    """The albumentations adapter class, made on first use (ImportError without albumentations)."""
    global _ALBUMENTATIONS_CLASS
    if _ALBUMENTATIONS_CLASS is not None:
        return _ALBUMENTATIONS_CLASS
    try:
        import albumentations as A
    except ImportError as e:
        raise ImportError(
            "the albumentations adapter needs albumentations, an optional extra: pip install "
            "'weathergen-enhance[albumentations]' (or: pip install albumentations==2.0.8)"
        ) from e
    base: Any = A.ImageOnlyTransform

    class AlbumentationsWeather(base):
        """A :class:`WeatherTransform` in an albumentations pipeline (``ImageOnlyTransform``:
        masks, boxes and keypoints pass unchanged).

        Call the pipeline with ``depth=`` (z-depth in metres, H x W, +inf = sky) and, when the
        frames' cameras differ, ``camera=`` (a :class:`~weathergen.camera.Camera`); without
        them the adapter's ``camera`` and the monocular prior are used. The draw comes from the
        pipeline's generator (``A.Compose(..., seed=S)`` makes it reproducible) through
        :meth:`WeatherTransform.get_params`; the parameters are in
        ``get_applied_params()["weather"]`` (and in a Compose's ``applied_transforms`` with
        ``save_applied_params=True``). Put it before spatial transforms, or give ``depth`` as
        a mask target (``additional_targets={"depth": "mask"}``) so it is warped with the image.
        """

        def __init__(
            self,
            transform: WeatherTransform | None = None,
            camera: Camera | None = None,
            p: float = 1.0,
        ):
            super().__init__(p=p)
            self.transform = transform if transform is not None else WeatherTransform()
            self.camera = camera

        @property
        def targets_as_params(self) -> list[str]:
            return ["image"]

        def get_params_dependent_on_data(self, params: dict, data: dict) -> dict:
            camera = data.get("camera", self.camera)
            if camera is None:
                height, width = data["image"].shape[:2]
                camera = default_camera(width, height)
            return {
                "weather": self.transform.get_params(self.random_generator, camera=camera),
                "depth_m": data.get("depth"),
                "camera": camera,
            }

        def apply(self, img: np.ndarray, weather=None, depth_m=None, camera=None, **params):
            return self.transform.apply(img, depth_m, camera, weather)

        def get_transform_init_args_names(self) -> tuple[str, ...]:
            return ("transform", "camera")

    # pickled by name (DataLoader workers under spawn / forkserver): the module's __getattr__
    # gives this class back
    AlbumentationsWeather.__qualname__ = "AlbumentationsWeather"
    _ALBUMENTATIONS_CLASS = AlbumentationsWeather
    return AlbumentationsWeather


def albumentations_transform(
    transform: WeatherTransform | None = None, camera: Camera | None = None, p: float = 1.0
):
    """``transform`` (default: ``synth``'s sampling) as an albumentations ``ImageOnlyTransform``
    applied with probability ``p``, for an ``A.Compose``; ImportError naming the extra when
    albumentations is not installed. See :data:`AlbumentationsWeather`."""
    return _albumentations_class()(transform, camera, p)
