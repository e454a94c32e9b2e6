"""Initial camera-to-base calibration from an ArUco board on the exoskeleton base (paper Appendix A.2).

The camera and the base are static during the board capture, so every frame sees the same
``T_camera_marker``: we detect the board's corners in each frame, solve a planar PnP per frame
(IPPE, which is exact for a plane and has no local-minimum trouble), drop frames whose
reprojection error stands out, and refine one pose with Levenberg-Marquardt over the corners of
all kept frames together. Pooling corners rather than averaging per-frame poses weights each
frame by how much it saw and averages the sensor noise where it enters (the corners).

``T_camera_base = T_camera_marker @ inv(T_base_marker)`` then follows per arm.

Also here: a synthetic board view (``render_board_view``) used by the tests and by the sample's
calibration session, so both share the board geometry with the detector by construction.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from calibrate.config import BoardSpec
from schemas.errors import InputError

TEXTURE_PX_PER_M = 4000.0
"""Resolution of the synthetic board texture (0.25 mm a pixel: far finer than any camera pixel)."""


def make_board(spec: BoardSpec) -> cv2.aruco.Board:
    """The OpenCV board object for ``spec`` (GridBoard or CharucoBoard)."""
    dictionary = spec.dictionary_obj()
    if spec.type == "grid":
        return cv2.aruco.GridBoard(spec.grid, spec.marker_length_m, spec.separation_m, dictionary)
    return cv2.aruco.CharucoBoard(spec.grid, spec.square_length_m, spec.marker_length_m, dictionary)


def board_texture(spec: BoardSpec, px_per_m: float = TEXTURE_PX_PER_M,
                  margin_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A printable image of the board with a white margin, and the map from its pixels to the board frame.

    Returns ``(image (h, w) uint8, A (3, 3))`` where ``A @ [col, row, 1]`` is the board-frame point
    (x, y in metres, z = 0) at the centre of texture pixel (col, row) (OpenCV pixel centres are integers).
    """
    w_m, h_m = spec.size_m
    board_w, board_h = round(w_m * px_per_m), round(h_m * px_per_m)
    margin = round(margin_m * px_per_m)
    # The output size matches the board's aspect ratio exactly, so OpenCV scales it by exactly
    # px_per_m and the pixel -> metre map below is exact (no centring slack).
    if abs(board_w - w_m * px_per_m) > 1e-6 or abs(board_h - h_m * px_per_m) > 1e-6:
        raise ValueError(f"board size {w_m}x{h_m} m is not a whole number of texture pixels at {px_per_m} px/m")
    image = make_board(spec).generateImage((board_w + 2 * margin, board_h + 2 * margin), marginSize=margin,
                                           borderBits=1)
    s = 1.0 / px_per_m
    A = np.array([[s, 0.0, (0.5 - margin) * s], [0.0, s, (0.5 - margin) * s], [0.0, 0.0, 1.0]])
    return image, A


