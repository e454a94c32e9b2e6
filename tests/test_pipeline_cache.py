"""The stage cache: dataclass round trip (arrays as read-only memmaps), atomic entries, links, file hashes,
size and least-recently-used eviction."""

from __future__ import annotations

import gc
import json
import os
import time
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


# ── size and eviction ─────────────────────────────────────────────────

def _aged(cache: StageCache, stage: str, key: str, nbytes: int, age_s: float) -> None:
    """An entry of ``nbytes`` of array data, last used ``age_s`` ago."""
    cache.save(stage, key, {"x": np.zeros(nbytes, np.uint8)})
    t = time.time() - age_s
    os.utime(cache.entry_dir(stage, key), (t, t))


def _file_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def test_size_counts_a_linked_array_once(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    cache.save("ingest", "a", fake_ingested(4))
    ep = cache.load("ingest", "a")
    one = cache.size_bytes()
    assert one == _file_bytes(cache.root)  # nothing linked yet: every file
    cache.save("visual", "b", VisualEpisode(rgb=ep.rgb, depth_mm=ep.depth_mm))  # both arrays linked
    linked = sum(p.stat().st_size for p in cache.entry_dir("visual", "b").glob("*.npy"))
    assert linked > 0 and cache.size_bytes() == _file_bytes(cache.root) - linked


def test_eviction_removes_the_least_recently_used_first(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    for key, age in (("k_old", 300), ("k_mid", 200), ("k_new", 100), ("k_keep", 400)):
        _aged(cache, "ingest", key, 100_000, age)
    total = cache.size_bytes()
    result = cache.evict(total - 150_000, keep=[("ingest", "k_keep")])  # two entries must go
    assert [cache.has("ingest", k) for k in ("k_old", "k_mid", "k_new", "k_keep")] == [False, False, True, True]
    assert result["evicted_entries"] == 2 and result["size_before_bytes"] == total
    assert result["size_bytes"] == cache.size_bytes() == total - result["evicted_bytes"]
    assert 200_000 < result["evicted_bytes"] < 201_000  # the arrays and their small files
    assert not [p for p in cache.root.rglob(".*") if "tmp-" in p.name or "old-" in p.name]  # nothing set aside
    # Under the limit already: nothing happens.
    assert cache.evict(10 * total)["evicted_entries"] == 0 and cache.has("ingest", "k_new")


def test_eviction_counts_a_linked_array_when_its_last_link_goes(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    _aged(cache, "ingest", "a", 100_000, 300)
    arr = cache.load("ingest", "a")["x"]
    cache.save("visual", "b", {"x": arr})  # the same file, linked
    t = time.time() - 200
    os.utime(cache.entry_dir("visual", "b"), (t, t))
    result = cache.evict(0)
    assert result["evicted_entries"] == 2 and result["size_bytes"] == cache.size_bytes() < 1000
    assert 100_000 < result["evicted_bytes"] < 101_000  # the shared array freed once


def test_entries_a_live_run_uses_are_never_evicted(tmp_path: Path) -> None:
    """Run A claims its entries (and leaves its marker); run B, finishing with a limit of 0, evicts only
    what was last used before A started; once A is done, B's next eviction may take A's entries."""
    root = tmp_path / "c"
    setup = StageCache(root)
    _aged(setup, "ingest", "used_by_a", 50_000, 500)
    _aged(setup, "ingest", "unused", 50_000, 400)
    a = StageCache(root)
    a.claim([("ingest", "used_by_a"), ("visual", "not_yet_written")])
    markers = list((root / ".runs").iterdir())
    assert len(markers) == 1 and f"-{os.getpid()}-" in markers[0].name
    b = StageCache(root)
    b.claim([("ingest", "b_own")])
    _aged(b, "ingest", "b_own", 50_000, 1000)  # old-looking, but B's own
    # Written by A after it started (e.g. a stage of A finishing now).
    a.save("visual", "not_yet_written", {"x": np.zeros(10)})
    report = b.finish_run(0.0)
    assert report["evicted_entries"] == 1 and not setup.has("ingest", "unused")
    assert setup.has("ingest", "used_by_a") and setup.has("visual", "not_yet_written") and setup.has("ingest", "b_own")
    assert report["max_gb"] == 0.0 and report["size_bytes"] == setup.size_bytes()
    assert len(list((root / ".runs").iterdir())) == 1  # B's marker gone, A's still there
    a.release()
    assert list((root / ".runs").iterdir()) == []
    assert StageCache(root).evict(0)["evicted_entries"] == 3  # nobody is using anything now


def test_markers_of_dead_runs_are_ignored_and_removed(tmp_path: Path) -> None:
    import pipeline.cache as cache_mod

    cache = StageCache(tmp_path / "c")
    _aged(cache, "ingest", "k", 1000, 100)
    runs = cache.root / ".runs"
    runs.mkdir()
    dead = runs / f".claim.run-{cache_mod._HOST}-{_dead_pid()}-0123abcd"
    dead.write_text(json.dumps({"started": time.time() - 3600}))  # would protect k, were it alive
    ancient = runs / f".claim.run-otherhost{cache_mod._HOST}-1-0123abcd"  # another host's, a month old
    ancient.write_text(json.dumps({"started": time.time() - 30 * 86400}))
    assert cache.evict(0)["evicted_entries"] == 1
    assert not dead.exists() and ancient.exists()  # another host's is not ours to remove
    # A killed run's marker also goes with the next run's sweep; a live one's stays. Neither reads as a
    # temporary (".tmp-"/".old-"), which the reliability tests look for after killed runs.
    dead.write_text("{}")
    cache.claim([])
    live = next(p for p in runs.iterdir() if p != ancient and p != dead)
    assert cache.sweep_stale() == [dead] and live.exists()
    assert ".tmp-" not in live.name and ".old-" not in live.name


def test_a_failed_run_leaves_no_marker(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    cache.claim([])
    assert len(list((cache.root / ".runs").iterdir())) == 1
    del cache  # the run failed before finish_run: its cache object goes
    gc.collect()
    assert list((tmp_path / "c" / ".runs").iterdir()) == []


def test_no_limit_reports_the_size(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "c")
    _aged(cache, "ingest", "k", 10_000, 1000)
    cache.claim([])
    report = cache.finish_run(float("inf"))
    size = cache.size_bytes()
    assert report == {"size_bytes": size, "size_gb": round(size / 1e9, 3), "max_gb": None, "evicted_entries": 0,
                      "evicted_bytes": 0, "evicted_gb": 0.0}
    assert cache.has("ingest", "k") and list((cache.root / ".runs").iterdir()) == []


def test_a_run_reports_the_cache_and_evicts_other_runs_entries(tmp_path: Path) -> None:
    """adapt() with a limit of 0: the other dataset's entries go, this run's stay (a rerun is all cached)."""
    from fixtures.fakes import fake_pipeline, write_fake_dataset

    from pipeline.run import AdaptOptions, adapt

    cache_dir = tmp_path / "cache"

    def run(dataset: Path, out: Path, max_gb: float | None) -> dict:
        opts = AdaptOptions(workers=0, quiet=True, cache_dir=cache_dir, cache_max_gb=max_gb, overwrite=True)
        report = adapt(dataset, out, opts, spec=fake_pipeline(), log=None)
        data = json.loads((out / "report.json").read_text())["cache"]
        assert data == report.cache
        return {"cache": data, "computed": {k: t.computed for k, t in report.stages.items()}}

    a = write_fake_dataset(tmp_path / "a", [[8, 6]])
    b = write_fake_dataset(tmp_path / "b", [[7], [9]])
    first = run(a, tmp_path / "out_a", None)
    assert first["cache"]["max_gb"] == 50.0 and first["cache"]["evicted_entries"] == 0
    assert first["cache"]["size_bytes"] == StageCache(cache_dir).size_bytes() > 0
    entries_a = len(StageCache(cache_dir).entries())
    assert entries_a == 1 + 2 * 4  # a scan, four stages of two episodes
    second = run(b, tmp_path / "out_b", 0.0)
    assert second["cache"]["evicted_entries"] == entries_a and second["cache"]["evicted_bytes"] > 0
    assert second["cache"]["size_bytes"] == StageCache(cache_dir).size_bytes()
    assert len(StageCache(cache_dir).entries()) == 2 + 2 * 4
    assert "evicted 9 entries" in (tmp_path / "out_b" / "report.txt").read_text()
    again = run(b, tmp_path / "out_b", 0.0)
    assert again["computed"]["ingest"] == 0 and again["cache"]["evicted_entries"] == 0
    assert list((cache_dir / ".runs").iterdir()) == []
