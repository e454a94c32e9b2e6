"""Initial calibration: ArUco board pose on synthetic images with a known pose, and the zero-pose capture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.board import (
    BoardDetector,
    board_texture,
    camera_base_from_board,
    estimate_board_pose,
    render_board_view,
)
from calibrate.config import BoardSpec, parse_board_spec, parse_session_spec
from calibrate.zeros import circular_mean, encoder_zeros_from_capture, wrap_pi
from schemas.errors import InputError

K = np.array([[460.0, 0.0, 321.3], [0.0, 461.0, 178.2], [0.0, 0.0, 1.0]])
SIZE = (640, 360)
GRID = BoardSpec(type="grid", dictionary="DICT_4X4_50", grid=(4, 3), marker_length_m=0.06, separation_m=0.015)
CHARUCO = BoardSpec(type="charuco", dictionary="DICT_5X5_100", grid=(5, 4), marker_length_m=0.045,
                    square_length_m=0.06)


def _pose(rx_deg: float, ry_deg: float, rz_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.radians([rx_deg, 0, 0]))[0] @ cv2.Rodrigues(np.radians([0, ry_deg, 0]))[0] \
        @ cv2.Rodrigues(np.radians([0, 0, rz_deg]))[0]
    T[:3, 3] = t
    return T


def _views(spec: BoardSpec, T: np.ndarray, n: int, seed: int = 0, K_: np.ndarray = K,
           D: np.ndarray | None = None) -> list[np.ndarray]:
    """Noisy grey images of the board at pose T over a mid-grey background (optionally distorted)."""
    rng = np.random.default_rng(seed)
    tex = board_texture(spec, px_per_m=2000.0)
    gray, cover = render_board_view(spec, K_, T, SIZE, texture=tex)
    clean = gray * cover + 110.0 * (1.0 - cover)
    if D is not None:
        # Distort: each output pixel samples the ideal image at its undistorted position.
        u, v = np.meshgrid(np.arange(SIZE[0], dtype=np.float32), np.arange(SIZE[1], dtype=np.float32))
        und = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K_, D, P=K_).reshape(
            SIZE[1], SIZE[0], 2)
        clean = cv2.remap(clean.astype(np.float32), und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    return [np.clip(clean + rng.normal(0.0, 2.5, clean.shape), 0, 255).astype(np.uint8) for _ in range(n)]


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    dT = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000.0), \
        float(np.degrees(np.linalg.norm(cv2.Rodrigues(dT[:3, :3])[0])))


@pytest.mark.parametrize("spec", [GRID, CHARUCO], ids=["grid", "charuco"])
@pytest.mark.parametrize("pose", [(-20, 10, 5, (-0.05, 0.03, 0.95)), (35, -25, -12, (0.10, -0.02, 1.25)),
                                  (-45, 5, 90, (0.0, 0.05, 0.8))])
def test_board_pose_on_synthetic_images(spec: BoardSpec, pose: tuple) -> None:
    T = _pose(pose[0], pose[1], pose[2], pose[3])
    result = estimate_board_pose(_views(spec, T, 2), spec, K)
    t_err, r_err = _errors(result.T_camera_marker, T)
    assert result.frames_used == 2
    assert t_err < 1.0, t_err  # mm at about a metre
    assert r_err < 0.15, r_err  # degrees
    assert result.rms_px < 0.5


def test_ecc_refinement_beats_detected_corners() -> None:
    """Refining the corners with ECC must be several times more accurate than OpenCV's corners alone."""
    T = _pose(30, -20, 8, (0.06, 0.0, 1.1))
    images = _views(GRID, T, 3, seed=3)
    plain = _errors(estimate_board_pose(images, GRID, K, use_ecc=False).T_camera_marker, T)
    refined = _errors(estimate_board_pose(images, GRID, K).T_camera_marker, T)
    assert refined[0] < 0.5 * plain[0] or refined[0] < 0.3


def test_board_pose_with_lens_distortion() -> None:
    D = np.array([0.08, -0.12, 0.0005, -0.0004, 0.03])
    T = _pose(-25, 15, 0, (0.0, 0.02, 1.0))
    result = estimate_board_pose(_views(GRID, T, 3, D=D), GRID, K, D)
    t_err, r_err = _errors(result.T_camera_marker, T)
    assert t_err < 1.5 and r_err < 0.2, (t_err, r_err)


