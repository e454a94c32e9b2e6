"""Seeded random generators of the sample generators: one stream per purpose and key.

Every random draw of a sample is made from ``np.random.default_rng([seed, purpose, *key])``: the
purpose (scene, calibration, episode, frame, ...) and the key (episode k, frame i) pick the
stream, so adding draws to one purpose never shifts another's, and one seed gives the same bytes.
"""

from __future__ import annotations

import numpy as np


def seeded_rng(seed: int, purpose: int, *key: int) -> np.random.Generator:
    """The generator of ``purpose`` (and ``key``, e.g. episode and frame index) for ``seed``."""
    return np.random.default_rng([seed, purpose, *key])
