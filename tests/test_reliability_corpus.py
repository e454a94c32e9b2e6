"""Issue 16: a corpus of bad inputs, generated here (no checked-in binaries).

Every case runs the CLI's ``main`` in this process and must give exit code 2, exactly one
``error: ...`` line that names the file / topic / frame / key, leave the input folder's bytes (and
its listing) unchanged, and leave nothing at OUT (no dataset, no staging folder, no lock).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
from fixtures.mcap_writers import T0_NS, calibration, write_recording

from pipeline.cli import EXIT_INPUT_ERROR, main
from schemas.calibration import save_calibration

H, W = 24, 32
MS = 1_000_000
BASE_ARGS = ["--workers", "0", "--visual", "passthrough", "--no-qa", "--quiet"]


def make_dataset(root: Path, *, files: int = 1, n_frames: int = 12, arms: tuple[str, ...] = ("left",)) -> Path:
    """A tiny contract dataset folder: ``files`` recordings of ``n_frames`` 32x24 frames at 10 fps."""
    (root / "recordings").mkdir(parents=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({
        "task": "stack the cups", "min_episode_s": 0.5,
        "robot": {"urdf": "builtin:rizon4",
                  "arms": {a: {"joints": [f"joint{i}" for i in range(1, 8)], "tcp_link": "flange",
                               "tcp_offset_m": [0.0, 0.0, 0.1]} for a in arms}},
        "exoskeleton": {"urdf": "builtin:airexo2"},
    }, sort_keys=False))
    save_calibration(calibration(arms, height=H, width=W), root / "calibration.yaml")
    for k in range(files):
        write_recording(root / "recordings" / f"rec_{k:03d}.mcap", n_frames=n_frames, size=(H, W), arms=arms,
                        t0_ns=T0_NS + k * 10_000 * MS)
    return root


def tree_digest(root: Path) -> str:
    """sha256 over every path under ``root`` (files, folders, links) and every file's bytes."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_symlink():
            h.update(b"->" + os.readlink(p).encode())
        elif p.is_file():
            h.update(hashlib.sha256(p.read_bytes()).digest())
        else:
            h.update(b"/")
    return h.hexdigest()


def edit_yaml(path: Path, fn: Callable[[dict], None]) -> None:
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))


def ds_yaml(fn: Callable[[dict], None]) -> Callable[[Path, Path], None]:
    return lambda ds, tmp: edit_yaml(ds / "dataset.yaml", fn)


def cal_yaml(fn: Callable[[dict], None]) -> Callable[[Path, Path], None]:
    return lambda ds, tmp: edit_yaml(ds / "calibration.yaml", fn)


def arm(data: dict) -> dict:
    return data["robot"]["arms"]["left"]


def cal_arm(data: dict) -> dict:
    return data["arms"]["left"]


# ── mutations that need more than a YAML edit ───────────────────────

def missing_mesh(ds: Path, tmp: Path) -> None:
    from kinematics.descriptions import BUILTIN_URDFS

    shutil.copytree(BUILTIN_URDFS["rizon4"].parent, ds / "urdf")
    (ds / "urdf" / "meshes" / "link3_rizon_dark.obj").unlink()
    edit_yaml(ds / "dataset.yaml", lambda d: d["robot"].update(urdf="urdf/rizon4.urdf"))


def two_arms_one_calibration(ds: Path, tmp: Path) -> None:
    edit_yaml(ds / "dataset.yaml", lambda d: d["robot"]["arms"].update(right=dict(arm(d))))


def truncate(ds: Path, tmp: Path) -> None:
    f = ds / "recordings" / "rec_000.mcap"
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])


def nan_encoder(ds: Path, tmp: Path) -> None:
    from fixtures.mcap_writers import linear_encoders

    base = linear_encoders(1)

    def enc(t: int) -> np.ndarray:
        v = base(t)
        if 400 * MS <= t < 420 * MS:
            v[2] = np.nan
        return v

    f = ds / "recordings" / "rec_000.mcap"
    f.unlink()
    write_recording(f, n_frames=12, size=(H, W), encoders=enc)


