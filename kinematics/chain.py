"""Forward kinematics of a URDF arm, batched, float64, mimic joints honoured: numpy, and torch for gradients.

The product path (ingest, encoder_to_pose, the visual stage's renders) needs poses, not gradients:
:meth:`TreeKinematics.link_poses` and :meth:`ArmKinematics.tcp_pose` are plain numpy, so a worker running
the classical chain never imports torch (~490 MB of RSS on its own). Calibration differentiates through
FK: the ``*_torch`` methods run the same tree on pytorch-kinematics, imported on their first call.

Mimic joints: a joint's value is an affine function of the independent inputs, ``dof = M @ inputs + c``,
resolved from the URDF (mimic chains of any depth). pytorch-kinematics (0.10) reads ``<mimic>`` but
ignores it (every mimic joint becomes an independent degree of freedom), so the torch path applies the
same map before its FK, which keeps everything differentiable. Its URDF loader also rounds joint origins
through float32; its frames are therefore built from the float64 parse (``kinematics.urdf``) with its own
Frame/Joint/Link classes. Both paths compose ``T_base_link = T_base_parent @ (T_origin @ T_motion)`` in
that grouping, with the same axis-angle formula, so they agree to float64 rounding.

Frames: ``T_base_x`` maps points in frame x into the URDF root link frame ("base").
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from kinematics.descriptions import resolve_urdf
from kinematics.urdf import UrdfJoint, UrdfModel, load_urdf
from schemas.errors import InputError

if TYPE_CHECKING:
    import pytorch_kinematics as pk
    import torch

ARM_JOINT_TYPES = ("revolute", "continuous")
GRIPPER_JOINT_NAME = "gripper_width_joint"  # the builtin descriptions' gripper joint (preferred when present)
_FIXED, _REVOLUTE, _PRISMATIC = 0, 1, 2
_MOTION = {"revolute": _REVOLUTE, "continuous": _REVOLUTE, "prismatic": _PRISMATIC}


# ── the tree as arrays (numpy FK) ───────────────────────────────────

@dataclass(frozen=True)
class _Tree:
    """Links in breadth-first order, children in file order (pytorch-kinematics' frame order too, so
    ``link_names`` did not change with the numpy FK), each after its parent, with what moves it."""

    links: tuple[str, ...]
    parent: np.ndarray  # (n_links,) index of the parent link, -1 for the root
    T_origin: np.ndarray  # (n_links, 4, 4) joint origin: the link in its parent's frame at joint value 0
    motion: np.ndarray  # (n_links,) _FIXED, _REVOLUTE or _PRISMATIC
    axis: np.ndarray  # (n_links, 3) unit joint axis in the link frame (unused for fixed)
    joint: tuple[str | None, ...]  # the joint reaching each link (None for the root)

    @property
    def dof_names(self) -> tuple[str, ...]:
        """The movable joints, in link order: the columns :func:`_fk` reads."""
        return tuple(j for j, m in zip(self.joint, self.motion, strict=True) if m != _FIXED and j is not None)


def _tree(model: UrdfModel, tip: str | None = None) -> _Tree:
    """The whole tree of ``model``, or only the path from its root to ``tip``."""
    entries: list[tuple[str, int, UrdfJoint | None]] = []
    if tip is None:
        queue: deque[tuple[str, int, UrdfJoint | None]] = deque([(model.root_link, -1, None)])
        while queue:
            link, parent, joint = queue.popleft()
            entries.append((link, parent, joint))
            queue.extend((child.child, len(entries) - 1, child) for child in model.child_joints(link))
    else:
        by_child = {j.child: j for j in model.joints.values()}
        path: list[UrdfJoint] = []
        link = tip
        while link in by_child:
            path.append(by_child[link])
            link = by_child[link].parent
        entries.append((model.root_link, -1, None))
        for k, joint in enumerate(reversed(path)):
            entries.append((joint.child, k, joint))
    n = len(entries)
    T_origin = np.tile(np.eye(4), (n, 1, 1))
    axis = np.zeros((n, 3))
    motion = np.zeros(n, dtype=np.int8)
    for i, (_, _, joint) in enumerate(entries):
        if joint is not None:
            T_origin[i] = joint.T_parent_child0
            axis[i] = joint.axis
            motion[i] = _MOTION.get(joint.type, _FIXED)
    return _Tree(links=tuple(e[0] for e in entries), parent=np.array([e[1] for e in entries]),
                 T_origin=T_origin, motion=motion, axis=axis,
                 joint=tuple(e[2].name if e[2] is not None else None for e in entries))


def _revolute(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(3,) unit axis, (B,) angles -> (B, 4, 4) rotations; pytorch-kinematics' formula term for term."""
    c, s = np.cos(theta), np.sin(theta)
    one_minus_c = 1.0 - c
    kx, ky, kz = (float(v) for v in axis)
    T = np.zeros((theta.shape[0], 4, 4))
    T[:, 0, 0] = c + kx * kx * one_minus_c
    T[:, 0, 1] = kx * ky * one_minus_c - kz * s
    T[:, 0, 2] = kx * kz * one_minus_c + ky * s
    T[:, 1, 0] = ky * kx * one_minus_c + kz * s
    T[:, 1, 1] = c + ky * ky * one_minus_c
    T[:, 1, 2] = ky * kz * one_minus_c - kx * s
    T[:, 2, 0] = kz * kx * one_minus_c - ky * s
    T[:, 2, 1] = kz * ky * one_minus_c + kx * s
    T[:, 2, 2] = c + kz * kz * one_minus_c
    T[:, 3, 3] = 1.0
    return T


