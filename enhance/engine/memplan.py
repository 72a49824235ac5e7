"""The memory plan of a training run: will one step fit, and if not, how to train it so it does.

Before the first step :func:`plan_step` measures the peak of a short probe (one forward and
backward of a single sample at two small crops of the first batch), fits the peak as
``a + b x samples x pixels`` (bytes; ``a`` the workspace, ``b`` the activations per sample pixel),
and scales it to the step.  It checks that against the budget (``--memory-budget``, else the
memory available now: ``psutil`` / the cgroup limit on the CPU, ``torch.cuda.mem_get_info`` on
CUDA) and picks the fastest way that fits: the step as configured; with activation checkpointing
per block (exact: the same gradients and BatchNorm statistics); then micro-batches with gradient
accumulation (``enhance.engine.microbatch``; BatchNorm normalises each micro-batch by its own
statistics, the running statistics are the whole batch's).  The peak is measured as the rise of
the resident set (the kernel's high-water mark, reset before each probe) on the CPU and
``torch.cuda.max_memory_allocated`` on CUDA.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

GIB = 2**30
MARGIN = 1.15  # the probe's fit under-reads the step by up to ~6 % (ours71, 64^2 -> 256^2)
AVAILABLE_SHARE = 0.9  # of the memory available now, the share a run plans to use
PROBE_SIDE = 128  # px: the larger probe crop (the smaller one is half of it)


class StepDoesNotFit(RuntimeError):
    """One training step needs more memory than the budget (``--no-auto-fit``, or no plan fits)."""


@dataclass(frozen=True)
class LinearPeak:
    """Peak rise of one training step: ``workspace + per_sample_px x samples x pixels`` bytes."""

    workspace: float
    per_sample_px: float

    def bytes(self, samples: int, pixels: int) -> float:
        return self.workspace + self.per_sample_px * samples * pixels


@dataclass(frozen=True)
class MemoryPlan:
    """How a step runs: micro-batches of ``micro_batch`` samples (``micro_batches`` of them; 1 =
    the whole batch at once) with or without ``checkpoint`` (activation checkpointing per block);
    ``estimate`` / ``budget`` in bytes (peak of the process, the limit it is held to)."""

    batch: int
    micro_batch: int
    checkpoint: bool
    estimate: float
    budget: float
    budget_source: str
    reason: str = ""
    per_layer: bool = False  # checkpointing per harmonic layer too (``grad_checkpoint="layer"``)

    @property
    def level(self) -> bool | str:
        """The model's ``grad_checkpoint`` setting this plan runs with."""
        return "layer" if self.per_layer else self.checkpoint

    @property
    def micro_batches(self) -> int:
        return math.ceil(self.batch / self.micro_batch)

    def to_json(self) -> dict:
        return {**asdict(self), "micro_batches": self.micro_batches}

    def how(self) -> str:
        """The plan in words: micro-batches or the whole batch, checkpointing."""
        how = (
            "the whole batch at once"
            if self.micro_batches == 1
            else f"{self.micro_batches} micro-batches of <= {self.micro_batch} with gradient "
            "accumulation (BatchNorm statistics per micro-batch)"
        )
        if self.per_layer:
            return how + ", activation checkpointing per block and per layer"
        return how + (", activation checkpointing per block" if self.checkpoint else "")

    def line(self, what: str) -> str:
        """The one line ``enhance train`` prints; ``what`` names the step."""
        why = f" ({self.reason})" if self.reason else ""
        return (
            f"memory plan: one step of {what} needs ~{self.estimate / GIB:.1f} GiB, budget "
            f"{self.budget / GIB:.1f} GiB ({self.budget_source}): {self.how()}{why}"
        )


def rss_bytes() -> int:
    """This process's resident set now (bytes)."""
    import psutil  # type: ignore[import-untyped]

    return int(psutil.Process().memory_info().rss)


def _cgroup_free() -> float:
    """Bytes the process's cgroup may still take (inf without a limit)."""
    for limit, usage in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            text = Path(limit).read_text().strip()
            if text == "max" or int(text) >= 2**60:
                return math.inf
            return int(text) - int(Path(usage).read_text())
        except (OSError, ValueError):
            continue
    return math.inf


