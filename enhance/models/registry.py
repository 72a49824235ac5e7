"""A small timm-like model registry.

``@register("name", ModelInfo(...))`` records a model factory (a class or a function returning an
``nn.Module``) with the facts about the model that training, evaluation and inference need (as
timm's ``pretrained_cfg`` carries ``input_size``); ``build("name", **kw)`` calls the factory with
the keyword arguments, ``model_info("name")`` returns the facts, ``list_models()`` the names.
The registry dicts below are the only module-level mutable state in ``enhance.models``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from torch import Tensor, nn

from enhance.padding import PAD_MODES, pad_to_multiple

F = TypeVar("F", bound=Callable[..., nn.Module])

_REGISTRY: dict[str, Callable[..., nn.Module]] = {}
_INFO: dict[str, ModelInfo] = {}


@dataclass(frozen=True)
class ModelInfo:
    """What a registered model needs and how it is trained by default; sizes in pixels.

    ``input_multiple``: H and W of the network's input must be multiples of it (1: any size);
    a training crop too.  ``pad_multiple`` / ``pad_mode``: evaluation and inference pad a frame
    at the bottom / right to multiples of ``pad_multiple`` (a multiple of ``input_multiple``) by
    ``pad_mode`` (``enhance.padding.PAD_MODES``) and crop the output back; a net that accepts
    any size still has its border outputs depend on that padding, so it is part of what a
    published figure was computed with.  ``default_loss``: the ``enhance.losses`` name that
    ``--loss auto`` trains with.  ``streamable``: ``enhance.inference.stream`` can run it in row
    strips.  ``default_lr``: the Adam learning rate of the model's recipe."""

    input_multiple: int = 1
    pad_multiple: int = 4
    pad_mode: str = "reflect"
    default_loss: str = "charbonnier"
    streamable: bool = False
    default_lr: float = 1e-4

    def __post_init__(self) -> None:
        if self.input_multiple < 1 or self.pad_multiple % self.input_multiple:
            raise ValueError(
                f"pad_multiple {self.pad_multiple} must be a multiple of input_multiple "
                f"{self.input_multiple} (>= 1)"
            )
        if self.pad_mode not in PAD_MODES:
            raise ValueError(
                f"pad_mode must be one of {', '.join(PAD_MODES)}, got {self.pad_mode!r}"
            )


def register(name: str, info: ModelInfo) -> Callable[[F], F]:
    """Decorator registering ``fn`` (class or factory function) under ``name`` with ``info``."""

    def deco(fn: F) -> F:
        if name in _REGISTRY and _REGISTRY[name] is not fn:
            raise ValueError(f"model {name!r} is already registered")
        _REGISTRY[name] = fn
        _INFO[name] = info
        return fn

    return deco


def _unknown(name: str) -> KeyError:
    return KeyError(f"unknown model {name!r}; known: {', '.join(list_models())}")


def model_info(name: str) -> ModelInfo:
    """The :class:`ModelInfo` the model ``name`` was registered with."""
    try:
        return _INFO[name]
    except KeyError:
        raise _unknown(name) from None


def frame_padding() -> tuple[int, str]:
    """(multiple, border mode) that pads a frame for every registered model: the least common
    multiple of their ``pad_multiple`` and the ``pad_mode`` they share (ValueError when they
    differ).  For callers that do not know their model (a runner of an exported ONNX file, a
    module handed to ``enhance.evaluate.enhance_images``)."""
    modes = {info.pad_mode for info in _INFO.values()}
    if len(modes) != 1:
        raise ValueError(f"the registered models pad by different modes: {sorted(modes)}")
    return math.lcm(*(info.pad_multiple for info in _INFO.values())), modes.pop()


def pad_for(name: str | None, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
    """(N x C x H x W ``x`` padded at the bottom / right as evaluation and inference pad the
    input of the model ``name``, the original (H, W)); ``name`` None: padded for any registered
    model (:func:`frame_padding`).  ``enhance.padding.crop_back`` crops the output back."""
    if name is None:
        multiple, mode = frame_padding()
    else:
        info = model_info(name)
        multiple, mode = info.pad_multiple, info.pad_mode
    return pad_to_multiple(x, multiple, mode)


def build(name: str, **kwargs) -> nn.Module:
    """Instantiate the model registered as ``name`` with ``kwargs``."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise _unknown(name) from None
    return factory(**kwargs)


def load_weights(net: nn.Module, state_dict, source: str, what: str, strict: bool = True) -> None:
    """``net.load_state_dict(state_dict)``; weights of another architecture are one ValueError
    naming ``source`` (the file) and ``what`` (the architecture) with counts of the missing,
    unexpected and differently shaped tensors, instead of torch's list of every key."""
    try:
        net.load_state_dict(state_dict, strict=strict)
    except (RuntimeError, KeyError, TypeError, AttributeError) as e:
        if not isinstance(state_dict, dict):
            raise ValueError(f"{source}: holds no state dict for {what}") from e
        mine = net.state_dict()
        kinds = {
            "missing": [k for k in mine if k not in state_dict],
            "unexpected": [k for k in state_dict if k not in mine],
            "of another shape": [
                k
                for k in mine
                if k in state_dict
                and tuple(getattr(state_dict[k], "shape", ())) != tuple(mine[k].shape)
            ],
        }
        found = [f"{len(v)} {kind}, e.g. {v[0]!r}" for kind, v in kinds.items() if v]
        raise ValueError(
            f"{source}: its weights are not those of {what} ({'; '.join(found) or e})"
        ) from None


def list_models() -> list[str]:
    """Sorted names of the registered models."""
    return sorted(_REGISTRY)


def is_model(name: str) -> bool:
    return name in _REGISTRY


def pin_kwargs(name: str, kwargs: dict) -> dict:
    """``kwargs`` plus the model's defaults that define its function (what a new checkpoint
    stores, so a later change of defaults cannot change what it loads as); models without such
    defaults return ``kwargs`` unchanged."""
    pin = getattr(_REGISTRY.get(name), "pin_kwargs", None)
    return pin(dict(kwargs)) if pin else dict(kwargs)


def stored_kwargs(name: str, kwargs: dict) -> dict:
    """The constructor keywords of a stored checkpoint's ``model_kwargs`` (a checkpoint written
    before ``pin_kwargs`` gets the defaults it was trained with)."""
    restore = getattr(_REGISTRY.get(name), "stored_kwargs", None)
    return restore(dict(kwargs)) if restore else dict(kwargs)