def _prismatic(axis: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(3,) unit axis, (B,) displacements -> (B, 4, 4) translations along the axis."""
    T = np.tile(np.eye(4), (d.shape[0], 1, 1))
    T[:, :3, 3] = d[:, None] * axis
    return T


def _fk(tree: _Tree, dof: np.ndarray) -> np.ndarray:
    """(B, n_dof) values of ``tree.dof_names`` -> (n_links, B, 4, 4) T_base_link."""
    batch = dof.shape[0]
    out = np.empty((len(tree.links), batch, 4, 4))
    k = 0
    for i in range(len(tree.links)):
        if tree.motion[i] == _FIXED:
            local: np.ndarray = np.broadcast_to(tree.T_origin[i], (batch, 4, 4))
        else:
            move = _revolute if tree.motion[i] == _REVOLUTE else _prismatic
            local = tree.T_origin[i] @ move(tree.axis[i], dof[:, k])
            k += 1
        parent = tree.parent[i]
        out[i] = local if parent < 0 else out[parent] @ local
    return out


# ── mimic joints: the affine map from inputs to DOFs ────────────────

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


# ── pytorch-kinematics (differentiable; imported on first use) ──────

def _pk_frame(model: UrdfModel, link: str, joint: UrdfJoint | None) -> pk.frame.Frame:
    """The pytorch-kinematics frame of ``link`` (reached through ``joint``) and, recursively, its subtree."""
    import pytorch_kinematics as pk
    import torch

    dtype = torch.float64
    if joint is None:
        pk_joint = pk.frame.Joint(dtype=dtype)
    else:
        offset = pk.Transform3d(matrix=torch.tensor(joint.T_parent_child0, dtype=dtype).unsqueeze(0), dtype=dtype)
        jtype = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}.get(joint.type, "fixed")
        limits = (joint.lower, joint.upper) if joint.lower is not None and joint.upper is not None else None
        pk_joint = pk.frame.Joint(joint.name, offset=offset, joint_type=jtype, axis=tuple(joint.axis.tolist()),
                                  dtype=dtype, limits=limits)
    frame = pk.frame.Frame(link, link=pk.frame.Link(link), joint=pk_joint)
    # Frame.__init__ only creates the list when no children are passed; assign explicitly.
    frame.children = [_pk_frame(model, j.child, j) for j in model.child_joints(link)]
    return frame


def build_chain(model: UrdfModel) -> pk.Chain:
    """Full-tree pytorch-kinematics chain (float64) of a parsed URDF; one frame per link, named after it.

    Imports torch: for calibration and tests, never the product's pose path.
    """
    import pytorch_kinematics as pk
    import torch

    return pk.Chain(_pk_frame(model, model.root_link, None), dtype=torch.float64)


@dataclass(frozen=True)
class _TorchFK:
    """A pytorch-kinematics chain with the affine DOF map of its own DOF order, as float64 tensors."""

    chain: Any  # pk.Chain or pk.SerialChain
    M: torch.Tensor
    c: torch.Tensor


def _torch_fk(model: UrdfModel, chain: Any, inputs: Sequence[str]) -> _TorchFK:
    import torch

    M, c, _ = dof_map(model, chain.get_joint_parameter_names(), inputs)
    return _TorchFK(chain, torch.tensor(M, dtype=torch.float64), torch.tensor(c, dtype=torch.float64))


# ── the classes the stages and calibration use ──────────────────────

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
        self._tree = _tree(self.model)
        self.link_names: tuple[str, ...] = self._tree.links
        self._M, self._c, _ = dof_map(self.model, self._tree.dof_names, self.inputs)
        self._torch: _TorchFK | None = None  # built on the first *_torch call

    def _flat_inputs(self, values: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        values = np.asarray(values, dtype=np.float64)
        if values.shape[-1:] != (len(self.inputs),):
            raise ValueError(f"expected (..., {len(self.inputs)}) joint values, got shape {values.shape}")
        return values.reshape(-1, len(self.inputs)), values.shape[:-1]

    def link_poses(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """(..., n_inputs) joint values -> {link: (..., 4, 4) T_base_link} as float64 arrays."""
        flat, batch = self._flat_inputs(values)
        T = _fk(self._tree, flat @ self._M.T + self._c)
        return {name: T[i].reshape(*batch, 4, 4) for i, name in enumerate(self.link_names)}

    def _torch_chain(self) -> _TorchFK:
        if self._torch is None:
            self._torch = _torch_fk(self.model, build_chain(self.model), self.inputs)
        return self._torch

    def dof_values_torch(self, values: torch.Tensor) -> torch.Tensor:
        """(B, n_inputs) -> (B, n_dof) in the torch chain's DOF order (mimic joints resolved)."""
        fk = self._torch_chain()
        return values @ fk.M.T + fk.c

    def link_poses_torch(self, values: torch.Tensor) -> dict[str, torch.Tensor]:
        """(..., n_inputs) joint values -> {link: (..., 4, 4) T_base_link}; differentiable."""
        import torch

        fk = self._torch_chain()
        values = torch.as_tensor(values, dtype=torch.float64)
        batch = values.shape[:-1]
        flat = values.reshape(-1, len(self.inputs))
        if flat.shape[0] == 0:
            return {name: torch.zeros(*batch, 4, 4, dtype=torch.float64) for name in self.link_names}
        T = fk.chain.forward_kinematics_tensor(self.dof_values_torch(flat))  # (n_frames, B, 4, 4)
        return {fk.chain.idx_to_frame[i]: T[i].reshape(*batch, 4, 4) for i in range(T.shape[0])}


class LinkPosesByFrame:
    """Every link's ``T_base_link`` for one frame at a time, computed when asked.

    What a renderer needs per frame, without holding (N, 4, 4) per link for a whole episode (14 links,
    two arms, robot and exoskeleton: ~52 MB for 10 minutes at 12 fps). :meth:`at` runs the same numpy FK
    as :meth:`ArmKinematics.link_poses` on that frame alone; the last frame asked is kept.
    """

    def __init__(self, kinematics: ArmKinematics, q_rad: np.ndarray, gripper_width_m: np.ndarray) -> None:
        self.kinematics = kinematics
        self.q_rad = np.asarray(q_rad, dtype=np.float64)
        self.gripper_width_m = np.asarray(gripper_width_m, dtype=np.float64)
        if self.q_rad.ndim != 2 or self.gripper_width_m.shape != self.q_rad.shape[:1]:
            raise ValueError(f"joints {self.q_rad.shape} / gripper {self.gripper_width_m.shape} do not match")
        self._last: tuple[int, dict[str, np.ndarray]] | None = None

    def __len__(self) -> int:
        return int(self.q_rad.shape[0])

    def at(self, frame: int) -> dict[str, np.ndarray]:
        """{link: (4, 4) T_base_link} at ``frame``."""
        if self._last is not None and self._last[0] == frame:
            return self._last[1]
        poses = self.kinematics.link_poses(self.q_rad[frame:frame + 1], self.gripper_width_m[frame:frame + 1])
        out = {link: T[0] for link, T in poses.items()}
        self._last = (frame, out)
        return out


class ArmKinematics:
    """One arm of a URDF: TCP pose from its joints, and every link's pose (gripper fingers included).

    ``joint_names`` are the arm's revolute joints in encoder order; ``tcp_offset_m`` is a translation
    in the ``tcp_link`` frame. ``gripper_joint`` drives the gripper (its value is the opening in m);
    by default ``gripper_width_joint`` if the URDF has it, else the only movable non-mimic joint that
    is not an arm joint, else none. The tree is read once; calls are batched and float64.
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

        # The path root -> tcp_link alone: cheaper than the full tree for the TCP.
        self._serial = _tree(model, tip=tcp_link)
        M, c, free = dof_map(model, self._serial.dof_names, self.joint_names)
        if free:
            dof, deps = next(iter(free.items()))
            raise InputError(f"tcp_link {tcp_link!r} moves with joint {sorted(deps)[0]!r} (via {dof!r}), "
                             "which is not one of the arm's joints", file=self.urdf_path)
        unused = [name for k, name in enumerate(self.joint_names) if not np.any(M[:, k])]
        if unused:
            raise InputError(f"arm joint {unused[0]!r} is not between the root link {self.root_link!r} and "
                             f"tcp_link {tcp_link!r}", file=self.urdf_path)
        self._serial_M, self._serial_c = M, c
        self._T_tcplink_tcp = np.eye(4)
        self._T_tcplink_tcp[:3, 3] = self.tcp_offset_m
        self._serial_torch: _TorchFK | None = None  # built on the first tcp_pose_torch call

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

    def _check_q(self, q: np.ndarray | torch.Tensor) -> None:
        if q.shape[-1] != len(self.joint_names):
            raise ValueError(f"expected (..., {len(self.joint_names)}) joint angles, got shape {tuple(q.shape)}")

    def tcp_pose(self, q_rad: np.ndarray) -> np.ndarray:
        """(..., 7) joint angles (rad) -> (..., 4, 4) T_base_tcp (float64)."""
        q = np.asarray(q_rad, dtype=np.float64)
        self._check_q(q)
        flat = q.reshape(-1, q.shape[-1])
        T_base_tcplink = _fk(self._serial, flat @ self._serial_M.T + self._serial_c)[-1]
        return (T_base_tcplink @ self._T_tcplink_tcp).reshape(*q.shape[:-1], 4, 4)

    def _inputs(self, q_rad: np.ndarray, gripper_width_m: np.ndarray | None) -> np.ndarray:
        q = np.asarray(q_rad, dtype=np.float64)
        self._check_q(q)
        if self.gripper_joint is None:
            return q
        width = (np.zeros(q.shape[:-1]) if gripper_width_m is None  # closed
                 else np.broadcast_to(np.asarray(gripper_width_m, dtype=np.float64), q.shape[:-1]))
        return np.concatenate([q, width[..., None]], axis=-1)

    def link_poses(self, q_rad: np.ndarray, gripper_width_m: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """(N, 7) joints (rad), (N,) gripper opening (m; None = closed) -> {link: (N, 4, 4) T_base_link}."""
        return self.tree.link_poses(self._inputs(q_rad, gripper_width_m))

    # differentiable twins (calibration): pytorch-kinematics, imported on the first call

    def tcp_pose_torch(self, q: torch.Tensor) -> torch.Tensor:
        """(..., 7) joint angles (rad) -> (..., 4, 4) T_base_tcp; differentiable w.r.t. q."""
        import pytorch_kinematics as pk
        import torch

        q = torch.as_tensor(q, dtype=torch.float64)
        self._check_q(q)
        batch = q.shape[:-1]
        flat = q.reshape(-1, q.shape[-1])
        if flat.shape[0] == 0:
            return torch.zeros(*batch, 4, 4, dtype=torch.float64)
        if self._serial_torch is None:
            serial = pk.SerialChain(self.tree._torch_chain().chain, self.tcp_link, dtype=torch.float64)
            self._serial_torch = _torch_fk(self.model, serial, self.joint_names)
        fk = self._serial_torch
        T_base_tcplink = fk.chain.forward_kinematics_tensor(flat @ fk.M.T + fk.c)[fk.chain.frame_to_idx[self.tcp_link]]
        T_tcplink_tcp = torch.as_tensor(self._T_tcplink_tcp, dtype=torch.float64)
        return (T_base_tcplink @ T_tcplink_tcp).reshape(*batch, 4, 4)

    def _inputs_torch(self, q: torch.Tensor, gripper_width_m: torch.Tensor | None) -> torch.Tensor:
        import torch

        q = torch.as_tensor(q, dtype=torch.float64)
        self._check_q(q)
        if self.gripper_joint is None:
            return q
        if gripper_width_m is None:
            width = torch.zeros(q.shape[:-1], dtype=torch.float64)  # closed
        else:
            width = torch.as_tensor(gripper_width_m, dtype=torch.float64).expand(q.shape[:-1])
        return torch.cat([q, width.unsqueeze(-1)], dim=-1)

    def link_poses_torch(self, q: torch.Tensor, gripper_width_m: torch.Tensor | None = None
                         ) -> dict[str, torch.Tensor]:
        """(..., 7) joints, (...,) gripper opening (m; None = closed) -> {link: (..., 4, 4) T_base_link}."""
        return self.tree.link_poses_torch(self._inputs_torch(q, gripper_width_m))


def arm_joint_lower_rad(urdf_spec: str | Path, arm_joints: Mapping[str, Sequence[str]]) -> dict[str, np.ndarray]:
    """Each arm's lower joint limits (7,) from a URDF (``builtin:<name>`` or a path), for ``arm_joints``
    (arm -> its joint names in encoder order): the ``joint_lower_rad`` that ``stages.ingest.ingest_episode``
    takes (the start of each joint's wrap-around range)."""
    urdf = resolve_urdf(urdf_spec)
    return {arm: ArmKinematics(urdf, list(joints)).joint_lower_rad for arm, joints in arm_joints.items()}
