"""Torch datasets over weathergen shards (the torch-free reader in ``weathergen.shards``).

Training samples are random crops with random horizontal / vertical flips; evaluation samples are
the full frames.  Images become float32 CHW tensors in [0, 1].

Reproducibility: the augmentation of a sample is a function of (seed, epoch, index) only, and the
order of an epoch is a permutation drawn from (seed, epoch) only (:class:`EpochSampler`), so a run
resumed from step k sees exactly the batches an uninterrupted run would, whatever the number of
DataLoader workers.  The sampler yields ``(epoch, index)`` keys; :class:`PairDataset` accepts such
keys (or a plain index, then epoch 0).  Every DataLoader worker opens its own HDF5 handles (the
reader opens them lazily per process).

:class:`OnlinePairDataset` (``enhance train --online``) renders the degraded image of each sample
on the fly instead (``weathergen.transforms``): its weather is a function of (seed, epoch, index)
too, so the same holds for it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from weathergen.shards import ShardSet, open_shards


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """uint8 H x W x 3 -> float32 3 x H x W in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)


def to_uint8(t: torch.Tensor) -> np.ndarray:
    """float 3 x H x W in [0, 1] -> uint8 H x W x 3 (clamped, rounded)."""
    a = t.detach().float().clamp(0, 1).mul(255.0).round().to(torch.uint8).cpu().numpy()
    return np.ascontiguousarray(a.transpose(1, 2, 0))


def _crop_size(crop: int | tuple[int, int] | None) -> tuple[int, int] | None:
    if crop is None or crop == 0:
        return None
    if isinstance(crop, int):
        return crop, crop
    h, w = crop
    return int(h), int(w)


class PairDataset(Dataset):
    """(degraded, clean) float tensor pairs of one split of a shard folder.

    crop: None = the full frame; an int or (h, w) = random crops of that size (training).
    flip: random horizontal and vertical flips (each with p = 0.5; training).
    seed: base seed of the augmentation; sample ``(epoch, i)`` always gets the same crop/flips.
    limit: use only the first ``limit`` samples.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        split: str | None = "train",
        crop: int | tuple[int, int] | None = None,
        flip: bool = False,
        seed: int = 0,
        limit: int | None = None,
    ):
        self.shards: ShardSet = open_shards(directory, split)
        self.split = split
        self.crop = _crop_size(crop)
        self.flip = flip
        self.seed = int(seed)
        self.n = len(self.shards) if limit is None else min(int(limit), len(self.shards))
        if self.n == 0:
            raise ValueError(f"{directory}: split {split!r} holds no samples")

    def __len__(self) -> int:
        return self.n

    @property
    def dataset_name(self) -> str:
        return str(self.shards.entries and self.shards.attrs(0).get("dataset", "?"))

    def frame_size(self) -> tuple[int, int]:
        """(W, H) of the frames."""
        w, h = self.shards.attrs(0)["size"]
        return int(w), int(h)

    def raw_pair(self, epoch: int, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``(epoch, index)`` before its crop and flips: the stored pair."""
        return self.shards.pair(index)

    def augment(self, epoch: int, index: int, deg: np.ndarray, clean: np.ndarray):
        rng = np.random.default_rng([self.seed, epoch, index])
        if self.crop is not None:
            ch, cw = self.crop
            h, w = deg.shape[:2]
            if ch > h or cw > w:
                raise ValueError(f"crop {ch}x{cw} larger than the {h}x{w} frames")
            y = int(rng.integers(0, h - ch + 1))
            x = int(rng.integers(0, w - cw + 1))
            deg, clean = deg[y : y + ch, x : x + cw], clean[y : y + ch, x : x + cw]
        if self.flip:
            if rng.random() < 0.5:
                deg, clean = deg[:, ::-1], clean[:, ::-1]
            if rng.random() < 0.5:
                deg, clean = deg[::-1], clean[::-1]
        return deg, clean

    def __getitem__(self, key) -> tuple[torch.Tensor, torch.Tensor]:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        index = int(index)
        if not 0 <= index < self.n:
            raise IndexError(index)
        deg, clean = self.raw_pair(int(epoch), index)
        if self.crop is not None or self.flip:
            deg, clean = self.augment(int(epoch), index, deg, clean)
        return to_tensor(deg), to_tensor(clean)


