"""The output features of a converted dataset (the contract's table), as LeRobot feature dicts."""

from __future__ import annotations

from typing import Any

KEY_RGB = "observation.images.global"
KEY_DEPTH = "observation.images.global_depth"
KEY_STATE = "observation.state"
KEY_JOINTS = "observation.joints"
KEY_ACTION = "action"

STATE_FIELDS = ("tcp_x_m", "tcp_y_m", "tcp_z_m", "rot6d_0", "rot6d_1", "rot6d_2", "rot6d_3", "rot6d_4",
                "rot6d_5", "gripper_width_m")
JOINT_FIELDS = tuple(f"joint{i}_rad" for i in range(1, 8)) + ("gripper_width_m",)


def state_names(arms: list[str]) -> list[str]:
    """Names of the ``observation.state`` / ``action`` entries, per arm (left first)."""
    return [f"{arm}_{f}" for arm in arms for f in STATE_FIELDS]


def joint_names(arms: list[str]) -> list[str]:
    """Names of the ``observation.joints`` entries, per arm (left first)."""
    return [f"{arm}_{f}" for arm in arms for f in JOINT_FIELDS]


def output_features(arms: list[str], height: int, width: int) -> dict[str, dict[str, Any]]:
    """The LeRobot ``features`` dict of a converted dataset; every feature carries ``names``."""
    return {
        KEY_RGB: {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        KEY_DEPTH: {
            "dtype": "video",
            "shape": (height, width, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True, "unit": "mm"},
        },
        KEY_STATE: {"dtype": "float32", "shape": (10 * len(arms),), "names": state_names(arms)},
        KEY_JOINTS: {"dtype": "float32", "shape": (8 * len(arms),), "names": joint_names(arms)},
        KEY_ACTION: {"dtype": "float32", "shape": (10 * len(arms),), "names": state_names(arms)},
    }
