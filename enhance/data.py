"""Torch datasets over weathergen shards (the torch-free reader in ``weathergen.shards``).

Training samples are random crops with random horizontal / vertical flips; evaluation samples are
the full frames.  Images become float32 CHW tensors in [0, 1].

Reproducibility: the augmentation of a sample is a function of (seed, epoch, index) only, and the
order of an epoch is a permutation drawn from (seed, epoch) only (:class:`EpochSampler`), so a run
resumed from step k sees exactly the batches an uninterrupted run would, whatever the number of
DataLoader workers.  The sampler yields ``(epoch, index)`` keys; :class:`ShardDataset`, the base of
:class:`PairDataset` and of the task datasets (``enhance.tasks.TaskShardDataset``), accepts such
keys (or a plain index, then epoch 0) and draws each sample's crop and flips with
:class:`enhance.augment.CropFlip`.  Every DataLoader worker opens its own HDF5 handles (the
reader opens them lazily per process).

:class:`OnlinePairDataset` (``enhance train --online``) renders the degraded image of each sample
on the fly instead (``weathergen.transforms``): its weather is a function of (seed, epoch, index)
too, so the same holds for it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from enhance.augment import CropFlip, Window, crop_size
from weathergen.shards import ShardSet, open_shards


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """uint8 H x W x 3 -> float32 3 x H x W in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)


def to_uint8(t: torch.Tensor) -> np.ndarray:
    """float 3 x H x W in [0, 1] -> uint8 H x W x 3 (clamped, rounded)."""
    a = t.detach().float().clamp(0, 1).mul(255.0).round().to(torch.uint8).cpu().numpy()
    return np.ascontiguousarray(a.transpose(1, 2, 0))


class ShardDataset(Dataset):
    """Samples of one split of a shard folder by ``(epoch, i)`` keys (a plain ``i``: epoch
    ``self.epoch``, 0 unless the caller sets it), with a :class:`~enhance.augment.CropFlip`
    draw per sample.

    ``indices`` are the shard samples the dataset's positions stand for (default all), cut to
    the first ``limit``; position ``i`` of epoch ``e`` is shard sample ``indices[i]`` and its
    crop / flips come from (seed, e, ``indices[i]``) only.  ``crop``: None or 0 = the full
    frame, an int or (h, w) = random crops of that size (:func:`~enhance.augment.crop_size`),
    or the windows :meth:`window` makes of it (the task datasets: what the task network takes).
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        split: str | None,
        crop: int | tuple[int, int] | None,
        hflip: bool,
        vflip: bool,
        seed: int,
    ):
        self.shards: ShardSet = open_shards(directory, split)
        self.directory, self.split, self.seed = directory, split, int(seed)
        size = crop_size(crop)
        self.crop = None if size is None else self.window(size)
        self.transform = CropFlip(self.crop, hflip, vflip)
        self.epoch = 0
        self.indices: Sequence[int] = range(len(self.shards))

    def window(self, crop: tuple[int, int]) -> tuple[int, int]:
        """The (h, w) px windows cut for a requested (h, w) ``crop`` (here: the crop itself)."""
        return crop

    def select(self, indices: Sequence[int], limit: int | None) -> None:
        """Use the first ``limit`` (None = all) of ``indices``; ValueError if none is left."""
        self.indices = indices if limit is None else indices[: int(limit)]
        if not self.indices:
            raise ValueError(f"{self.directory}: split {self.split!r} holds no samples")

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def dataset_name(self) -> str:
        return str(self.shards.entries and self.shards.attrs(0).get("dataset", "?"))

    def frame_size(self) -> tuple[int, int]:
        """(W, H) of the frames."""
        w, h = self.shards.attrs(0)["size"]
        return int(w), int(h)

    def locate(self, key: int | tuple[int, int]) -> tuple[int, int]:
        """(epoch, shard sample index) of a key; IndexError outside the dataset."""
        epoch, i = key if isinstance(key, tuple) else (self.epoch, key)
        i = int(i)
        if not 0 <= i < len(self.indices):
            raise IndexError(i)
        return int(epoch), int(self.indices[i])

    def draw(self, epoch: int, index: int, shape: tuple[int, ...]) -> Window | None:
        """The crop / flips of sample ``(epoch, index)`` for frames of ``shape``; None where the
        dataset neither crops nor flips."""
        if not self.transform.active:
            return None
        return self.transform.get_params(np.random.default_rng([self.seed, epoch, index]), shape)


class PairDataset(ShardDataset):
    """(degraded, clean) float tensor pairs of one split of a shard folder.

    crop: None / 0 = the full frame; an int or (h, w) = random crops of that size (training).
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
        super().__init__(directory, split, crop, flip, flip, seed)
        self.flip = flip
        self.select(self.indices, limit)

    def raw_pair(self, epoch: int, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``(epoch, index)`` before its crop and flips: the stored pair."""
        return self.shards.pair(index)

    def __getitem__(self, key) -> tuple[torch.Tensor, torch.Tensor]:
        epoch, index = self.locate(key)
        deg, clean = self.raw_pair(epoch, index)
        p = self.draw(epoch, index, deg.shape)
        if p is not None:
            deg, clean = self.transform.apply(deg, p), self.transform.apply(clean, p)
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
        self.indices = range(len(self.weather))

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
