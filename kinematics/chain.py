"""Forward kinematics of a URDF arm (pytorch-kinematics), batched, float64, mimic joints honoured.

pytorch-kinematics (0.10) reads ``<mimic>`` but ignores it: every mimic joint becomes an independent
degree of freedom. So the chain's DOF vector is computed here from the independent inputs by an
affine map ``dof = M @ inputs + c`` resolved from the URDF (mimic chains of any depth), which keeps
everything differentiable. Its URDF loader also rounds joint origins through float32; the frames
are therefore built here from a float64 parse (``kinematics.urdf``) with pytorch-kinematics' own
Frame/Joint/Link classes.

Frames: ``T_base_x`` maps points in frame x into the URDF root link frame ("base").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

from kinematics.descriptions import resolve_urdf
from kinematics.urdf import UrdfJoint, UrdfModel, load_urdf
from schemas.errors import InputError

DTYPE = torch.float64
ARM_JOINT_TYPES = ("revolute", "continuous")
GRIPPER_JOINT_NAME = "gripper_width_joint"  # the builtin descriptions' gripper joint (preferred when present)


def _pk_frame(model: UrdfModel, link: str, joint: UrdfJoint | None) -> pk.frame.Frame:
    """The pytorch-kinematics frame of ``link`` (reached through ``joint``) and, recursively, its subtree."""
    if joint is None:
        pk_joint = pk.frame.Joint(dtype=DTYPE)
    else:
        offset = pk.Transform3d(matrix=torch.tensor(joint.T_parent_child0, dtype=DTYPE).unsqueeze(0), dtype=DTYPE)
        jtype = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}.get(joint.type, "fixed")
        limits = (joint.lower, joint.upper) if joint.lower is not None and joint.upper is not None else None
        pk_joint = pk.frame.Joint(joint.name, offset=offset, joint_type=jtype, axis=tuple(joint.axis.tolist()),
                                  dtype=DTYPE, limits=limits)
    frame = pk.frame.Frame(link, link=pk.frame.Link(link), joint=pk_joint)
    # Frame.__init__ only creates the list when no children are passed; assign explicitly.
    frame.children = [_pk_frame(model, j.child, j) for j in model.child_joints(link)]
    return frame


def build_chain(model: UrdfModel) -> pk.Chain:
    """Full-tree pytorch-kinematics chain (float64) of a parsed URDF; one frame per link, named after it."""
    return pk.Chain(_pk_frame(model, model.root_link, None), dtype=DTYPE)


def _affine_of(model: UrdfModel, name: str, inputs: Sequence[str], trail: tuple[str, ...] = ()
               ) -> tuple[np.ndarray, float, set[str]]:
    """Joint ``name``'s value as ``row @ inputs + const``; also the non-input joints it depends on."""
    if name in trail:
        raise InputError(f"mimic joints form a cycle: {' -> '.join((*trail, name))}",
                         file=model.path, key=f"joint {name}")
    if name in inputs:
        row = np.zeros(len(inputs))
        row[list(inputs).index(name)] = 1.0
        return row, 0.0, set()
    joint = model.joints[name]
    if joint.mimic is not None:
        row, const, free = _affine_of(model, joint.mimic.joint, inputs, (*trail, name))
        return joint.mimic.multiplier * row, joint.mimic.multiplier * const + joint.mimic.offset, free
    return np.zeros(len(inputs)), 0.0, ({name} if joint.movable else set())


def dof_map(model: UrdfModel, dof_names: Sequence[str], inputs: Sequence[str]
            ) -> tuple[np.ndarray, np.ndarray, dict[str, set[str]]]:
    """Affine map from independent ``inputs`` to a chain's DOFs: ``dof = M @ inputs + c``.

    Returns ``M`` (n_dof, n_inputs), ``c`` (n_dof,) and, per DOF, the joints outside ``inputs`` it
    depends on (held at 0 by the map).
    """
    M = np.zeros((len(dof_names), len(inputs)))
    c = np.zeros(len(dof_names))
    free: dict[str, set[str]] = {}
    for i, name in enumerate(dof_names):
        M[i], c[i], deps = _affine_of(model, name, inputs)
        if deps:
            free[name] = deps
    return M, c, free


