"""The one runner of Tables 2-5: context, time budget, cached jobs, dispatch.

``run(name, scale, out, ...)`` sets the torch threads, resolves the device, starts the table's
time budget, calls the table's builder with a :class:`Context` and writes what it returns with
the one table writer (:mod:`paper.tables`).

A builder does its work as jobs (``Context.job``): a job has a record file (JSON) and a stamp
(a hash of everything that determines its result); a job whose record holds the same stamp, and
whose listed files exist, is reused, otherwise its folder is cleared and it runs, and its record
is written last (atomically), so an interrupted job is redone on the next invocation.  A job
without a stamp always runs (Table 2: a budgeted run's length depends on the time left).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from paper.scales import SCALES, TASK_SCALES, Scale, get_scale
from paper.tables import Table, write_json, write_table
from runkit.atomicio import sha256_file

REPO = Path(__file__).resolve().parents[1]


class ReproduceError(RuntimeError):
    """A reproduction run cannot go on (missing data, missing earlier table); the CLI's exit 1."""


# --------------------------------------------------------------------------------- budget
@dataclass
class Budget:
    """A wall-clock budget (None = unlimited) that started when this object was made."""

    seconds: float | None
    t0: float = field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return math.inf if self.seconds is None else self.seconds - self.elapsed()

    def share(
        self,
        weight: float = 1.0,
        of: float = 1.0,
        reserve: float = 0.0,
        fraction: float = 1.0,
        lo: float = 0.0,
        hi: float = math.inf,
    ) -> float:
        """``fraction`` x (time left - ``reserve``) x ``weight`` / ``of``, clipped to [lo, hi]:
        one run's time cap when the runs still to go weigh ``of`` in all."""
        return max(lo, min(hi, fraction * (self.left() - reserve) * weight / of))


# ------------------------------------------------------------------------ side by side
# how worker processes start: spawn, as a forked child of a process whose OpenMP threads ran
# can hang in its first parallel region (the stubbed tests fork, to keep their stubs)
WORKER_START_METHOD = "spawn"
JOIN_TIMEOUT_S = 30.0  # a terminated side-by-side job's exit, before it is killed


def worker_cpus(ctx: Context, n: int) -> list[set[int] | None]:
    """The CPU sets of ``n`` processes working side by side: on the CPU with a budget and
    ``n`` > 1, one process per job when there is a usable CPU for each (each pinned to its own
    CPUs, so each gets the whole budget on its own cores, as ``n`` sequential parts would get
    1 / ``n`` of it; empty set: no affinity API, unpinned); else one entry, None: in turn here."""
    from enhance.threads import usable_cpus

    if n < 2 or ctx.device != "cpu" or ctx.budget.seconds is None or usable_cpus() < n:
        return [None]
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return [set() for _ in range(n)]
    return [set(cpus[i::n]) for i in range(n)]


def _pinned(fn: Callable, cpus: set[int] | None, threads: int, args: tuple):
    import torch

    if cpus:
        os.sched_setaffinity(0, cpus)
    torch.set_num_threads(threads)
    return fn(*args)


def _worker(results, index: int, fn: Callable, cpus, threads: int, args: tuple) -> None:
    """One side-by-side job in its own process: posts ``(index, True, result)``, or ``(index,
    False, (exception, traceback text))`` when ``fn`` raises."""
    import pickle
    import signal
    import traceback

    # terminate() must end this process whatever it inherited: a forked worker (the tests' start
    # method) would run the parent's SIGTERM handler, post a SystemExit result into a queue the
    # parent no longer reads, fill its pipe while holding the queue's write lock, and deadlock
    # its sibling's exit and the parent's join (seen as a test suite that hung)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        results.put((index, True, _pinned(fn, cpus, threads, args)))
    except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
        try:
            pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an exception that cannot travel: its text does
            e = RuntimeError(f"{type(e).__name__}: {e}")
        results.put((index, False, (e, traceback.format_exc())))


