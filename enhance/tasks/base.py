"""The task interface, its registry, task checkpoints, shard datasets with task labels, and the
torchvision-layout ResNet the task networks share.

A :class:`Task` wraps a perception network (``task.network``, an ``nn.Module`` that maps
N x 3 x H x W RGB in [0, 1] to a dict of outputs, one of which, ``"features"``, is the task
network's last conv feature map f_ht_last) with what the task-driven objective and the evaluation
need::

    outputs = task(images)                       # network forward (dict)
    loss = task.loss(outputs, batch)             # scalar L_HT against the batch's labels
    preds = task.predict(outputs, batch)         # per-image predictions (numpy / lists)
    metrics = task.metric([preds, ...], [batch, ...])   # dict of floats over a whole split
    outputs, f_ht = task.last_features(images)   # the forward plus f_ht_last (explicit return)

``build_task(name, **kw)`` builds a registered task (``depth``, ``lane``, ``detection``);
``freeze(task)`` puts its network in eval mode with ``requires_grad=False`` on every parameter;
gradients still flow *through* it to its input (nothing is detached).

Batches are dicts: ``degraded`` / ``clean`` float N x 3 x H x W in [0, 1] plus the task's label keys
(``Task.label_keys``): depth ``depth_gt`` (N x 1 x H x W metres, 0 = no ground truth), lane
``lanes`` (N x 6 x R, x per h_sample row, -2 = none) and ``h_samples`` (N x R), detection ``boxes``
(a list of per-image dicts with ``boxes`` (n x 4 xyxy pixels), ``labels`` (class indices) and
``iscrowd``).  :class:`TaskShardDataset` and :func:`collate` produce them from weathergen shards.

Task checkpoints (``save_task`` / ``load_task``) are dicts of tensors and strings only, readable
with ``torch.load(weights_only=True)``: ``{"format": "enhance-task-1", "task": name,
"task_kwargs": JSON, "state_dict": ..., "sha256": ...}``, read (and their SHA-256 checked) by
the project's one checkpoint reader, ``enhance.engine.checkpoint.read_checkpoint``.
``load_task`` also takes a plain state dict of the same architecture (and, through
``Task.convert_state_dict``, the foreign layouts each task knows: Monodepth2's encoder / decoder
files, torchvision's older RetinaNet keys).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from enhance.augment import apply_to_labels
from enhance.data import ShardDataset, to_tensor
from enhance.engine.checkpoint import atomic_torch_save, checkpoint_digest, read_checkpoint

TASK_FORMAT = "enhance-task-1"

# --------------------------------------------------------------------------------------------
# torchvision-layout ResNet (same module names, hence the same state-dict keys, and the same init)
# --------------------------------------------------------------------------------------------


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters (torchvision.ops.FrozenBatchNorm2d):
    ``weight``, ``bias``, ``running_mean``, ``running_var`` are buffers, not parameters."""

    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight.reshape(1, -1, 1, 1)
        b = self.bias.reshape(1, -1, 1, 1)
        rv = self.running_var.reshape(1, -1, 1, 1)
        rm = self.running_mean.reshape(1, -1, 1, 1)
        scale = w * (rv + self.eps).rsqrt()
        return x * scale + (b - rm * scale)


