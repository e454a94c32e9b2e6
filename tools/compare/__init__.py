"""Compare two LeRobot datasets: schema, episodes, kinematics, images, depth and a domain-gap score.

``python -m tools.compare A B --out OUT`` (or ``make compare A=... B=... OUT=...``) takes two LeRobot
datasets (local roots or hub repo ids) and writes ``OUT/report.html`` (figures under
``OUT/figures/``) and ``OUT/compare.json``. The question it answers: do the pseudo-robot
demonstrations of a converted dataset look like real (teleoperated) robot demonstrations?

From Python::

    from tools.compare import compare_datasets
    result = compare_datasets("outputs/sample", "data/teleop", "outputs/compare", max_frames=300)
    result["c2st_image_acc"]  # ~0.5: a classifier cannot tell A's frames from B's
"""

from __future__ import annotations

from tools.compare.core import compare_datasets

__all__ = ["compare_datasets"]
