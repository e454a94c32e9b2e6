"""Where the task graph runs: in this process (synchronous), on a LocalCluster, or on a running scheduler.

Every executor calls ``on_result(result)`` in the calling thread as each task finishes, so the
caller can print progress and write finished episodes while later ones are still being computed.
The synchronous executor runs one episode's tasks at a time, in episode order, with no threads
or processes (for debugging and tests).

Distributed runs need the workers to see the same paths as this process (the input dataset and
the stage cache): with ``--scheduler`` on other machines, put both on a shared filesystem.

Before any work, :meth:`DistributedExecutor.preflight` runs :func:`check_worker_paths` on every worker:
a worker that does not see the dataset or the stage cache as this process does (another machine
without the shared filesystem, a container without the mount) fails the run in one line naming
the worker and the path. A worker lost mid-run (killed, out of memory, its node gone) is dask's to
handle: the scheduler reruns its tasks elsewhere (a task whose worker died
``distributed.scheduler.allowed-failures`` times, 3 by default, fails the run with one clear line).
Tasks are not retried on exceptions (``retries=``): our failures are deterministic (bad input, a
full disk) and would only fail again.

A task that fails on bad input (``InputError``) or on the environment (disk full, read-only,
permission) is reported once, as the CLI's one line: the worker's own "Compute Failed" log record
with its traceback dump is dropped (:class:`QuietInputErrors`). Any other failure keeps that record.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from dask.callbacks import Callback
from dask.delayed import Delayed
from distributed.diagnostics.plugin import WorkerPlugin

from pipeline.dag import StageResult
from schemas.digest import sha256_file
from schemas.errors import InputError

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


CONNECT_TIMEOUT_S = 30.0
WAIT_FOR_WORKERS_ENV = "AIREXO_WAIT_FOR_WORKERS_S"
DEFAULT_WAIT_FOR_WORKERS_S = 300.0
"""How long ``--scheduler`` waits for a first worker (batch jobs may start late); the env var overrides."""


@dataclass(frozen=True)
class PathCheck:
    """What every worker must see as this process does: folders it writes (each with a probe file this
    process wrote there, so a same-named folder on another machine does not pass) and files it reads
    (with their sha256)."""

    writable: dict[str, tuple[str, str]] = field(default_factory=dict)  # what -> (folder, probe file name)
    readable: dict[str, tuple[str, str]] = field(default_factory=dict)  # what -> (file, sha256)
    sized: tuple[tuple[str, str, int], ...] = ()  # (what, file, size): big inputs, not hashed again


def check_worker_paths(check: PathCheck) -> list[str]:
    """Run in a worker: the problems it has with ``check``'s paths, one phrase each (empty: all fine)."""
    problems = []
    for what, (path, sha) in check.readable.items():
        try:
            if sha256_file(path) != sha:
                problems.append(f"sees a different {what} at {path}")
        except FileNotFoundError:
            problems.append(f"cannot see the {what} {path} (no such file there)")
        except OSError as exc:
            problems.append(f"cannot read the {what} {path} ({exc.strerror or exc})")
    for what, path, size in check.sized:
        try:
            if os.stat(path).st_size != size:
                problems.append(f"sees a different {what} at {path}")
        except FileNotFoundError:
            problems.append(f"cannot see the {what} {path} (no such file there)")
        except OSError as exc:
            problems.append(f"cannot read the {what} {path} ({exc.strerror or exc})")
    for what, (folder, probe) in check.writable.items():
        if not os.path.isdir(folder):
            problems.append(f"cannot see the {what} {folder} (no such folder there)")
            continue
        if not os.path.isfile(os.path.join(folder, probe)):
            problems.append(f"sees another {what} at {folder} (not this run's: a folder of the same name on "
                            f"another filesystem)")
            continue
        mine = os.path.join(folder, f"{probe}-{socket.gethostname()}-{os.getpid()}")
        try:
            with open(mine, "w") as f:
                f.write("ok")
            os.unlink(mine)
        except OSError as exc:
            problems.append(f"cannot write into the {what} {folder} ({exc.strerror or exc})")
    return problems


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB).

    Linux: ``VmHWM``, the high-water mark of this program's own memory. Not ``ru_maxrss``: that one survives
    ``exec``, so a worker spawned (fork + exec) from a driver that had imported LeRobot reported the driver's
    size at the fork (830 MB for an idle worker holding 75 MB). Elsewhere ``ru_maxrss`` (Linux units).
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)  # kB
    except OSError:
        pass
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)  # KiB (Linux)


def _has_bokeh() -> bool:
    """Run on the scheduler: whether it can draw the dashboard."""
    return importlib.util.find_spec("bokeh") is not None


class Executor(Protocol):
    """Runs groups of delayed tasks (one group per episode) and reports each finished task."""

    description: str
    n_workers: int  # processes that run tasks at once (shards are planned for them)

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None: ...

    def warm(self, fn: Callable[..., Any], *args: Any) -> None: ...

    def preflight(self, check: PathCheck) -> None: ...

    def peak_rss_mb(self) -> dict[str, float]: ...

    def close(self) -> None: ...


