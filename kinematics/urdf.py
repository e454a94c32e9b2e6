"""The project's one URDF reader: the kinematic tree, mesh references, and the visual elements.

Two entry points share the XML and number parsing:

* :func:`load_urdf` / :func:`parse_urdf`: the kinematic tree (float64 origins, axes, limits, mimic),
  checked to be one connected tree, plus every mesh reference so that a URDF whose meshes are
  missing fails early with a clear message.
* :func:`load_urdf_visuals`: every ``<visual>`` (origin, mesh filename and scale or primitive
  geometry, material colour) for ``render.urdf_visuals``, which turns them into triangle meshes.
  It does not check the tree, and :func:`load_urdf` does not read visual geometry: a kinematic
  oddity must not stop a render and a bad visual must not stop FK.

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


@dataclass(frozen=True)
class UrdfGeometry:
    """A visual's ``<geometry>``: a mesh reference or a box / cylinder / sphere primitive."""

    kind: str  # "mesh", "box", "cylinder" or "sphere"
    filename: str | None = None  # mesh: as written (relative, file:// or package://)
    scale: np.ndarray | None = None  # mesh: (3,) float64
    size: np.ndarray | None = None  # box: (3,) extents, metres
    radius: float | None = None  # cylinder and sphere, metres
    length: float | None = None  # cylinder, metres


@dataclass(frozen=True)
class UrdfVisual:
    """One ``<visual>`` of a link: where its geometry sits in the link frame, what it is, its colour."""

    link: str
    key: str  # "link <name> visual <i>": how error messages about this visual name it
    T_link_visual: np.ndarray  # (4, 4) float64, the visual's <origin>
    geometry: UrdfGeometry
    color_rgb: np.ndarray | None  # (3,) in [0, 1] from the URDF material; None when it gives none
    name: str | None = None


@dataclass(frozen=True)
class UrdfVisuals:
    """Every ``<visual>`` of a URDF, links in file order and visuals in file order within a link."""

    name: str
    path: Path
    visuals: tuple[UrdfVisual, ...]


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (rad, fixed axes x, y, z) to a rotation matrix ``Rz @ Ry @ Rx``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ Ry @ Rx


