"""Issue 12 item 4: a real dask cluster. ``dask scheduler`` and ``dask worker`` processes started on
their own (loopback, free ports, one thread each), ``adapt --scheduler ADDR`` on the short sample:
the same dataset as a local run; one worker SIGKILLed mid-run and the run still completes with the
same dataset; a worker that cannot see the stage cache fails the run before any work, in one line.

The kill point is exact, not timed: the workers carry ``$AIREXO_TEST_HOLD=ingest`` with
``$AIREXO_TEST_HOLD_ONCE`` naming a file; the test creates that file, and the one worker that
removes it (``pipeline.cache.hold_for_tests``) announces its pid on stderr and sleeps inside its
ingest task; the test kills that pid as soon as the line appears.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cloudpickle
import numpy as np
import pyarrow.parquet as pq
import pytest
from test_reliability_kill import decoded_frames

from pipeline.cache import TEST_HOLD_ENV, TEST_HOLD_ONCE_ENV
from pipeline.cli import main

# Functions of this module run on the workers (client.run), which cannot import a test module: ship them by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

REPO_ROOT = Path(__file__).resolve().parents[1]
DASK = str(Path(sys.executable).with_name("dask"))
ARGS = ["--visual", "passthrough", "--no-qa"]
START_TIMEOUT_S = 240.0  # a worker's start on a loaded 2-core machine; events are waited for, never slept on


class Proc:
    """A subprocess whose stderr lines are collected by a thread (so a test can wait for one)."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path = REPO_ROOT) -> None:
        self.popen = subprocess.Popen(argv, cwd=cwd, env=env, text=True, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout_s: float = START_TIMEOUT_S) -> re.Match[str]:
        """The first stderr line (from now on) matching ``pattern``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                if self.popen.poll() is not None:
                    break
                continue
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f"never saw {pattern!r}: {''.join(self.seen)[-3000:]}")

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait(timeout=60)


def worker(address: str, name: str, env: dict[str, str], prefix: tuple[str, ...] = ()) -> Proc:
    """``dask worker``: one process (no nanny, so a killed worker stays dead), one thread, loopback."""
    return Proc([*prefix, DASK, "worker", address, "--name", name, "--nthreads", "1", "--nworkers", "1",
                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"], env)


def wait_for_worker_names(address: str, present: set[str], absent: set[str] = frozenset(),  # type: ignore[assignment]
                          timeout_s: float = START_TIMEOUT_S) -> None:
    """Until the scheduler lists every worker named in ``present`` and none in ``absent``."""
    from distributed import Client

    with Client(address, timeout=60) as client:
        deadline = time.monotonic() + timeout_s
        while True:
            names = {w["name"] for w in client.scheduler_info(n_workers=-1)["workers"].values()}
            if present <= names and not names & absent:
                return
            if time.monotonic() > deadline:
                raise AssertionError(f"workers {names}, expected {present} and not {absent}")
            time.sleep(0.2)  # polling the scheduler's state (no event to wait on), not synchronising work


@pytest.fixture(scope="module")
def child_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(tmp_path_factory.getbasetemp().parent / "airexo-pycache")
    return env


@pytest.fixture(scope="module")
def cluster_procs(tmp_path_factory: pytest.TempPathFactory, child_env: dict[str, str]) -> Iterator[dict]:
    """A scheduler and two workers on 127.0.0.1, free ports; the workers can be told to hold once."""
    root = tmp_path_factory.mktemp("cluster")
    arm = root / "hold-once"
    procs: list[Proc] = []
    try:
        sched = Proc([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
                      "127.0.0.1:0"], child_env)
        procs.append(sched)
        address = sched.wait_for(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)").group(1)
        env = dict(child_env, **{TEST_HOLD_ENV: "ingest", TEST_HOLD_ONCE_ENV: str(arm)})
        workers = {name: worker(address, name, env) for name in ("w1", "w2")}
        procs += workers.values()
        # Not waited for here: the workers start while the sample is generated (see `ready`).
        yield {"address": address, "arm": arm, "workers": workers, "env": child_env, "root": root}
    finally:
        for p in reversed(procs):
            p.stop()


@pytest.fixture
def cluster(cluster_procs: dict) -> dict:
    """The cluster, once both workers have registered (at once after the first test)."""
    if not cluster_procs.get("ready"):
        wait_for_worker_names(cluster_procs["address"], set(cluster_procs["workers"]))
        cluster_procs["ready"] = True
    return cluster_procs


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory, cluster_procs: dict) -> dict[str, Path]:
    """The short sample and its local (in-process) conversion (the cluster starts meanwhile)."""
    from tools.sample.generate import generate_sample

    root = tmp_path_factory.mktemp("cluster_sample")
    generate_sample(root / "recorded", seed=0, short=True)
    assert main(["adapt", str(root / "recorded"), str(root / "local"), *ARGS, "--workers", "0", "--quiet",
                 "--cache-dir", str(root / "local-cache")]) == 0
    return {"recorded": root / "recorded", "local": root / "local", "root": root}


def assert_same_dataset(a: Path, b: Path) -> None:
    """Equal parquet values, equal decoded frames, equal meta/airexo.json."""
    files_a = sorted(p.relative_to(a) for p in (a / "data").rglob("*.parquet"))
    assert files_a and files_a == sorted(p.relative_to(b) for p in (b / "data").rglob("*.parquet"))
    for rel in files_a:
        assert pq.read_table(a / rel).equals(pq.read_table(b / rel)), rel
    fa, fb = decoded_frames(a), decoded_frames(b)
    assert fa.keys() == fb.keys()
    for name in fa:
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)
    assert json.loads((a / "meta" / "airexo.json").read_text()) == json.loads((b / "meta" / "airexo.json").read_text())


def test_scheduler_run_equals_local_run(cluster: dict, sample: dict[str, Path], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    rc = main(["adapt", str(sample["recorded"]), str(out), *ARGS, "--scheduler", cluster["address"],
               "--cache-dir", str(tmp_path / "cache")])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"(dask scheduler at {cluster['address']})" in err
    assert re.search(r"^dask dashboard: http://127\.0\.0\.1:\d+/status", err, re.M), err  # the link, on loopback
    assert re.search(r"^\[ingest\s+1/2\] .*: \d+ frames", err, re.M), err  # stage lines in a non-TTY log
    assert_same_dataset(sample["local"], out)
    report = json.loads((out / "report.json").read_text())
    assert report["executor"] == f"dask scheduler at {cluster['address']}"
    rss = report["peak_rss_mb"]  # every process: the driver, the scheduler, each worker
    assert sorted(k.split(" ")[0] for k in rss) == ["driver", "scheduler", "worker", "worker"], rss
    assert all(v > 10 for v in rss.values()), rss


TRAINING_STACK = ("lerobot", "transformers", "diffusers", "accelerate", "torchvision")


def loaded(names: tuple[str, ...]) -> list[str]:
    """Run on a worker: which of ``names`` it has imported."""
    return [n for n in names if n in sys.modules]


LEARNED_BACKEND_MODULES = ("render.diffusion",)
"""In the visual stage's code digest, but imported only by a learned refiner (``stages.refine`` loads it
when ``refine: controlnet`` is configured): torch and diffusers are its job."""


def import_classical_chain() -> None:
    """Run on a worker: import every module of the classical chain (ingest, FK, filter, the classical visual
    adaptor), as its first tasks would."""
    import importlib

    from pipeline.registry import _INGEST_CODE, _POSE_CODE, _VISUAL_CODE

    for mod in (*_INGEST_CODE, *_POSE_CODE, "stages.filter", *_VISUAL_CODE):
        if mod not in LEARNED_BACKEND_MODULES:
            importlib.import_module(mod)


def test_a_classical_worker_does_not_import_the_training_stack(cluster: dict) -> None:
    """After the conversions above (ingest, encoder_to_pose, filter, passthrough on the workers) and the
    classical visual chain's imports: no LeRobot, transformers, diffusers, accelerate on a worker."""
    from distributed import Client

    with Client(cluster["address"], timeout=60) as client:
        client.run(import_classical_chain)
        found = client.run(loaded, TRAINING_STACK)
    assert found and all(v == [] for v in found.values()), found


