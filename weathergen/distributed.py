"""Shard tasks on a Dask cluster (``pip install weathergen-enhance[dask]``).

``weathergen synth ... --scheduler tcp://HOST:PORT`` submits one task per shard to a running Dask
cluster; ``--scheduler local --workers N`` starts a ``LocalCluster`` of N single-threaded worker
processes for the length of the run. The scheduler does the placement, the bookkeeping of dead
workers and the retries; nothing here is a home-made engine.

Why the output is byte-identical to a single-machine run: a task is a whole shard, its frames'
seeds depend only on the run seed, the split and the frame index, and the client writes the
manifest itself, in plan order, once every task is back.

Faults:

- A task that raises (a full disk, a flaky network file system) is resubmitted up to
  ``retries`` times (``client.submit(..., retries=...)``). Bad input frames are not retried: they
  are data errors (:class:`~weathergen.datasets.DatasetError`) and reach the caller as such, or
  are skipped with ``--on-error skip``.
- A worker process that dies mid-shard (killed, out of memory, its machine lost) costs only that
  shard: the scheduler reschedules the task on another worker (up to
  ``distributed.scheduler.allowed-failures`` deaths per task, default 3, after which the run
  stops with :class:`DistributedError`; finished shards stay and a rerun resumes). The dead
  worker's half-written shard exists only under its temporary name (``.NAME.tmp-PID``): the
  manifest never lists it and the run deletes it at the end.
- A client that dies (killed, its machine lost) releases the folder lock; the scheduler drops
  its queued tasks, and a task still running checks the lock (the run's
  :class:`~runkit.runlock.LockGuard`: held, with the run's token in its record) before each
  frame and before it renames its shard into the folder: it stops, drops its temporary file and
  renames nothing. A rerun resumes.

Workers need the package installed, the dataset root and the output folder at the same paths
(a shared file system). The output folder is passed as an absolute path; ``--root`` and split
files go as given (a skipped frame's path is recorded as spelled), so give them as absolute
paths, or as paths valid from the workers' working directory. Start them
single-threaded (``dask worker --nthreads 1 --nworkers N``) and, for about twice the speed,
without Dask's small malloc trim threshold (see :data:`LOCAL_CLUSTER_CONFIG`, which
``--scheduler local`` applies itself), e.g. with a Dask config file where the workers start::

    # ~/.config/dask/weathergen.yaml
    distributed:
      nanny:
        pre-spawn-environ:
          MALLOC_TRIM_THRESHOLD_: null
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from weathergen.datasets import DatasetError

# Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also switches off glibc's
# adaptive mmap threshold: every image-sized numpy temporary is then a fresh mmap, page-faulted
# and zeroed, and synthesis runs at about half speed (measured: 1.9 vs 4.0 frames/s at 512 x 256).
# Memory stays flat without it (benchmarks/bench_memory.py).
LOCAL_CLUSTER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


class DistributedError(RuntimeError):
    """The Dask side failed: missing package, unreachable scheduler, a task that kept dying."""


def _import_distributed():
    try:
        import distributed
    except ImportError as e:
        raise DistributedError(
            "--scheduler needs Dask distributed: pip install 'weathergen-enhance[dask]' "
            "(or pip install 'dask[distributed]')"
        ) from e
    return distributed


@contextlib.contextmanager
def connect(scheduler: str, workers: int = 1) -> Iterator:
    """A ``dask.distributed.Client`` for ``scheduler``: ``"local"`` starts (and stops) a
    LocalCluster of ``workers`` single-threaded processes, anything else is a scheduler address
    such as ``tcp://10.0.0.5:8786`` (how long to try: Dask's
    ``distributed.comm.timeouts.connect``, e.g. ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT``)."""
    distributed = _import_distributed()
    import dask

    with contextlib.ExitStack() as stack:
        if scheduler == "local":
            # The nannies live in this process and export their workers' variables into our
            # os.environ before each spawn; put it back afterwards.
            saved = dict(os.environ)

            def restore_environ() -> None:
                os.environ.clear()
                os.environ.update(saved)

            stack.callback(restore_environ)
            with dask.config.set(LOCAL_CLUSTER_CONFIG):
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=max(1, workers),
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address=None,
                    )
                )
            address = cluster
        else:
            address = scheduler
        try:
            client = stack.enter_context(distributed.Client(address))
        except (OSError, TimeoutError) as e:
            raise DistributedError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
        yield client


def shard_task(work: Callable, task, cfg, out_dir: str, guard: Callable | None = None) -> dict:
    """What a worker runs: ``work(task, cfg, out_dir)``, one whole shard (the pipeline passes
    :func:`weathergen.pipeline.synth_shard`, pickled by reference).

    A :class:`DatasetError` comes back as a value (it names a bad input file: retrying cannot
    help, and the exception class does not survive pickling). ``guard``: the run's
    :class:`~runkit.runlock.LockGuard`, passed on to ``work``: a task whose client died (or
    whose folder another run holds now) stops before the next frame and never renames its
    shard into the folder.
    """
    import cv2

    cv2.setNumThreads(1)
    try:
        if guard is None:
            return work(task, cfg, Path(out_dir))
        return work(task, cfg, Path(out_dir), guard=guard)
    except DatasetError as e:
        return {"task": task, "dataset_error": (e.path, e.problem)}


def run_tasks(
    work: Callable,
    tasks: list,
    cfg,
    out_dir: str | Path,
    scheduler: str,
    workers: int = 1,
    retries: int = 2,
    on_result: Callable[[dict], None] | None = None,
    guard: Callable | None = None,
) -> list[dict]:
    """Run ``work(task, cfg, out_dir)`` for each shard of ``tasks`` on the Dask cluster
    ``scheduler``; results in completion order.

    The first failure cancels the tasks not yet started and is raised (finished shards stay on
    disk for a rerun to resume).
    """
    distributed = _import_distributed()
    out = str(Path(out_dir).resolve())
    # cfg.root and split files go as given, not resolved: the paths of skipped frames in the
    # shards and the manifest spell them as given, and must match a single-machine run's.
    run_id = uuid.uuid4().hex[:8]
    results = []
    with connect(scheduler, workers) as client:
        futures = [
            client.submit(
                shard_task,
                work,
                t,
                cfg,
                out,
                guard,
                key=f"weathergen-{t.name}-{run_id}",
                retries=retries,
                priority=-k,  # plan order, so a stopped run leaves a prefix done
            )
            for k, t in enumerate(tasks)
        ]
        try:
            for fut in distributed.as_completed(futures):
                try:
                    r = fut.result()
                except distributed.KilledWorker as e:
                    raise DistributedError(
                        f"a worker died on every attempt at {fut.key} ({e}); finished shards "
                        "are kept, rerun to resume"
                    ) from e
                if "dataset_error" in r:
                    raise DatasetError(*r["dataset_error"])
                results.append(r)
                if on_result is not None:
                    on_result(r)
        except BaseException:
            client.cancel(futures)
            raise
    return results