def norm_layer(kind: str) -> Callable[[int], nn.Module]:
    if kind == "batch":
        return nn.BatchNorm2d
    if kind == "frozen":
        return FrozenBatchNorm2d
    raise ValueError(f"unknown norm {kind!r}; choose batch or frozen")


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None, norm=nn.BatchNorm2d):
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = norm(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = norm(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """torchvision's ResNet-v1.5 bottleneck (stride on the 3x3 conv)."""

    expansion = 4

    def __init__(self, inplanes, planes, stride=1, downsample=None, norm=nn.BatchNorm2d):
        super().__init__()
        self.conv1 = _conv1x1(inplanes, planes)
        self.bn1 = norm(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = norm(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = norm(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


RESNETS = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


class ResNetBody(nn.Module):
    """torchvision's ResNet without ``avgpool`` / ``fc``: conv1, bn1, relu, maxpool, layer1-4.

    Module names, shapes and initialisation (kaiming-normal fan-out convs, BN weight 1 / bias 0)
    follow ``torchvision.models.resnet``, so a torchvision (or Monodepth2 ``encoder.``) ResNet state
    dict loads with the same keys once its ``fc.*`` entries are dropped.  ``forward`` returns the
    five feature maps [relu(bn1(conv1)), layer1, layer2, layer3, layer4].
    """

    def __init__(self, depth: int = 18, norm: str = "batch"):
        super().__init__()
        if depth not in RESNETS:
            raise ValueError(f"unsupported ResNet depth {depth}; choose {sorted(RESNETS)}")
        block, layers = RESNETS[depth]
        nl = norm_layer(norm)
        self.depth = depth
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nl(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, 64, layers[0], 1, nl)
        self.layer2 = self._make_layer(block, 128, layers[1], 2, nl)
        self.layer3 = self._make_layer(block, 256, layers[2], 2, nl)
        self.layer4 = self._make_layer(block, 512, layers[3], 2, nl)
        self.channels = [64, 64 * block.expansion, 128 * block.expansion]
        self.channels += [256 * block.expansion, 512 * block.expansion]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, block, planes, blocks, stride, nl) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                _conv1x1(self.inplanes, planes * block.expansion, stride),
                nl(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample, nl)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes, norm=nl) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> list[Tensor]:
        c1 = self.relu(self.bn1(self.conv1(x)))
        c2 = self.layer1(self.maxpool(c1))
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c1, c2, c3, c4, c5]


def drop_fc(state_dict: dict, prefix: str = "") -> dict:
    """A copy of a ResNet state dict without ``fc.*`` (and non-tensor entries)."""
    return {
        k: v
        for k, v in state_dict.items()
        if isinstance(v, Tensor) and not k.startswith(prefix + "fc.")
    }


# --------------------------------------------------------------------------------------------
# the task interface and registry
# --------------------------------------------------------------------------------------------


class Task:
    """A perception task around ``self.network``.  Subclasses set ``name``, ``label_keys``,
    ``default_alpha`` and implement ``loss``, ``predict``, ``targets``, ``score`` (or
    ``records`` + ``reduce``) and ``sample_labels``, and declare in ``label_targets`` which
    kind of augmentation target each label is (``mask``, ``lanes``, ``boxes``, ``width``:
    :func:`enhance.augment.apply_to_labels`; labels not named there do not move); the network
    has a ``feature_channels`` attribute (channels of f_ht_last)."""

    name = "task"
    label_keys: tuple[str, ...] = ()
    label_targets: dict[str, str] = {}
    default_alpha = 0.01
    #: metric names, and whether higher is better
    metric_directions: dict[str, bool] = {}
    #: the headline metric (Table 3 / 5)
    main_metric = ""

    def __init__(self, network: nn.Module, kwargs: dict | None = None):
        self.network = network
        self.kwargs = dict(kwargs or {})
        self.frozen = False

    # -- forward -----------------------------------------------------------------------------
    def __call__(self, images: Tensor) -> dict:
        return self.network(images)

    def last_features(self, images: Tensor) -> tuple[dict, Tensor]:
        """(network outputs, f_ht_last): the forward and the last conv features it returned."""
        out = self.network(images)
        return out, out["features"]

    @property
    def feature_channels(self) -> int:
        return int(self.network.feature_channels)

    # -- learning / evaluation ---------------------------------------------------------------
    def loss(self, outputs: dict, batch: dict) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, outputs: dict, batch: dict | None = None) -> list:  # pragma: no cover
        raise NotImplementedError

    def targets(self, batch: dict) -> list:  # pragma: no cover - abstract
        """The per-image ground truth of ``batch`` in the form ``score`` reads."""
        raise NotImplementedError

    def score(self, predictions: list, targets: list) -> dict:
        """Metrics of per-image predictions against per-image targets."""
        return self.reduce(self.records(predictions, targets))

    def records(self, predictions: list, targets: list) -> list:
        """Compact per-image evaluation records (what a streaming evaluation keeps; default:
        the (prediction, target) pairs; depth keeps its per-image errors)."""
        return list(zip(predictions, targets, strict=True))

    def reduce(self, records: list) -> dict:  # pragma: no cover - abstract
        """Metrics from the records of a whole split."""
        raise NotImplementedError

    def batch_records(self, predictions: list, batch: dict) -> list:
        """:meth:`records` of one batch's predictions against the batch's labels."""
        t = self.targets(batch)
        if len(predictions) != len(t):
            raise ValueError(f"batch of {len(t)} images has {len(predictions)} predictions")
        return self.records(list(predictions), t)

    def metric(self, predictions: Sequence[list], batches: Sequence[dict]) -> dict:
        """Metrics over a split: ``predictions[i]`` is what ``predict`` returned for
        ``batches[i]`` (a batch, or just its label keys: :meth:`labels_only`)."""
        if len(predictions) != len(batches):
            raise ValueError(f"{len(predictions)} prediction lists for {len(batches)} batches")
        recs = []
        for p, b in zip(predictions, batches, strict=True):
            recs += self.batch_records(p, b)
        return self.reduce(recs)

    def labels_only(self, batch: dict) -> dict:
        """The batch without its images (what ``metric`` needs to keep per batch)."""
        return {k: v for k, v in batch.items() if k not in ("degraded", "clean", "image")}

    # -- data --------------------------------------------------------------------------------
    def sample_labels(self, sample: dict, **context) -> dict:  # pragma: no cover - abstract
        """Label tensors of one shard sample (``weathergen.shards.ShardSet.sample``)."""
        raise NotImplementedError

    def crop_window(self, crop: tuple[int, int], frame: tuple[int, int]) -> tuple[int, int]:
        """The (h, w) px windows of (H, W) ``frame`` px frames the network takes for a requested
        (h, w) ``crop`` (default: the crop itself)."""
        return crop

    # -- state -------------------------------------------------------------------------------
    def to(self, device) -> Task:
        self.network.to(device)
        return self

    def train(self, mode: bool = True) -> Task:
        self.network.train(mode and not self.frozen)
        return self

    def eval(self) -> Task:
        self.network.eval()
        return self

    def parameters(self):
        return self.network.parameters()

    def state_dict(self) -> dict:
        return self.network.state_dict()

    def convert_state_dict(self, state_dict: dict) -> dict:
        """Map a foreign layout of this architecture to ``network``'s keys (identity here)."""
        return state_dict

    def load_state_dict(self, state_dict: dict, strict: bool = True):
        return self.network.load_state_dict(self.convert_state_dict(dict(state_dict)), strict)


_TASKS: dict[str, Callable[..., Task]] = {}


def register_task(name: str):
    def deco(fn):
        if name in _TASKS and _TASKS[name] is not fn:
            raise ValueError(f"task {name!r} is already registered")
        _TASKS[name] = fn
        return fn

    return deco


def build_task(name: str, **kwargs) -> Task:
    """Build the task registered as ``name`` (depth, lane, detection) with ``kwargs``.  The
    built-in tasks register when ``enhance.tasks`` (this module's package) is imported."""
    try:
        factory = _TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known: {', '.join(list_tasks())}") from None
    return factory(**kwargs)


def list_tasks() -> list[str]:
    """The registered task names (the built-in ones register with the package)."""
    return sorted(_TASKS)


def freeze(task: Task) -> Task:
    """Eval mode and ``requires_grad=False`` for every parameter of the task network.

    Nothing is detached: a loss on the network's output still back-propagates to its *input*
    (the enhanced image), which is how the task-driven objective trains the enhancer.
    ``task.train()`` keeps a frozen network in eval mode.
    """
    task.network.eval()
    task.network.requires_grad_(False)
    task.frozen = True
    return task


# --------------------------------------------------------------------------------------------
# task checkpoints
# --------------------------------------------------------------------------------------------


def save_task(task: Task, path: str | os.PathLike, extra: dict | None = None) -> None:
    """Write a task checkpoint (tensors and strings only, with the SHA-256 of its contents that
    :func:`load_task` verifies; atomic rename)."""
    obj = {
        "format": TASK_FORMAT,
        "task": task.name,
        "task_kwargs": json.dumps(task.kwargs, sort_keys=True),
        "state_dict": task.state_dict(),
    }
    if extra:
        obj.update(extra)
    obj["sha256"] = checkpoint_digest(obj)
    atomic_torch_save(obj, Path(path))


def load_task(
    path_or_state: str | os.PathLike | dict,
    name: str | None = None,
    strict: bool = True,
    **kwargs,
) -> Task:
    """A task with weights from a task checkpoint or a plain state dict.

    A task checkpoint (``save_task``) rebuilds its own task with its stored kwargs (``kwargs``
    override them).  A plain state dict (or a dict with a ``state_dict`` / ``model`` entry
    holding one) needs ``name``; the task is built with ``kwargs`` and the weights go through
    ``Task.convert_state_dict`` first.
    """
    from enhance.models import load_weights

    source = "the state dict" if isinstance(path_or_state, dict) else str(path_or_state)
    obj = path_or_state if isinstance(path_or_state, dict) else read_checkpoint(path_or_state)
    if not isinstance(obj, dict):
        raise ValueError(f"{source}: not a task checkpoint or state dict")
    if obj.get("format") == TASK_FORMAT:
        stored = json.loads(obj["task_kwargs"])
        if name is not None and name != obj["task"]:
            raise ValueError(f"{source}: checkpoint holds task {obj['task']!r}, not {name!r}")
        task = build_task(obj["task"], **{**stored, **kwargs})
        load_weights(task, obj["state_dict"], source, f"the {obj['task']} task", strict)
        return task
    if isinstance(obj.get("format"), str) and "objective" in obj:
        raise ValueError(
            f"{source}: an enhancer training checkpoint ({obj.get('model_name')}), not a task "
            "network (enhance pretrain-task writes one)"
        )
    if name is None:
        raise ValueError(f"{source}: a plain state dict needs the task name")
    for key in ("state_dict", "model"):
        if isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    task = build_task(name, **kwargs)
    load_weights(task, obj, source, f"the {name} task", strict)
    return task


# --------------------------------------------------------------------------------------------
# shard datasets with task labels
# --------------------------------------------------------------------------------------------


class TaskShardDataset(ShardDataset):
    """Frames of one split of a shard folder with the task's labels.

    Items are dicts: ``degraded``, ``clean`` (3 x H x W float in [0, 1]), the task's label keys,
    ``index`` and ``source``.  ``crop`` (None / 0 = full frames, an int or (h, w) px) cuts a
    random window and ``flip`` mirrors horizontally with p = 0.5, both drawn from
    (seed, epoch, index) (``dataset.epoch`` for plain keys, set by the caller); the labels move
    with the image as ``task.label_targets`` says (:func:`enhance.augment.apply_to_labels`); the
    windows are the ones the task network takes for ``crop`` (``task.crop_window``: lanes keep
    the full width, so ``crop=N`` cuts N x W windows).  ``clean_only`` iterates over the clean
    frames once each (pre-training the task network: a shard holds 4 degraded variants per clean
    frame).  ``context`` is passed to ``task.sample_labels`` (detection: ``boxes=BoxLabelIndex``).
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        task: Task,
        split: str | None = "test",
        limit: int | None = None,
        flip: bool = False,
        seed: int = 0,
        clean_only: bool = False,
        crop: int | tuple[int, int] | None = None,
        **context,
    ):
        self.task, self.flip, self.context = task, flip, context
        super().__init__(directory, split, crop, flip, False, seed)
        indices: list[int] = list(self.indices)
        if clean_only:
            groups = self.shards.clean_groups()
            indices = [groups[c][0] for c in sorted(groups)]
        has_labels = getattr(task, "has_labels", None)
        if has_labels is not None and indices:
            indices = [i for i in indices if has_labels(self.source(i), **context)]
            if not indices:
                raise ValueError(f"{directory}: no sample of split {split!r} has labels there")
        self.select(indices, limit)

    def window(self, crop: tuple[int, int]) -> tuple[int, int]:
        """The windows the task takes for ``crop`` (``task.crop_window``; lanes: full width)."""
        w, h = self.frame_size()
        return self.task.crop_window(crop, (h, w))

    def source(self, index: int) -> str:
        """The ``source`` of shard sample ``index`` (without reading its images)."""
        return self.shards.source(index)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Item ``i`` (or ``(epoch, i)``, the training loader's keys: the crop / flip of an item
        is drawn from (seed, epoch, index), else from (seed, ``self.epoch``, index))."""
        epoch, index = self.locate(key)
        s = self.shards.sample(index)
        labels = self.task.sample_labels(s, **self.context)
        deg, clean = s["degraded"], s["clean"]
        p = self.draw(epoch, index, clean.shape)
        if p is not None:
            deg, clean = self.transform.apply(deg, p), self.transform.apply(clean, p)
            labels = apply_to_labels(labels, self.task.label_targets, p)
        item = {"degraded": to_tensor(deg), "clean": to_tensor(clean), **labels}
        item["index"] = index
        item["source"] = s["source"]
        return item


def collate(items: list[dict]) -> dict:
    """Stack tensors of equal shape; keep everything else (box dicts, strings) as lists."""
    out = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        if isinstance(vals[0], Tensor) and all(v.shape == vals[0].shape for v in vals):
            out[key] = torch.stack(vals)
        elif isinstance(vals[0], int | float) and not isinstance(vals[0], bool):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out


def batch_to(batch: dict, device) -> dict:
    """Move a batch's tensors (and the tensors in its per-image dicts) to ``device``."""

    def move(v):
        if isinstance(v, Tensor):
            return v.to(device)
        if isinstance(v, dict):
            return {k: move(x) for k, x in v.items()}
        if isinstance(v, list):
            return [move(x) for x in v]
        return v

    return {k: move(v) for k, v in batch.items()}
