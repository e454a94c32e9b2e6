"""adapt(): atomic output, --overwrite, inputs untouched, the run report and meta/airexo.json."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from fixtures.fakes import fake_pipeline, write_fake_dataset

from pipeline.cache import sha256_file
from pipeline.run import AdaptOptions, adapt
from schemas.errors import InputError


def run(dataset: Path, out: Path, **opts):
    opts.setdefault("quiet", True)
    return adapt(dataset, out, AdaptOptions(workers=0, **opts), spec=fake_pipeline(), log=None)


def hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): sha256_file(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(parent: Path) -> list[str]:
    """Anything the run left beside OUT apart from the cache and the inputs."""
    return sorted(p.name for p in parent.iterdir() if p.name not in {"ds", ".airexo-cache"})


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_fake_dataset(tmp_path / "ds", [[8, 2], [6]])


def test_output_report_and_metadata(dataset: Path, tmp_path: Path) -> None:
    before = hashes(dataset)
    out = tmp_path / "out"
    report = run(dataset, out, repo_id="me/cups")
    assert hashes(dataset) == before  # inputs never modified
    assert leftovers(tmp_path) == ["out"]

    data = json.loads((out / "report.json").read_text())
    assert data["output"] == str(out) and data["repo_id"] == "me/cups"
    assert data["frames_in"] == 8 + 2 + 6 + 3 * 2 and data["frames_out"] == 14
    assert data["drops"] == {"no_depth": 3, "joint_gap": 3, "episode_rejected": 2}
    assert data["rejected"] == [{"label": "rec_000.mcap#1", "reasons": ["too short: 0.2 s < 0.5 s"]}]
    assert set(data["stages"]) == {"scan", "ingest", "encoder_to_pose", "visual", "filter", "write"}
    assert data["stages"]["write"]["frames"] == 14
    assert "rejected rec_000.mcap#1" in (out / "report.txt").read_text()
    assert report.frames_out == 14

    meta = json.loads((out / "meta" / "airexo.json").read_text())
    prov = meta["provenance"]
    assert prov["inputs"] == before  # relpath -> sha256 of every input file
    assert prov["config"]["dataset"]["task"] == "stack the cups"
    assert prov["project_version"].startswith("0.1.0")
    assert meta["camera"]["width"] == 32 and len(meta["camera"]["K"]) == 3
    assert meta["arms"]["left"]["T_camera_base"][0][3] == pytest.approx(0.1)


def test_failing_stage_leaves_no_output_and_no_temp(tmp_path: Path) -> None:
    dataset = write_fake_dataset(tmp_path / "ds", [[8], [6, "boom"]])
    with pytest.raises(RuntimeError, match="stage failure"):
        run(dataset, tmp_path / "out")
    assert leftovers(tmp_path) == []  # no OUT, no staging directory


def test_input_error_in_a_stage_leaves_nothing(tmp_path: Path) -> None:
    dataset = write_fake_dataset(tmp_path / "ds", [[8, "bad"]])
    with pytest.raises(InputError, match="topic /camera/color/image_raw, frame 3: unreadable message"):
        run(dataset, tmp_path / "out")
    assert leftovers(tmp_path) == []


def test_failed_rerun_keeps_the_previous_output(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run(dataset, out)
    before = hashes(out)
    (dataset / "recordings" / "rec_001.mcap").write_text('[6, "boom"]')
    with pytest.raises(RuntimeError):
        run(dataset, out, overwrite=True)
    assert hashes(out) == before and leftovers(tmp_path) == ["out"]


def test_existing_output_needs_overwrite(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run(dataset, out)
    (out / "stale.txt").write_text("from the first run")
    with pytest.raises(InputError, match="already exists; pass --overwrite"):
        run(dataset, out)
    assert (out / "stale.txt").exists()
    run(dataset, out, overwrite=True)
    assert not (out / "stale.txt").exists() and (out / "meta" / "info.json").is_file()
    assert leftovers(tmp_path) == ["out"]


def test_overwrite_refuses_what_is_not_a_dataset(dataset: Path, tmp_path: Path) -> None:
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("...")
    with pytest.raises(InputError, match="not a LeRobot dataset"):
        run(dataset, precious, overwrite=True)
    assert (precious / "thesis.tex").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    run(dataset, empty, overwrite=True)  # an empty directory is fine
    with pytest.raises(InputError, match="contain the input dataset"):
        run(dataset, tmp_path, overwrite=True)


def test_every_episode_rejected_is_an_input_error(tmp_path: Path) -> None:
    dataset = write_fake_dataset(tmp_path / "ds", [[2, 3]])
    with pytest.raises(InputError, match="no episode was kept"):
        run(dataset, tmp_path / "out")
    assert leftovers(tmp_path) == []


def test_no_cache_leaves_no_cache(dataset: Path, tmp_path: Path) -> None:
    run(dataset, tmp_path / "out", use_cache=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "out"]


def test_progress_lines(dataset: Path, tmp_path: Path) -> None:
    import io

    log = io.StringIO()
    adapt(dataset, tmp_path / "out", AdaptOptions(workers=0), spec=fake_pipeline(), log=log)
    text = log.getvalue()
    for stage in ("scan", "ingest", "encoder_to_pose", "visual", "filter", "write"):
        assert f"[{stage}" in text
    assert "rec_000.mcap#1: rejected" in text and "wrote " in text


# ── issue 16: killed runs' leftovers, the lock, paths into the inputs ──

def test_stale_staging_of_dead_runs_is_removed_live_ones_kept(dataset: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = tmp_path / ".out.partial-0badc0de"
        orphan = tmp_path / ".out.partial-00000000"  # killed before it wrote its owner file
        alive = tmp_path / ".out.partial-1111aaaa"
        other = tmp_path / ".other.partial-2222bbbb"  # another OUT's: not ours to judge
        for folder, pid in ((stale, dead.pid), (orphan, None), (alive, live.pid), (other, dead.pid)):
            (folder / "dataset").mkdir(parents=True)
            if pid is not None:
                (folder / "owner.json").write_text(json.dumps({"pid": pid, "host": socket.gethostname()}))
        run(dataset, tmp_path / "out")
        assert not stale.exists() and not orphan.exists()
        assert alive.is_dir() and other.is_dir()
        assert leftovers(tmp_path) == sorted(["out", alive.name, other.name])
    finally:
        live.kill()
        live.wait()


def test_lock_is_released_after_success_and_failure(dataset: Path, tmp_path: Path) -> None:
    from pipeline.run import OutputLock

    run(dataset, tmp_path / "out")
    assert not (tmp_path / ".out.lock").exists()
    (dataset / "recordings" / "rec_001.mcap").write_text('[6, "boom"]')
    with pytest.raises(RuntimeError):
        run(dataset, tmp_path / "out2")
    assert not (tmp_path / ".out2.lock").exists()
    lock = OutputLock(tmp_path / "out2")  # not stuck
    lock.acquire()
    lock.release()


def test_cache_inside_the_inputs_or_the_output_is_refused(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="the stage cache lies inside the input dataset"):
        run(dataset, tmp_path / "out", cache_dir=dataset / "recordings" / "cache")
    with pytest.raises(InputError, match="the stage cache lies inside the output"):
        run(dataset, tmp_path / "out", cache_dir=tmp_path / "out" / "cache")
    with pytest.raises(InputError, match="the output lies inside the input dataset"):
        run(dataset, dataset / "out")
    assert leftovers(tmp_path) == [] and sorted(p.name for p in dataset.iterdir()) == [
        "calibration.yaml", "dataset.yaml", "recordings"]


def test_calibration_without_an_arm_of_dataset_yaml_fails_before_any_work(tmp_path: Path) -> None:
    import yaml

    dataset = write_fake_dataset(tmp_path / "ds", [[8]])
    data = yaml.safe_load((dataset / "dataset.yaml").read_text())
    data["robot"]["arms"]["right"] = data["robot"]["arms"]["left"]
    (dataset / "dataset.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError) as exc:
        run(dataset, tmp_path / "out")
    assert exc.value.file == str(dataset / "calibration.yaml") and exc.value.key == "arms.right"
    assert leftovers(tmp_path) == []  # no cache either: nothing ran
