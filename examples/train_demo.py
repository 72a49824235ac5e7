"""Train, evaluate and export an enhancer on demo shards, through the Python API.

    .venv/bin/python examples/train_demo.py [OUT_DIR]   # ~1-2 minutes on a 2-core CPU

The same with the command line:

    weathergen synth --dataset demo --out OUT/shards --demo-frames 8 --size 256x128 --shard-size 8
    enhance train OUT/shards --model ours33 --crop 64 --batch-size 4 --max-steps 30 --lr 1e-3 \
        --amp auto --out OUT/run
    enhance eval OUT/shards --checkpoint OUT/run/last.pt --save-images 2
    enhance export --checkpoint OUT/run/last.pt --format onnx
"""

from __future__ import annotations

import sys
from pathlib import Path

from enhance.evaluate import evaluate_checkpoint, format_markdown
from enhance.export import export_checkpoint
from enhance.train import TrainConfig, train
from weathergen.pipeline import SynthConfig, run


def main(out: str = "demo_out/enhance") -> None:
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
        max_steps=30,
        lr=1e-3,
        amp="auto",  # bf16 where the hardware has it (CUDA, AVX512-BF16 / AMX CPUs), else fp32
    )
    resume = (run_dir / "last.pt").is_file()
    summary = train(cfg, resume=resume)
    print(
        f"trained {summary['steps']} steps: loss {summary['first_loss']:.4f} -> "
        f"{summary['final_loss']:.4f}"
    )
    doc = evaluate_checkpoint(shards, run_dir / "last.pt", save_images=2, progress=False)
    print(format_markdown(doc["results"]), end="")
    res = export_checkpoint(run_dir / "last.pt", "onnx", run_dir / "ours33.onnx", dynamic=False)
    print(f"ONNX: {res['path']}, max |onnxruntime - torch| = {res['max_abs_diff']:.1e}")


if __name__ == "__main__":
    main(*sys.argv[1:])