def render_board_view(spec: BoardSpec, K: np.ndarray, T_camera_marker: np.ndarray, size: tuple[int, int],
                      supersample: int = 4, texture: tuple[np.ndarray, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Image of the board seen by a pinhole camera (no distortion): ``(gray (H, W) uint8, coverage (H, W) float)``.

    A plane maps to the image by the homography ``K [r1 r2 t]``; we warp the texture with it at
    ``supersample`` times the resolution and average blocks down (area anti-aliasing), so the
    corners land where the pinhole model puts them to a small fraction of a pixel.
    ``coverage`` is the board's share of each pixel (for compositing onto a scene).
    """
    width, height = size
    if texture is None:
        texture = board_texture(spec)
    tex, A = texture
    if T_camera_marker[2, 3] <= 0:
        raise ValueError("board is behind the camera")
    s = supersample
    # Pixel centres: final pixel u covers supersampled pixels s*u .. s*u+s-1, centre s*u + (s-1)/2.
    S = np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    H_plane = K @ np.column_stack([T_camera_marker[:3, 0], T_camera_marker[:3, 1], T_camera_marker[:3, 3]])
    H = S @ H_plane @ A
    big = (width * s, height * s)
    warped = cv2.warpPerspective(tex, H, big, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = cv2.warpPerspective(np.full(tex.shape, 255, np.uint8), H, big, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    gray = cv2.resize(warped.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    coverage = cv2.resize(cover.astype(np.float32), size, interpolation=cv2.INTER_AREA) / 255.0
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8), coverage


def _detector_parameters() -> cv2.aruco.DetectorParameters:
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel corner refinement: without it corners are quantised to the contour polygon and
    # the pose is off by millimetres at a metre.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.005
    return params


class BoardDetector:
    """Finds the board's corners in images: board-frame 3D points and their image positions."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.board = make_board(spec)
        params = _detector_parameters()
        if spec.type == "grid":
            self._aruco = cv2.aruco.ArucoDetector(spec.dictionary_obj(), params)
        else:
            self._charuco = cv2.aruco.CharucoDetector(self.board, cv2.aruco.CharucoParameters(), params)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``(object_points (N, 3), image_points (N, 2))`` float64, or None when too little is seen."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if self.spec.type == "grid":
            corners, ids, _ = self._aruco.detectMarkers(gray)
            if ids is None or len(ids) == 0:
                return None
            obj, img = self.board.matchImagePoints(corners, ids)
        else:
            ch_corners, ch_ids, _, _ = self._charuco.detectBoard(gray)
            if ch_ids is None or len(ch_ids) < 4:
                return None
            obj, img = self.board.matchImagePoints(ch_corners, ch_ids)
        if obj is None or len(obj) < 4:
            return None
        return obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)


@dataclass(frozen=True)
class BoardPose:
    """Result of the board capture: one ``T_camera_marker`` and how well the frames agree on it."""

    T_camera_marker: np.ndarray  # (4, 4)
    rms_px: float  # reprojection RMS over the kept frames' corners
    frames_seen: int  # frames where the board was detected
    frames_used: int  # of those, frames kept after outlier rejection
    n_points: int  # corners in the final solve
    spread_mm: float  # std of per-frame translations (how noisy one frame alone would be)
    spread_deg: float  # std of per-frame rotation angles about the pooled one


def _to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).reshape(3)
    return T


