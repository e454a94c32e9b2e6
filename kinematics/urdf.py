"""A small URDF reader: the kinematic tree (float64 origins, axes, limits, mimic) and mesh references.

Only what the pipeline needs. Visual geometry is read by ``render.urdf_visuals``; here meshes are
only listed so that a URDF whose meshes are missing fails early with a clear message.
URDF rotations are fixed-axis roll-pitch-yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import InputError

MOVABLE_TYPES = ("revolute", "continuous", "prismatic")
SUPPORTED_TYPES = (*MOVABLE_TYPES, "fixed")


@dataclass(frozen=True)
class Mimic:
    """``value = multiplier * value(joint) + offset`` (URDF ``<mimic>``)."""

    joint: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class UrdfJoint:
    """One URDF joint. ``T_parent_child0`` is the joint origin: child link frame at zero joint value."""

    name: str
    type: str
    parent: str
    child: str
    T_parent_child0: np.ndarray  # (4, 4) float64
    axis: np.ndarray  # (3,) unit vector in the child frame
    lower: float | None = None  # None when the URDF gives no limit (continuous joints)
    upper: float | None = None
    mimic: Mimic | None = None

    @property
    def movable(self) -> bool:
        return self.type in MOVABLE_TYPES


@dataclass(frozen=True)
class MeshRef:
    """A ``<mesh filename=...>`` in a link's visual or collision element."""

    link: str
    element: str  # "visual" or "collision"
    filename: str


@dataclass(frozen=True)
class UrdfModel:
    """The kinematic tree of a URDF. ``joints`` keeps file order; ``links`` too."""

    name: str
    root_link: str
    links: tuple[str, ...]
    joints: dict[str, UrdfJoint]
    meshes: tuple[MeshRef, ...]
    path: Path | None = None

    def child_joints(self, link: str) -> list[UrdfJoint]:
        """Joints whose parent is ``link``, in file order."""
        return [j for j in self.joints.values() if j.parent == link]


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (rad, fixed axes x, y, z) to a rotation matrix ``Rz @ Ry @ Rx``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ Ry @ Rx


