"""Checkpoints: what they hold, how they are written (atomically, the previous one kept) and read
(``weights_only=True``, SHA-256 verified): :func:`read_checkpoint` reads every checkpoint file of
the project (training runs, enhancer weights, task networks), :func:`read_enhancer` is the one
reader of enhancer weights.

Checkpoint faults: ``last.pt`` is never overwritten in place.  A save writes a temporary file,
fsyncs it, moves the current ``last.pt`` to ``last.prev.pt`` and the new file to ``last.pt``, then
fsyncs the folder.  Every checkpoint carries a SHA-256 of its contents (``sha256``, over the
tensors' bytes and the primitives), checked on load.  Resuming takes ``last.pt`` if it loads and
verifies, else ``last.prev.pt`` (with a warning).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path

import torch
from torch import nn

from enhance.models import build, load_weights, stored_kwargs
from runkit.atomicio import atomic_open

CKPT_FORMAT = "enhance-checkpoint-1"


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """torch.save ``obj`` to ``path`` atomically (``runkit.atomicio.atomic_open``)."""
    with atomic_open(path) as f:
        torch.save(obj, f)


def previous_path(path: str | os.PathLike) -> Path:
    """Where :func:`save_checkpoint` keeps the previous checkpoint: last.pt -> last.prev.pt."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(obj: dict, path: str | os.PathLike, keep_previous: bool = True) -> None:
    """Write a checkpoint so that a kill at any moment leaves a good one to resume from.

    Temporary file + fsync, then the current ``path`` becomes :func:`previous_path` and the new
    file ``path`` (two renames), then the folder is fsynced.  Killed while writing: ``path`` is
    untouched; killed between the renames: ``path`` is missing and the previous one is in place.
    """
    with atomic_open(path, previous_path(path) if keep_previous else None) as f:
        torch.save(obj, f)


def _hash_into(h, obj) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(b"D%d" % len(obj))
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _hash_into(h, obj[k])
    elif isinstance(obj, list | tuple):
        h.update(b"L%d" % len(obj))
        for v in obj:
            _hash_into(h, v)
    else:
        h.update(f"{type(obj).__name__}:{obj!r}".encode())


def checkpoint_digest(ckpt: dict) -> str:
    """SHA-256 over a checkpoint's contents (tensor bytes, dtypes, shapes, keys, primitives),
    its own ``sha256`` entry left out."""
    h = hashlib.sha256()
    _hash_into(h, {k: v for k, v in ckpt.items() if k != "sha256"})
    return h.hexdigest()


REQUIRED_KEYS = ("model", "optimizer", "scaler", "rng", "config", "step", "epoch")


NOT_OURS = "not a checkpoint of this project"
_GLOBAL = re.compile(r"Unsupported global: GLOBAL ([\w.]+)")


def load_failure(path: str | os.PathLike, e: BaseException) -> ValueError:
    """The one-line ValueError for a file ``torch.load(..., weights_only=True)`` refused.

    A file that is not a PyTorch archive (text, another format) or holds pickled Python objects
    (which this project's checkpoints never do: they hold tensors and JSON text only) is "not a
    checkpoint of this project". torch's advice to load such a file with ``weights_only=False``
    is left out: that runs code from the file."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError:
        size, head = -1, b""
    archive = zipfile.is_zipfile(path)
    if not archive and not head.startswith(b"\x80"):  # neither torch.save's zip nor a pickle
        if size == 0:
            kind = "an empty file"
        elif all(32 <= b < 127 or b in b"\t\r\n" for b in head):
            kind = "a text file"
        else:
            kind = f"{size} bytes of another format"
        return ValueError(f"{path}: {NOT_OURS} ({kind}, not a PyTorch archive)")
    if isinstance(e, pickle.UnpicklingError) and "weights only" in str(e).lower():
        m = _GLOBAL.search(str(e))
        what = f" ({m[1]})" if m else ""
        return ValueError(
            f"{path}: {NOT_OURS}: it holds pickled Python objects{what}, which checkpoints of "
            "enhance never do (tensors and JSON text only); it was not loaded"
        )
    first = str(e).splitlines()[0] if str(e) else ""
    return ValueError(
        f"{path}: unreadable checkpoint, truncated or damaged ({type(e).__name__}: {first})"
    )


def _read(path: str | os.PathLike, map_location="cpu"):
    """``torch.load(path, weights_only=True)``; anything unreadable is a ValueError naming it
    (:func:`load_failure`)."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # a truncated zip, a broken pickle, a pickled object, text, ...
        raise load_failure(path, e) from e


def _verify(ckpt: dict, path: str | os.PathLike) -> dict:
    """``ckpt`` if its SHA-256 (when it carries one) matches its contents, else ValueError."""
    if "sha256" in ckpt and checkpoint_digest(ckpt) != ckpt["sha256"]:
        raise ValueError(f"{path}: checksum mismatch (the file is corrupt)")
    return ckpt


def read_checkpoint(path: str | os.PathLike, map_location="cpu"):
    """What ``path`` holds, read with ``weights_only=True``; a dict carrying a SHA-256
    (``sha256``: training and task checkpoints) is verified against its contents.  Anything
    unreadable or corrupt is a ValueError naming ``path``; a missing file FileNotFoundError."""
    obj = _read(path, map_location)
    return _verify(obj, path) if isinstance(obj, dict) else obj


