"""Batched numpy forward kinematics, geometric Jacobian and damped-least-squares IK for trajectory planning.

The planner needs hundreds of IK iterations over dozens of targets; the pipeline's torch chain
(``kinematics.chain.ArmKinematics``) costs ~0.15 ms per configuration on this machine, this
plain product of 4x4s a few microseconds. It reads the same URDF model (``kinematics.urdf``), and
a test checks it against ``ArmKinematics.tcp_pose``; ground truth is always computed with the latter.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinematics.urdf import UrdfJoint, load_urdf


def _rotation_about(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations about a fixed unit ``axis`` by ``angle_rad`` (B,) (Rodrigues)."""
    x, y, z = axis
    Kx = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angle_rad)[:, None, None], np.cos(angle_rad)[:, None, None]
    return np.eye(3)[None] + s * Kx[None] + (1.0 - c) * (Kx @ Kx)[None]


class FastArmFk:
    """FK of the serial chain root -> ``tcp_link`` (+ ``tcp_offset_m``) of a URDF, batched over configurations."""

    def __init__(self, urdf_path: str | Path, joint_names: list[str] | tuple[str, ...], tcp_link: str = "flange",
                 tcp_offset_m: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0)) -> None:
        model = load_urdf(urdf_path)
        by_child = {j.child: j for j in model.joints.values()}
        path: list[UrdfJoint] = []
        link = tcp_link
        while link != model.root_link:
            joint = by_child[link]
            path.append(joint)
            link = joint.parent
        self.path = path[::-1]
        self.joint_index = {name: i for i, name in enumerate(joint_names)}
        for j in self.path:
            if j.type != "fixed" and j.name not in self.joint_index:
                raise ValueError(f"joint {j.name} on the path to {tcp_link} is not an arm joint")
        self.T_link_tcp = np.eye(4)
        self.T_link_tcp[:3, 3] = tcp_offset_m
        lower, upper = [], []
        for name in joint_names:
            j = model.joints[name]
            lower.append(j.lower if j.lower is not None else -np.pi)
            upper.append(j.upper if j.upper is not None else np.pi)
        self.lower_rad = np.asarray(lower)
        self.upper_rad = np.asarray(upper)

    def fk(self, q_rad: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """T_base_tcp (B, 4, 4) for joints (B, 7); with ``jacobian`` also the geometric Jacobian (B, 6, 7).

        Jacobian rows: linear velocity of the TCP (3), then angular velocity (3), both in the base frame.
        """
        q = np.atleast_2d(np.asarray(q_rad, dtype=np.float64))
        b = q.shape[0]
        T = np.broadcast_to(np.eye(4), (b, 4, 4)).copy()
        axes, origins, cols = [], [], []
        for j in self.path:
            T = T @ j.T_parent_child0
            if j.type == "fixed":
                continue
            k = self.joint_index[j.name]
            axes.append(T[:, :3, :3] @ j.axis)
            origins.append(T[:, :3, 3].copy())
            cols.append(k)
            Rj = np.zeros((b, 4, 4))
            Rj[:, :3, :3] = _rotation_about(j.axis, q[:, k])
            Rj[:, 3, 3] = 1.0
            T = T @ Rj
        T = T @ self.T_link_tcp
        if not jacobian:
            return T, None
        J = np.zeros((b, 6, q.shape[1]))
        p_tcp = T[:, :3, 3]
        for a, o, k in zip(axes, origins, cols, strict=True):
            J[:, :3, k] = np.cross(a, p_tcp - o)
            J[:, 3:, k] = a
        return T, J


def pose_error(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """(B, 6) error twist: position difference, then rotation error 0.5 * sum_k R[:, k] x R_target[:, k]."""
    e = np.zeros((T.shape[0], 6))
    e[:, :3] = T_target[:, :3, 3] - T[:, :3, 3]
    e[:, 3:] = 0.5 * np.sum(np.cross(T[:, :3, :3], T_target[:, :3, :3], axis=1), axis=2)
    return e


def solve_ik(fk: FastArmFk, T_target: np.ndarray, q_seed: np.ndarray, q_rest: np.ndarray | None = None,
             margin_rad: float = 0.1, iterations: int = 120, damping: float = 0.02,
             rest_gain: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joints (B, 7) reaching base-frame poses ``T_target`` (B, 4, 4); also position (m) and rotation (rad) errors.

    Damped least squares with a null-space pull towards ``q_rest`` (keeps solutions in the
    seed's branch, so joint-space interpolation between them stays natural), joints clamped
    ``margin_rad`` inside the limits.
    """
    T_target = np.asarray(T_target, dtype=np.float64)
    b = T_target.shape[0]
    q = np.broadcast_to(np.asarray(q_seed, dtype=np.float64), (b, 7)).copy()
    rest = q.copy() if q_rest is None else np.broadcast_to(q_rest, (b, 7)).copy()
    lo, hi = fk.lower_rad + margin_rad, fk.upper_rad - margin_rad
    eye6 = np.eye(6)[None]
    for _ in range(iterations):
        T, J = fk.fk(q, jacobian=True)
        e = pose_error(T, T_target)
        # Clip big steps so the linearisation holds (targets can be far from the seed).
        norm = np.linalg.norm(e[:, :3], axis=1, keepdims=True)
        e[:, :3] *= np.minimum(1.0, 0.08 / np.maximum(norm, 1e-12))
        rnorm = np.linalg.norm(e[:, 3:], axis=1, keepdims=True)
        e[:, 3:] *= np.minimum(1.0, 0.3 / np.maximum(rnorm, 1e-12))
        JT = np.swapaxes(J, 1, 2)
        A = J @ JT + damping**2 * eye6
        dq = (JT @ np.linalg.solve(A, e[:, :, None]))[:, :, 0]
        J_pinv = JT @ np.linalg.inv(A)
        null = np.eye(7)[None] - J_pinv @ J
        dq += (null @ (rest_gain * (rest - q))[:, :, None])[:, :, 0]
        q = np.clip(q + dq, lo, hi)
    T, _ = fk.fk(q)
    e = pose_error(T, T_target)
    rot_err = np.linalg.norm(e[:, 3:], axis=1)
    return q, np.linalg.norm(e[:, :3], axis=1), np.arcsin(np.clip(rot_err, 0.0, 1.0))
