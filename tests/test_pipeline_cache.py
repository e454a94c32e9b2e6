"""The stage cache: dataclass round trip (arrays as read-only memmaps), atomic entries, links, file hashes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from fixtures.fakes import fake_ingested, fake_spans

from pipeline.cache import StageCache, digest, sha256_file
from schemas.episode import FilterVerdict, VisualEpisode


def test_ingested_episode_round_trip(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    ep = fake_ingested(5, arms=("left", "right"))
    cache.save("ingest", "k1", ep, {"frames": 5})
    back = cache.load("ingest", "k1")
    assert type(back) is type(ep) and back.label == ep.label and back.drops == ep.drops
    assert isinstance(back.rgb, np.memmap) and not back.rgb.flags.writeable
    np.testing.assert_array_equal(back.rgb, ep.rgb)
    np.testing.assert_array_equal(back.depth_mm, ep.depth_mm)
    assert back.depth_mm.dtype == np.uint16
    np.testing.assert_array_equal(back.joints_rad["right"], ep.joints_rad["right"])
    np.testing.assert_array_equal(back.intrinsics.K, ep.intrinsics.K)
    assert back.encoder_stats == {"frozen_joints": 0, "nan_readings": 0}
    assert cache.summary("ingest", "k1") == {"frames": 5}


def test_spans_paths_tuples_none_and_empty_arrays(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    spans = fake_spans(tmp_path / "a.mcap", 2)
    cache.save("scan", "s", spans)
    assert cache.load("scan", "s") == spans
    value = {"t": (1, "x"), "none": None, "empty": np.zeros((0, 3), np.float32),
             "v": VisualEpisode(rgb=np.zeros((1, 2, 2, 3), np.uint8), depth_mm=np.zeros((1, 2, 2), np.uint16))}
    cache.save("misc", "m", value)
    back = cache.load("misc", "m")
    assert back["t"] == (1, "x") and back["none"] is None and back["empty"].shape == (0, 3)
    assert back["v"].human_mask is None


def test_missing_key_and_has(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    assert not cache.has("ingest", "nope")
    with pytest.raises(KeyError):
        cache.load("ingest", "nope")


def test_unchanged_memmap_is_linked_not_copied(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    cache.save("ingest", "a", fake_ingested(4))
    ep = cache.load("ingest", "a")
    cache.save("visual", "b", VisualEpisode(rgb=ep.rgb, depth_mm=ep.depth_mm[::-1].copy()))
    files = sorted(cache.entry_dir("visual", "b").glob("*.npy"))
    assert os.stat(files[0]).st_nlink == 2  # rgb: the same inode as ingest's
    assert os.stat(files[1]).st_nlink == 1  # depth: a new array, written
    np.testing.assert_array_equal(cache.load("visual", "b").rgb, ep.rgb)


def test_resave_replaces_entry_and_leaves_no_temp(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    v1 = FilterVerdict(keep=True, reasons=[], frame_keep=np.ones(3, bool))
    v2 = FilterVerdict(keep=False, reasons=["too short"], frame_keep=np.zeros(3, bool))
    cache.save("filter", "k", v1)
    cache.save("filter", "k", v2)
    assert cache.load("filter", "k").reasons == ["too short"]
    leftovers = [p.name for p in cache.entry_dir("filter", "k").parent.iterdir()]
    assert leftovers == ["k"]


def test_failed_save_leaves_nothing(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    with pytest.raises(TypeError):
        cache.save("x", "k", {"bad": object()})
    assert not cache.has("x", "k")
    assert list(cache.entry_dir("x", "k").parent.iterdir()) == []


def test_digest_is_canonical() -> None:
    assert digest({"a": 1, "b": [1, 2]}) == digest({"b": [1, 2], "a": 1})
    assert digest({"a": np.float64(1.5)}) == digest({"a": 1.5})
    assert digest({"a": 1}) != digest({"a": 2})


def test_file_hash_memo_follows_changes(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    f = tmp_path / "in.bin"
    f.write_bytes(b"one")
    assert cache.file_sha256(f) == sha256_file(f)
    first = cache.file_sha256(f)
    f.write_bytes(b"two!")  # new size: the memo must not be trusted
    assert cache.file_sha256(f) == sha256_file(f) != first


def test_concurrent_store_of_the_same_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two workers finishing the same key: the second one's rename fails; it keeps the first entry."""
    import pipeline.cache as cache_mod

    cache = StageCache(tmp_path / "c")
    final = cache.entry_dir("s", "k")
    real = os.replace
    raced = {"done": False}

    def racing_replace(src, dst):
        if Path(dst) == final and not raced["done"]:
            raced["done"] = True
            StageCache(tmp_path / "c").save("s", "k", {"who": "other"})  # lands first
        return real(src, dst)

    monkeypatch.setattr(cache_mod.os, "replace", racing_replace)
    cache.save("s", "k", {"who": "me"})
    assert cache.load("s", "k") == {"who": "other"}
    assert [p.name for p in final.parent.iterdir()] == ["k"]


