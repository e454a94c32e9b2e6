"""On-disk store of stage outputs, keyed by content hash, shared by every worker process.

An entry is a directory ``<root>/<stage>/<key[:2]>/<key>/`` holding ``value.json`` (the output with
every ndarray replaced by a reference) and one ``.npy`` per array. Arrays are loaded back as
read-only memory maps, so a stage reading a cached episode pages in only what it touches and
workers never ship frames through dask. Entries are written into a temporary directory and
renamed into place, so a crashed or concurrent writer never leaves a half entry that looks done;
replacing an entry (a forced recompute) swaps the two directories in one ``renameat2`` exchange on
Linux, so a reader always finds a complete entry at its path. A temporary directory names its
writer (``.<key>.tmp-<host>-<pid>-<random>``); :meth:`StageCache.sweep_stale` removes those whose
writer is dead (a killed run), and nothing else.

An array that was itself loaded from the store and is saved unchanged (an identity stage) is
hard-linked rather than copied.

Frames on disk, not in RAM (issue 12: memory flat in episode length): a stage's big arrays come from
:class:`FrameFiles` (``StageCache.frames()``), memory maps of ``.npy`` files in ``<root>/.frames/``
(same filesystem as the entries). Saving such an array *adopts* its file: it is renamed into the
entry, never copied. Every memory map this module creates or loads is registered with a per-process
:class:`ResidentPages` thread that drops its resident pages (``madvise(MADV_DONTNEED)``) a few times a
second: the data stays in the file and the page cache, so reading or writing an episode of any length
keeps a process's resident memory (what ``VmHWM`` counts, file pages included) about constant. A large
array that cannot be adopted is written in chunks, not through one in-memory copy.

Size and eviction: :meth:`StageCache.size_bytes` is what the store holds on disk (a hard-linked array
counted once). A run *claims* the entries it will use (:meth:`StageCache.claim`: their folders' mtimes
become "now", which is what least-recently-used means here) and, at its end, :meth:`StageCache.finish_run`
evicts the least recently used entries of other runs until the store fits its limit. An entry is never
evicted while a run that may need it is alive: each claiming run leaves a marker in ``.runs/`` with its
start time, and only entries last used before the earliest live marker's start are candidates (the
current run's own entries were claimed after its start, so they are always kept).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import errno
import hashlib
import importlib
import json
import math
import mmap
import os
import re
import shutil
import socket
import sys
import threading
import time
import uuid
import weakref
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from schemas.digest import sha256_file

VALUE_FILE = "value.json"
SUMMARY_FILE = "summary.json"
HASHES_FILE = "file_hashes.json"
RUNS_DIR = ".runs"
FRAMES_DIR = ".frames"
"""Frame files being written by stages (:class:`FrameFiles`), adopted into entries when saved."""
RELEASE_INTERVAL_S = 0.2
"""How often :class:`ResidentPages` drops the resident pages of this process's memory maps."""
CHUNK_BYTES = 64 * 2**20
"""An array larger than this that cannot be adopted or linked is written in chunks of about this size."""
"""Markers of the runs using the store now (``temp_name("claim", "run")``: they name their process)."""
STALE_CLAIM_S = 7 * 24 * 3600
"""A run marker older than this is ignored (its run, on another host, must have died without removing it)."""
GB = 1e9
DEFAULT_MAX_GB = 50.0
"""The store's default size limit (``--cache-max-gb``), checked at the end of each run: see finish_run."""
_TAG = "__airexo__"
TEST_HOLD_ENV = "AIREXO_TEST_HOLD"
"""Tests only: a point name (``ingest``, ``visual``, ... or ``write``) where a run announces itself on
stderr and sleeps, so a test can kill it there (``tests/test_reliability_kill.py``)."""

_HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:24] or "host"
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old|run)-(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)-[0-9a-f]{8}$")


TEST_HOLD_ONCE_ENV = "AIREXO_TEST_HOLD_ONCE"
"""Tests only: with it set to a file's path, only the process that removes that file holds (one dask
worker of several; no file: nobody holds), so a test arms the hold for exactly one task."""