def origin_to_matrix(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """4x4 transform from a URDF ``<origin xyz rpy>``."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(rpy)
    T[:3, 3] = xyz
    return T


def _floats(text: str | None, n: int, default: tuple[float, ...] | None, *, file: str | Path, key: str,
            uniform3: bool = False) -> np.ndarray:
    """Parse ``n`` whitespace-separated finite numbers; ``default`` when absent (None: required).

    ``uniform3``: one number stands for three equal ones. ROS tools accept ``scale="0.001"``; the
    visual reader has always accepted it for each of its 3-vectors, the kinematic reader never.
    """
    if text is None:
        if default is None:
            raise InputError("missing required attribute", file=file, key=key)
        return np.asarray(default, dtype=np.float64)
    try:
        values = np.asarray([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"expected {n} numbers, got {text!r}", file=file, key=key) from None
    if uniform3 and n == 3 and values.size == 1:
        values = np.repeat(values, 3)
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise InputError(f"expected {n} finite numbers, got {text!r}", file=file, key=key)
    return values


def _origin(elem: ET.Element | None, *, file: str | Path, key: str, uniform3: bool = False) -> np.ndarray:
    """The transform of an ``<origin>`` element (identity when absent); ``key`` names the element."""
    if elem is None:
        return np.eye(4)
    rpy = _floats(elem.get("rpy"), 3, (0.0, 0.0, 0.0), file=file, key=f"{key}.rpy", uniform3=uniform3)
    xyz = _floats(elem.get("xyz"), 3, (0.0, 0.0, 0.0), file=file, key=f"{key}.xyz", uniform3=uniform3)
    return origin_to_matrix(xyz, rpy)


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


# ----------------------------------------------------------------------------------------------
# Visual elements


def load_urdf_visuals(path: str | Path) -> UrdfVisuals:
    """Every ``<visual>`` of every link of a URDF file, in document order (the tree is not checked).

    Colour: the visual's inline ``<color>``, else a named material defined anywhere in the file
    (robot-level definitions first, then named inline ones, as urdfdom registers them), else None.
    Raises :class:`InputError` naming the file for a missing file, bad XML or bad values.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("URDF file not found", file=path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"not valid XML: {exc}", file=path) from None
    if root.tag != "robot":
        raise InputError(f"root element is <{root.tag}>, expected <robot>", file=path)

    named_colors: dict[str, np.ndarray] = {}
    for mat in [*root.findall("material"), *root.iter("material")]:
        name, color = mat.get("name"), _material_color(mat, file=path, key=f"material {mat.get('name')}")
        if name and color is not None:
            named_colors.setdefault(name, color)

    visuals: list[UrdfVisual] = []
    for link in root.findall("link"):
        link_name = link.get("name")
        if not link_name:
            raise InputError("link without a name", file=path)
        for i, vis in enumerate(link.findall("visual")):
            visuals.append(_visual(vis, link_name, named_colors, file=path, key=f"link {link_name} visual {i}"))
    return UrdfVisuals(name=root.get("name", ""), path=path, visuals=tuple(visuals))


def _material_color(elem: ET.Element, *, file: Path, key: str) -> np.ndarray | None:
    color = elem.find("color")
    if color is None or color.get("rgba") is None:
        return None
    rgba = _floats(color.get("rgba"), 4, (0.7, 0.7, 0.7, 1.0), file=file, key=f"{key}.color.rgba")
    return np.clip(rgba[:3], 0.0, 1.0)


def _visual(vis: ET.Element, link_name: str, named_colors: dict[str, np.ndarray], *, file: Path,
            key: str) -> UrdfVisual:
    T_link_visual = _origin(vis.find("origin"), file=file, key=f"{key}.origin", uniform3=True)
    geom = vis.find("geometry")
    if geom is None:
        raise InputError("visual without <geometry>", file=file, key=key)
    mesh = geom.find("mesh")
    if mesh is not None:
        filename = mesh.get("filename")
        if not filename:
            raise InputError("mesh without a filename", file=file, key=key)
        scale = _floats(mesh.get("scale"), 3, (1.0, 1.0, 1.0), file=file, key=f"{key}.mesh.scale", uniform3=True)
        geometry = UrdfGeometry(kind="mesh", filename=filename, scale=scale)
    else:
        primitive = _primitive(geom, file=file, key=key)
        if primitive is None:
            raise InputError("geometry is none of mesh/box/cylinder/sphere", file=file, key=key)
        geometry = primitive
    color = None
    mat = vis.find("material")
    if mat is not None:
        color = _material_color(mat, file=file, key=f"{key}.material")
        if color is None and mat.get("name") in named_colors:
            color = named_colors[mat.get("name")]  # type: ignore[index]
    return UrdfVisual(link=link_name, key=key, T_link_visual=T_link_visual, geometry=geometry, color_rgb=color,
                      name=vis.get("name"))


def _primitive(geom: ET.Element, *, file: Path, key: str) -> UrdfGeometry | None:
    box, cyl, sph = geom.find("box"), geom.find("cylinder"), geom.find("sphere")
    if box is not None:
        size = _floats(box.get("size"), 3, None, file=file, key=f"{key}.box.size", uniform3=True)
        return UrdfGeometry(kind="box", size=size)
    if cyl is not None:
        r = _floats(cyl.get("radius"), 1, None, file=file, key=f"{key}.cylinder.radius")[0]
        length = _floats(cyl.get("length"), 1, None, file=file, key=f"{key}.cylinder.length")[0]
        return UrdfGeometry(kind="cylinder", radius=r, length=length)
    if sph is not None:
        r = _floats(sph.get("radius"), 1, None, file=file, key=f"{key}.sphere.radius")[0]
        return UrdfGeometry(kind="sphere", radius=r)
    return None