class WorkerError(ReproduceError):
    """A side-by-side job's process died without a result (killed, out of memory)."""


def side_by_side(
    ctx: Context, what: str, fn: Callable, jobs: list[tuple], cpus: list[set[int]]
) -> tuple[list, int]:
    """``[fn(*args) for args in jobs]``, each call in its own process pinned to its CPU set
    (:func:`worker_cpus`), the torch threads split between them; (results in job order, torch
    threads per process).  ``what`` names the jobs in the log line.

    The first job to fail stops the others at once (its exception is raised here, with the
    worker's traceback as its cause), rather than after the others' hours of work; so do Ctrl-C
    and SIGTERM to this process, which would otherwise leave the workers running orphaned."""
    import multiprocessing
    import queue
    import signal
    import threading

    import torch

    per = max(1, torch.get_num_threads() // len(jobs))
    ctx.log(
        f"{len(jobs)} {what} side by side, one process each on CPUs "
        + " / ".join(",".join(map(str, sorted(c))) or "any" for c in cpus)
        + f", {per} torch thread(s) each"
    )
    mp = multiprocessing.get_context(WORKER_START_METHOD)
    posted = mp.Queue()
    procs = [
        mp.Process(target=_worker, args=(posted, i, fn, c, per, args), name=f"{what}-{i}")
        for i, (args, c) in enumerate(zip(jobs, cpus, strict=True))
    ]
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None

    def terminated(signum, frame):
        raise SystemExit(128 + signum)

    if main:
        signal.signal(signal.SIGTERM, terminated)
    done: dict[int, object] = {}
    try:
        for p in procs:
            p.start()
        while len(done) < len(procs):
            try:
                i, ok, value = posted.get(timeout=1.0)
            except queue.Empty:
                dead = [
                    (k, p.exitcode) for k, p in enumerate(procs) if k not in done and p.exitcode
                ]
                if dead:
                    k, code = dead[0]
                    raise WorkerError(
                        f"{what} job {k} ({procs[k].name}) died without a result "
                        f"(exit code {code}: killed or out of memory?)"
                    ) from None
                continue
            if not ok:
                err, text = value
                raise err from WorkerError(f"in {what} job {i}'s process:\n{text}")
            done[i] = value
        return [done[i] for i in range(len(procs))], per
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            if p.pid is not None:
                p.join(JOIN_TIMEOUT_S)
                if p.is_alive():  # stuck in its exit (a queue's feeder thread): no waiting on it
                    p.kill()
                    p.join()
        if main:
            signal.signal(signal.SIGTERM, previous)


# --------------------------------------------------------------------------------- stamps
def stamp(obj) -> str:
    """Short hash of a JSON-able description of a job's inputs."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def file_stamp(path: str | os.PathLike) -> str:
    """Short SHA-256 of a file's bytes (checkpoints in a job's stamp)."""
    return sha256_file(path)[:16]


def cached(record: Path, key: str | None) -> dict | None:
    """The record at ``record`` if it holds stamp ``key`` (None never matches)."""
    if key is None or not record.is_file():
        return None
    try:
        doc = json.loads(record.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("stamp") == key else None


# --------------------------------------------------------------------------------- context
def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` when available, else ``cpu``; CUDA asked for but absent: an error."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ReproduceError(f"--device {name} requested but CUDA is not available here")
    return name


def hardware() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def resolve_path(p: str | os.PathLike) -> Path:
    """A path as written in a run's config.json: absolute, relative to here, or to the repo."""
    p = Path(p)
    if p.is_absolute() or p.exists():
        return p
    return REPO / p