def test_a_classical_worker_does_not_import_torch(cluster: dict) -> None:
    """Nor torch (~490 MB of RSS on its own): the pose path's forward kinematics is numpy; the differentiable
    twin (pytorch-kinematics) is imported by calibration only, on first use."""
    from distributed import Client

    with Client(cluster["address"], timeout=60) as client:
        client.run(import_classical_chain)
        found = client.run(loaded, ("torch",))
    assert found and all(v == [] for v in found.values()), found


def test_a_worker_killed_mid_run(cluster: dict, sample: dict[str, Path], tmp_path: Path) -> None:
    """SIGKILL the worker holding an ingest task: the scheduler reruns it on the other; same dataset."""
    out = tmp_path / "out"
    cluster["arm"].write_text("hold")
    result: dict[str, object] = {}

    def drive() -> None:
        try:
            result["rc"] = main(["adapt", str(sample["recorded"]), str(out), *ARGS, "--quiet",
                                 "--scheduler", cluster["address"], "--cache-dir", str(tmp_path / "cache")])
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            result["exc"] = exc

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    # Whichever worker took the hold: wait on both stderr streams.
    held: tuple[str, int] | None = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while held is None and time.monotonic() < deadline and driver.is_alive():
        for name, proc in cluster["workers"].items():
            try:
                line = proc.lines.get(timeout=0.5)
            except queue.Empty:
                continue
            proc.seen.append(line)
            m = re.search(rf"{TEST_HOLD_ENV}: holding at ingest \(pid (\d+)\)", line)
            if m:
                held = (name, int(m.group(1)))
                break
    assert held is not None, f"no worker held: {result}"
    name, pid = held
    assert pid == cluster["workers"][name].popen.pid
    assert not cluster["arm"].exists()  # taken by exactly that one worker
    os.kill(pid, signal.SIGKILL)
    cluster["workers"][name].popen.wait(timeout=60)
    driver.join(timeout=600)
    assert not driver.is_alive(), "the run did not finish after the kill"
    assert result.get("rc") == 0, result
    assert_same_dataset(sample["local"], out)