def load_checkpoint(path: str | os.PathLike, map_location="cpu", verify: bool = True) -> dict:
    """Read a training checkpoint with ``weights_only=True``; check its format and
    (``verify``) its SHA-256 when it carries one.  Raises ValueError on anything that does not
    check out."""
    ckpt = read_checkpoint(path, map_location) if verify else _read(path, map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not an enhance checkpoint")
    return ckpt


def load_resume_checkpoint(run_dir: str | os.PathLike) -> tuple[dict, Path]:
    """(checkpoint, its path) to resume ``run_dir`` from: ``last.pt`` if it loads, verifies and
    holds a training state, else ``last.prev.pt`` (with a warning)."""
    run_dir = Path(run_dir)
    last = run_dir / "last.pt"
    problems = []
    for path in (last, previous_path(last)):
        if not path.is_file():
            problems.append(f"{path.name}: missing")
            continue
        try:
            ckpt = load_checkpoint(path)
            missing = [k for k in REQUIRED_KEYS if k not in ckpt]
            if missing:
                raise ValueError(f"{path}: incomplete checkpoint (no {', '.join(missing)})")
        except ValueError as e:
            problems.append(str(e))
            continue
        if path != last:
            warnings.warn(
                f"--resume: {'; '.join(problems)}; resuming from the previous checkpoint "
                f"{path} (step {ckpt['step']})",
                RuntimeWarning,
                stacklevel=2,
            )
        return ckpt, path
    raise FileNotFoundError(f"--resume: no good checkpoint in {run_dir} ({'; '.join(problems)})")


def remove_stale_temps(run_dir: str | os.PathLike) -> list[Path]:
    """Delete the temporary files a killed run left behind (``.NAME.tmp-PID``)."""
    gone = []
    for p in Path(run_dir).glob(".*.tmp-*"):
        with contextlib.suppress(OSError):
            p.unlink()
            gone.append(p)
    return gone


def read_enhancer(path: str | os.PathLike) -> tuple[str, dict, dict, dict]:
    """(registry name, model keywords, state dict, the whole checkpoint) of an enhancer file.

    Accepted: a training checkpoint of this package (``format`` = CKPT_FORMAT; its SHA-256 is
    verified) or a bare ``{"model": registry name, "state_dict": ..., "model_kwargs": ...}``.
    Model keywords a checkpoint does not record get the values it was trained with
    (``enhance.models.stored_kwargs``).  Raises ValueError naming ``path`` otherwise.
    """
    ckpt = read_checkpoint(path)
    if isinstance(ckpt, dict) and ckpt.get("format") == CKPT_FORMAT:
        name, sd, kw = ckpt["model_name"], ckpt["model"], ckpt.get("model_kwargs", "{}")
    elif (
        isinstance(ckpt, dict)
        and isinstance(ckpt.get("model"), str)
        and isinstance(ckpt.get("state_dict"), dict)
    ):
        name, sd, kw = ckpt["model"], ckpt["state_dict"], ckpt.get("model_kwargs", {})
    else:
        raise ValueError(
            f"{path}: not an enhancer checkpoint (expected an enhance training checkpoint or "
            "{'model': name, 'state_dict': ...})"
        )
    kw = json.loads(kw) if isinstance(kw, str) else dict(kw or {})
    return name, stored_kwargs(name, kw), sd, ckpt


def model_from_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[nn.Module, dict]:
    """(model in eval mode on ``device``, checkpoint dict) of an enhancer file
    (:func:`read_enhancer`)."""
    name, kwargs, sd, ckpt = read_enhancer(path)
    try:
        model = build(name, **kwargs)
    except KeyError as e:
        raise ValueError(f"{path}: {e.args[0]}") from None
    except TypeError as e:  # keywords of another architecture
        raise ValueError(f"{path}: model_kwargs {kwargs} do not build {name} ({e})") from None
    load_weights(model, sd, str(path), name)
    return model.to(device).eval(), ckpt


def load_enhancer(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[nn.Module, str]:
    """(enhancer in eval mode on ``device``, its registry name) of an enhancer file
    (:func:`model_from_checkpoint`)."""
    model, ckpt = model_from_checkpoint(path, device)
    return model, ckpt.get("model_name") or ckpt["model"]


def rng_state() -> dict:
    # world-size independent: the CPU generator and the current CUDA device's one (rank 0's)
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        if isinstance(cuda, list | tuple):  # older checkpoints: every device's state
            cuda = cuda[min(torch.cuda.current_device(), len(cuda) - 1)] if cuda else None
        if cuda is not None:
            torch.cuda.set_rng_state(cuda)


def training_state(model, opt, scaler, cfg, pos: dict, extra: dict | None = None) -> dict:
    """A checkpoint dict: model / optimizer / scaler state, RNG, configuration, position, extra
    entries, and the SHA-256 of all of it."""
    ckpt = {
        "format": CKPT_FORMAT,
        "model_name": cfg.model,
        "model_kwargs": json.dumps(cfg.model_kwargs, sort_keys=True),
        "config": cfg.to_json(),
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scaler": scaler.state_dict(),
        "rng": rng_state(),
        **pos,
        **(extra or {}),
    }
    ckpt["sha256"] = checkpoint_digest(ckpt)
    return ckpt
