"""The three scales of the reproduction runs, one definition per scale for every table.

* ``full``: the paper's protocol.  Roots from ``KITTI_ROOT`` and ``TUSIMPLE_ROOT`` (a dataset
  whose root is unset is skipped and said so), 1024 x 512 frames, eigen_zhou / TuSimple train and
  test splits, the paper's recipe (100 epochs, batch 8, Adam 1e-4 / 5 at 30, 50, 80, full frames),
  every test frame.  Days of GPU time; ``AMP=bf16`` in the environment turns on autocast,
  ``PRETRAIN_STEPS`` sets the task networks' pre-training steps (default 20,000).
* ``smoke`` (the Makefile default): the same pipeline, short, on a 2-core CPU: the built-in demo
  scenes plus the real samples in ``../shared/data`` when present, 192 x 96 frames, 64 x 64
  crops, batch 4, bf16 autocast where the hardware has it (``amp=auto``) + channels_last, lr
  5e-4 (ours: the paper's 1e-4), every model the same number of steps (at most 400), planned to
  fit a 16-minute budget (Table 2; Tables 3 / 5: 25 minutes); evaluation on the first 16 test
  pairs (``SMOKE_EVAL_PAIRS``) in float32.
  Its numbers show that the pipeline works; they are not comparable with the paper.
* ``cpu``: as smoke at 256 x 128 with 24 demo frames, every test pair, and every model trained
  twice (seeds 0 and 1), so the ranking's stability can be read off: the two seeds train side by
  side, one process per core, each within a 105-minute budget (on one core, in turn, sharing
  it); under 2 hours on a 2-core CPU (Table 2 only).  64 x 64 crops, as smoke: 2.2x the steps of
  96 x 96 in the same time (the last run at 96 x 96, seeds in turn, trained 7-60 steps per model,
  too few for a stable ranking).  Its lr drops to 1/5 at 70% and again at 90% of each run's
  steps (``CPU_LR_DECAY``): at a constant lr the seeds' last iterates differed by up to 1.4 dB.

``get_scale(name)`` builds a :class:`Scale` (reading the environment then); ``Scale.tasks`` is
the recipe of Tables 3 and 5 (None where they have no such scale).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

SCALES = ("smoke", "cpu", "full")
TASK_SCALES = SCALES  # the scales Tables 3 and 5 define
TASKS = ("lane", "depth", "detection")

SMOKE_BUDGET_S = 16 * 60  # Table 2's whole smoke run, leaving margin under 20 minutes
CPU_BUDGET_S = 105 * 60  # SCALE=cpu: both seeds, leaving margin under 2 hours
TASKS_SMOKE_BUDGET_S = 25 * 60  # Tables 3 / 5 at smoke
TASKS_CPU_BUDGET_S = 105 * 60  # Tables 3 / 5 at cpu, each invocation
# smoke evaluates the first 16 test pairs.  Test pairs are stored frame by frame, each clean frame's
# 4 weather variants in a row, so the former limit of 4 scored ONE scene: on the KITTI sample
# (16 test pairs = 4 frames) ours71 after 30 steps scored 19.20 / 0.7896 on the first 4 (input
# 18.86 / 0.8120) but 18.11 / 0.7938 on all 16 (input 17.41 / 0.7755); its per-pair SSIM gain ran
# from -0.107 to +0.109, by scene and variant.  16 = the whole test split of both real samples
# (4 KITTI, 2 TuSimple frames) and 4 of the 12 demo frames, ~2 minutes of the budget's evaluation
# time on a 2-core CPU, where every pair (48 demo) would take ~4
SMOKE_EVAL_PAIRS = 16
# the paper's Adam lr for its own nets (the short scales use 5e-4 for the baselines)
OURS_RECIPE = {"ours33": {"lr": 1e-4}, "ours71": {"lr": 1e-4}}
# cpu: the lr / 5 at 70% and again at 90% of each run's planned steps.  At a constant lr the
# last iterate of a ~220-step run is as noisy as the models' differences (the seeds' PSNR
# differed by up to 1.4 dB per model, and the ranking with them); the paper's 30 / 50 / 80%
# would leave a run this far from converged at lr / 5 or less for 70% of its steps.  Measured
# (benchmarks/table2_cpu_avx2.md): 2 pairs swap between the seeds, on demo and KITTI, against 5,
# on all three datasets, at a constant lr.  smoke (15-30 steps) keeps the constant lr.
CPU_LR_DECAY = {"milestones": (70, 90), "milestone_unit": "percent"}


@dataclass
class TaskRecipe:
    """Tables 3 and 5 at one scale."""

    pretrain: dict  # enhance.taskpretrain.pretrain_config keywords (per task: "steps", "lr")
    td_train: dict  # TrainConfig keywords of the task-driven runs
    td_init_from_plain: bool
    eval_n: int | None  # test pairs scored (None = all)
    eval_amp: str  # autocast of the enhancers at evaluation
    plain_max_time: float | None  # a missing plain run's time cap (smoke; None: none allowed)
    budget_s: float | None
    # a missing plain run's steps, the same for every model (Table 2 shares its budget so that
    # every model trains about the same steps); None: the time cap alone
    plain_steps: int | None = None
    # each task's pre-training and task-driven runs in a process of its own, pinned to its own
    # core (``paper.runner.worker_cpus``), when there is one per task (a CPU with a budget)
    side_by_side: bool = False
    # a task-driven run's time cap in seconds (the step cap is meant to stop it first)
    td_max_time: float = 600.0


@dataclass
class Scale:
    name: str
    size: tuple[int, int]
    train: dict  # TrainConfig keywords (Table 2, and the plain runs Tables 3 / 5 fall back on)
    eval_limit: int | None
    eval_amp: str
    seeds: tuple[int, ...] = (0,)  # training seeds; each trains every model on every dataset
    per_model: dict = field(default_factory=dict)  # model -> TrainConfig keywords over ``train``
    budget_s: float | None = None  # Table 2's wall-clock budget, shared between its runs
    demo_frames: int | None = None  # demo frames per split; None: the real datasets (full)
    tasks: TaskRecipe | None = None  # Tables 3 / 5; None: not defined at this scale

    def train_for(self, model: str, base: dict | None = None) -> dict:
        """``model``'s TrainConfig keywords: ``base`` (default ``train``; Tables 3 / 5 pass their
        ``td_train``) with its ``per_model`` overrides."""
        return {**(self.train if base is None else base), **self.per_model.get(model, {})}

    @property
    def cpu_sized(self) -> bool:
        """Sized for a 2-core CPU: one synthesis worker, small shards, best.pt not kept."""
        return self.demo_frames is not None


def get_scale(name: str) -> Scale:
    """The scale ``name`` (smoke | cpu | full); ``full`` reads ``AMP`` and ``PRETRAIN_STEPS``."""
    if name in ("smoke", "cpu"):
        smoke = name == "smoke"
        return Scale(
            name,
            (192, 96) if smoke else (256, 128),
            dict(
                epochs=1000 if smoke else 10000,
                max_steps=400 if smoke else 4000,
                batch_size=4,
                crop=64,
                lr=5e-4,
                amp="auto",  # bf16 where native (AMX / AVX512-BF16, CUDA): ~50x slower emulated
                channels_last=True,
                **({} if smoke else CPU_LR_DECAY),
            ),
            eval_limit=SMOKE_EVAL_PAIRS if smoke else None,
            eval_amp="none",  # float32: bf16 rounding is amplified by the deep BN chains
            seeds=(0,) if smoke else (0, 1),
            per_model=dict(OURS_RECIPE),
            budget_s=SMOKE_BUDGET_S if smoke else CPU_BUDGET_S,
            demo_frames=12 if smoke else 24,
            tasks=_demo_tasks(smoke),
        )
    if name == "full":
        amp = os.environ.get("AMP", "none")
        steps = int(os.environ.get("PRETRAIN_STEPS", "20000"))
        return Scale(
            "full",
            (1024, 512),
            dict(amp=amp),
            eval_limit=None,
            eval_amp="none",
            tasks=TaskRecipe(
                dict(
                    steps=dict.fromkeys(TASKS, steps), lr=dict.fromkeys(TASKS, 1e-4), batch_size=8
                ),
                dict(amp=amp, crop=None),
                td_init_from_plain=False,
                eval_n=None,
                eval_amp="none",
                plain_max_time=None,
                budget_s=None,
            ),
        )
    raise ValueError(f"unknown scale {name!r}; known: {', '.join(SCALES)}")


def _demo_tasks(smoke: bool) -> TaskRecipe:
    """Tables 3 / 5 on the demo data at smoke (``smoke``) or cpu."""
    return TaskRecipe(
        # depth at lr 1e-3 saturates its sigmoid disparities (constant 100 m); 3e-4 learns.
        # cpu: 300 steps of 4 at 256 x 128 (~1 s each on one AVX2 core)
        dict(
            steps=dict.fromkeys(TASKS, 80 if smoke else 300),
            lr={"lane": 1e-3, "depth": 3e-4, "detection": 1e-3},
            batch_size=4,
        ),
        # cpu: 48 steps of 2 full 256 x 128 frames: on one AVX2 core in fp32 ~6 s a step for
        # ours33, ~16 s for ours71 (L_HT and the FIE included); the two tasks side by side
        dict(
            epochs=1000 if smoke else 10000,
            max_steps=8 if smoke else 48,
            batch_size=2,
            lr=5e-4,
            amp="auto",
            channels_last=True,
            crop=None,
        ),
        td_init_from_plain=True,
        eval_n=12 if smoke else None,
        eval_amp="auto" if smoke else "none",
        # a missing plain run (no Table 2 run of this scale), at Table 2's per-model recipe
        # (ours: lr 1e-4).  smoke: 24 steps (Table 2's smoke runs: 15-27), ~5.5 min for the five
        # on a 2-core AVX2 CPU in fp32 (ours71 ~5 s / step), cap 4 min each; cpu: 120 steps,
        # 10 min at most each
        plain_max_time=240.0 if smoke else 600.0,
        budget_s=TASKS_SMOKE_BUDGET_S if smoke else TASKS_CPU_BUDGET_S,
        plain_steps=24 if smoke else 120,
        side_by_side=not smoke,
        td_max_time=600.0 if smoke else 1500.0,
    )
