"""Train, evaluate and export an enhancer on demo shards, through the Python API.

    .venv/bin/python examples/train_demo.py [OUT_DIR] [--steps 30] [--amp auto] [--threads N]
        [--exporter dynamo]

The same with the command line:

    weathergen synth --dataset demo --out OUT/shards --demo-frames 8 --size 256x128 --shard-size 8
    enhance train OUT/shards --model ours33 --crop 64 --batch-size 4 --max-steps 30 --lr 1e-3 \
        --amp auto --out OUT/run
    enhance eval OUT/shards --checkpoint OUT/run/last.pt --save-images 2
    enhance export --checkpoint OUT/run/last.pt --format onnx
"""

from __future__ import annotations

import argparse
from pathlib import Path

from enhance.threads import passive_wait_policy, set_threads

passive_wait_policy()  # before torch is imported, as the enhance CLI: idle OpenMP threads sleep

from enhance.engine.config import AMP_MODES  # noqa: E402
from enhance.evaluate import evaluate_checkpoint, format_markdown  # noqa: E402
from enhance.inference.export import export_checkpoint  # noqa: E402
from enhance.train import TrainConfig, train  # noqa: E402
from weathergen.pipeline import SynthConfig, run  # noqa: E402


def main(
    out: str = "demo_out/enhance", steps: int = 30, amp: str = "auto", exporter: str = "dynamo"
) -> None:
    """Synthesise 8 demo frames at 256 x 128 into OUT/shards, train ours33 for ``steps`` steps
    (64 px crops, batch 4) into OUT/run (resumed when OUT/run/last.pt exists), evaluate it on the
    test split and export it to ONNX with ``exporter`` (as ``enhance export --exporter``)."""
    out_dir = Path(out)
    shards = out_dir / "shards"
    run(
        SynthConfig(dataset="demo", size=(256, 128), shard_size=8, dataset_options={"n_frames": 8}),
        shards,
        progress=False,
    )
    run_dir = out_dir / "run"
    cfg = TrainConfig(
        shards=str(shards),
        model="ours33",
        out=str(run_dir),
        crop=64,
        batch_size=4,
        max_steps=steps,
        lr=1e-3,
        amp=amp,  # auto: bf16 where the hardware has it (CUDA, AVX512-BF16 / AMX CPUs), else fp32
    )
    resume = (run_dir / "last.pt").is_file()
    summary = train(cfg, resume=resume)
    print(
        f"trained {summary['steps']} steps: loss {summary['first_loss']:.4f} -> "
        f"{summary['final_loss']:.4f}"
    )
    doc = evaluate_checkpoint(shards, run_dir / "last.pt", save_images=2, progress=False)
    print(format_markdown(doc["results"]), end="")
    onnx = run_dir / "ours33.onnx"
    res = export_checkpoint(run_dir / "last.pt", "onnx", onnx, dynamic=False, exporter=exporter)
    print(f"ONNX: {res['path']}, max |onnxruntime - torch| = {res['max_abs_diff']:.1e}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="demo_out/enhance", help="output folder")
    ap.add_argument("--steps", type=int, default=30, help="training steps (default 30)")
    ap.add_argument(
        "--amp",
        choices=AMP_MODES,
        default="auto",
        help="autocast: auto = bf16 where the hardware has it (CUDA, AVX512-BF16 / AMX CPUs), "
        "else fp32 (default auto)",
    )
    ap.add_argument(
        "--exporter",
        choices=("dynamo", "legacy"),
        default="dynamo",
        help="ONNX exporter, as enhance export --exporter (default dynamo)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: the idle cores now, as the enhance CLI; on a busy "
        "2-core machine 2 spin-waiting threads ran a step 30x slower than 1)",
    )
    args = ap.parse_args()
    set_threads(args.threads)
    main(args.out, args.steps, args.amp, args.exporter)
