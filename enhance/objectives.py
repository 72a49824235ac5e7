"""The training objectives :func:`enhance.engine.fit` runs: what one step's loss is, which
parameters train, what else a checkpoint holds (``enhance.engine.loop.Objective``).

``RecoveryObjective(enhancer, loss_name)``: plain training (``enhance train``), the model's own
recovery loss on (degraded, clean) pairs.

``TaskDrivenObjective(enhancer, task, alpha, beta, use_fie)`` (paper section III-C;
``enhance train --task``)::

    out = enhancer.forward_features(degraded)          # image, stage_outputs, features = f_en_last
    L_R  = Charbonnier(out.image, clean, eps = 5e-3)    # or any enhance.losses LossFn
    task_out, f_ht = task.last_features(out.image)      # frozen task net, gradient flows through
    L_HT = task.loss(task_out, batch)                   # the task's own loss against its labels
    L_FI = || n(FIE_en(f_en)) - n(FIE_ht(f_ht)) ||^2    # enhance.fie
    total = L_R + alpha L_HT + beta L_FI

``alpha`` defaults to the paper's per-task value (lane 0.01, depth 0.05, detection 0.002).  The
paper gives no beta; the default here is 0.01 (L_FI lies in [0, 4]; at that weight it is of the
order of the Charbonnier term).  ``use_fie=False`` drops the FIE (Table 5 (c)).  The task network
is frozen (``enhance.tasks.freeze``): eval mode, no parameter gradients, and ``train()`` on the
objective leaves it in eval mode.  ``trainable_parameters()`` = enhancer + FIE parameters.
The task sees the raw enhancer output (no clamping: clamping would zero the task gradient wherever
the young enhancer leaves [0, 1]); evaluation clamps to [0, 1] as saved images would be.
Checkpoints hold the enhancer and ``objective.fie`` (``fie``: its state dict, fixed projections
included); ``objective.state_dict()`` also contains the frozen task net under ``task_net.``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from enhance.engine.config import DEFAULT_BETA
from enhance.engine.loop import Objective
from enhance.engine.runtime import Runtime
from enhance.fie import FeatureIdentityLoss
from enhance.losses import get_loss
from enhance.tasks.base import Task, batch_to, freeze

FIE_KEY = "fie"  # checkpoint entry: objective.fie.state_dict() (weights + fixed projections)


class RecoveryObjective(Objective):
    """The model's own recovery loss (``enhance.losses``; Charbonnier for ours) on
    (degraded, clean) pairs: ``loss(model.forward_features(degraded), degraded, clean)``.
    The forward pass runs under the run's autocast, the loss in float32."""

    kind = "recovery"
    plannable = True

    def __init__(self, enhancer: nn.Module, loss_name: str):
        super().__init__()
        self.enhancer = enhancer
        self.loss_name = loss_name
        self.loss_fn = get_loss(loss_name)

    def training_loss(self, batch, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        degraded, clean = batch
        with runtime.autocast():
            out = self.enhancer.forward_features(degraded)
        return self.loss_fn(out, degraded, clean)


def feature_channels(enhancer: nn.Module, size: int = 32) -> int:
    """Channels of ``enhancer.forward_features(x).features`` from a tiny dry run (eval mode,
    no grad; every module's train flag is restored)."""
    modes = {m: m.training for m in enhancer.modules()}
    enhancer.eval()
    try:
        p = next(enhancer.parameters(), None)
        dev = p.device if p is not None else torch.device("cpu")
        with torch.no_grad():
            f = enhancer.forward_features(torch.zeros(1, 3, size, size, device=dev)).features
    finally:
        for m, t in modes.items():
            m.training = t
    return int(f.shape[1])


class TaskDrivenObjective(Objective):
    """L_R + alpha L_HT + beta L_FI for one batch.  ``forward(batch)`` -> dict of loss tensors
    ``total``, ``recovery``, ``task``, ``fi`` (zero without FIE) plus float ``parts``.

    batch: ``degraded`` / ``clean`` (N x 3 x H x W in [0, 1]) and the task's label keys.
    recovery_loss: an ``enhance.losses`` LossFn ``(out, degraded, clean) -> (loss, parts)``
        (default: Charbonnier on the final image, eps 5e-3).
    """

    def __init__(
        self,
        enhancer: nn.Module,
        task: Task,
        alpha: float | None = None,
        beta: float = DEFAULT_BETA,
        use_fie: bool = True,
        recovery_loss: Callable | None = None,
        fie_kwargs: dict | None = None,
        en_channels: int | None = None,
    ):
        super().__init__()
        self.enhancer = enhancer
        self.task = freeze(task)
        self.task_net = task.network  # a submodule so .to(device) moves it
        self.alpha = float(task.default_alpha if alpha is None else alpha)
        self.beta = float(beta)
        self.use_fie = bool(use_fie)
        self.recovery_loss = recovery_loss or get_loss("charbonnier")
        self.loss_name = getattr(recovery_loss, "__name__", "charbonnier")
        self.info: dict = {}  # config.json / summary entries (Objective.describe)
        self.fie = None
        if self.use_fie:
            c_en = en_channels or feature_channels(enhancer)
            self.fie = FeatureIdentityLoss(c_en, task.feature_channels, **(fie_kwargs or {}))

    def train(self, mode: bool = True):
        super().train(mode)
        self.task_net.eval()  # frozen: BatchNorm statistics stay those of pre-training
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        params = list(self.enhancer.parameters())
        if self.fie is not None:
            params += list(self.fie.parameters())
        return params

    kind = "task-driven"
    nonfinite_hint = "Try a lower --lr, --alpha or --beta, --amp none, or --grad-clip."

    def training_loss(self, batch: dict, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        with runtime.autocast():
            terms = self(batch)
        return terms["total"], terms["parts"]

    def batch_to(self, batch: dict, runtime: Runtime) -> dict:
        batch = batch_to(batch, runtime.device)
        for k in ("degraded", "clean"):
            batch[k] = runtime.to_device(batch[k])
        return batch

    def batch_len(self, batch: dict) -> int:
        return int(batch["degraded"].shape[0])

    # the memory plan (enhance.engine.memplan): every term is a mean over the batch's images
    # (lane: cross-entropy over equally many rows and lanes per image; detection and depth: per
    # image, then averaged; FIE: per image), so micro-batches weighted by their share of the
    # images give the whole batch's loss and gradient, BatchNorm aside (per micro-batch)
    plannable = True

    def sample_size(self, batch: dict) -> tuple[int, int]:
        h, w = batch["degraded"].shape[-2:]
        return int(h), int(w)

    def probe_batch(self, batch: dict, height: int, width: int) -> dict:
        """The first frame's images cropped to height x width, without labels (the task's
        labels live on the whole frame; :meth:`probe_loss` needs none)."""
        return {k: batch[k][:1, ..., :height, :width] for k in ("degraded", "clean")}

    def probe_loss(self, batch: dict, runtime: Runtime) -> Tensor:
        """The step's computation on a label-free probe: the enhancer, its recovery loss, the
        frozen task network on the enhanced image (every output it returns summed, in place of
        the task loss) and the FIE term, forward and backward."""
        with runtime.autocast():
            degraded, clean = batch["degraded"], batch["clean"]
            out = self.enhancer.forward_features(degraded)
            rec = self.recovery_loss(out, degraded, clean)
            rec = rec[0] if isinstance(rec, tuple) else rec
            task_out, f_ht = self.task.last_features(out.image)
            stand_in = sum(t.float().mean() for t in float_tensors(task_out))
            total = rec + self.alpha * stand_in
            if self.fie is not None:
                total = total + self.beta * self.fie(out.features, f_ht)
        return total

    def split_batch(self, batch: dict, size: int) -> list[dict]:
        return split_frames(batch, self.batch_len(batch), size)

    def extra_state(self) -> dict:
        return {FIE_KEY: self.fie.state_dict()} if self.fie is not None else {}

    def load_extra_state(self, ckpt: dict) -> None:
        if self.fie is not None:
            self.fie.load_state_dict(ckpt[FIE_KEY])

    def postfix(self, parts: dict[str, float]) -> dict[str, str]:
        return {"task": f"{parts['task']:.3f}", "fi": f"{parts['fi']:.3f}"}

    def describe(self) -> dict:
        return self.info

    def forward(self, batch: dict) -> dict:
        degraded, clean = batch["degraded"], batch["clean"]
        out = self.enhancer.forward_features(degraded)
        rec = self.recovery_loss(out, degraded, clean)
        rec, parts = rec if isinstance(rec, tuple) else (rec, {})
        task_out, f_ht = self.task.last_features(out.image)
        l_ht = self.task.loss(task_out, batch).float()
        if self.fie is not None:
            l_fi = self.fie(out.features, f_ht)
        else:
            l_fi = torch.zeros((), device=rec.device)
        total = rec + self.alpha * l_ht + self.beta * l_fi
        parts = dict(parts)
        parts.update(
            recovery=float(rec.detach()), task=float(l_ht.detach()), fi=float(l_fi.detach())
        )
        return {"total": total, "recovery": rec, "task": l_ht, "fi": l_fi, "parts": parts}


def float_tensors(value) -> list[Tensor]:
    """The floating-point tensors inside a network's output (dicts, lists, tuples)."""
    if isinstance(value, Tensor):
        return [value] if value.is_floating_point() else []
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, list | tuple):
        return [t for v in value for t in float_tensors(v)]
    return []


def split_frames(batch: dict, n: int, size: int) -> list[dict]:
    """A dict batch of ``n`` frames in micro-batches of at most ``size`` frames: each tensor and
    list of one entry per frame is cut along the frames, anything else (constants of the batch)
    kept."""
    out = []
    for i in range(0, n, size):
        chunk = {}
        for k, v in batch.items():
            per_frame = (isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == n) or (
                isinstance(v, list) and len(v) == n
            )
            chunk[k] = v[i : i + size] if per_frame else v
        out.append(chunk)
    return out


class TaskPretrainObjective(Objective):
    """A task network's own loss on the CLEAN images of a batch (``enhance pretrain-task``):
    ``task.loss(task(clean), batch)``, in float32.  The network that trains (and checkpoints
    store under ``model``) is the task's, ``task.network``; there is no enhancer.

    The memory plan probes the network on crops of the first clean frame with every output it
    returns summed (the task's labels live on the whole frame); every task loss is a mean over
    the batch's images, so micro-batches weighted by their share give the batch's loss."""

    kind = "task-pretrain"
    plannable = True
    nonfinite_hint = "Try a lower --lr."

    def __init__(self, task: Task):
        super().__init__()
        self.task = task
        self.enhancer = task.network  # the network fit trains, checkpoints and moves
        self.loss_name = f"{task.name} task loss"

    def training_loss(self, batch: dict, runtime: Runtime) -> tuple[Tensor, dict[str, float]]:
        with runtime.autocast():
            out = self.task(batch["clean"])
        return self.task.loss(out, batch).float(), {}

    def batch_to(self, batch: dict, runtime: Runtime) -> dict:
        batch = batch_to(batch, runtime.device)
        batch["clean"] = runtime.to_device(batch["clean"])
        return batch

    def batch_len(self, batch: dict) -> int:
        return int(batch["clean"].shape[0])

    def sample_size(self, batch: dict) -> tuple[int, int]:
        h, w = batch["clean"].shape[-2:]
        return int(h), int(w)

    def probe_batch(self, batch: dict, height: int, width: int) -> dict:
        return {"clean": batch["clean"][:1, ..., :height, :width]}

    def probe_loss(self, batch: dict, runtime: Runtime) -> Tensor:
        with runtime.autocast():
            return sum(t.float().mean() for t in float_tensors(self.task(batch["clean"])))

    def split_batch(self, batch: dict, size: int) -> list[dict]:
        return split_frames(batch, self.batch_len(batch), size)

    def network_label(self, cfg) -> str:
        return f"{self.task.name} task network"

    def describe(self) -> dict:
        name = self.task.name
        return {
            "title": f"{name} task network on the clean frames",
            "desc": f"pretrain {name}",
            "summary": {"task": name},
        }