def hold_for_tests(point: str) -> None:
    """With ``$AIREXO_TEST_HOLD`` equal to ``point``: say so on stderr and sleep (a test kills us here)."""
    if os.environ.get(TEST_HOLD_ENV) == point:
        once = os.environ.get(TEST_HOLD_ONCE_ENV)
        if once:
            try:
                os.unlink(once)  # atomic: one process wins
            except FileNotFoundError:
                return
        print(f"{TEST_HOLD_ENV}: holding at {point} (pid {os.getpid()})", file=sys.stderr, flush=True)
        time.sleep(3600)


def temp_name(name: str, kind: str = "tmp") -> str:
    """A hidden temporary name beside ``name`` that says which process owns it (see ``sweep_stale``)."""
    return f".{name}.{kind}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (a zombie counts as dead)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def owner_dead(temp: Path) -> bool:
    """True for a temporary name of :func:`temp_name` whose writing process, on this host, is gone."""
    m = _TEMP_RE.match(temp.name)
    if m is None or m["host"] != _HOST:
        return False  # not ours to judge: another machine sharing the cache may be writing it
    pid = int(m["pid"])
    return pid != os.getpid() and not pid_alive(pid)


_RENAME_EXCHANGE = 2
_libc: Any = None


def exchange(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            _libc.renameat2  # noqa: B018 (glibc >= 2.28)
        except (OSError, AttributeError):
            _libc = False
    if _libc is False:
        return False
    at_fdcwd = -100
    rc = _libc.renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False  # this filesystem cannot exchange: fall back
    raise OSError(err, os.strerror(err), str(b))


def digest(obj: Any) -> str:
    """sha256 of a JSON-able object in canonical form (sorted keys, no whitespace)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()


def _json_default(obj: Any) -> Any:
    """Make configs hashable: numpy, paths, dataclasses, tuples and sets become plain JSON."""
    if isinstance(obj, np.ndarray):
        return {"ndarray": obj.tolist(), "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot fingerprint {type(obj).__name__}")


# ── frames on disk: memory maps whose pages do not stay resident ────

def _shared_mmap(arr: np.ndarray) -> mmap.mmap | None:
    """The shared ``mmap`` under a memory-mapped array or a view of one; None for an array in RAM or one
    over a copy-on-write map (mode ``c``: a plain view of one has no ``mode`` of its own, so the whole base
    chain is asked)."""
    base: Any = arr
    while isinstance(base, np.ndarray):
        if isinstance(base, np.memmap) and base.mode == "c":
            return None
        base = base.base
    return base if isinstance(base, mmap.mmap) else None


def release_pages(arr: np.ndarray) -> None:
    """Drop the resident pages of the file mapping under ``arr`` (no-op for an array in RAM).

    Only for shared mappings (numpy's modes ``r``, ``r+``, ``w+``: never ``c``, whose private pages this
    would discard): their contents live on in the file and the page cache, and the next access maps them
    again. The whole mapping is released, so a part being written is mapped again on its next write.
    """
    mm = _shared_mmap(arr)
    if mm is None:
        return
    with contextlib.suppress(ValueError, OSError):  # closed meanwhile (its array is gone)
        mm.madvise(mmap.MADV_DONTNEED)


class ResidentPages:
    """Per process: the memory maps of stage arrays, whose resident pages a daemon thread drops every
    ``interval_s`` (:func:`release_pages`), so code that reads or writes them frame by frame (the
    visual chain, the writer, the QA video) never holds a whole episode resident. Weak references
    only: an array that goes is forgotten. Started on the first :meth:`watch`."""

    def __init__(self, interval_s: float = RELEASE_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self._arrays: dict[int, weakref.ref] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._pid = os.getpid()

    def watch(self, arr: np.ndarray) -> None:
        if _shared_mmap(arr) is None:  # in RAM, or private pages that must stay
            return
        with self._lock:
            if self._pid != os.getpid():  # a forked child: the parent's thread is not here
                self._arrays, self._thread, self._pid = {}, None, os.getpid()
            self._arrays = {k: r for k, r in self._arrays.items() if r() is not None}
            self._arrays[id(arr)] = weakref.ref(arr)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="resident-pages", daemon=True)
                self._thread.start()

    def release_all(self) -> int:
        """Release every watched array now; returns how many are alive."""
        with self._lock:
            refs = list(self._arrays.values())
        alive = 0
        for ref in refs:
            arr = ref()
            if arr is not None:
                release_pages(arr)
                alive += 1
            del arr
        return alive

    def _run(self) -> None:
        while True:
            time.sleep(self.interval_s)
            self.release_all()


RESIDENT = ResidentPages()
"""This process's :class:`ResidentPages`."""


class FrameFiles:
    """A :class:`~schemas.episode.FrameAllocator` whose arrays are memory maps of ``.npy`` files in ``folder``
    (a stage cache's ``.frames/``; :meth:`StageCache.frames`).

    A file is named like a temporary of this process (:func:`temp_name`, so ``sweep_stale`` removes those
    of killed runs) and removed when its array goes unless the cache adopted it first. Picklable (the
    folder travels); arrays of zero bytes are plain (numpy cannot map an empty file).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).absolute()

    def __call__(self, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        shape = tuple(int(n) for n in shape)
        dt = np.dtype(dtype)
        if math.prod(shape) * dt.itemsize == 0:
            return np.zeros(shape, dt)
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / temp_name("frames")
        arr = np.lib.format.open_memmap(path, mode="w+", dtype=dt, shape=shape)  # zero-filled (sparse) file
        weakref.finalize(arr, _unlink_quietly, path)  # never adopted (dropped, or the stage failed): gone
        RESIDENT.watch(arr)
        return arr

    def release(self, arr: np.ndarray) -> None:
        release_pages(arr)

    def __repr__(self) -> str:
        return f"FrameFiles({str(self.folder)!r})"




class StageCache:
    """Content-addressed store of stage outputs (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        # Arrays we handed out as memory maps, by id, so saving one unchanged can link its file.
        self._loaded: dict[int, tuple[weakref.ref, Path]] = {}
        self._lock = threading.Lock()
        self._run_marker: weakref.finalize | None = None  # this run's marker in .runs/ (see claim); removes it
        self._claimed: set[Path] = set()  # entry folders this run uses: never evicted by it

    # Pickled into dask tasks: only the path travels; each process keeps its own bookkeeping.
    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root}

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Unpickled in a worker: the driver made the folder, so a missing one means this worker does not
        # see it (a node without the shared filesystem, joined after the pre-flight check). Creating it
        # here would put the stage outputs on that node's own disk, out of the driver's reach.
        root = Path(state["root"])
        if not root.is_dir():
            from schemas.errors import InputError

            raise InputError(f"a dask worker on {socket.gethostname()} cannot see the stage cache {root}; every "
                             f"worker must see it at the same path as the driver (a shared filesystem)")
        self.__init__(root)  # type: ignore[misc]

    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:2] / key

    def has(self, stage: str, key: str) -> bool:
        return (self.entry_dir(stage, key) / VALUE_FILE).is_file()

    @property
    def frames_dir(self) -> Path:
        """Where stages' frame files are written (inside the root: same filesystem, so adopting is a rename)."""
        return (self.root / FRAMES_DIR).absolute()

    def frames(self) -> FrameFiles:
        """The allocator whose arrays this store adopts without a copy when they are saved."""
        return FrameFiles(self.frames_dir)

    # ── saving ───────────────────────────────────────────────────────
    def save(self, stage: str, key: str, value: Any, summary: dict[str, Any] | None = None,
             replace: bool = True) -> Path:
        """Store ``value`` under (stage, key).

        An existing complete entry is replaced (a forced recompute) when ``replace``, else kept (another
        process stored the same key meanwhile: same key, same inputs, same result).
        """
        final = self.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / temp_name(key)
        tmp.mkdir()
        adopted: dict[int, tuple[np.ndarray, str]] = {}  # frame files moved into the entry, by array id
        try:
            counter = [0]
            tree = self._encode(value, tmp, counter, adopted)
            (tmp / SUMMARY_FILE).write_text(json.dumps(summary or {}, default=_json_default))
            (tmp / VALUE_FILE).write_text(json.dumps(tree))  # last: the entry is complete once it exists
            hold_for_tests(stage)
            self._publish(tmp, final, replace)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        with self._lock:  # saved again unchanged (by an identity stage in this process): linked, not copied
            for arr, name in adopted.values():
                self._loaded[id(arr)] = (weakref.ref(arr), final / name)
        return final

    def _publish(self, tmp: Path, final: Path, replace: bool) -> None:
        """Rename the finished ``tmp`` to ``final`` so that a reader never sees a missing or half entry."""
        complete = (final / VALUE_FILE).is_file()
        if complete and not replace:
            shutil.rmtree(tmp, ignore_errors=True)
            return
        if final.exists() and exchange(tmp, final):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old entry
            return
        if final.exists():
            # No atomic exchange here: move the old entry aside, then rename (readers retry, see load).
            old = final.parent / temp_name(final.name, "old")
            with contextlib.suppress(FileNotFoundError):
                os.replace(final, old)
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.replace(tmp, final)
        except OSError:
            if not (final / VALUE_FILE).is_file():
                raise
            # Another process stored this key meanwhile: same key, same inputs, same result.
            shutil.rmtree(tmp, ignore_errors=True)

    def sweep_stale(self) -> list[Path]:
        """Remove temporary entries left by killed runs (their writer, on this host, is dead); return them."""
        removed: list[Path] = []
        candidates = [p for p in self.root.glob(".*") if p.name.startswith(f".{HASHES_FILE}.")]
        with contextlib.suppress(OSError):
            candidates += list(self.root.glob("*/*/.*"))
            candidates += list((self.root / FRAMES_DIR).glob(".*"))  # frame files of killed stages
            candidates += list((self.root / RUNS_DIR).glob(".*"))  # run markers (see claim)
        for path in candidates:
            if owner_dead(path):
                if path.is_dir():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    with contextlib.suppress(FileNotFoundError):
                        path.unlink()
                removed.append(path)
        return removed

    def _encode(self, obj: Any, folder: Path, counter: list[int],
                adopted: dict[int, tuple[np.ndarray, str]] | None = None) -> Any:
        adopted = {} if adopted is None else adopted
        if isinstance(obj, np.ndarray):
            name = f"a{counter[0]:03d}.npy"
            counter[0] += 1
            if id(obj) in adopted:  # the same frame file twice in one value: one file, two names
                os.link(folder / adopted[id(obj)][1], folder / name)
                return {_TAG: "npy", "file": name}
            src = self._source_file(obj)
            if src is not None:
                try:
                    os.link(src, folder / name)
                    return {_TAG: "npy", "file": name}
                except OSError:
                    pass  # another filesystem, or links not allowed: copy below
            frames = self._frame_file(obj)
            if frames is not None:
                try:
                    # msync first: on a shared filesystem a worker on another host reads the file, not
                    # this host's page cache, so its bytes must be on the server before the entry exists
                    obj.flush()
                    os.replace(frames, folder / name)  # adopt: the stage wrote it where it lies
                    adopted[id(obj)] = (obj, name)
                    return {_TAG: "npy", "file": name}
                except OSError:
                    pass  # cannot rename it here (not expected: same filesystem): copy below
            _write_array(folder / name, obj)
            return {_TAG: "npy", "file": name}
        if isinstance(obj, np.generic):
            return obj.item()
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            cls = type(obj)
            fields = {f.name: self._encode(getattr(obj, f.name), folder, counter, adopted)
                      for f in dataclasses.fields(obj) if f.init}
            return {_TAG: "dataclass", "type": f"{cls.__module__}:{cls.__qualname__}", "fields": fields}
        if isinstance(obj, Path):
            return {_TAG: "path", "value": str(obj)}
        if isinstance(obj, tuple):
            return {_TAG: "tuple", "items": [self._encode(v, folder, counter, adopted) for v in obj]}
        if isinstance(obj, list):
            return [self._encode(v, folder, counter, adopted) for v in obj]
        if isinstance(obj, dict):
            if not all(isinstance(k, str) for k in obj):
                raise TypeError("only dicts with string keys can be cached")
            if _TAG in obj:
                raise TypeError(f"dict key {_TAG!r} is reserved")
            return {k: self._encode(v, folder, counter, adopted) for k, v in obj.items()}
        if obj is None or isinstance(obj, (bool, int, float, str)):
            return obj
        raise TypeError(f"cannot cache a {type(obj).__name__}")

    def _source_file(self, arr: np.ndarray) -> Path | None:
        """The .npy this very array object was loaded from, if it still exists."""
        with self._lock:
            hit = self._loaded.get(id(arr))
        if hit is None:
            return None
        ref, path = hit
        return path if ref() is arr and path.is_file() else None

    def _frame_file(self, arr: np.ndarray) -> Path | None:
        """The file in :attr:`frames_dir` that ``arr`` maps whole (a :class:`FrameFiles` array), else None.

        Only the array that maps the file itself, not a view of part of it, and only a file whose
        header says exactly this array (so renaming it stores exactly ``arr``).
        """
        if not (isinstance(arr, np.memmap) and isinstance(arr.base, mmap.mmap) and arr.filename):
            return None
        path = Path(arr.filename)
        if path.parent != self.frames_dir or arr.mode not in ("r+", "w+") or not arr.flags.c_contiguous:
            return None
        try:
            with open(path, "rb") as f:
                version = np.lib.format.read_magic(f)
                read = {(1, 0): np.lib.format.read_array_header_1_0,
                        (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                if read is None:
                    return None
                shape, fortran, dtype = read(f)
                offset = f.tell()
        except (OSError, ValueError):
            return None
        if tuple(shape) != arr.shape or fortran or dtype != arr.dtype or offset != arr.offset:
            return None
        return path

    # ── size and eviction ────────────────────────────────────────────
    def entries(self) -> list[Path]:
        """Every complete entry's folder (``<stage>/<key[:2]>/<key>``)."""
        return [p.parent for p in self.root.glob(f"[!.]*/[!.]*/[!.]*/{VALUE_FILE}")]

    def size_bytes(self) -> int:
        """Bytes the store holds on disk: every file under the root, a hard-linked file counted once (the run
        markers aside: they come and go with runs and weigh nothing)."""
        seen: set[tuple[int, int]] = set()
        total = 0
        for folder, dirs, names in os.walk(self.root):
            if folder == str(self.root) and RUNS_DIR in dirs:
                dirs.remove(RUNS_DIR)
            for name in names:
                try:
                    st = os.lstat(os.path.join(folder, name))
                except FileNotFoundError:
                    continue  # removed meanwhile (another run's temporary)
                if (st.st_dev, st.st_ino) not in seen:
                    seen.add((st.st_dev, st.st_ino))
                    total += st.st_size
        return total

    def claim(self, entries: Iterable[tuple[str, str]]) -> None:
        """Mark ``(stage, key)`` entries as used by this run now (those not stored yet will be, later).

        The first claim also leaves this run's marker in ``.runs/``: from then on no other run's
        :meth:`finish_run` evicts an entry this run used, read or wrote.
        """
        if self._run_marker is None:
            runs = self.root / RUNS_DIR
            runs.mkdir(exist_ok=True)
            marker = runs / temp_name("claim", "run")  # names its process, but is no temporary: not ".tmp-"
            marker.write_text(json.dumps({"started": time.time()}))
            # Removed by release(), or when this object goes (a run that failed before finish_run).
            self._run_marker = weakref.finalize(self, _unlink_quietly, marker)
        now = time.time()
        for stage, key in entries:
            entry = self.entry_dir(stage, key)
            self._claimed.add(entry)
            with contextlib.suppress(FileNotFoundError):
                os.utime(entry, (now, now))

    def release(self) -> None:
        """Drop this run's marker (the run ended, done or failed); idempotent."""
        if self._run_marker is not None:
            self._run_marker()
            self._run_marker = None
        self._claimed.clear()

    def _oldest_live_claim(self) -> float:
        """The earliest start time among the runs using the store now (markers of dead ones are removed)."""
        now = time.time()
        oldest = now
        runs = self.root / RUNS_DIR
        for marker in runs.glob(".*") if runs.is_dir() else ():
            if owner_dead(marker):
                with contextlib.suppress(FileNotFoundError):
                    marker.unlink()
                continue
            try:
                started = float(json.loads(marker.read_text())["started"])
            except FileNotFoundError:
                continue  # that run just ended
            except (ValueError, KeyError, TypeError):  # being written: that run starts now
                started = now
            # Another host's run cannot be checked from here; one "running" for a week crashed long ago.
            if now - started < STALE_CLAIM_S:
                oldest = min(oldest, started)
        return oldest

    def evict(self, max_bytes: float, keep: Iterable[tuple[str, str]] = ()) -> dict[str, Any]:
        """Remove least recently used entries until the store holds at most ``max_bytes``.

        Never one this run claimed or one in ``keep``, nor one used since the start of a live run (see the
        module docstring), so the store can stay above the limit. Returns the size before and after and
        what was evicted.
        """
        before = self.size_bytes()
        kept = self._claimed | {self.entry_dir(stage, key) for stage, key in keep}
        size, evicted, freed = before, 0, 0
        if size > max_bytes:
            cutoff = self._oldest_live_claim()
            candidates = []
            for entry in self.entries():
                with contextlib.suppress(FileNotFoundError):
                    used = entry.stat().st_mtime
                    if entry not in kept and used < cutoff:
                        candidates.append((used, str(entry)))
            for _, entry in sorted(candidates):
                if size <= max_bytes:
                    break
                gone = self._remove_entry(Path(entry))
                size -= gone
                freed += gone
                evicted += 1
        return {"size_before_bytes": before, "size_bytes": size, "evicted_entries": evicted,
                "evicted_bytes": freed}

    def _remove_entry(self, entry: Path) -> int:
        """Remove one entry; the bytes that freed (a file still linked from another entry frees nothing)."""
        aside = entry.parent / temp_name(entry.name, "old")
        try:
            os.replace(entry, aside)  # first out of sight: a reader never finds half an entry
        except FileNotFoundError:
            return 0
        freed = 0
        for path in aside.iterdir():
            with contextlib.suppress(FileNotFoundError):
                st = path.lstat()
                freed += st.st_size if st.st_nlink == 1 else 0
        shutil.rmtree(aside, ignore_errors=True)
        return freed

    def finish_run(self, max_gb: float | None = None) -> dict[str, Any]:
        """End of a run: :meth:`evict` down to ``max_gb`` (None: :data:`DEFAULT_MAX_GB`; ``inf``: no limit),
        then :meth:`release`. Returns the run report's ``cache`` numbers (GB = 1e9 bytes)."""
        limit = DEFAULT_MAX_GB if max_gb is None else float(max_gb)
        try:
            result = self.evict(limit * GB) if math.isfinite(limit) else None
            size = result["size_bytes"] if result else self.size_bytes()
        finally:
            self.release()
        evicted = result["evicted_bytes"] if result else 0
        return {"size_bytes": size, "size_gb": round(size / GB, 3), "max_gb": limit if math.isfinite(limit) else None,
                "evicted_entries": result["evicted_entries"] if result else 0, "evicted_bytes": evicted,
                "evicted_gb": round(evicted / GB, 3)}

    # ── loading ──────────────────────────────────────────────────────
    def load(self, stage: str, key: str) -> Any:
        """The stored value, arrays as read-only memory maps. KeyError if absent."""
        folder = self.entry_dir(stage, key)
        for attempt in range(5):
            try:
                tree = json.loads((folder / VALUE_FILE).read_text())
            except FileNotFoundError:
                raise KeyError(f"{stage}/{key}") from None
            try:
                return self._decode(tree, folder)
            except FileNotFoundError:
                # Another run replaced this entry between our reads (no atomic exchange on this
                # filesystem): read the new one.
                if attempt == 4:
                    raise
                time.sleep(0.05 * (attempt + 1))
        raise AssertionError("unreachable")

    def summary(self, stage: str, key: str) -> dict[str, Any]:
        """The small summary saved beside the value (empty if none)."""
        path = self.entry_dir(stage, key) / SUMMARY_FILE
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return {}

    def _decode(self, tree: Any, folder: Path) -> Any:
        if isinstance(tree, list):
            return [self._decode(v, folder) for v in tree]
        if not isinstance(tree, dict):
            return tree
        tag = tree.get(_TAG)
        if tag is None:
            return {k: self._decode(v, folder) for k, v in tree.items()}
        if tag == "npy":
            return self._load_array(folder / tree["file"])
        if tag == "dataclass":
            cls = _import_dataclass(tree["type"])
            return cls(**{k: self._decode(v, folder) for k, v in tree["fields"].items()})
        if tag == "path":
            return Path(tree["value"])
        if tag == "tuple":
            return tuple(self._decode(v, folder) for v in tree["items"])
        raise ValueError(f"unknown cache tag {tag!r} in {folder}")

    def _load_array(self, path: Path) -> np.ndarray:
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError:
            # numpy cannot map a zero-length array; those are tiny anyway.
            arr = np.load(path, allow_pickle=False)
        if isinstance(arr, np.memmap):
            with self._lock:
                self._loaded = {k: v for k, v in self._loaded.items() if v[0]() is not None}
                self._loaded[id(arr)] = (weakref.ref(arr), path)
            RESIDENT.watch(arr)  # read frame by frame by the next stage: its pages need not stay
        return arr

    # ── input file hashes (memoised on size + mtime, like git's index) ─────
    def file_sha256(self, path: str | Path) -> str:
        """sha256 of an input file, reusing an earlier result while its size and mtime are unchanged."""
        path = Path(path).resolve()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns]
        memo_path = self.root / HASHES_FILE
        with self._lock:
            memo = _read_json(memo_path)
            hit = memo.get(str(path))
            if hit and hit.get("stamp") == stamp:
                return str(hit["sha256"])
        sha = sha256_file(path)
        with self._lock:
            memo = _read_json(memo_path)
            memo[str(path)] = {"stamp": stamp, "sha256": sha}
            tmp = memo_path.with_name(temp_name(HASHES_FILE))
            try:
                tmp.write_text(json.dumps(memo, indent=1))
                os.replace(tmp, memo_path)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                raise
        return sha


def _write_array(path: Path, arr: np.ndarray) -> None:
    """``arr`` as ``.npy`` at ``path``: small ones with ``np.save``; large ones chunk by chunk along the
    first axis through a memory map whose pages are released after each chunk (a memory-mapped
    ``arr`` that is not contiguous would otherwise be copied into RAM whole, and one that is would
    stay resident as it is read)."""
    if arr.nbytes <= CHUNK_BYTES or arr.ndim == 0 or arr.shape[0] < 2:
        np.save(path, np.ascontiguousarray(arr), allow_pickle=False)
        return
    out = np.lib.format.open_memmap(path, mode="w+", dtype=arr.dtype, shape=arr.shape)
    try:
        step = max(1, CHUNK_BYTES // max(1, arr[0].nbytes))
        for i in range(0, arr.shape[0], step):
            out[i:i + step] = arr[i:i + step]
            release_pages(out)
            release_pages(arr)
        out.flush()
    finally:
        del out


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _import_dataclass(spec: str) -> type:
    module, _, qualname = spec.partition(":")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise ValueError(f"{spec} is not a dataclass")
    return obj
