"""Sensor clocks: a jittery ~12 Hz RGB-D camera and ~100 Hz encoders, as integer nanosecond stamps."""

from __future__ import annotations

import numpy as np

CAMERA_RATE_HZ = 12.0
CAMERA_JITTER_S = 0.002
"""Std of the camera's frame-to-frame stamp jitter (USB cameras are not perfectly periodic)."""
ENCODER_RATE_HZ = 100.0
ENCODER_JITTER_S = 0.0008
"""Std of the encoder sampling jitter (the exoskeleton's microcontroller polls its encoders in turn)."""

SESSION_START_NS = 1_734_000_000_000_000_000
"""A fixed wall-clock epoch (Dec 2024) so stamps look real and stay deterministic."""


def jittered_stamps_ns(start_ns: int, end_ns: int, rate_hz: float, jitter_s: float,
                       rng: np.random.Generator) -> np.ndarray:
    """Stamps (int64 ns) from ``start_ns`` up to ``end_ns`` at ``rate_hz`` with Gaussian jitter.

    Jitter is clipped to a third of the period so stamps stay strictly increasing; the first and
    last stamps are clamped into the interval (so the count is always ``floor(span * rate) + 1``).
    """
    period_ns = 1e9 / rate_hz
    n = int(np.floor((end_ns - start_ns) / period_ns)) + 1
    nominal = start_ns + np.arange(n, dtype=np.float64) * period_ns
    jitter = np.clip(rng.normal(0.0, jitter_s * 1e9, size=n), -period_ns / 3, period_ns / 3)
    return np.clip(np.rint(nominal + jitter).astype(np.int64), start_ns, end_ns)
