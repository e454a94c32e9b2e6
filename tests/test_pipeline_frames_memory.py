"""Issue 12 item 3: memory flat in episode length, at the unit level.

Stage frames go to files of the stage cache (``pipeline.cache.FrameFiles``), the cache adopts those files
when it saves a stage's output (a rename, no copy), and resident pages of those maps are released. These
tests measure the numbers that make that true: inode identity of adopted files, resident memory before
and after a release, and the peak RSS of a fresh process ingesting an episode, against its frame bytes
(with frames in RAM, the same measurement shows them all: the test can fail).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures.mcap_writers import calibration, config, lower_limits, write_recording

from pipeline.cache import FRAMES_DIR, RELEASE_INTERVAL_S, FrameFiles, StageCache, release_pages
from schemas.episode import VisualEpisode
from stages.ingest import ingest_episode, scan_episodes
from stages.ingest.pairing import FrameStore

ROOT = Path(__file__).resolve().parents[1]
MB = 2**20


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_saved_frame_files_are_adopted_not_copied(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "cache")
    alloc = cache.frames()
    rgb = alloc((6, 8, 10, 3), np.uint8)
    rgb[:] = np.arange(rgb.size, dtype=np.uint64).reshape(rgb.shape) % 251
    depth = alloc((6, 8, 10), np.uint16)
    depth[2] = 7
    written = {Path(rgb.filename).stat().st_ino, Path(depth.filename).stat().st_ino}
    entry = cache.save("visual", "k1", VisualEpisode(rgb=rgb, depth_mm=depth))
    stored = {p.stat().st_ino for p in entry.glob("*.npy")}
    assert written <= stored  # the very files the stage wrote, renamed into the entry
    assert list(cache.frames_dir.iterdir()) == []
    back = cache.load("visual", "k1")
    np.testing.assert_array_equal(back.rgb, rgb)
    np.testing.assert_array_equal(back.depth_mm, depth)
    # a view of part of a frame file is copied (its file holds more than the view); the file goes with its array
    part = alloc((4, 5), np.float32)
    part[:] = 3.0
    entry = cache.save("x", "k2", {"a": part[:2]})
    assert Path(part.filename).is_file()
    np.testing.assert_array_equal(cache.load("x", "k2")["a"], np.full((2, 5), 3.0, np.float32))
    name = Path(part.filename)
    del part
    assert not name.exists()


def test_release_drops_resident_pages_and_keeps_the_data(tmp_path: Path) -> None:
    # not a FrameFiles array: this process's ResidentPages thread must not release it while we measure
    arr = np.lib.format.open_memmap(tmp_path / "a.npy", mode="w+", dtype=np.uint8, shape=(200, MB))
    before = _rss_mb()
    for i in range(arr.shape[0]):
        arr[i] = i % 256
    written = _rss_mb()
    release_pages(arr[10:20])  # a view releases its whole file mapping
    after = _rss_mb()
    assert written - before > 150, (before, written)  # 200 MB written through the map: resident
    assert written - after > 150, (written, after)  # and gone from this process after the release
    assert int(arr[123, 17]) == 123 and int(arr[199, -1]) == 199  # read back from the page cache
    release_pages(np.zeros(3))  # an array in RAM: nothing to do


def test_release_leaves_private_copy_on_write_pages_alone(tmp_path: Path) -> None:
    # a copy-on-write map's changes exist only in its private pages: dropping them would lose them,
    # also through a plain view (which has no mode of its own)
    np.save(tmp_path / "a.npy", np.zeros(MB, np.uint8))
    private = np.load(tmp_path / "a.npy", mmap_mode="c")
    private[5] = 42
    release_pages(np.asarray(private)[1:])
    release_pages(private)
    assert int(private[5]) == 42


def test_frame_files_arrays_do_not_stay_resident(tmp_path: Path) -> None:
    arr = FrameFiles(tmp_path / FRAMES_DIR)((200, MB), np.uint8)
    before = _rss_mb()
    peak = before
    for i in range(arr.shape[0]):
        arr[i] = i % 256
        peak = max(peak, _rss_mb())
    time.sleep(3 * RELEASE_INTERVAL_S)
    # the ResidentPages thread released it while it was written and after
    assert _rss_mb() - before < 20, (before, _rss_mb())
    assert int(arr[77].sum()) == 77 * MB


def test_frame_store_on_files_matches_ram(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, size=(37, 9, 11, 3), dtype=np.uint8)
    keep = np.flatnonzero(rng.random(37) < 0.7)
    stores = [FrameStore(np.uint8), FrameStore(np.uint8, FrameFiles(tmp_path / FRAMES_DIR))]
    for store in stores:
        store.FILE_BLOCK_BYTES = 5 * frames[0].nbytes  # several blocks
        for f in frames:
            store.append(f)
    ram, disk = (s.drain(keep, (9, 11, 3)) for s in stores)
    assert isinstance(disk, np.memmap) and not isinstance(ram, np.memmap)
    np.testing.assert_array_equal(ram, frames[keep])
    np.testing.assert_array_equal(disk, frames[keep])


INGEST = """
import json, sys
from pathlib import Path
from fixtures.mcap_writers import calibration, config, lower_limits
from stages.ingest import ingest_episode, scan_episodes
from pipeline.cache import FrameFiles
from pipeline.executor import peak_rss_mb

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024