class OnlinePairDataset(PairDataset):
    """(degraded, clean) float tensor pairs with weather rendered on the fly from the clean
    frames and depth of one split of a shard folder (``enhance train --online``): no degraded
    image of the shards is read, none is written.

    :class:`PairDataset` (same crops and flips) over :class:`weathergen.transforms.OnlineWeather`
    instead of the stored pairs: the shards' own sampling ranges and protocol,
    ``draws_per_frame`` samples of each clean frame per epoch (default the protocol's variants
    per frame, so an epoch is as long as the stored split's). Sample ``(epoch, index)``'s
    weather comes from (seed, epoch, index) and its crop / flips from the same triple, so every
    epoch has new weather and a resumed run sees the very pairs an uninterrupted one would.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        split: str | None = "train",
        crop: int | tuple[int, int] | None = None,
        flip: bool = False,
        seed: int = 0,
        draws_per_frame: int | None = None,
    ):
        from weathergen.transforms import OnlineWeather, ShardFrames

        super().__init__(directory, split, crop, flip, seed)
        self.weather = OnlineWeather(
            ShardFrames(self.shards), seed=seed, draws_per_frame=draws_per_frame
        )
        self.n = len(self.weather)

    def raw_pair(self, epoch: int, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.weather[(epoch, index)]


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The sample order of ``epoch``: a permutation drawn from (seed, epoch) only."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([int(seed), int(epoch), 0x5EED]).permutation(n)


class EpochSampler(Sampler):
    """Rank ``rank``'s ``(epoch, index)`` keys of one epoch, from global batch ``start_batch``.

    Global batch k is ``epoch_order(...)[k*B:(k+1)*B]`` (B = ``batch_size``, the global batch):
    exactly the batch a single process takes at step k, so a resumed run picks up mid-epoch where
    the interrupted one stopped.  With ``world`` > 1 rank r takes the r-th contiguous slice of
    B / world samples of every full global batch (the last incomplete one is dropped, as the
    single-process loader does when the split holds at least one batch).
    """

    def __init__(
        self,
        n: int,
        seed: int,
        epoch: int,
        batch_size: int = 1,
        start_batch: int = 0,
        rank: int = 0,
        world: int = 1,
        shuffle: bool = True,
    ):
        if batch_size % world:
            raise ValueError(
                f"--batch-size {batch_size} (the global batch) must be a multiple of the "
                f"{world} processes"
            )
        if world > 1 and n < batch_size:
            raise ValueError(
                f"the split holds {n} samples, fewer than one global batch of {batch_size}; "
                "lower --batch-size"
            )
        self.n, self.seed, self.epoch, self.shuffle = n, seed, epoch, shuffle
        self.batch_size, self.rank, self.world = batch_size, rank, world
        self.local = batch_size // world
        self.start_batch = start_batch

    def __iter__(self) -> Iterator[tuple[int, int]]:
        order = epoch_order(self.n, self.seed, self.epoch, self.shuffle)
        if self.world == 1:
            for i in order[self.start_batch * self.batch_size :]:
                yield self.epoch, int(i)
            return
        for b in range(self.start_batch, self.n // self.batch_size):
            lo = b * self.batch_size + self.rank * self.local
            for i in order[lo : lo + self.local]:
                yield self.epoch, int(i)

    def __len__(self) -> int:
        if self.world == 1:
            return max(0, self.n - self.start_batch * self.batch_size)
        return max(0, self.n // self.batch_size - self.start_batch) * self.local


# Workers start from a clean forkserver process, not a fork of the trainer: a fork taken while
# OpenCV's, OpenMP's or HDF5's threads hold a lock deadlocks the child (seen in the test suite).
LOADER_CONTEXT = "forkserver"


def _worker_init(worker_id: int) -> None:
    # one thread per worker: the main process owns the cores for the network
    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass


def _check_before_workers(dataset: Dataset, workers: int) -> None:
    """With workers, check the whole-file checksum of every shard of ``dataset`` here, once per
    run (:meth:`ShardSet.check_files`): the workers, started afresh every epoch, are handed the
    result with the dataset and do not hash the files again."""
    shards = getattr(dataset, "shards", None)
    if workers > 0 and isinstance(shards, ShardSet):
        shards.check_files()


def train_loader(
    dataset: Dataset,
    batch_size: int,
    epoch: int,
    seed: int,
    start_batch: int = 0,
    workers: int = 0,
    pin_memory: bool = False,
    rank: int = 0,
    world: int = 1,
    collate_fn=None,
) -> DataLoader:
    """DataLoader over one epoch of ``dataset`` in the (seed, epoch) order, from global batch
    ``start_batch``; under DDP rank ``rank``'s batches of ``batch_size / world``
    (:class:`EpochSampler`).  ``dataset`` takes ``(epoch, index)`` keys.

    Drops the last incomplete batch (BatchNorm and exact resume both want full batches) unless
    the split is smaller than one batch.
    """
    sampler = EpochSampler(len(dataset), seed, epoch, batch_size, start_batch, rank, world)
    _check_before_workers(dataset, workers)
    gen = torch.Generator()
    gen.manual_seed(int(seed) * 1_000_003 + int(epoch))
    return DataLoader(
        dataset,
        batch_size=sampler.local,
        sampler=sampler,
        drop_last=world == 1 and len(dataset) >= batch_size,
        num_workers=workers,
        worker_init_fn=_worker_init if workers > 0 else None,
        multiprocessing_context=LOADER_CONTEXT if workers > 0 else None,
        generator=gen,
        pin_memory=pin_memory,
        collate_fn=collate_fn,
        persistent_workers=False,
    )


def batches_per_epoch(n: int, batch_size: int) -> int:
    return n // batch_size if n >= batch_size else 1


def eval_loader(dataset: PairDataset, workers: int = 0) -> DataLoader:
    """Full frames, one at a time, in index order."""
    _check_before_workers(dataset, workers)
    return DataLoader(
        dataset,
        batch_size=1,
        shuffle=False,
        num_workers=workers,
        worker_init_fn=_worker_init if workers > 0 else None,
        multiprocessing_context=LOADER_CONTEXT if workers > 0 else None,
    )