class TreeKinematics:
    """Poses of every link of a URDF from a few independent joint values (mimic joints follow them).

    Movable joints that are neither inputs nor mimics of inputs are held at 0.
    """

    def __init__(self, urdf_path: str | Path, inputs: Sequence[str], model: UrdfModel | None = None) -> None:
        self.urdf_path = Path(urdf_path)
        self.model = model if model is not None else load_urdf(urdf_path)
        self.inputs = tuple(inputs)
        for name in self.inputs:
            joint = self.model.joints.get(name)
            if joint is None:
                raise InputError(f"joint {name!r} not found in the URDF", file=self.urdf_path)
            if not joint.movable or joint.mimic is not None:
                raise InputError(f"joint {name!r} must be a movable, non-mimic joint (it is {joint.type}"
                                 f"{', mimic' if joint.mimic else ''})", file=self.urdf_path)
        self.chain = build_chain(self.model)
        n_frames = len(self.chain.idx_to_frame)
        self.link_names: tuple[str, ...] = tuple(self.chain.idx_to_frame[i] for i in range(n_frames))
        M, c, _ = dof_map(self.model, self.chain.get_joint_parameter_names(), self.inputs)
        self._M = torch.tensor(M, dtype=DTYPE)
        self._c = torch.tensor(c, dtype=DTYPE)

    def dof_values_torch(self, values: torch.Tensor) -> torch.Tensor:
        """(B, n_inputs) -> (B, n_dof) in the chain's DOF order (mimic joints resolved)."""
        return values @ self._M.T + self._c

    def link_poses_torch(self, values: torch.Tensor) -> dict[str, torch.Tensor]:
        """(..., n_inputs) joint values -> {link: (..., 4, 4) T_base_link}; differentiable."""
        values = torch.as_tensor(values, dtype=DTYPE)
        batch = values.shape[:-1]
        flat = values.reshape(-1, len(self.inputs))
        if flat.shape[0] == 0:
            return {name: torch.zeros(*batch, 4, 4, dtype=DTYPE) for name in self.link_names}
        T = self.chain.forward_kinematics_tensor(self.dof_values_torch(flat))  # (n_frames, B, 4, 4)
        return {name: T[i].reshape(*batch, 4, 4) for i, name in enumerate(self.link_names)}

    def link_poses(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """(..., n_inputs) joint values -> {link: (..., 4, 4) T_base_link} as float64 arrays."""
        with torch.no_grad():
            poses = self.link_poses_torch(torch.from_numpy(np.array(values, dtype=np.float64)))
        return {name: T.numpy() for name, T in poses.items()}


class ArmKinematics:
    """One arm of a URDF: TCP pose from its joints, and every link's pose (gripper fingers included).

    ``joint_names`` are the arm's revolute joints in encoder order; ``tcp_offset_m`` is a translation
    in the ``tcp_link`` frame. ``gripper_joint`` drives the gripper (its value is the opening in m);
    by default ``gripper_width_joint`` if the URDF has it, else the only movable non-mimic joint that
    is not an arm joint, else none. The chain is built once; calls are batched and float64.
    """

    def __init__(self, urdf_path: str | Path, joint_names: Sequence[str], tcp_link: str = "flange",
                 tcp_offset_m: Sequence[float] = (0.0, 0.0, 0.0), gripper_joint: str | None = None) -> None:
        self.urdf_path = Path(urdf_path)
        model = load_urdf(self.urdf_path)
        self.model = model
        self.joint_names = tuple(joint_names)
        self.tcp_link = tcp_link
        self.tcp_offset_m = np.asarray(tcp_offset_m, dtype=np.float64).reshape(3)
        self.root_link = model.root_link

        lower, upper = [], []
        for name in self.joint_names:
            joint = model.joints.get(name)
            if joint is None:
                raise InputError(f"arm joint {name!r} not found in the URDF (its joints: {', '.join(model.joints)})",
                                 file=self.urdf_path)
            if joint.type not in ARM_JOINT_TYPES or joint.mimic is not None:
                raise InputError(f"arm joint {name!r} must be a revolute joint, it is "
                                 f"{'a mimic ' if joint.mimic else ''}{joint.type}", file=self.urdf_path)
            # The contract wraps joints without limits into [-pi, pi).
            lo = joint.lower if joint.type == "revolute" and joint.lower is not None else -np.pi
            hi = joint.upper if joint.type == "revolute" and joint.upper is not None else lo + 2 * np.pi
            lower.append(lo)
            upper.append(hi)
        self.joint_lower_rad = np.asarray(lower, dtype=np.float64)
        self.joint_upper_rad = np.asarray(upper, dtype=np.float64)
        if tcp_link not in model.links:
            raise InputError(f"tcp_link {tcp_link!r} is not a link of the URDF", file=self.urdf_path)

        self.gripper_joint = self._pick_gripper_joint(gripper_joint)
        inputs = self.joint_names + ((self.gripper_joint,) if self.gripper_joint else ())
        self.tree = TreeKinematics(self.urdf_path, inputs, model=model)

        # Serial chain root -> tcp_link: cheaper than the full tree for the TCP alone.
        self._serial = pk.SerialChain(self.tree.chain, tcp_link, dtype=DTYPE)
        M, c, free = dof_map(model, self._serial.get_joint_parameter_names(), self.joint_names)
        if free:
            dof, deps = next(iter(free.items()))
            raise InputError(f"tcp_link {tcp_link!r} moves with joint {sorted(deps)[0]!r} (via {dof!r}), "
                             "which is not one of the arm's joints", file=self.urdf_path)
        unused = [name for k, name in enumerate(self.joint_names) if not np.any(M[:, k])]
        if unused:
            raise InputError(f"arm joint {unused[0]!r} is not between the root link {self.root_link!r} and "
                             f"tcp_link {tcp_link!r}", file=self.urdf_path)
        self._serial_M = torch.tensor(M, dtype=DTYPE)
        self._serial_c = torch.tensor(c, dtype=DTYPE)
        self._tcp_index = self._serial.frame_to_idx[tcp_link]
        T_tcplink_tcp = torch.eye(4, dtype=DTYPE)
        T_tcplink_tcp[:3, 3] = torch.tensor(self.tcp_offset_m, dtype=DTYPE)
        self._T_tcplink_tcp = T_tcplink_tcp

    def _pick_gripper_joint(self, requested: str | None) -> str | None:
        joints = self.model.joints
        if requested is not None:
            joint = joints.get(requested)
            if joint is None or not joint.movable or joint.mimic is not None:
                raise InputError(f"gripper joint {requested!r} is not a movable, non-mimic joint of the URDF",
                                 file=self.urdf_path)
            return requested
        if GRIPPER_JOINT_NAME in joints and joints[GRIPPER_JOINT_NAME].movable:
            return GRIPPER_JOINT_NAME
        candidates = [j.name for j in joints.values()
                      if j.movable and j.mimic is None and j.name not in self.joint_names]
        return candidates[0] if len(candidates) == 1 else None

    @property
    def link_names(self) -> tuple[str, ...]:
        """Every link of the URDF (the keys of :meth:`link_poses`)."""
        return self.tree.link_names

    def _check_q(self, q: torch.Tensor) -> None:
        if q.shape[-1] != len(self.joint_names):
            raise ValueError(f"expected (..., {len(self.joint_names)}) joint angles, got shape {tuple(q.shape)}")

    def tcp_pose_torch(self, q: torch.Tensor) -> torch.Tensor:
        """(..., 7) joint angles (rad) -> (..., 4, 4) T_base_tcp; differentiable w.r.t. q."""
        q = torch.as_tensor(q, dtype=DTYPE)
        self._check_q(q)
        batch = q.shape[:-1]
        flat = q.reshape(-1, q.shape[-1])
        if flat.shape[0] == 0:
            return torch.zeros(*batch, 4, 4, dtype=DTYPE)
        th = flat @ self._serial_M.T + self._serial_c
        T_base_tcplink = self._serial.forward_kinematics_tensor(th)[self._tcp_index]
        return (T_base_tcplink @ self._T_tcplink_tcp).reshape(*batch, 4, 4)

    def tcp_pose(self, q_rad: np.ndarray) -> np.ndarray:
        """(N, 7) joint angles (rad) -> (N, 4, 4) T_base_tcp (float64)."""
        with torch.no_grad():
            return self.tcp_pose_torch(torch.from_numpy(np.array(q_rad, dtype=np.float64))).numpy()

    def _inputs_torch(self, q: torch.Tensor, gripper_width_m: torch.Tensor | None) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=DTYPE)
        self._check_q(q)
        if self.gripper_joint is None:
            return q
        if gripper_width_m is None:
            width = torch.zeros(q.shape[:-1], dtype=DTYPE)  # closed
        else:
            width = torch.as_tensor(gripper_width_m, dtype=DTYPE).expand(q.shape[:-1])
        return torch.cat([q, width.unsqueeze(-1)], dim=-1)

    def link_poses_torch(self, q: torch.Tensor, gripper_width_m: torch.Tensor | None = None
                         ) -> dict[str, torch.Tensor]:
        """(..., 7) joints, (...,) gripper opening (m; None = closed) -> {link: (..., 4, 4) T_base_link}."""
        return self.tree.link_poses_torch(self._inputs_torch(q, gripper_width_m))

    def link_poses(self, q_rad: np.ndarray, gripper_width_m: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """(N, 7) joints (rad), (N,) gripper opening (m; None = closed) -> {link: (N, 4, 4) T_base_link}."""
        with torch.no_grad():
            width = None if gripper_width_m is None else torch.from_numpy(np.array(gripper_width_m, np.float64))
            poses = self.link_poses_torch(torch.from_numpy(np.array(q_rad, dtype=np.float64)), width)
        return {name: T.numpy() for name, T in poses.items()}


def arm_joint_lower_rad(urdf_spec: str | Path, arm_joints: Mapping[str, Sequence[str]]) -> dict[str, np.ndarray]:
    """Each arm's lower joint limits (7,) from a URDF (``builtin:<name>`` or a path), for ``arm_joints``
    (arm -> its joint names in encoder order): the ``joint_lower_rad`` that ``stages.ingest.ingest_episode``
    takes (the start of each joint's wrap-around range)."""
    urdf = resolve_urdf(urdf_spec)
    return {arm: ArmKinematics(urdf, list(joints)).joint_lower_rad for arm, joints in arm_joints.items()}