path, frames_dir = Path(sys.argv[1]), sys.argv[2]
span = scan_episodes(path)[0]
alloc = FrameFiles(frames_dir) if frames_dir else None
before = rss_mb()
ep = ingest_episode(span, config(("left",)), calibration(("left",), height=240, width=320), lower_limits(("left",)),
                    allocate=alloc)
print(json.dumps({"growth_mb": peak_rss_mb() - before, "frames": ep.n_frames,
                  "frame_mb": (ep.rgb.nbytes + ep.depth_mm.nbytes) / 2**20}))
"""


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("long_ingest") / "long.mcap"
    # 500 frames of 240x320 (rgb + depth: 192 MB); every 9th without depth, so kept frames are a subset
    write_recording(path, n_frames=500, fps=10.0, size=(240, 320), depth_offset_ns=lambda k: None if k % 9 == 4
                    else 0, writer_options={"compression": "lz4"})
    return path


def _ingest_in_fresh_process(path: Path, frames_dir: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    proc = subprocess.run([sys.executable, "-c", INGEST, str(path), frames_dir], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_ingest_with_frame_files_keeps_rss_far_below_its_frames(long_recording: Path, tmp_path: Path) -> None:
    disk = _ingest_in_fresh_process(long_recording, str(tmp_path / FRAMES_DIR))
    ram = _ingest_in_fresh_process(long_recording, "")
    assert disk["frames"] == ram["frames"] == 500 - 56
    frame_mb = disk["frame_mb"]
    assert frame_mb > 150
    # in RAM the episode's frames are all resident at once (the measurement sees them) ...
    assert ram["growth_mb"] > 0.8 * frame_mb, ram
    # ... on files, about two 8 MB blocks per stream plus decoding buffers, whatever the length
    assert disk["growth_mb"] < 0.25 * frame_mb, disk


def test_ingest_with_frame_files_equals_ingest_in_ram(long_recording: Path, tmp_path: Path) -> None:
    span = scan_episodes(long_recording)[0]
    args = (span, config(("left",)), calibration(("left",), height=240, width=320), lower_limits(("left",)))
    ram = ingest_episode(*args)
    disk = ingest_episode(*args, allocate=FrameFiles(tmp_path / FRAMES_DIR))
    assert isinstance(disk.rgb, np.memmap) and isinstance(disk.depth_mm, np.memmap)
    np.testing.assert_array_equal(disk.rgb, ram.rgb)
    np.testing.assert_array_equal(disk.depth_mm, ram.depth_mm)
    np.testing.assert_array_equal(disk.stamps_ns, ram.stamps_ns)
    assert disk.drops == ram.drops
    # only the output's two files are left (the blocks went as they were drained)
    assert len(list((tmp_path / FRAMES_DIR).iterdir())) == 2


def test_sweep_removes_frame_files_of_dead_processes_only(tmp_path: Path) -> None:
    import pipeline.cache as cache_mod

    cache = StageCache(tmp_path / "c")
    live = cache.frames()((3, 4), np.uint8)
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = cache.frames_dir / f".frames.tmp-{cache_mod._HOST}-{int(proc.stdout)}-0123abcd"
    dead.write_bytes(b"half")
    assert cache.sweep_stale() == [dead]
    assert Path(live.filename).is_file()