def backwards(ds: Path, tmp: Path) -> None:
    """Joint message 30 carries a header stamp 30 ms before message 29's (logged in order)."""
    from fixtures.mcap_writers import RecordingWriter, depth_pattern_mm, intrinsics, rgb_pattern

    from schemas.recording import encoder_joint_names

    f = ds / "recordings" / "rec_000.mcap"
    f.unlink()
    names = encoder_joint_names("left")
    with RecordingWriter(f, "cdr") as w:
        w.write_camera_info(T0_NS - 1, intrinsics(H, W))
        for j in range(70):
            t = T0_NS - 40 * MS + 20 * MS * j
            w.write_joints(t - 30 * MS if j == 30 else t, names, np.full(8, 0.5), log_time_ns=t)
            if j % 5 == 2:
                k = j // 5
                w.write_color(t, rgb_pattern(k, H, W), log_time_ns=t)
                w.write_depth(t, depth_pattern_mm(k, H, W), log_time_ns=t)


def stop_without_start(ds: Path, tmp: Path) -> None:
    f = ds / "recordings" / "rec_000.mcap"
    f.unlink()
    write_recording(f, n_frames=12, size=(H, W), markers=[(T0_NS + 500 * MS, "stop")])


def remove(rel: str) -> Callable[[Path, Path], None]:
    def fn(ds: Path, tmp: Path) -> None:
        p = ds / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return fn


def write_text(rel: str, text: str | bytes) -> Callable[[Path, Path], None]:
    def fn(ds: Path, tmp: Path) -> None:
        p = ds / rel
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    return fn


@dataclass
class Case:
    """One bad input: how to make it, what the one line must contain, and how to call the CLI."""

    name: str
    mutate: Callable[[Path, Path], None] | None
    expect: tuple[str, ...]
    out: Callable[[Path, Path], Path] = lambda ds, tmp: tmp / "outs" / "out"  # noqa: E731
    extra: Callable[[Path, Path], list[str]] = field(default=lambda ds, tmp: [])