def _unshare_works() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs none /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _unshare_works(), reason="needs unshare (a private mount namespace) to hide a folder")
def test_a_worker_that_cannot_see_the_cache_fails_before_any_work(cluster: dict, sample: dict[str, Path],
                                                                  tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A third worker in its own mount namespace, with an empty tmpfs over the folder of the cache and
    OUT (as on a machine without the shared filesystem): one line naming it and the cache, exit 2, and
    no task ran (the cache holds no stage output)."""
    hidden = tmp_path / "shared"
    hidden.mkdir()
    mount = ("unshare", "-rm", "sh", "-c", 'mount -t tmpfs none "$0" && exec "$@"', str(hidden))
    blind = worker(cluster["address"], "blind", cluster["env"], prefix=mount)
    try:
        wait_for_worker_names(cluster["address"], {"blind"})
        rc = main(["adapt", str(sample["recorded"]), str(hidden / "out"), *ARGS, "--quiet",
                   "--scheduler", cluster["address"], "--cache-dir", str(hidden / "cache")])
        lines = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(lines) == 1, lines
        assert re.match(rf"error: dask worker tcp://127\.0\.0\.1:\d+ cannot see the stage cache {hidden / 'cache'} "
                        r"\(no such folder there\)\. Every worker must see", lines[0]), lines[0]
        assert lines[0].count("dask worker") == 1  # only the blind one
        assert not (hidden / "out").exists()
        left = sorted(p.name for p in (hidden / "cache").iterdir())
        assert not [n for n in left if (hidden / "cache" / n).is_dir() or "probe" in n], left  # no stage ran
    finally:
        blind.stop()
        wait_for_worker_names(cluster["address"], set(), absent={"blind"})


def test_check_worker_paths(tmp_path: Path) -> None:
    """The worker-side check: a missing folder, a same-named folder without this run's probe, a
    different dataset.yaml, a missing recording; all fine otherwise."""
    from pipeline.executor import PathCheck, check_worker_paths

    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / ".probe").write_text("probe")
    yaml_file = tmp_path / "dataset.yaml"
    yaml_file.write_text("task: x\n")
    from pipeline.cache import sha256_file

    good = PathCheck(writable={"stage cache": (str(cache), ".probe")},
                     readable={"dataset.yaml": (str(yaml_file), sha256_file(yaml_file))},
                     sized=(("recording", str(yaml_file), yaml_file.stat().st_size),))
    assert check_worker_paths(good) == []
    assert sorted(p.name for p in cache.iterdir()) == [".probe"]  # its own probe removed again
    bad = PathCheck(writable={"stage cache": (str(cache), ".other"), "x": (str(tmp_path / "nope"), ".p")},
                    readable={"dataset.yaml": (str(yaml_file), "0" * 64)},
                    sized=(("recording", str(tmp_path / "gone.mcap"), 1),))
    problems = check_worker_paths(bad)
    assert problems == [f"sees a different dataset.yaml at {yaml_file}",
                        f"cannot see the recording {tmp_path / 'gone.mcap'} (no such file there)",
                        f"sees another stage cache at {cache} (not this run's: a folder of the same name on "
                        f"another filesystem)",
                        f"cannot see the x {tmp_path / 'nope'} (no such folder there)"]


def test_a_late_worker_that_cannot_see_the_cache_refuses_the_task(tmp_path: Path) -> None:
    """A worker joining after the pre-flight check: unpickling the task's cache fails with the reason,
    instead of creating a same-named folder on that worker's own disk."""
    import pickle

    from pipeline.cache import StageCache
    from schemas.errors import InputError

    cache = StageCache(tmp_path / "cache")
    data = pickle.dumps(cache)
    assert pickle.loads(data).root == cache.root  # seen: fine
    shutil.rmtree(tmp_path / "cache")
    with pytest.raises(InputError, match="cannot see the stage cache .*same path as the driver"):
        pickle.loads(data)
    assert not (tmp_path / "cache").exists()