def test_texture_corners_are_where_the_map_says() -> None:
    """Detected corners on the flat texture sit where the texture's pixel -> board map puts them."""
    tex, A = board_texture(GRID, px_per_m=1000.0)
    obj, img = BoardDetector(GRID).detect(tex)
    pix = (np.linalg.inv(A) @ np.column_stack([obj[:, :2], np.ones(len(obj))]).T)[:2].T
    assert np.abs(img - pix).max() < 0.2


def test_no_board_is_an_input_error() -> None:
    with pytest.raises(InputError, match="not found in any frame"):
        estimate_board_pose([np.full((SIZE[1], SIZE[0]), 128, np.uint8)] * 2, GRID, K, source="board.mcap")


def test_camera_base_from_board() -> None:
    T_cb = _pose(-120, 3, 40, (0.1, 0.3, 1.2))
    T_bm = _pose(10, 80, -30, (0.2, -0.1, 0.05))
    T_cm = T_cb @ T_bm
    assert np.allclose(camera_base_from_board(T_cm, T_bm), T_cb, atol=1e-12)


def test_board_spec_parsing(tmp_path: Path) -> None:
    file = tmp_path / "dataset.yaml"
    good = {"type": "grid", "dictionary": "DICT_4X4_50", "grid": [4, 3], "marker_length_m": 0.06,
            "separation_m": 0.015, "T_base_marker": {"left": np.eye(4).tolist()}}
    spec = parse_board_spec(good, file=file)
    assert spec.size_m == pytest.approx((0.285, 0.21))
    for bad, key in [({"dictionary": "DICT_NOPE"}, "dictionary"), ({"grid": [4]}, "grid"),
                     ({"separation_m": 0}, "separation_m"), ({"T_base_marker": {"middle": np.eye(4).tolist()}},
                                                              "T_base_marker.middle"),
                     ({"T_base_marker": {"left": (2 * np.eye(4)).tolist()}}, "T_base_marker.left"),
                     ({"type": "chessboard"}, "type")]:
        with pytest.raises(InputError, match=key):
            parse_board_spec(good | bad, file=file)
    session = parse_session_spec({"play": "cal/play.mcap", "zero_pose_joints_rad": {"left": [0.1] * 7}}, file=file)
    assert session.play_mcap == (tmp_path / "cal" / "play.mcap").resolve()
    assert session.board_mcap.name == "board.mcap"
    assert np.allclose(session.jig_joints("left"), 0.1) and np.allclose(session.jig_joints("right"), 0.0)
    with pytest.raises(InputError, match="zero_pose_joints_rad.left"):
        parse_session_spec({"zero_pose_joints_rad": {"left": [0.1] * 6}}, file=file)


def test_circular_mean_across_the_wrap() -> None:
    readings = np.array([6.27, 6.28, 0.003, 0.01, 6.275])[:, None]
    mean, spread = circular_mean(readings)
    expected = np.angle(np.exp(1j * readings[:, 0]).mean())
    assert abs(wrap_pi(mean[0] - expected)) < 1e-12
    assert abs(wrap_pi(mean[0])) < 0.01  # an arithmetic mean would be ~3.8 rad
    assert spread[0] < 0.01


def test_encoder_zeros_from_capture() -> None:
    rng = np.random.default_rng(0)
    zero = rng.uniform(0, 2 * np.pi, 7)
    zero[2] = 0.002  # this joint's readings straddle the wrap
    sign = np.array([1, -1, 1, 1, -1, -1, 1], dtype=float)
    jig = np.radians([0, 0, 0, 2, 0, -1, 0])
    q = jig + rng.normal(0, 2e-4, (200, 7))
    enc = np.mod(zero + sign * q, 2 * np.pi)
    est = encoder_zeros_from_capture(enc, sign, jig)
    assert np.abs(wrap_pi(est.encoder_zero_rad - zero)).max() < 1e-4
    # the mapping then gives the jig pose back
    assert np.abs(wrap_pi(sign * (enc - est.encoder_zero_rad)) - q).max() < 1e-3
    moving = enc.copy()
    moving[:, 4] += np.linspace(0, 0.5, 200)
    with pytest.raises(InputError, match="joint5"):
        encoder_zeros_from_capture(moving, sign, jig, source="zero_pose.mcap")