def _reproj_rms(obj: np.ndarray, img: np.ndarray, K: np.ndarray, D: np.ndarray, rvec: np.ndarray,
                tvec: np.ndarray) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def _ecc_template(spec: BoardSpec, px_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Board texture for ECC at about the image's resolution, lightly blurred like a camera's optics."""
    if spec.type == "grid":
        margin = min(spec.separation_m, spec.marker_length_m / 8.0)
    else:
        margin = spec.square_length_m / 8.0
    margin = round(margin * px_per_m) / px_per_m  # a whole number of texture pixels
    tex, A = board_texture(spec, px_per_m=px_per_m, margin_m=margin)
    return cv2.GaussianBlur(tex.astype(np.float32), (0, 0), 0.7), A


def refine_corners_ecc(gray: np.ndarray, spec: BoardSpec, K: np.ndarray, T_init: np.ndarray,
                       obj: np.ndarray, min_correlation: float = 0.8) -> np.ndarray | None:
    """Re-locate the board's corners by aligning the whole board image with a homography (ECC).

    Detected marker corners are only good to ~0.5-0.8 px (the contour polygon of a 30 px marker),
    and OpenCV 4.13's ChArUco corners sit half a pixel off the pixel-centre convention. Every
    black/white edge of the board constrains a homography, so fitting one (Evangelidis & Psarakis'
    ECC, invariant to gain and offset) and mapping the board's corners through it gives ~0.1 px.
    ``gray`` must be undistorted. Returns image points for ``obj``, or None if ECC does not converge
    to a correlation of at least ``min_correlation`` (the caller keeps the detected corners).
    """
    h_plane = K @ np.column_stack([T_init[:3, 0], T_init[:3, 1], T_init[:3, 3]])
    # Template resolution: two template pixels per image pixel at the board's distance, at least
    # 1000 px/m: a coarser template renders the marker bits aliased and biases the fit.
    px_per_m = float(np.clip(2.0 * K[0, 0] / T_init[2, 3], 1000.0, 3000.0))
    px_per_m = round(px_per_m / 50.0) * 50.0
    try:
        tex, A = _ecc_template(spec, px_per_m)
    except ValueError:
        tex, A = _ecc_template(spec, 1000.0)
    W0 = h_plane @ A
    W0 = (W0 / W0[2, 2]).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    try:
        cc, W = cv2.findTransformECC(tex, gray.astype(np.float32), W0, cv2.MOTION_HOMOGRAPHY, crit, None, 1)
    except cv2.error:
        return None
    if not cc >= min_correlation:
        return None
    tex_pts = np.linalg.inv(A) @ np.column_stack([obj[:, :2], np.ones(len(obj))]).T
    img = W.astype(np.float64) @ tex_pts
    return (img[:2] / img[2]).T


def estimate_board_pose(images: Iterable[np.ndarray], spec: BoardSpec, K: np.ndarray,
                        D: np.ndarray | None = None, *, source: str | None = None,
                        use_ecc: bool = True) -> BoardPose:
    """Pool board corners over static frames into one ``T_camera_marker`` (IPPE per frame, then joint LM).

    Per frame: detect the board, solve IPPE, re-locate the corners with ECC (``refine_corners_ecc``).
    Frames whose reprojection error under the pooled pose exceeds ``max(0.5 px, 3 x median)``
    (motion blur, a hand in front of the board) are dropped and the pose is solved again.
    Images with lens distortion are undistorted first, so everything after works on a pinhole.
    Raises InputError (naming ``source``) when no frame shows the board.
    """
    D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64).reshape(-1)
    distorted = bool(np.any(D != 0))
    no_dist = np.zeros(5)
    detector = BoardDetector(spec)
    frames: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for image in images:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if distorted:
            gray = cv2.undistort(gray, K, D)
        found = detector.detect(gray)
        if found is None:
            continue
        obj, img = found
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, no_dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        if use_ecc:
            refined = refine_corners_ecc(gray, spec, K, _to_T(rvec, tvec), obj)
            if refined is not None:
                img = refined
                ok, rvec, tvec = cv2.solvePnP(obj, img, K, no_dist, rvec, tvec, useExtrinsicGuess=True,
                                              flags=cv2.SOLVEPNP_ITERATIVE)
        frames.append((obj, img, rvec, tvec))
    if not frames:
        raise InputError(f"the {spec.type} board ({spec.dictionary}) was not found in any frame", file=source)

    def pooled(sel: list[int], rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obj = np.concatenate([frames[i][0] for i in sel])
        img = np.concatenate([frames[i][1] for i in sel])
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
        return cv2.solvePnPRefineLM(obj, img, K, no_dist, rvec.copy(), tvec.copy(), criteria=crit)

    # Start from the frame with most corners: its pose is the most reliable seed.
    seed = max(range(len(frames)), key=lambda i: len(frames[i][0]))
    everything = list(range(len(frames)))
    rvec, tvec = pooled(everything, frames[seed][2], frames[seed][3])
    errs = np.array([_reproj_rms(f[0], f[1], K, no_dist, rvec, tvec) for f in frames])
    limit = max(0.5, 3.0 * float(np.median(errs)))
    kept = [i for i in everything if errs[i] <= limit] or everything
    if len(kept) < len(frames):
        rvec, tvec = pooled(kept, rvec, tvec)
    obj_all = np.concatenate([frames[i][0] for i in kept])
    img_all = np.concatenate([frames[i][1] for i in kept])
    T = _to_T(rvec, tvec)
    per_t = np.array([np.asarray(frames[i][3]).reshape(3) for i in kept])
    per_ang = []
    for i in kept:
        dR = cv2.Rodrigues(frames[i][2])[0] @ T[:3, :3].T
        per_ang.append(np.degrees(np.linalg.norm(cv2.Rodrigues(dR)[0])))
    return BoardPose(
        T_camera_marker=T,
        rms_px=_reproj_rms(obj_all, img_all, K, no_dist, rvec, tvec),
        frames_seen=len(frames),
        frames_used=len(kept),
        n_points=len(obj_all),
        spread_mm=float(np.linalg.norm(per_t.std(axis=0)) * 1000.0) if len(kept) > 1 else 0.0,
        spread_deg=float(np.sqrt(np.mean(np.square(per_ang)))) if len(kept) > 1 else 0.0,
    )


def camera_base_from_board(T_camera_marker: np.ndarray, T_base_marker: np.ndarray) -> np.ndarray:
    """``T_camera_base = T_camera_marker @ inv(T_base_marker)`` (paper eq. in A.2), inverse taken rigidly."""
    inv = np.eye(4)
    R, t = T_base_marker[:3, :3], T_base_marker[:3, 3]
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return T_camera_marker @ inv