@dataclass
class Context:
    """What a table builder gets: the scale, folders, device and budget of this invocation."""

    table: str
    scale: Scale
    out: Path
    work: Path
    device: str
    budget: Budget

    def log(self, msg: str) -> None:
        print(f"[{self.table}] {msg}", flush=True)

    def job(
        self,
        record: Path,
        key: str | None,
        run: Callable[[], dict],
        needs: tuple[Path, ...] = (),
        clear: Path | None = None,
    ) -> tuple[dict, bool]:
        """(record, reused): the cached record of stamp ``key`` when it and every file in
        ``needs`` exist; else ``clear`` is removed, ``run()`` runs and ``{"stamp": key, **its
        result}`` is written to ``record``."""
        done = cached(record, key)
        if done is not None and all(Path(p).is_file() for p in needs):
            return done, True
        if clear is not None and clear.exists():
            shutil.rmtree(clear)
        done = {"stamp": key, **run()}
        write_json(record, done)
        return done, False


# --------------------------------------------------------------------------------- tables
@dataclass(frozen=True)
class Spec:
    name: str
    module: str  # its builder is ``module.name(ctx) -> Table``
    scales: tuple[str, ...]
    work: str | None  # default work folder under OUT ({scale} filled in)
    budget: Callable[[Scale], float | None]
    # threads when --threads is not given: None = the idle cores (enhance.threads); a callable
    # of the scale name returning a count or None (leave torch's default)
    threads: Callable[[str], int | None] | None = None


def _task_threads(scale: str) -> int | None:
    env = os.environ.get("TORCH_THREADS")
    if env:
        return int(env)
    return 1 if scale == "smoke" else None  # shared 2-core machine: 1 avoids OpenMP spin-waits


def _task_budget(sc: Scale) -> float | None:
    return sc.tasks.budget_s if sc.tasks else None


TABLES: dict[str, Spec] = {
    "table2": Spec(
        "table2",
        "paper.table2",
        SCALES,
        "work-{scale}",
        lambda sc: sc.budget_s,
    ),
    "table3": Spec(
        "table3",
        "paper.tasks",
        TASK_SCALES,
        "work-tasks-{scale}",
        _task_budget,
        _task_threads,
    ),
    "table4": Spec(
        "table4",
        "paper.cost",
        SCALES,
        None,
        lambda sc: None,
    ),
    "table5": Spec(
        "table5",
        "paper.tasks",
        TASK_SCALES,
        "work-tasks-{scale}",
        _task_budget,
        _task_threads,
    ),
}


def set_threads(spec: Spec | None, scale: str, threads: int | None) -> None:
    from enhance.threads import set_threads as _set

    if threads is None and spec is not None and spec.threads is not None:
        n = spec.threads(scale)
        if n is not None:
            import torch

            torch.set_num_threads(n)
        return
    _set(threads)


def run(
    name: str,
    scale: str = "smoke",
    out: str | os.PathLike = "results",
    work: str | os.PathLike | None = None,
    device: str = "auto",
    threads: int | None = None,
    budget_s: float | None = None,
) -> Table:
    """Build table ``name`` (table2 | table3 | table4 | table5) and write it into ``out``.

    budget_s: wall-clock budget (default: the scale's for that table; smoke 16 min for Table 2,
    25 min for Tables 3 / 5, cpu 105 min, full none)."""
    import importlib

    spec = TABLES.get(name)
    if spec is None:
        raise ValueError(f"unknown table {name!r}; known: {', '.join(TABLES)}")
    if scale not in spec.scales:
        raise ValueError(f"{name} has no scale {scale!r}; known: {', '.join(spec.scales)}")
    sc = get_scale(scale)
    set_threads(spec, scale, threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if work is not None:
        work = Path(work)
    else:
        work = out / spec.work.format(scale=scale) if spec.work else out
    if spec.work:
        work.mkdir(parents=True, exist_ok=True)
    ctx = Context(
        name,
        sc,
        out,
        work,
        resolve_device(device),
        Budget(spec.budget(sc) if budget_s is None else budget_s),
    )
    table = getattr(importlib.import_module(spec.module), name)(ctx)
    paths = write_table(table, out, log=ctx.log)
    ctx.log(
        f"wrote {', '.join(str(p) for p in paths)} in {ctx.budget.elapsed():.0f} s",
    )
    return table
