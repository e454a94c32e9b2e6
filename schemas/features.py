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


# ── camera geometry in the camera features' ``info`` (meta/info.json) ─────────────────────────────
# LeRobot carries every key of a feature's ``info`` through lerobot-edit-dataset (split, merge,
# delete_episodes, remove_feature, reencode_videos all copy or merge the dict; only ``video.*``
# encoder keys are re-probed), while files of our own under meta/ are dropped. So the geometry a
# policy needs to rebuild point clouds lives here too; meta/airexo.json stays for provenance.
# The ``camera.`` prefix keeps our keys apart from LeRobot's ``video.*`` ones.
INFO_CAMERA_WIDTH = "camera.width"
INFO_CAMERA_HEIGHT = "camera.height"
INFO_CAMERA_K = "camera.K"
INFO_CAMERA_D = "camera.D"
INFO_CAMERA_FRAME = "camera.frame"
INFO_T_CAMERA_BASE = "camera.T_camera_base"
CAMERA_FEATURES = (KEY_RGB, KEY_DEPTH)


def camera_feature_info(airexo_meta: dict[str, Any]) -> dict[str, Any]:
    """The ``info`` entries describing the camera of both image features, from ``meta/airexo.json``'s document.

    ``camera.K`` (3x3), ``camera.D``, ``camera.width`` / ``camera.height`` (pixels the K refers to),
    ``camera.frame`` (OpenCV axes) and ``camera.T_camera_base`` ({arm: 4x4}, maps arm-base points
    into the camera frame). Colour and depth are aligned, so both features get the same entries.
    """
    cam = airexo_meta["camera"]
    arms = airexo_meta.get("arms") or {}
    return {
        INFO_CAMERA_WIDTH: int(cam["width"]),
        INFO_CAMERA_HEIGHT: int(cam["height"]),
        INFO_CAMERA_K: [[float(v) for v in row] for row in cam["K"]],
        INFO_CAMERA_D: [float(v) for v in cam.get("D", [])],
        INFO_CAMERA_FRAME: "opencv (x right, y down, z forward), metres",
        INFO_T_CAMERA_BASE: {arm: [[float(v) for v in row] for row in a["T_camera_base"]] for arm, a in arms.items()},
    }