def memory_budget(
    device: torch.device, budget_gb: float | None, share: int = 1
) -> tuple[float, str]:
    """(bytes the process's peak may reach, where that came from).  ``budget_gb`` (the
    ``--memory-budget``) wins; else what this process holds plus ``AVAILABLE_SHARE`` of the
    memory available now, split among ``share`` processes of this machine."""
    if budget_gb is not None:
        return budget_gb * GIB, "--memory-budget"
    if device.type == "cuda":
        gpu_free, _ = torch.cuda.mem_get_info(device)
        held = torch.cuda.memory_allocated(device)
        return held + AVAILABLE_SHARE * gpu_free / share, "free GPU memory"
    import psutil

    free = min(float(psutil.virtual_memory().available), _cgroup_free())
    source = "available memory" if math.isinf(_cgroup_free()) else "cgroup limit"
    return rss_bytes() + AVAILABLE_SHARE * free / share, source


def _release_cpu_memory() -> None:
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # hand freed heap pages back: a clean baseline
    except OSError:
        pass


def _reset_rss_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")  # Linux: VmHWM := VmRSS
        return True
    except OSError:
        return False


def _rss_peak() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise OSError("no VmHWM in /proc/self/status")


def measure_peak(fn: Callable[[], None], device: torch.device) -> float:
    """Bytes the peak memory rises by while ``fn()`` runs."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        torch.cuda.synchronize(device)
        return float(torch.cuda.max_memory_allocated(device) - base)
    _release_cpu_memory()
    if not _reset_rss_peak():
        raise OSError("cannot measure the CPU peak here (needs Linux /proc/self/clear_refs)")
    base = rss_bytes()
    fn()
    return float(max(_rss_peak() - base, 0))


def fit_peak(small: tuple[int, float], large: tuple[int, float]) -> LinearPeak:
    """The line through two (pixels of one sample, peak rise in bytes) probes."""
    (p1, m1), (p2, m2) = small, large
    slope = max(m2 - m1, 0.0) / (p2 - p1)
    if slope == 0.0:  # noise swamped the smaller probe: all of the larger one is activations
        slope = m2 / p2
    return LinearPeak(max(m1 - slope * p1, 0.0), slope)


def probe_sizes(height: int, width: int) -> list[tuple[int, int]]:
    """Crops (h, w) the probe runs: a warm-up, the larger and the smaller (multiples of 16);
    the frame itself when it is no larger than the larger probe."""
    h2, w2 = min(height, PROBE_SIDE), min(width, PROBE_SIDE)
    if (h2, w2) == (height, width) or min(h2, w2) < 32:
        return [(height, width)]
    h2, w2 = h2 // 16 * 16, w2 // 16 * 16
    return [(h2 // 2, w2 // 2), (h2, w2), (h2 // 2, w2 // 2)]


def probe_peak(step: Callable[[int, int], None], height: int, width: int, device) -> LinearPeak:
    """Fit :class:`LinearPeak` from one-sample steps ``step(h, w)`` at :func:`probe_sizes`."""
    sizes = probe_sizes(height, width)
    if len(sizes) == 1:
        return LinearPeak(0.0, measure_peak(lambda: step(height, width), device) / (height * width))
    step(*sizes[0])  # warm-up: one-time allocations (kernels, caches) out of the measurement
    large = measure_peak(lambda: step(*sizes[1]), device)
    small = measure_peak(lambda: step(*sizes[2]), device)
    return fit_peak((sizes[2][0] * sizes[2][1], small), (sizes[1][0] * sizes[1][1], large))


def choose_plan(
    peak: Callable[[bool | str], LinearPeak],
    batch: int,
    pixels: int,
    base: float,
    budget: tuple[float, str],
    checkpoint: bool | str | None,
    keep: int | None = None,
) -> MemoryPlan:
    """The fastest exact plan whose estimate ``base + MARGIN x peak(level).bytes(m, pixels)``
    fits; ``level`` is a ``grad_checkpoint`` setting (False, True = per block, ``"layer"``).

    ``checkpoint``: the model's activation checkpointing now (None: it has none).  Tried in this
    order: as configured; per block (if off); per block and layer, the whole batch (exact, ~18 %
    slower than per block); micro-batches of the largest size that fits per block, then per
    layer.  ``keep``: the micro-batch size the run trained with so far (a resume), taken first
    where it fits, so the run goes on computing the same steps.  Raises :class:`StepDoesNotFit`
    when one sample at a time does not fit either."""
    limit, source = budget

    def estimate(level: bool | str, m: int) -> float:
        return base + MARGIN * peak(level).bytes(m, pixels)

    def plan(level: bool | str, m: int, reason: str = "") -> MemoryPlan:
        est = estimate(level, m)
        return MemoryPlan(batch, m, bool(level), est, limit, source, reason, level == "layer")

    now: bool | str = checkpoint if checkpoint is not None else False
    finer: list[bool | str] = [now]
    if checkpoint is not None:
        finer += [lv for lv in (True, "layer") if lv == "layer" or now is False]
    finer = list(dict.fromkeys(finer))
    if keep is not None and keep < batch:
        for level in finer:
            if estimate(level, keep) <= limit:
                return plan(level, keep, "the micro-batches the run trained with")
    for level in finer:
        if estimate(level, batch) <= limit:
            why = "" if level == now else "checkpointing turned on: the step does not fit without"
            return plan(level, batch, why)
    whole = f"the whole batch needs ~{estimate(finer[0], batch) / GIB:.1f} GiB"
    for level in [lv for lv in finer if lv] or finer:
        for k in range(2, batch + 1):
            m = math.ceil(batch / k)
            if estimate(level, m) <= limit:
                return plan(level, m, whole)
    raise StepDoesNotFit(
        f"one sample of {pixels} px needs ~{estimate(finer[-1], 1) / GIB:.1f} GiB even alone, "
        f"over the budget of {limit / GIB:.1f} GiB ({source}): use a smaller --crop or a larger "
        "--memory-budget"
    )


def fitting_options(
    peak: LinearPeak, batch: int, height: int, width: int, base: float, limit: float
) -> list[str]:
    """The options that would make the unsplit step fit ``limit``: a smaller --batch-size, a
    smaller --crop (multiple of 16), a larger --memory-budget."""
    out = []
    room = (limit - base) / MARGIN - peak.workspace
    per_sample = peak.per_sample_px * height * width
    if room >= per_sample:
        out.append(f"--batch-size {min(int(room // per_sample), batch - 1)}")
    side = int(math.sqrt(max(room, 0.0) / (peak.per_sample_px * batch))) // 16 * 16
    if side >= 16:
        out.append(f"--crop {side}")
    need = base + MARGIN * peak.bytes(batch, height * width)
    out.append(f"--memory-budget {math.ceil(need / GIB * 10) / 10:g}")
    return out


def local_processes() -> int:
    """Training processes sharing this machine's memory (the launcher's LOCAL_WORLD_SIZE)."""
    return max(int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1), 1)


def _probe_step(objective, batch, runtime) -> Callable[[int, int], None]:
    """``step(h, w)``: forward and backward of the first sample of ``batch`` cropped to h x w,
    gradients dropped."""

    def step(h: int, w: int) -> None:
        loss = objective.probe_loss(objective.probe_batch(batch, h, w), runtime)
        loss.backward()
        del loss
        for p in objective.parameters():
            p.grad = None

    return step


@contextlib.contextmanager
def probing(module: torch.nn.Module, device: torch.device) -> Iterator[None]:
    """While probing ``module`` in training mode: afterwards its state (weights, buffers, none
    added: FIE's per-size projections), its mode and the RNG are as they were before."""
    state = {k: v.clone() for k, v in module.state_dict().items()}
    training = module.training
    module.train()
    try:
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            _release_cpu_memory()
            yield
    finally:
        for name in set(module.state_dict()) - set(state):  # made by the probe's sizes
            owner, _, buffer = name.rpartition(".")
            delattr(module.get_submodule(owner), buffer)
        module.load_state_dict(state)
        module.train(training)


def _base_bytes(module: torch.nn.Module, device: torch.device) -> float:
    """What the process holds now plus the gradients and Adam's two moments of ``module``."""
    params = sum(p.numel() * p.element_size() for p in module.parameters() if p.requires_grad)
    held = torch.cuda.memory_allocated(device) if device.type == "cuda" else rss_bytes()
    return held + 3 * params


def check_step_fits(
    module: torch.nn.Module,
    step: Callable[[int, int], None],
    batch: int,
    size: tuple[int, int],
    device: torch.device,
    what: str,
    budget_gb: float | None = None,
    flags: tuple[str, ...] = ("--batch-size", "--crop", "--memory-budget"),
) -> MemoryPlan:
    """For a loop without micro-batches (``pretrain-task``): probe ``step(h, w)`` (forward and
    backward of one sample of ``module`` cropped to h x w), estimate the step of ``batch``
    samples of ``size`` (h, w) and return its plan (the whole batch); raises
    :class:`StepDoesNotFit` naming the need, the budget and the options among ``flags`` that
    fit when it does not.  ``module`` is left as it was (:func:`probing`)."""
    h, w = size
    with probing(module, device):
        peak = probe_peak(step, h, w, device)
        base = _base_bytes(module, device)
    limit, source = memory_budget(device, budget_gb)
    need = base + MARGIN * peak.bytes(batch, h * w)
    if need > limit:
        fits = fitting_options(peak, batch, h, w, base, limit)
        options = " or ".join(o for o in fits if o.split()[0] in flags) or "a smaller input"
        raise StepDoesNotFit(
            f"one step of {what} needs ~{need / GIB:.1f} GiB, over the budget of "
            f"{limit / GIB:.1f} GiB ({source}); it fits with {options}"
        )
    return MemoryPlan(batch, batch, False, need, limit, source)


def plan_training_step(
    objective,
    batch,
    runtime,
    budget_gb: float | None,
    auto_fit: bool,
    share: int = 1,
    keep: int | None = None,
) -> MemoryPlan:
    """Probe, estimate and plan the step of ``batch`` (module docstring) for ``objective`` (an
    :class:`enhance.engine.loop.Objective` whose ``plannable`` is true).  Leaves the objective as
    it found it (weights, buffers, none added, RNG, gradients, its checkpointing); the caller
    applies the plan.  ``keep`` as in :func:`choose_plan` (ignored without ``auto_fit``).  Raises
    :class:`StepDoesNotFit` when the configured step does not fit and ``auto_fit`` is off, naming
    the estimate and the options that would fit."""
    net = objective.enhancer
    device = runtime.device
    ckpt0: bool | str | None = getattr(net, "grad_checkpoint", None)
    n = objective.batch_len(batch)
    h, w = objective.sample_size(batch)
    peaks: dict[bool | str, LinearPeak] = {}

    def peak(ckpt: bool | str) -> LinearPeak:
        if ckpt not in peaks:
            if ckpt0 is not None:
                net.grad_checkpoint = ckpt
            peaks[ckpt] = probe_peak(_probe_step(objective, batch, runtime), h, w, device)
        return peaks[ckpt]

    try:
        with probing(objective, device):
            base = _base_bytes(objective, device)
            budget = memory_budget(device, budget_gb, share)
            plan = choose_plan(peak, n, h * w, base, budget, ckpt0, keep if auto_fit else None)
    finally:
        if ckpt0 is not None:
            net.grad_checkpoint = ckpt0
    if not auto_fit and (plan.micro_batches > 1 or plan.level != (ckpt0 or False)):
        cur = peaks[ckpt0 or False]
        need = base + MARGIN * cur.bytes(n, h * w)
        options = fitting_options(cur, n, h, w, base, budget[0])
        if plan.level != (ckpt0 or False) and plan.micro_batches == 1:
            value = "layer" if plan.per_layer else "true"
            options.insert(0, f"--model-arg grad_checkpoint={value}")
        raise StepDoesNotFit(
            f"one step of {n} x {w}x{h} needs ~{need / GIB:.1f} GiB, over the budget of "
            f"{budget[0] / GIB:.1f} GiB ({budget[1]}), and --no-auto-fit keeps it as configured; "
            f"it fits with {' or '.join(options)}, or without --no-auto-fit ({plan.how()})"
        )
    return plan