CASES = [
    # dataset.yaml: syntax, types, ranges, unknown keys
    Case("yaml_syntax", write_text("dataset.yaml", "task: [unclosed\n"), ("dataset.yaml", "not valid YAML")),
    Case("yaml_top_list", write_text("dataset.yaml", "- a\n- b\n"), ("dataset.yaml", "top level must be a mapping")),
    Case("unknown_top_key", ds_yaml(lambda d: d.update(max_joint_gap=40)),
         ("dataset.yaml", "key max_joint_gap", "did you mean 'max_joint_gap_ms'")),
    Case("gap_string", ds_yaml(lambda d: d.update(max_joint_gap_ms="fifty")),
         ("dataset.yaml", "key max_joint_gap_ms", "expected a number", "'fifty'")),
    Case("gap_negative", ds_yaml(lambda d: d.update(max_joint_gap_ms=-5)),
         ("dataset.yaml", "key max_joint_gap_ms", "> 0")),
    Case("fps_zero", ds_yaml(lambda d: d.update(fps=0)), ("dataset.yaml", "key fps", "> 0")),
    Case("fps_bool", ds_yaml(lambda d: d.update(fps=True)), ("dataset.yaml", "key fps", "boolean")),
    Case("sampling_bad", ds_yaml(lambda d: d.update(sampling="every")), ("dataset.yaml", "key sampling")),
    Case("dropped_frac_range", ds_yaml(lambda d: d.update(max_dropped_frac=1.5)),
         ("dataset.yaml", "key max_dropped_frac", "<= 1")),
    Case("keyframe_string", ds_yaml(lambda d: d.update(keyframe_thresholds={"translation_m": "5mm"})),
         ("dataset.yaml", "key keyframe_thresholds.translation_m", "expected a number")),
    Case("keyframe_unknown", ds_yaml(lambda d: d.update(keyframe_thresholds={"rotation": 0.1})),
         ("dataset.yaml", "key keyframe_thresholds.rotation", "did you mean 'rotation_rad'")),
    Case("keyframe_not_mapping", ds_yaml(lambda d: d.update(keyframe_thresholds=5)),
         ("dataset.yaml", "key keyframe_thresholds", "expected a mapping")),
    Case("task_missing", ds_yaml(lambda d: d.pop("task")), ("dataset.yaml", "key task")),
    Case("tcp_offset_int", ds_yaml(lambda d: arm(d).update(tcp_offset_m=5)),
         ("dataset.yaml", "key robot.arms.left.tcp_offset_m", "list of 3")),
    Case("tcp_offset_strings", ds_yaml(lambda d: arm(d).update(tcp_offset_m=["a", 0, 0])),
         ("dataset.yaml", "key robot.arms.left.tcp_offset_m", "'a'")),
    Case("joints_six", ds_yaml(lambda d: arm(d).update(joints=arm(d)["joints"][:6])),
         ("dataset.yaml", "key robot.arms.left.joints", "7 joint names")),
    Case("arm_key_typo", ds_yaml(lambda d: arm(d).update(tcp_lnk="flange")),
         ("dataset.yaml", "key robot.arms.left.tcp_lnk", "did you mean 'tcp_link'")),
    Case("arm_name", ds_yaml(lambda d: d["robot"]["arms"].update(middle=arm(d))),
         ("dataset.yaml", "key robot.arms.middle", "unknown arm")),
    Case("urdf_missing", ds_yaml(lambda d: d["robot"].update(urdf="nope.urdf")),
         ("dataset.yaml", "key robot.urdf", "URDF not found")),
    Case("mesh_missing", missing_mesh, ("rizon4.urdf", "link 'link3'", "link3_rizon_dark.obj", "not found")),
    Case("tcp_link_not_in_urdf", ds_yaml(lambda d: arm(d).update(tcp_link="flang")),
         ("dataset.yaml", "key robot.arms.left.tcp_link", "did you mean 'flange'")),
    Case("joint_not_in_urdf", ds_yaml(lambda d: arm(d).update(joints=[*arm(d)["joints"][:6], "joint8"])),
         ("dataset.yaml", "key robot.arms.left.joints[6]", "'joint8'")),
    # calibration.yaml
    Case("cal_width_string", cal_yaml(lambda d: d["camera"].update(width="640px")),
         ("calibration.yaml", "key camera.width", "expected an integer", "'640px'")),
    Case("cal_width_zero", cal_yaml(lambda d: d["camera"].update(width=0)),
         ("calibration.yaml", "key camera.width", ">= 1")),
    Case("cal_K_shape", cal_yaml(lambda d: d["camera"].update(K=[[1, 0], [0, 1]])),
         ("calibration.yaml", "key camera.K", "3 x 3")),
    Case("cal_D_length", cal_yaml(lambda d: d["camera"].update(D=[0.1, 0.2, 0.3])),
         ("calibration.yaml", "key camera.D")),
    Case("cal_key_typo", cal_yaml(lambda d: d["camera"].update(heigth=24)),
         ("calibration.yaml", "key camera.heigth", "did you mean 'height'")),
    Case("cal_gripper_list", cal_yaml(lambda d: cal_arm(d).update(gripper=[0.2, 1.2])),
         ("calibration.yaml", "key arms.left.gripper", "expected a mapping")),
    Case("cal_gripper_string", cal_yaml(lambda d: cal_arm(d)["gripper"].update(encoder_open_rad="open")),
         ("calibration.yaml", "key arms.left.gripper.encoder_open_rad", "expected a number")),
    Case("cal_not_rigid", cal_yaml(lambda d: cal_arm(d).update(T_camera_base=(2 * np.eye(4)).tolist())),
         ("calibration.yaml", "key arms.left.T_camera_base", "not a rigid transform")),
    Case("cal_joint_sign", cal_yaml(lambda d: cal_arm(d).update(joint_sign=[1, 1, 2, 1, 1, 1, 1])),
         ("calibration.yaml", "key arms.left.joint_sign", "+1 or -1")),
    Case("cal_lacks_arm", two_arms_one_calibration,
         ("calibration.yaml", "key arms.right", "no calibration for arm 'right'", "dataset.yaml")),
    Case("cal_missing", remove("calibration.yaml"), ("calibration.yaml", "not found")),
    # folder layout and output / cache paths
    Case("no_recordings", remove("recordings"), ("recordings", "missing recordings/ folder")),
    Case("dir_named_mcap", lambda ds, tmp: (ds / "recordings" / "zz.mcap").mkdir(), ("zz.mcap", "not a file")),
    Case("out_inside_dataset", None, ("inside the input dataset",), out=lambda ds, tmp: ds / "out"),
    Case("out_in_recordings", None, ("x.mcap", "inside the input dataset"),
         out=lambda ds, tmp: ds / "recordings" / "x.mcap"),
    Case("out_through_symlink", lambda ds, tmp: (tmp / "link").symlink_to(ds), ("inside the input dataset",),
         out=lambda ds, tmp: tmp / "link" / "out"),
    Case("cache_inside_dataset", None, ("the stage cache lies inside the input dataset",),
         extra=lambda ds, tmp: ["--cache-dir", str(ds / "cache")]),
    Case("out_exists", lambda ds, tmp: (tmp / "outs" / "out").mkdir(parents=True), ("out", "--overwrite")),
    Case("out_parent_is_a_file", lambda ds, tmp: (tmp / "afile").write_text("x"), ("afile", "cannot create"),
         out=lambda ds, tmp: tmp / "afile" / "out"),
    Case("visual_option_typo", None, ("key --visual-set refien", "did you mean 'refine'"),
         extra=lambda ds, tmp: ["--visual-set", "refien=none"]),
    Case("visual_yaml_type", ds_yaml(lambda d: d.update(visual={"masks": {"exo_dilate_px": "4px"}})),
         ("dataset.yaml", "key visual.masks.exo_dilate_px", "expected an integer")),
    # recordings: damage found while reading
    Case("truncated_mcap", truncate, ("rec_000.mcap", "--salvage")),
    Case("not_an_mcap", write_text("recordings/rec_000.mcap", b"hello, not an mcap" * 10), ("rec_000.mcap",)),
    Case("nan_encoder", nan_encoder, ("rec_000.mcap", "topic /exo/joint_states", "frame ", "nan")),
    Case("time_backwards", backwards, ("rec_000.mcap", "topic /exo/joint_states", "time goes backwards")),
    Case("stop_without_start", stop_without_start, ("rec_000.mcap", "topic /episode", "stop")),
]


