"""Train an enhancer on weather rendered on the fly, in your own loop: no shards written.

    .venv/bin/python examples/train_online.py [--out train_online_out] [--steps 40] [--workers 1]

Clean demo frames with their exact depth are held in memory; ``weathergen.transforms.
OnlineWeather`` renders a new draw of haze + rain streaks + lens drops for every (epoch,
index) inside a torch DataLoader worker (the sampler hands out (epoch, index) keys, so the
workers start once); a small Dataset crops and flips the pair; ours33
trains on it with Adam and the Charbonnier loss. At the end the net is scored on held-out demo
frames under fixed weather draws (PSNR against the bad-weather input) and saved to
OUT/ours33.pt. Same seed, same run: the weather of sample (epoch, index) depends on (seed, epoch,
index) only, whichever worker renders it.

With shards on disk the command line does the same: ``enhance train SHARDS --online``.
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from enhance.data import to_tensor
from enhance.losses import charbonnier
from enhance.metrics import psnr
from enhance.models import build
from weathergen.datasets.demo import DemoDataset
from weathergen.transforms import FrameList, OnlineWeather


class Crops(Dataset):
    """Random ``crop`` x ``crop`` windows (and flips) of the on-the-fly pairs, as float tensors.
    Keys are (epoch, index); the window is drawn from (seed, epoch, index) like the weather."""

    def __init__(self, weather: OnlineWeather, crop: int, seed: int):
        self.weather, self.crop, self.seed = weather, crop, seed

    def __len__(self) -> int:
        return len(self.weather)

    def __getitem__(self, key: tuple[int, int]):
        epoch, index = key
        degraded, clean = self.weather[(epoch, index)]
        rng = np.random.default_rng([self.seed, epoch, index])
        h, w = clean.shape[:2]
        y, x = int(rng.integers(0, h - self.crop + 1)), int(rng.integers(0, w - self.crop + 1))
        window = (slice(y, y + self.crop), slice(x, x + self.crop))
        degraded, clean = degraded[window], clean[window]
        if rng.random() < 0.5:
            degraded, clean = degraded[:, ::-1], clean[:, ::-1]
        return to_tensor(degraded), to_tensor(clean)


def epoch_keys(n: int, seed: int):
    """(epoch, index) keys without end: each epoch every index once, in an order drawn from
    (seed, epoch). The sampler runs in the main process, so the workers start once and still
    see a new epoch (and new weather) every n samples."""
    for epoch in itertools.count():
        for index in np.random.default_rng([seed, epoch]).permutation(n):
            yield epoch, int(index)


class EpochKeys:
    def __init__(self, n: int, seed: int):
        self.n, self.seed = n, seed

    def __iter__(self):
        return epoch_keys(self.n, self.seed)


def frames(split: str, n: int, size: tuple[int, int]) -> FrameList:
    demo = DemoDataset(split, size, n_frames=n)
    return FrameList([(f.image, f.depth, f.camera) for f in map(demo.load, range(len(demo)))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="train_online_out", help="folder for ours33.pt")
    ap.add_argument("--frames", type=int, default=8, help="clean demo frames to train on")
    ap.add_argument("--size", default="512x256", help="frame WIDTHxHEIGHT")
    ap.add_argument("--steps", type=int, default=40, help="training steps")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--crop", type=int, default=64, help="square training crop, px")
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    ap.add_argument("--workers", type=int, default=1, help="DataLoader workers rendering weather")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--test-frames", type=int, default=4, help="held-out frames scored at the end")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    weather = OnlineWeather(frames("train", args.frames, size), seed=args.seed)
    data = Crops(weather, args.crop, args.seed)
    model = build("ours33").to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    loader = DataLoader(
        data,
        batch_size=args.batch_size,
        sampler=EpochKeys(len(data), args.seed),
        num_workers=args.workers,
        multiprocessing_context="forkserver" if args.workers else None,
    )
    t0 = time.perf_counter()
    step = 0
    for step, (degraded, clean) in zip(range(1, args.steps + 1), loader, strict=False):
        x = degraded.contiguous(memory_format=torch.channels_last)
        loss = charbonnier(model(x), clean)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 10 == 0 or step == 1:
            epoch = (step - 1) * args.batch_size // len(data)
            print(
                f"step {step:4d}  epoch {epoch}  loss {loss.item():.4f}  "
                f"{time.perf_counter() - t0:6.1f} s",
                flush=True,
            )

    # held-out frames, one fixed draw each (another seed): PSNR of the input and of the output
    test_frames = frames("test", args.test_frames, size)
    test = OnlineWeather(test_frames, seed=10_000 + args.seed, draws_per_frame=1)
    model.eval()
    before, after = [], []
    with torch.no_grad():
        for i in range(len(test)):
            degraded, clean = (to_tensor(a)[None] for a in test[(0, i)])
            out = model(degraded.contiguous(memory_format=torch.channels_last)).clamp(0, 1)
            before.append(float(psnr(degraded, clean, data_range=1.0)[0]))
            after.append(float(psnr(out, clean, data_range=1.0)[0]))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out_dir / "ours33.pt")
    print(
        f"trained {step} steps in {time.perf_counter() - t0:.0f} s on weather drawn on the fly; "
        f"test PSNR {np.mean(before):.2f} dB (bad-weather input) -> {np.mean(after):.2f} dB "
        f"(ours33), {len(test)} pairs; weights in {out_dir / 'ours33.pt'}"
    )


if __name__ == "__main__":
    main()