# ── killed writers and concurrent runs (issue 16) ───────────────────

def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_sweep_removes_only_temporaries_of_dead_writers(tmp_path: Path) -> None:
    import pipeline.cache as cache_mod

    cache = StageCache(tmp_path / "c")
    cache.save("ingest", "ab12", {"x": np.arange(3)})
    folder = cache.entry_dir("ingest", "ab12").parent
    host = cache_mod._HOST
    dead = folder / f".ab34.tmp-{host}-{_dead_pid()}-0123abcd"  # a killed run's half entry
    mine = folder / f".ab56.tmp-{host}-{os.getpid()}-0123abcd"  # this process is writing it
    other_host = folder / f".ab78.tmp-otherhost{host}-{_dead_pid()}-0123abcd"  # cannot judge from here
    stale_memo = cache.root / f".file_hashes.json.tmp-{host}-{_dead_pid()}-0123abcd"
    for d in (dead, mine, other_host):
        d.mkdir()
        (d / "a000.npy").write_bytes(b"half")
    stale_memo.write_text("{")
    removed = cache.sweep_stale()
    assert sorted(removed) == sorted([dead, stale_memo])
    assert mine.is_dir() and other_host.is_dir() and not dead.exists() and not stale_memo.exists()
    assert cache.load("ingest", "ab12")["x"].tolist() == [0, 1, 2]  # complete entries untouched


def test_temporary_names_carry_their_writer(tmp_path: Path) -> None:
    from pipeline.cache import owner_dead, temp_name

    name = temp_name("abcd")
    assert name.startswith(".abcd.tmp-") and f"-{os.getpid()}-" in name
    assert not owner_dead(tmp_path / name)  # our own
    assert not owner_dead(tmp_path / "abcd")  # not a temporary name at all


def test_readers_never_see_a_half_entry_while_another_run_replaces_it(tmp_path: Path) -> None:
    """One thread re-saves the same key (a forced recompute in another run), one reads it: every read
    is a complete entry (no FileNotFoundError / KeyError), arrays whole."""
    import threading

    root = tmp_path / "c"
    StageCache(root).save("visual", "k", {"a": np.zeros(50_000), "b": np.zeros(10)})
    errors: list[BaseException] = []
    stop = threading.Event()

    def writer() -> None:
        cache = StageCache(root)
        for i in range(40):
            cache.save("visual", "k", {"a": np.full(50_000, float(i)), "b": np.full(10, float(i))})
        stop.set()

    def reader() -> None:
        cache = StageCache(root)
        try:
            while not stop.is_set():
                v = cache.load("visual", "k")
                assert v["a"].shape == (50_000,) and v["b"].shape == (10,)
                assert np.all(v["a"] == v["a"][0])
        except BaseException as exc:  # reported below, in the test thread
            errors.append(exc)

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors[0]
    assert [p.name for p in StageCache(root).entry_dir("visual", "k").parent.iterdir()] == ["k"]


def test_keep_an_entry_another_process_stored(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    cache.save("s", "k", {"who": "first"})
    cache.save("s", "k", {"who": "second"}, replace=False)  # not forced: the stored one stands
    assert cache.load("s", "k") == {"who": "first"}
    cache.save("s", "k", {"who": "forced"})
    assert cache.load("s", "k") == {"who": "forced"}
