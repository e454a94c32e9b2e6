"""Issue 16: kill -9 during ingest, visual and write, then rerun -> the same data as an uninterrupted
run and nothing left behind; two clean runs -> identical data; a killed lock holder never blocks;
a failing task on a dask worker prints only our one line.

The run to kill is a subprocess told by ``$AIREXO_TEST_HOLD`` (``pipeline.cache.hold_for_tests``) to
announce a point on stderr and sleep there: at ``ingest`` / ``visual`` it has written a cache entry's
temporary folder but not renamed it, at ``write`` LeRobot holds the first episode in the staging
folder. The test kills it as soon as the line appears, so the kill point is exact, not timed.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_reliability_corpus import BASE_ARGS, make_dataset, truncate

from pipeline.cache import TEST_HOLD_ENV
from pipeline.cli import main

REPO_ROOT = Path(__file__).resolve().parents[1]
ADAPT_ARGS = ["--workers", "0", "--visual", "passthrough", "--no-qa"]


@pytest.fixture(scope="module")
def kill_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("kill") / "ds")


@pytest.fixture(scope="module")
def reference(kill_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run, with its own cache."""
    root = tmp_path_factory.mktemp("reference")
    out = root / "out"
    assert main(["adapt", str(kill_dataset), str(out), *BASE_ARGS, "--cache-dir", str(root / "cache")]) == 0
    return out


@pytest.fixture(scope="module")
def child_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment of the runs started here: bytecode cached in a temporary prefix, so the second
    interpreter does not compile torch's sources again (where PYTHONDONTWRITEBYTECODE is set)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    # Kept across sessions beside pytest's numbered temp folders (bytecode is checked against the sources).
    env["PYTHONPYCACHEPREFIX"] = str(tmp_path_factory.getbasetemp().parent / "airexo-pycache")
    return env


def data_files(root: Path) -> dict[str, str]:
    """sha256 of every data parquet file."""
    files = sorted((root / "data").rglob("*.parquet"))
    assert files
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def decoded_frames(root: Path) -> dict[str, np.ndarray]:
    """Every video of the dataset decoded to its native pixel format (colour rgb24, depth 16 bit)."""
    import av

    frames: dict[str, np.ndarray] = {}
    videos = sorted((root / "videos").rglob("*.mp4"))
    assert videos
    for path in videos:
        with av.open(str(path)) as container:
            decoded = [f.to_ndarray() for f in container.decode(video=0)]
        frames[str(path.relative_to(root))] = np.stack(decoded)
    return frames


def assert_same_data(a: Path, b: Path) -> None:
    assert data_files(a) == data_files(b)
    fa, fb = decoded_frames(a), decoded_frames(b)
    assert fa.keys() == fb.keys()
    for name in fa:
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)


def leftovers(out: Path, cache: Path) -> list[str]:
    """Temporary things of any run: staging folders and lock beside OUT, temporaries in the cache."""
    beside = [p.name for p in out.parent.glob(f".{out.name}.*")]
    temps = [str(p.relative_to(cache)) for p in cache.rglob(".*") if ".tmp-" in p.name or ".old-" in p.name]
    return sorted(beside + temps)


def start_held(ds: Path, out: Path, cache: Path, point: str, env: dict[str, str],
               timeout_s: float = 300.0) -> subprocess.Popen[str]:
    """Start ``adapt`` in a subprocess and return once it is holding at ``point``."""
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "adapt", str(ds), str(out), *ADAPT_ARGS,
                             "--cache-dir", str(cache)], cwd=REPO_ROOT, env=dict(env, **{TEST_HOLD_ENV: point}),
                            text=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr], daemon=True).start()  # type: ignore[union-attr]
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if line.startswith(f"{TEST_HOLD_ENV}: holding at {point}"):
            return proc
    proc.kill()
    raise AssertionError(f"the run never reached {point}: {''.join(seen)[-2000:]}")


@pytest.mark.slow
def test_kill_at_ingest_visual_and_write_then_rerun(kill_dataset: Path, reference: Path, tmp_path: Path,
                                                    child_env: dict[str, str]) -> None:
    """Three runs into one OUT, each killed (SIGKILL) at its point; each next run starts by removing what
    the killed one left; the last, uninterrupted run writes the same data as a run never killed."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    for point in ("ingest", "visual", "write"):
        proc = start_held(kill_dataset, out, cache, point, child_env)
        try:
            staging = list(tmp_path.glob(".out.partial-*"))
            assert len(staging) == 1, staging  # its own: the killed run's folder was removed
            owner = json.loads((staging[0] / "owner.json").read_text())
            assert owner["pid"] == proc.pid
            temps = [p for p in cache.rglob(".*.tmp-*")]
            if point == "write":
                assert (staging[0] / "dataset").is_dir() and not temps  # LeRobot holds the first episode
            else:
                # the held save's temporary folder, and no other (the killed run's was swept)
                assert [p.parent.parent.name for p in temps] == [point], temps
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
        assert not out.exists()
        assert (tmp_path / ".out.lock").exists()  # the file stays; the kernel dropped the flock with the process
        assert leftovers(out, cache)  # what the killed run left behind

    assert main(["adapt", str(kill_dataset), str(out), *BASE_ARGS, "--cache-dir", str(cache)]) == 0
    assert leftovers(out, cache) == []  # found and removed by the rerun
    assert_same_data(reference, out)


def test_two_clean_runs_are_identical(kill_dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    assert main(["adapt", str(kill_dataset), str(out), *BASE_ARGS, "--no-cache"]) == 0
    assert_same_data(reference, out)


def test_a_killed_lock_holder_does_not_block(tmp_path: Path) -> None:
    from pipeline.run import OutputLock

    out = tmp_path / "out"
    lock_path = tmp_path / ".out.lock"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open({str(lock_path)!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "os.write(fd, b'{\"pid\": %d}' % os.getpid())\n"
        "print('held', flush=True)\n"
        "time.sleep(120)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        from schemas.errors import InputError

        with pytest.raises(InputError, match=f"another run \\(pid {holder.pid}\\)"):
            OutputLock(out).acquire()
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=30)
    lock = OutputLock(out)
    lock.acquire()  # the dead holder's lock is gone with it
    lock.release()
    assert not lock_path.exists()


@pytest.mark.slow
def test_failed_task_on_a_dask_worker_prints_one_line(tmp_path: Path, child_env: dict[str, str]) -> None:
    """A truncated recording scanned on a LocalCluster worker: no "Compute Failed" dump, one line, exit 2."""
    ds = make_dataset(tmp_path / "ds")
    truncate(ds, tmp_path)
    proc = subprocess.run([sys.executable, "-m", "pipeline", "adapt", str(ds), str(tmp_path / "out"),
                           "--workers", "1", "--visual", "passthrough", "--no-qa", "--quiet"],
                          capture_output=True, text=True, cwd=REPO_ROOT, timeout=300, env=child_env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--salvage" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()
