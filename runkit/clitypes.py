"""Click pieces shared by the ``weathergen`` and ``enhance`` command lines (torch-free).

Conventions (both CLIs):

* Exit status 2: a usage error, reported by click (bad option value, missing argument, options
  that do not go together): :class:`click.UsageError` / :class:`click.BadParameter`.
* Exit status 1: a runtime failure (a missing or corrupt file, a shard folder without the
  requested split, a NaN loss, a dead worker...).  A :class:`CLIGroup` turns the library's
  exceptions (``OSError``, ``ValueError``, ``LookupError``, ``RuntimeError`` and its subclasses
  ``ShardError`` / ``DatasetError`` / ``NonFiniteLoss``, ``ArithmeticError``, ``MemoryError``)
  raised by any of its commands into a :class:`RuntimeFailure`: one line ``error: <message>`` on
  stderr, no traceback.  Set ``WEATHERGEN_TRACEBACK=1`` to get the traceback instead.
  Anything else (``TypeError``, ``AttributeError``...) is a bug and keeps its traceback.
* Sizes are ``WIDTHxHEIGHT`` (:data:`SIZE`, :class:`Size`).
* Every option has help text and shows its default (:data:`CONTEXT_SETTINGS`).
* Ctrl-C and SIGTERM stop a command the same way (``runkit.interrupt``): its clean-up runs
  (temporary files removed, pools and locks closed) and it exits with 130 / 143.
"""

from __future__ import annotations

import os
import re
import signal
import sys
from typing import Any, NoReturn

import click

from runkit.interrupt import signal_of, sigterm_interrupts

EXIT_RUNTIME = 1
EXIT_USAGE = 2  # click.UsageError.exit_code
TRACEBACK_ENV = "WEATHERGEN_TRACEBACK"
CONTEXT_SETTINGS: dict[str, Any] = {"show_default": True}

# what a library raises for bad input or a failed run (ShardError, DatasetError, DistributedError
# and NonFiniteLoss are RuntimeErrors; FileNotFoundError / FileExistsError are OSErrors)
RUNTIME_ERRORS: tuple[type[BaseException], ...] = (
    OSError,
    ValueError,
    LookupError,
    RuntimeError,
    ArithmeticError,
    MemoryError,
    EOFError,
)


class RuntimeFailure(click.ClickException):
    """A runtime failure: ``error: <message>`` on stderr, exit status 1."""

    exit_code = EXIT_RUNTIME

    def show(self, file: Any = None) -> None:
        click.echo(f"error: {self.format_message()}", file=file, err=file is None)


# torch re-raises an exception of a DataLoader worker with the worker's traceback as its message
_WORKER_WRAPPED = re.compile(r"Caught \w+ in (DataLoader worker process \d+)\.")
_EXCEPTION_LINE = re.compile(r"[A-Za-z_][\w.]*: ")


def _unwrap_worker(text: str) -> str:
    """The original message of a DataLoader worker's exception, and which worker."""
    m = _WORKER_WRAPPED.match(text)
    if m is None:
        return text
    lines = text.splitlines()
    last = max((i for i, ln in enumerate(lines) if _EXCEPTION_LINE.match(ln)), default=None)
    if last is None:
        return text
    message = "\n".join([lines[last].split(": ", 1)[1], *lines[last + 1 :]])
    return f"{message} (in {m.group(1)})"


def describe(exc: BaseException) -> str:
    """A one-line message for ``exc`` that names the file or the problem."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
        if exc.filename2 is not None:
            text += f" (and {exc.filename2})"
    elif isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        text = exc.args[0]  # str(KeyError) would quote it
    else:
        text = _unwrap_worker(str(exc))
    text = " ".join(line.strip() for line in text.splitlines() if line.strip())
    if not text:
        text = "out of memory" if isinstance(exc, MemoryError) else type(exc).__name__
    return text


def as_runtime_failure(exc: BaseException) -> RuntimeFailure | None:
    """The :class:`RuntimeFailure` a CLI reports for ``exc``; None for click's own exceptions
    (usage errors, ``Exit``, ``Abort``) and for exceptions that are bugs (they keep their
    traceback)."""
    if isinstance(exc, (click.ClickException, click.exceptions.Exit, click.exceptions.Abort)):
        return None
    if not isinstance(exc, RUNTIME_ERRORS):
        return None
    return RuntimeFailure(describe(exc))


def exit_interrupted(e: KeyboardInterrupt, hint: str = "") -> NoReturn:
    """Report a command stopped by Ctrl-C / SIGTERM (``interrupted (SIGTERM): <hint>`` on
    stderr) and exit with 128 + the signal, as a shell reports it."""
    name = signal.Signals(signal_of(e)).name
    click.echo(f"interrupted ({name})" + (f": {hint}" if hint else ""), err=True)
    sys.exit(128 + signal_of(e))


class CLIGroup(click.Group):
    """A click group whose commands report library errors as :class:`RuntimeFailure` (exit 1)
    and show every option's default."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        settings = {**CONTEXT_SETTINGS, **(kwargs.pop("context_settings", None) or {})}
        super().__init__(*args, context_settings=settings, **kwargs)

    def invoke(self, ctx: click.Context) -> Any:
        try:
            with sigterm_interrupts():  # SIGTERM as Ctrl-C: every command cleans up the same
                return super().invoke(ctx)
        except KeyboardInterrupt as e:  # not handled by the command itself (synth, train)
            exit_interrupted(e)
        except Exception as e:
            failure = as_runtime_failure(e)
            if failure is None or os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
                raise
            raise failure from e


class Size(click.ParamType):
    """``WIDTHxHEIGHT`` (``512x256``; ``X`` also accepted) -> ``(width, height)`` ints, each at
    least ``minimum`` pixels; with ``keep_aspect`` also ``WIDTHx0`` -> ``(width, 0)`` (the
    command computes the height from its input's aspect)."""

    name = "size"

    def __init__(self, minimum: int = 8, keep_aspect: bool = False) -> None:
        self.minimum = int(minimum)
        self.keep_aspect = bool(keep_aspect)

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "WxH"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[int, int]:
        if isinstance(value, (tuple, list)) and len(value) == 2:
            parts = [str(v) for v in value]
        else:
            parts = str(value).strip().lower().split("x")
        try:
            if len(parts) != 2:
                raise ValueError
            w, h = (int(p) for p in parts)
        except ValueError:
            self.fail(
                f"expected WIDTHxHEIGHT such as 1024x512, got {value!r}", param=param, ctx=ctx
            )
        if w < self.minimum or (h < self.minimum and not (self.keep_aspect and h == 0)):
            zero = ""
            if self.keep_aspect and w >= self.minimum:
                zero = f" (or a height of 0: keep the aspect, {w}x0)"
            self.fail(
                f"{w}x{h}: width and height must be at least {self.minimum} px{zero}",
                param=param,
                ctx=ctx,
            )
        return w, h

    def __repr__(self) -> str:
        return f"Size(minimum={self.minimum}, keep_aspect={self.keep_aspect})"


SIZE = Size()

__all__ = [
    "CLIGroup",
    "CONTEXT_SETTINGS",
    "EXIT_RUNTIME",
    "EXIT_USAGE",
    "RUNTIME_ERRORS",
    "RuntimeFailure",
    "SIZE",
    "Size",
    "TRACEBACK_ENV",
    "as_runtime_failure",
    "describe",
]