def _floats(text: str | None, n: int, default: tuple[float, ...], *, file: str, key: str) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=np.float64)
    try:
        values = np.asarray([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"expected {n} numbers, got {text!r}", file=file, key=key) from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise InputError(f"expected {n} finite numbers, got {text!r}", file=file, key=key)
    return values


def _origin(elem: ET.Element | None, *, file: str, key: str) -> np.ndarray:
    T = np.eye(4)
    if elem is None:
        return T
    T[:3, :3] = rpy_to_matrix(_floats(elem.get("rpy"), 3, (0.0, 0.0, 0.0), file=file, key=f"{key}.rpy"))
    T[:3, 3] = _floats(elem.get("xyz"), 3, (0.0, 0.0, 0.0), file=file, key=f"{key}.xyz")
    return T


def _optional_float(elem: ET.Element | None, attr: str, *, file: str, key: str) -> float | None:
    if elem is None or elem.get(attr) is None:
        return None
    try:
        return float(elem.get(attr))  # type: ignore[arg-type]
    except ValueError:
        raise InputError(f"not a number: {elem.get(attr)!r}", file=file, key=key) from None


def parse_urdf(text: str, *, file: str | Path | None = None) -> UrdfModel:
    """Parse URDF text into a :class:`UrdfModel`; malformed trees raise InputError naming ``file``."""
    fname = str(file) if file is not None else "<urdf string>"
    try:
        robot = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputError(f"not valid URDF/XML: {exc}", file=fname) from None
    if robot.tag != "robot":
        raise InputError(f"root element is <{robot.tag}>, expected <robot>", file=fname)

    links: list[str] = []
    meshes: list[MeshRef] = []
    for link in robot.findall("link"):
        name = link.get("name")
        if not name:
            raise InputError("a <link> has no name", file=fname)
        links.append(name)
        for element in ("visual", "collision"):
            for geom in link.findall(f"{element}/geometry/mesh"):
                filename = geom.get("filename")
                if filename:
                    meshes.append(MeshRef(link=name, element=element, filename=filename))

    joints: dict[str, UrdfJoint] = {}
    for elem in robot.findall("joint"):
        name = elem.get("name")
        if not name:
            raise InputError("a <joint> has no name", file=fname)
        key = f"joint {name}"
        jtype = elem.get("type", "")
        if jtype not in SUPPORTED_TYPES:
            raise InputError(f"joint type {jtype!r} not supported (use one of {SUPPORTED_TYPES})", file=fname, key=key)
        parent_elem, child_elem = elem.find("parent"), elem.find("child")
        if parent_elem is None or child_elem is None or not parent_elem.get("link") or not child_elem.get("link"):
            raise InputError("joint needs <parent link=...> and <child link=...>", file=fname, key=key)
        axis = _floats(elem.find("axis").get("xyz") if elem.find("axis") is not None else None, 3,
                       (1.0, 0.0, 0.0), file=fname, key=f"{key}.axis")  # URDF default axis is x
        norm = float(np.linalg.norm(axis))
        if jtype != "fixed" and norm < 1e-12:
            raise InputError("joint axis is zero", file=fname, key=f"{key}.axis")
        limit = elem.find("limit")
        lower = upper = None
        if jtype in ("revolute", "prismatic"):
            lower = _optional_float(limit, "lower", file=fname, key=f"{key}.limit.lower")
            upper = _optional_float(limit, "upper", file=fname, key=f"{key}.limit.upper")
            # URDF defaults missing lower/upper to 0 when a <limit> is present.
            if limit is not None:
                lower = 0.0 if lower is None else lower
                upper = 0.0 if upper is None else upper
        mimic = None
        mimic_elem = elem.find("mimic")
        if mimic_elem is not None:
            if not mimic_elem.get("joint"):
                raise InputError("<mimic> without joint attribute", file=fname, key=key)
            mult = _optional_float(mimic_elem, "multiplier", file=fname, key=f"{key}.mimic.multiplier")
            off = _optional_float(mimic_elem, "offset", file=fname, key=f"{key}.mimic.offset")
            mimic = Mimic(joint=mimic_elem.get("joint"), multiplier=1.0 if mult is None else mult,  # type: ignore[arg-type]
                          offset=0.0 if off is None else off)
        if name in joints:
            raise InputError("duplicate joint name", file=fname, key=key)
        joints[name] = UrdfJoint(
            name=name, type=jtype, parent=parent_elem.get("link"), child=child_elem.get("link"),  # type: ignore[arg-type]
            T_parent_child0=_origin(elem.find("origin"), file=fname, key=f"{key}.origin"),
            axis=axis / norm if norm > 0 else axis, lower=lower, upper=upper, mimic=mimic,
        )

    link_set = set(links)
    children: dict[str, str] = {}
    for j in joints.values():
        for end in (j.parent, j.child):
            if end not in link_set:
                raise InputError(f"joint refers to link {end!r}, which is not defined", file=fname,
                                 key=f"joint {j.name}")
        if j.child in children:
            raise InputError(f"link {j.child!r} is the child of two joints ({children[j.child]}, {j.name})",
                             file=fname)
        children[j.child] = j.name
        if j.mimic is not None and j.mimic.joint not in joints:
            raise InputError(f"mimics joint {j.mimic.joint!r}, which is not defined", file=fname,
                             key=f"joint {j.name}")
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise InputError(f"expected one root link, found {roots}", file=fname)
    # A cycle would leave links unreachable from the root.
    reached, stack = {roots[0]}, [roots[0]]
    while stack:
        parent = stack.pop()
        for j in (j for j in joints.values() if j.parent == parent):
            if j.child not in reached:
                reached.add(j.child)
                stack.append(j.child)
    if reached != link_set:
        raise InputError(f"links not connected to the root {roots[0]!r}: {sorted(link_set - reached)}", file=fname)
    return UrdfModel(name=robot.get("name", ""), root_link=roots[0], links=tuple(links), joints=joints,
                     meshes=tuple(meshes), path=Path(file) if file is not None else None)


def load_urdf(path: str | Path) -> UrdfModel:
    """Read and parse a URDF file (InputError naming the file when missing or malformed)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("URDF file not found", file=path)
    return parse_urdf(path.read_text(), file=path)
