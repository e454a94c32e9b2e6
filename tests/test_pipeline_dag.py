"""The DAG: structure, synchronous runs on fake episodes, cache hits, invalidation, forced stages."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import pytest
import yaml
from fixtures.fakes import fake_calibration, fake_config, fake_pipeline, fake_spans, write_fake_dataset

from pipeline.cache import StageCache
from pipeline.dag import RunContext, build_episode_graphs, episode_sources, stage_key
from pipeline.run import AdaptOptions, adapt, resolve_forced
from schemas.errors import InputError

STAGES = ("scan", "ingest", "encoder_to_pose", "visual", "filter")


def counting(spec, calls: Counter):
    """The same DAG with every stage function counting its calls (sync mode: nothing is pickled)."""
    def wrap(name, fn):
        def counted(*args):
            calls[name] += 1
            return fn(*args)
        return counted

    return dataclasses.replace(
        spec, scan=dataclasses.replace(spec.scan, fn=wrap("scan", spec.scan.fn)),
        stages=tuple(dataclasses.replace(s, fn=wrap(s.name, s.fn)) for s in spec.stages))


def run(dataset: Path, out: Path, spec, **opts) -> object:
    return adapt(dataset, out, AdaptOptions(workers=0, overwrite=True, quiet=True, **opts), spec=spec, log=None)


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_fake_dataset(tmp_path / "ds", [[8, 2], [6]])


def test_graph_has_one_chain_per_episode(tmp_path: Path) -> None:
    spec = fake_pipeline()
    cache = StageCache(tmp_path / "c")
    ctx = RunContext(dataset_root=tmp_path, config=fake_config(), calibration=fake_calibration())
    files = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for f in files:
        cache.save("scan", f.name, fake_spans(f, 2))
    results = [type("R", (), {"key": f.name})() for f in files]
    sources = episode_sources(spec.scan, cache, results, files)
    assert [s.label for s in sources] == ["a.mcap#0", "a.mcap#1", "b.mcap#0", "b.mcap#1"]
    graphs = build_episode_graphs(spec, ctx, cache, sources)
    assert len(graphs) == 4
    for g in graphs:
        assert list(g.nodes) == ["ingest", "encoder_to_pose", "visual", "filter"]
        deps = {d.key for d in g.nodes["filter"].dask.values() if hasattr(d, "key")} or set(g.nodes["filter"].dask)
        assert f"ingest#{g.source.index:04d}" in deps and f"encoder_to_pose#{g.source.index:04d}" in deps
    keys = [k for g in graphs for k in g.keys.values()]
    assert len(set(keys)) == len(keys)  # every stage of every episode has its own key


def test_key_depends_on_config_code_and_inputs(tmp_path: Path) -> None:
    spec = fake_pipeline()
    stage = spec.stage("filter")
    ctx = RunContext(dataset_root=tmp_path, config=fake_config(), calibration=fake_calibration())
    base = stage_key(stage, ctx, "src", ["a", "b"])
    assert stage_key(stage, ctx, "src", ["a", "b"]) == base
    assert stage_key(stage, ctx, "src", ["a", "c"]) != base
    assert stage_key(dataclasses.replace(stage, version="2"), ctx, "src", ["a", "b"]) != base
    other = dataclasses.replace(ctx, config=fake_config(min_episode_s=5.0))
    assert stage_key(stage, other, "src", ["a", "b"]) != base
    # ...but not on configuration the stage does not read
    assert stage_key(stage, dataclasses.replace(ctx, salvage=True), "src", ["a", "b"]) == base


def test_runs_synchronously_and_rerun_hits_cache(dataset: Path, tmp_path: Path) -> None:
    calls: Counter = Counter()
    spec = counting(fake_pipeline(), calls)
    report = run(dataset, tmp_path / "out", spec)
    assert calls == Counter(scan=2, ingest=3, encoder_to_pose=3, visual=3, filter=3)
    assert report.frames_out == 14 and [e.kept for e in report.episodes] == [True, False, True]
    assert report.stages["ingest"].computed == 3 and report.stages["ingest"].cached == 0

    calls.clear()
    again = run(dataset, tmp_path / "out", spec)
    assert calls == Counter()  # not one stage function called again
    assert again.stages["ingest"].cached == 3 and again.frames_out == 14


def test_config_change_recomputes_only_what_reads_it(dataset: Path, tmp_path: Path) -> None:
    calls: Counter = Counter()
    spec = counting(fake_pipeline(), calls)
    run(dataset, tmp_path / "out", spec)
    cfg = yaml.safe_load((dataset / "dataset.yaml").read_text())

    calls.clear()
    cfg["min_episode_s"] = 0.1  # the filter reads it; nothing upstream does
    (dataset / "dataset.yaml").write_text(yaml.safe_dump(cfg))
    report = run(dataset, tmp_path / "out", spec)
    assert calls == Counter(filter=3)
    assert all(e.kept for e in report.episodes)

    calls.clear()
    cfg["task"] = "sort the blocks"  # ingest reads it: ingest and all downstream recompute
    (dataset / "dataset.yaml").write_text(yaml.safe_dump(cfg))
    run(dataset, tmp_path / "out", spec)
    assert calls == Counter(ingest=3, encoder_to_pose=3, visual=3, filter=3)


def test_changed_recording_recomputes_its_episodes_only(dataset: Path, tmp_path: Path) -> None:
    calls: Counter = Counter()
    spec = counting(fake_pipeline(), calls)
    run(dataset, tmp_path / "out", spec)
    calls.clear()
    (dataset / "recordings" / "rec_001.mcap").write_text("[7]")
    report = run(dataset, tmp_path / "out", spec)
    assert calls == Counter(scan=1, ingest=1, encoder_to_pose=1, visual=1, filter=1)
    assert report.episodes[2].frames_out == 7


def test_forced_stages_and_downstream(dataset: Path, tmp_path: Path) -> None:
    calls: Counter = Counter()
    spec = counting(fake_pipeline(), calls)
    run(dataset, tmp_path / "out", spec)
    calls.clear()
    run(dataset, tmp_path / "out", spec, stages=("encoder_to_pose",))
    assert calls == Counter(encoder_to_pose=3, filter=3)  # filter reads the pose; visual does not
    calls.clear()
    run(dataset, tmp_path / "out", spec, from_stage="ingest")
    assert calls == Counter(ingest=3, encoder_to_pose=3, visual=3, filter=3)
    assert resolve_forced(spec, ("scan",), None) == set(STAGES)
    with pytest.raises(InputError, match="unknown stage 'inpaint'"):
        resolve_forced(spec, ("inpaint",), None)


@pytest.mark.slow
def test_local_cluster_runs_the_same_graph(dataset: Path, tmp_path: Path) -> None:
    """A worker process (pickled tasks, cache shared on disk) gives the same dataset as sync mode."""
    sync = run(dataset, tmp_path / "sync", fake_pipeline(), use_cache=False)
    dist = adapt(dataset, tmp_path / "dist", AdaptOptions(workers=1, quiet=True, use_cache=False),
                 spec=fake_pipeline(), log=None)
    assert dist.executor.startswith("LocalCluster")
    assert [e.frames_out for e in dist.episodes] == [e.frames_out for e in sync.episodes]
    import pandas as pd

    a = pd.read_parquet(tmp_path / "sync" / "data")
    b = pd.read_parquet(tmp_path / "dist" / "data")
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.slow
def test_connects_to_a_running_scheduler(dataset: Path, tmp_path: Path) -> None:
    """--scheduler ADDRESS: the graph runs on someone else's cluster (here an in-process one)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        report = adapt(dataset, tmp_path / "out", AdaptOptions(scheduler=cluster.scheduler_address, quiet=True),
                       spec=fake_pipeline(), log=None)
    assert report.executor == f"dask scheduler at {cluster.scheduler_address}"
    assert report.frames_out == 14


def test_code_digest_of_a_package_follows_every_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stage that is a package re-runs when any of its files changes, not only ``__init__.py``."""
    import importlib

    from pipeline import dag

    pkg = tmp_path / "digest_probe_pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "rules.py").write_text("LIMIT = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    monkeypatch.setattr(dag, "_code_digests", {})
    before = dag.code_digest(("digest_probe_pkg",))
    (pkg / "sub" / "rules.py").write_text("LIMIT = 2\n")
    monkeypatch.setattr(dag, "_code_digests", {})
    assert dag.code_digest(("digest_probe_pkg",)) != before
    (pkg / "sub" / "rules.py").write_text("LIMIT = 1\n")
    monkeypatch.setattr(dag, "_code_digests", {})
    assert dag.code_digest(("digest_probe_pkg",)) == before  # content, not file times
