"""The command line: InputError -> one line + exit 2 (traceback only with --debug); help; push with a mocked Hub."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from unittest import mock

import pytest
from fixtures.fakes import fake_calibration, fake_ingested, fake_pose, write_fake_dataset

from pipeline.cli import EXIT_INPUT_ERROR, main
from schemas.errors import InputError
from stages.write import airexo_metadata, episode_to_write, write_dataset

REPO_ROOT = Path(__file__).resolve().parents[1]


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


def test_missing_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["adapt", str(tmp_path / "nope"), str(tmp_path / "out")]) == EXIT_INPUT_ERROR
    assert "dataset folder not found" in one_error_line(capsys)


def test_bad_calibration_names_file_and_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = write_fake_dataset(tmp_path / "ds", [[8]])
    text = (ds / "calibration.yaml").read_text().replace("joint_sign: [1, 1, 1, 1, 1, 1, 1]",
                                                          "joint_sign: [1, 1, 1, 2, 1, 1, 1]")
    (ds / "calibration.yaml").write_text(text)
    assert main(["adapt", str(ds), str(tmp_path / "out"), "--workers", "0"]) == EXIT_INPUT_ERROR
    line = one_error_line(capsys)
    assert "calibration.yaml" in line and "key arms.left.joint_sign" in line
    assert not (tmp_path / "out").exists()


def test_debug_shows_the_exception(tmp_path: Path) -> None:
    with pytest.raises(InputError):
        main(["adapt", str(tmp_path / "nope"), str(tmp_path / "out"), "--debug"])


def test_unknown_stage_and_existing_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = write_fake_dataset(tmp_path / "ds", [[8]])
    assert main(["adapt", str(ds), str(tmp_path / "out"), "--stages", "ingest,inpaint"]) == EXIT_INPUT_ERROR
    assert "unknown stage 'inpaint'" in one_error_line(capsys)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "x").write_text("x")
    assert main(["adapt", str(ds), str(tmp_path / "out")]) == EXIT_INPUT_ERROR
    assert "--overwrite" in one_error_line(capsys)
    assert main(["adapt", str(ds), str(tmp_path / "out2"), "--workers", "-1"]) == EXIT_INPUT_ERROR
    assert "--workers" in one_error_line(capsys)


@pytest.mark.slow
def test_subprocess_exit_code_and_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "pipeline", "adapt", str(tmp_path / "nope"), str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr


@pytest.mark.parametrize("command", ["adapt", "push", "bench"])
def test_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: airexo-adapt " + command in capsys.readouterr().out


def test_version_and_log_level(capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.cli import project_version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == f"airexo-adapt {project_version()}" and out.split()[1].startswith("0.1.0")
    with pytest.raises(SystemExit) as exc:
        main(["adapt", "a", "b", "--log-level", "loud"])
    assert exc.value.code == 2 and "--log-level" in capsys.readouterr().err
    import logging

    before = logging.getLogger().level
    try:
        assert main(["adapt", "/nonexistent/ds", "/nonexistent/out", "--log-level", "info"]) == EXIT_INPUT_ERROR
        assert logging.getLogger().level == logging.INFO
    finally:
        logging.getLogger().setLevel(before)


def test_console_script_is_the_same_program() -> None:
    """The installed ``airexo-adapt`` is ``pipeline.cli:main`` (its usage line says so)."""
    script = Path(sys.executable).with_name("airexo-adapt")
    if not script.is_file():
        pytest.skip("airexo-adapt not installed in this environment")
    proc = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: airexo-adapt")


# ── push ────────────────────────────────────────────────────────────

@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Path:
    ing = fake_ingested(4)
    cal = fake_calibration()
    root = tmp_path / "ds_out"
    write_dataset(root, [episode_to_write(ing, fake_pose(ing))], repo_id="local/x", fps=10, arms=["left"],
                  airexo_meta=airexo_metadata(cal.camera, cal, ["left"], {"inputs": {}}))
    return root


def test_push_uploads_with_lerobot(tiny_dataset: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # any real Hub call would fail loudly
    api = mock.MagicMock(name="HfApi()")
    with mock.patch("lerobot.datasets.lerobot_dataset.HfApi", return_value=api), \
         mock.patch("huggingface_hub.repocard.RepoCard.validate") as card_validate, \
         mock.patch("huggingface_hub.repocard.upload_file") as card_upload:
        assert main(["push", str(tiny_dataset), "me/cups", "--private"]) == 0
    api.create_repo.assert_called_once_with(repo_id="me/cups", private=True, repo_type="dataset", exist_ok=True)
    api.upload_folder.assert_called_once()
    kwargs = api.upload_folder.call_args.kwargs
    assert Path(kwargs["folder_path"]) == tiny_dataset.absolute()
    assert kwargs["repo_id"] == "me/cups" and kwargs["repo_type"] == "dataset"
    assert "images/" in kwargs["ignore_patterns"] and "videos/" not in kwargs["ignore_patterns"]
    api.create_tag.assert_called_once()
    assert api.create_tag.call_args.kwargs["tag"] == "v3.0"
    card_validate.assert_called_once()  # the card check asks the Hub too: mocked
    card = card_upload.call_args.kwargs
    assert card["repo_id"] == "me/cups" and card["path_in_repo"] == "README.md" and card["repo_type"] == "dataset"
    # what the folder upload carries: LeRobot's files and ours
    files = {str(p.relative_to(tiny_dataset)) for p in tiny_dataset.rglob("*") if p.is_file()}
    assert {"meta/info.json", "meta/airexo.json", "meta/stats.json", "meta/tasks.parquet"} <= files
    assert any(f.startswith("videos/observation.images.global_depth/") for f in files)
    assert "pushed" in capsys.readouterr().err


def test_push_refuses_bad_input_before_touching_the_hub(tiny_dataset: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    with mock.patch("lerobot.datasets.lerobot_dataset.HfApi") as hf:
        assert main(["push", str(tiny_dataset), "not a repo"]) == EXIT_INPUT_ERROR
        assert "user/name" in one_error_line(capsys)
        (tmp_path / "empty").mkdir()
        assert main(["push", str(tmp_path / "empty"), "me/cups"]) == EXIT_INPUT_ERROR
        assert "no meta/info.json" in one_error_line(capsys)
    hf.assert_not_called()


def test_visual_options_merge_yaml_and_overrides_and_reject_typos() -> None:
    from dataclasses import replace

    from pipeline.run import visual_config
    from schemas.config import DatasetConfig

    cfg = DatasetConfig(task="t", robot_urdf="builtin:rizon4", arms={}, exoskeleton_urdf="builtin:airexo2",
                        extra={"visual": {"refine": "none", "masks": {"exo_dilate_px": 7}}})
    merged = visual_config(cfg, ["refine=mask-only", "depth.denoise=true"])
    assert merged["refine"] == "mask-only"  # the override wins over dataset.yaml
    assert merged["masks"]["exo_dilate_px"] == 7  # dataset.yaml kept where not overridden
    assert merged["depth"]["denoise"] is True
    with pytest.raises(InputError, match="unknown key 'refien'; did you mean 'refine'"):
        visual_config(replace(cfg, extra={}), ["refien=none"])
    with pytest.raises(InputError, match="key visual.masks.exo_dilate_px: expected an integer, got a string"):
        visual_config(replace(cfg, extra={"visual": {"masks": {"exo_dilate_px": "7px"}}}), [], Path("/ds"))
    with pytest.raises(InputError, match="key --visual-set depth.denoise: expected a boolean, got the number 2"):
        visual_config(cfg, ["depth.denoise=2"])
    with pytest.raises(InputError, match="KEY=VALUE"):
        visual_config(cfg, ["refine"])


def test_calibration_flag_replaces_the_datasets_calibration(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    ds = write_fake_dataset(tmp_path / "ds", [[8]])
    other = tmp_path / "refined.yaml"
    other.write_text((ds / "calibration.yaml").read_text().replace("joint_sign: [1, 1, 1, 1, 1, 1, 1]",
                                                                   "joint_sign: [1, 1, 1, 3, 1, 1, 1]"))
    assert main(["adapt", str(ds), str(tmp_path / "out"), "--workers", "0", "--calibration", str(other)]) \
        == EXIT_INPUT_ERROR
    line = one_error_line(capsys)
    assert "refined.yaml" in line and "key arms.left.joint_sign" in line  # the given file was read, not DATASET's