class SyncExecutor:
    """dask's synchronous scheduler, one episode after another, in this thread."""

    description = "synchronous (in process)"
    n_workers = 1

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None:
        """Each group's tasks in turn; a task of a later group that depends on an earlier group's
        (a shard's write task on its episodes) gets their results, it does not run them again."""
        from dask._task_spec import DataNode
        from dask.local import get_sync

        done: dict[Any, Any] = {}
        for group in groups:
            if not group:
                continue
            wanted = {task.key for task in group}

            def posttask(key: Any, result: Any, dsk: Any, state: Any, worker_id: Any,
                         wanted: set[Any] = wanted) -> None:
                done[key] = result
                if key in wanted:
                    on_result(result)

            graph: dict[Any, Any] = {}
            for task in group:
                graph.update(task.__dask_graph__())
            for key in graph.keys() & done.keys():
                graph[key] = DataNode(key, done[key])
            with Callback(posttask=posttask):
                get_sync(graph, [task.key for task in group])

    def warm(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` where the tasks will run (here)."""
        fn(*args)

    def preflight(self, check: PathCheck) -> None:
        """Nothing to check: the tasks run in this process."""

    def peak_rss_mb(self) -> dict[str, float]:
        """No other process: the driver's own peak is the run's."""
        return {}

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
        self.address = address
        if address:
            try:
                self.client = Client(address, timeout=CONNECT_TIMEOUT_S)
            except OSError as exc:  # unreachable, refused, timed out: the user's address or network
                raise InputError(f"cannot reach the dask scheduler at {address} (--scheduler): "
                                 f"{' '.join(str(exc).split())}") from None
            self.description = f"dask scheduler at {address}"
        else:
            n = workers or available_cores()
            # The dashboard on loopback at a free port (never clashes with another run's); without bokeh
            # (not a dependency of ours) its page says what to install.
            dashboard = "127.0.0.1:0"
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
                                            dashboard_address=dashboard, silence_logs=logging.WARNING)
            self.client = Client(self.cluster)
            self.description = f"LocalCluster, {n} worker process{'es' if n != 1 else ''}"
            # The scheduler lives in this process and logs every client request at INFO.
            logging.getLogger("distributed").setLevel(logging.WARNING)
        self.client.register_plugin(QuietInputErrors())

    @property
    def n_workers(self) -> int:
        """Workers now connected (what the shards are planned for)."""
        try:
            return max(1, len(self.client.scheduler_info().get("workers", {})))
        except Exception:  # noqa: BLE001 - a planning figure; one writer is always correct
            return 1

    @property
    def dashboard_link(self) -> str | None:
        """The scheduler's dashboard URL (with a note when bokeh is missing there), or None if it serves none."""
        try:
            if "dashboard" not in self.client.scheduler_info().get("services", {}):
                return None
            link = self.client.dashboard_link
            if link and not self.client.run_on_scheduler(_has_bokeh):
                link += " (needs bokeh>=3.1 where the scheduler runs)"
            return link or None
        except Exception:  # noqa: BLE001 - a link is a nicety; never fail a run over it
            return None

    def wait_for_workers(self, timeout_s: float | None = None) -> None:
        """At least one worker (a scheduler of batch jobs may have none yet); InputError after ``timeout_s``."""
        if timeout_s is None:
            timeout_s = float(os.environ.get(WAIT_FOR_WORKERS_ENV, DEFAULT_WAIT_FOR_WORKERS_S))
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            raise InputError(f"no dask worker joined the scheduler {self.address} (--scheduler) in {timeout_s:.0f} s; "
                             f"start workers (`dask worker {self.address}`)") from None

    def preflight(self, check: PathCheck) -> None:
        """Run :func:`check_worker_paths` on every worker; one InputError naming each worker that fails."""
        self.wait_for_workers()
        results = self.client.run(check_worker_paths, check)
        bad = [f"dask worker {addr} {'; '.join(problems)}" for addr, problems in sorted(results.items()) if problems]
        if bad:
            raise InputError("; ".join(bad) + ". Every worker must see the dataset and the stage cache at the "
                             "same paths as this process (a shared filesystem; --cache-dir DIR on it)")

    def peak_rss_mb(self) -> dict[str, float]:
        """Peak RSS of every live worker (``worker <address>``) and of a scheduler in its own process.

        A worker lost during the run is not in it (its memory went with it)."""
        try:
            out = {f"worker {addr}": mb for addr, mb in sorted(self.client.run(peak_rss_mb).items())}
            if self.cluster is None:  # a LocalCluster's scheduler lives in this process (the driver's figure)
                out["scheduler"] = self.client.run_on_scheduler(peak_rss_mb)
            return out
        except Exception:  # noqa: BLE001 - a figure for the report; never fail a finished run over it
            return {}

    def run(self, groups: Sequence[Sequence[Delayed]], on_result: OnResult) -> None:
        from distributed import as_completed

        flat = [task for group in groups for task in group]
        if not flat:
            return
        from distributed import KilledWorker

        futures = self.client.compute(flat)
        try:
            for future in as_completed(futures):
                try:
                    on_result(future.result())  # re-raises a task's exception here
                except KilledWorker as exc:  # the scheduler gave up rerunning it: say so in words
                    task = getattr(exc, "task", exc.args[0] if exc.args else "?")
                    tries = getattr(exc, "allowed_failures", "several")
                    raise RuntimeError(f"task {task} lost its dask worker {tries} times (out of memory? killed?); "
                                       f"see the workers' logs") from None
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
