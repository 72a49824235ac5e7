"""A small timm-like model registry.

``@register("name")`` records a model factory (a class or a function returning an ``nn.Module``);
``build("name", **kw)`` calls it with the keyword arguments; ``list_models()`` lists the names.
The registry dict below is the only module-level mutable state in ``enhance.models``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from torch import nn

F = TypeVar("F", bound=Callable[..., nn.Module])

_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def register(name: str) -> Callable[[F], F]:
    """Decorator registering ``fn`` (class or factory function) under ``name``."""

    def deco(fn: F) -> F:
        if name in _REGISTRY and _REGISTRY[name] is not fn:
            raise ValueError(f"model {name!r} is already registered")
        _REGISTRY[name] = fn
        return fn

    return deco


def build(name: str, **kwargs) -> nn.Module:
    """Instantiate the model registered as ``name`` with ``kwargs``."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(list_models())}") from None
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
