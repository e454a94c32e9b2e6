"""Where the task graph runs: in this process (synchronous), on a LocalCluster, or on a running scheduler.

Every executor calls ``on_result(result)`` in the calling thread as each task finishes, so the
caller can print progress and write finished episodes while later ones are still being computed.
The synchronous executor runs one episode's tasks at a time, in episode order, with no threads
or processes (for debugging and tests).

Distributed runs need the workers to see the same paths as this process (the input dataset and
the stage cache): with ``--scheduler`` on other machines, put both on a shared filesystem.

A task that fails on bad input (``InputError``) or on the environment (disk full, read-only,
permission) is reported once, as the CLI's one line: the worker's own "Compute Failed" log record
with its traceback dump is dropped (:class:`QuietInputErrors`). Any other failure keeps that record.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import dask
from dask.callbacks import Callback
from dask.delayed import Delayed
from distributed.diagnostics.plugin import WorkerPlugin

from pipeline.dag import StageResult

OnResult = Callable[[StageResult], None]


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's total)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_QUIET_TEXT = ("InputError(", "No space left on device", "Read-only file system", "Permission denied",
               "Disk quota exceeded", "Operation not permitted", "File too large")


def quiet_failed_task(record: logging.LogRecord) -> bool:
    """Logging filter for ``distributed.worker``: False (drop) for the "Compute Failed" record of a task
    that raised an InputError or an environment OSError; the CLI reports those in one line."""
    if not str(record.msg).startswith("Compute Failed"):
        return True
    args = record.args if isinstance(record.args, tuple) else ()
    exception_text = str(args[3]) if len(args) > 3 else ""
    return not any(t in exception_text for t in _QUIET_TEXT)


class QuietInputErrors(WorkerPlugin):
    """Installs :func:`quiet_failed_task` in every worker (also ones started later)."""

    name = "airexo-quiet-input-errors"

    def setup(self, worker: Any) -> None:
        logger = logging.getLogger("distributed.worker")
        if quiet_failed_task not in logger.filters:
            logger.addFilter(quiet_failed_task)


class Executor(Protocol):
    """Runs groups of delayed tasks (one group per episode) and reports each finished task."""

    description: str

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None: ...

    def warm(self, fn: Callable[..., Any], *args: Any) -> None: ...

    def close(self) -> None: ...


class SyncExecutor:
    """dask's synchronous scheduler, one episode after another, in this thread."""

    description = "synchronous (in process)"

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None:
        def posttask(key: Any, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
            if isinstance(result, StageResult):
                on_result(result)

        for group in groups:
            if not group:
                continue
            with Callback(posttask=posttask):
                dask.compute(*group, scheduler="synchronous")

    def warm(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` where the tasks will run (here)."""
        fn(*args)

    def close(self) -> None:
        pass

    def __enter__(self) -> SyncExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DistributedExecutor:
    """A dask.distributed client: a LocalCluster (one single-threaded process per worker) or ``address``."""

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        from distributed import Client, LocalCluster

        self.cluster = None
        if address:
            self.client = Client(address)
            self.description = f"dask scheduler at {address}"
        else:
            n = workers or available_cores()
            # distributed configures its loggers at INFO on import; the cluster's start-up chatter
            # (scheduler address, nannies, workers registering) is not for the user's terminal.
            for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core",
                         "distributed.http.proxy"):
                logging.getLogger(name).setLevel(logging.WARNING)
            # One thread per process: stages are numpy/torch/Open3D heavy and hold the GIL in parts;
            # processes give real parallelism, and nannies pin BLAS/OpenMP to one thread each.
            with warnings.catch_warnings():
                # Without a dashboard the scheduler still serves its HTTP endpoints; when another cluster
                # holds the default port it moves to a free one and warns: nothing for the user to do.
                warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=None, silence_logs=logging.WARNING)
            self.client = Client(self.cluster)
            self.description = f"LocalCluster, {n} worker process{'es' if n != 1 else ''}"
            # The scheduler lives in this process and logs every client request at INFO.
            logging.getLogger("distributed").setLevel(logging.WARNING)
        self.client.register_plugin(QuietInputErrors())

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None:
        from distributed import as_completed

        flat = [task for group in groups for task in group]
        if not flat:
            return
        futures = self.client.compute(flat)
        try:
            for future in as_completed(futures):
                on_result(future.result())  # re-raises a task's exception here
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:  # after an error: do not let the rest run on
                self.client.cancel(pending)

    def warm(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` once in every worker process (imports, per-process caches)."""
        self.client.run(fn, *args)

    def close(self) -> None:
        # Shutting down reports every worker and nanny at INFO/WARNING (workers slow to exit after a
        # heavy torch import are killed, which is expected here): keep that out of the user's terminal.
        quiet = [logging.getLogger(name) for name in ("distributed", "distributed.nanny", "distributed.scheduler")]
        levels = [lg.level for lg in quiet]
        for lg in quiet:
            lg.setLevel(logging.ERROR)
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()
            for lg, level in zip(quiet, levels, strict=True):
                lg.setLevel(level)

    def __enter__(self) -> DistributedExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(workers: int | None = None, scheduler: str | None = None) -> SyncExecutor | DistributedExecutor:
    """``scheduler`` wins; ``workers == 0`` is synchronous; else a LocalCluster of ``workers`` (default: cores)."""
    if scheduler:
        return DistributedExecutor(address=scheduler)
    if workers == 0:
        return SyncExecutor()
    return DistributedExecutor(workers=workers)
