"""CameraIntrinsics.scaled: a resized image sees the same scene at the resized pixel centres."""

from __future__ import annotations

import numpy as np

from schemas.calibration import CameraIntrinsics


def _project(intr: CameraIntrinsics, p_camera: np.ndarray) -> np.ndarray:
    uvw = np.asarray(intr.K) @ p_camera
    return uvw[:2] / uvw[2]


def test_scaled_maps_pixel_centres_of_the_resized_image() -> None:
    K = np.array([[400.0, 0.0, 319.5], [0.0, 410.0, 179.5], [0.0, 0.0, 1.0]])
    full = CameraIntrinsics(width=640, height=360, K=K)
    half = full.scaled(0.5)
    assert (half.width, half.height) == (320, 180)
    # Pixel (0, 0) of the half image covers full pixels 0..1: its centre is the full image's (0.5, 0.5).
    p = np.array([0.13, -0.07, 1.4])
    u_full = _project(full, p)
    u_half = _project(half, p)
    np.testing.assert_allclose(u_half, 0.5 * (u_full + 0.5) - 0.5, atol=1e-12)
    # The image centre stays the image centre: (W - 1) / 2 at both sizes for a centred principal point.
    assert half.cx == (half.width - 1) / 2 and half.cy == (half.height - 1) / 2
    assert full.K[0, 2] == 319.5  # the original is left alone
    assert full.scaled(1.0) is full