@pytest.fixture(scope="module")
def base_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("corpus") / "ds")


def leftovers(parent: Path, out: Path) -> list[str]:
    """What a failed run left at OUT or beside it (a stage cache may stay: it is not OUT)."""
    if not parent.is_dir():
        return []
    return sorted(p.name for p in parent.iterdir() if p.name.startswith((out.name, f".{out.name}")))


def check_refused(capsys: pytest.CaptureFixture[str], argv: list[str], ds: Path, out: Path,
                  expect: tuple[str, ...], existed: bool = False) -> str:
    """Run the CLI; assert exit 2, one line naming what ``expect`` lists, inputs unchanged, nothing at OUT."""
    before = tree_digest(ds)
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_INPUT_ERROR, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    for text in expect:
        assert text in err[0], (text, err[0])
    assert tree_digest(ds) == before, "the input folder changed"
    if not existed:
        assert not out.exists() and not out.is_symlink(), "something was left at OUT"
    assert leftovers(out.parent, out) == ([out.name] if existed else [])
    return err[0]


def test_corpus_is_big_enough() -> None:
    assert len(CASES) >= 30 and len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input(case: Case, base_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(base_dataset, ds)
    if case.mutate is not None:
        case.mutate(ds, tmp_path)
    out = case.out(ds, tmp_path)
    existed = out.exists()
    check_refused(capsys, ["adapt", str(ds), str(out), *BASE_ARGS, *case.extra(ds, tmp_path)], ds, out,
                  case.expect, existed)


# ── the environment: a full disk, a read-only folder, a run already writing OUT ──

def test_disk_full_while_writing(base_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    from stages.write import LeRobotWriter

    def full(self: LeRobotWriter, ep: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.root / "data"))

    monkeypatch.setattr(LeRobotWriter, "add_episode", full)
    out = tmp_path / "outs" / "out"
    line = check_refused(capsys, ["adapt", str(base_dataset), str(out), *BASE_ARGS], base_dataset, out,
                         ("No space left on device", "data"))
    assert "Traceback" not in line


def test_disk_full_without_errno_as_pyarrow_says_it(base_dataset: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from stages.write import LeRobotWriter

    def full(self: LeRobotWriter, ep: object) -> None:
        raise OSError("IOError: [Errno 28] error writing data/chunk-000/file-000.parquet: No space left on device")

    monkeypatch.setattr(LeRobotWriter, "add_episode", full)
    out = tmp_path / "outs" / "out"
    check_refused(capsys, ["adapt", str(base_dataset), str(out), *BASE_ARGS], base_dataset, out,
                  ("No space left on device", "file-000.parquet"))


def test_read_only_output_folder(base_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    # The tests may run as root, for whom chmod does not make a folder read-only: refuse the mkdir instead.
    real_mkdir = Path.mkdir
    ro = tmp_path / "readonly"

    def mkdir(self: Path, *args: object, **kwargs: object) -> None:
        if self == ro or self.is_relative_to(ro):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        real_mkdir(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "mkdir", mkdir)
    out = ro / "sub" / "out"
    check_refused(capsys, ["adapt", str(base_dataset), str(out), *BASE_ARGS], base_dataset, out,
                  ("readonly", "Read-only file system"))


def test_second_run_into_the_same_out_is_refused_at_once(base_dataset: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    import time

    from pipeline.run import OutputLock

    out = tmp_path / "outs" / "out"
    out.parent.mkdir()
    lock = OutputLock(out)
    lock.acquire()  # as a running conversion holds it
    try:
        t0 = time.perf_counter()
        before = tree_digest(base_dataset)
        assert main(["adapt", str(base_dataset), str(out), *BASE_ARGS]) == EXIT_INPUT_ERROR
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {os.getpid()}" in err[0] and "another run" in err[0], err
        assert str(out) in err[0]
        assert time.perf_counter() - t0 < 20  # refused before any conversion work
        assert tree_digest(base_dataset) == before and not out.exists()
        assert not list(out.parent.glob(".out.partial-*"))
    finally:
        lock.release()
    assert not (out.parent / ".out.lock").exists()


def test_extension_keys_are_kept_and_sections_of_other_tools_type_checked(tmp_path: Path) -> None:
    from schemas.config import load_dataset_config
    from schemas.errors import InputError

    ds = make_dataset(tmp_path / "ds")
    edit_yaml(ds / "dataset.yaml", lambda d: d.update({"x-rig": {"room": 3}, "calibration_session": {}}))
    cfg = load_dataset_config(ds / "dataset.yaml")
    assert cfg.extra == {"x-rig": {"room": 3}, "calibration_session": {}}
    edit_yaml(ds / "dataset.yaml", lambda d: d.update(calibration_board=[1, 2]))
    with pytest.raises(InputError, match="key calibration_board: expected a mapping"):
        load_dataset_config(ds / "dataset.yaml")
