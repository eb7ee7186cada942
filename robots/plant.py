"""The Drake plant of a robot and its cell.

A URDF is generated from the DH description and loaded, together with the cell (floor,
pedestal, workpiece table, fixture: ``robots/cells/*.yaml``), into a MultibodyPlant with
SceneGraph. The plant gives Drake forward kinematics, collision queries (robot against the
cell and against itself), gravity torques, still pictures and a Meshcat view.

URDF layout for n joints::

    world --fixed "base"--> link0 --joint1--> link1 -- ... --jointN--> linkN
          --fixed "flange_joint"--> flange --fixed "tool_joint"--> tool

With the per-joint split T_i = P_i Rz(theta_i) Q_i of ``robots.kinematics``, the frame of
body ``link{i}`` is joint i's frame *after* its rotation (z = the rotation axis); joint i's
origin in ``link{i-1}`` is ``Q_{i-1} P_i Rz(theta_offset_i)`` (Q_0 = I, link0 = the robot's
base frame), and the flange sits at ``Q_n`` in ``linkN``. The revolute joints therefore
turn by MODEL angles without their offsets::

    plant positions = joint_map @ q_controller          (see plant_positions())

A coupled joint_map makes controller limits a non-box region in model space, so the URDF
carries only the loose box that contains it; limits are checked in controller space with
``Robot.within_limits``.

Collision geometry: one capsule per straight piece of a link (a DH link is an L: d along z,
then a along x), a sphere for a link without length, a cylinder for the base, a thin
capsule from the flange to the tool point. Radii come from ``Robot.link_radius`` or scale
with the reach. Collisions are ignored between links next to each other in the chain and
between links that touch in every configuration (the capsules of links i and j whose
connecting links are shorter than r_i + r_j, e.g. the two links around a spherical wrist);
these filters are written into the URDF as drake:collision_filter_group elements.
The links on the mount (link0, link1) are not checked against the floor and pedestal.

Masses: ``link_mass`` / ``link_com`` (com in the frame after joint i's DH transform) become
the links' inertials (rotational inertia of a solid sphere of the link radius); a link
without mass gets no inertial, which Drake treats as massless, so gravity torques are
exactly zero for a massless robot. The payload is the inertial of the ``tool`` body.
Gravity points along -z of the world.
"""
from __future__ import annotations

import collections
import json
import re
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from robots.description import DescriptionError, Robot
from robots.transforms import make_transform, rot_x, rot_y, rot_z, trans, transform_to_xyz_rpy, xyz_rpy_to_transform
from robots.schema import Fields, load_document

# --------------------------------------------------------------------------------------
# Chain geometry from the DH table
# --------------------------------------------------------------------------------------

_OPS = {
    "tx": lambda v: trans(x=v), "ty": lambda v: trans(y=v), "tz": lambda v: trans(z=v),
    "rx": rot_x, "ry": rot_y, "rz": rot_z,
}


def _ops_transform(ops) -> np.ndarray:
    T = np.eye(4)
    for kind, value in ops:
        if value != 0.0:
            T = T @ _OPS[kind](float(value))
    return T


def _ops_points(ops) -> list[np.ndarray]:
    """The corner points of the path that the elementary translations trace (first = origin)."""
    T = np.eye(4)
    points = [np.zeros(3)]
    for kind, value in ops:
        if value == 0.0:
            continue
        T = T @ _OPS[kind](float(value))
        if kind[0] == "t" and np.linalg.norm(T[:3, 3] - points[-1]) > 1e-9:
            points.append(T[:3, 3].copy())
    return points


def _chain_ops(robot: Robot) -> tuple[list[list], list[list]]:
    """Elementary transforms of the chain.

    Returns (between, link_q): between[b] takes body b's frame to the next joint's origin
    (b = 0..n-1) or to the flange (b = n); link_q[b] (b = 1..n) takes body b's frame to the
    DH frame after joint b (the frame in which link_com is given).
    """
    n = robot.n_joints
    a, al, d, off, be = robot.a, robot.alpha, robot.d, robot.theta_offset, robot.beta
    dh = robot.convention == "dh"

    def P(k):  # joint k (0-based), before its rotation, including the constant offset
        return ([] if dh else [("rx", al[k]), ("tx", a[k]), ("ry", be[k])]) + [("rz", off[k])]

    def Q(k):  # joint k, after its rotation
        return [("tz", d[k]), ("tx", a[k]), ("rx", al[k]), ("ry", be[k])] if dh else [("tz", d[k])]

    between = [P(0)] + [Q(b - 1) + P(b) for b in range(1, n)] + [Q(n - 1)]
    link_q = [[]] + [Q(b - 1) for b in range(1, n + 1)]
    return between, link_q


def joint_origins(robot: Robot) -> np.ndarray:
    """The fixed transforms of the chain, (n + 1, 4, 4): [0] joint 1's origin in the base
    frame, [b] joint b + 1's origin in link b's frame (after joint b's rotation), [n] the
    flange in link n's frame; the URDF's joint origins. The flange in the base frame is
    O_0 Rz(t_1) O_1 ... Rz(t_n) O_n with t = joint_map @ q (model angles without offsets)."""
    between, _ = _chain_ops(robot)
    return np.stack([_ops_transform(ops) for ops in between])


def plant_positions(robot: Robot, q_controller: np.ndarray) -> np.ndarray:
    """Controller angles (..., n) to the plant's joint positions: joint_map @ q (no offsets)."""
    return robot.model_angles(q_controller)


def default_link_radii(robot: Robot) -> np.ndarray:
    """Collision capsule radius per link (m): Robot.link_radius, else 6 % of the reach,
    bounded to [2.5 cm, 20 cm], and three quarters of that for the wrist links (4 and on)."""
    if robot.link_radius is not None:
        return np.asarray(robot.link_radius, dtype=float)
    r = float(np.clip(0.06 * robot.reach(), 0.025, 0.20))
    radii = np.full(robot.n_joints, r)
    radii[3:] *= 0.75
    return radii


@dataclass
class _LinkShape:
    points: list[np.ndarray]  # path corners in the body frame
    radius: float

    @property
    def length(self) -> float:
        return float(sum(np.linalg.norm(q - p) for p, q in zip(self.points, self.points[1:])))


def _link_shapes(robot: Robot) -> list[_LinkShape]:
    """Capsule paths of link1..linkN (index 0 = link1), each in its body frame."""
    between, _ = _chain_ops(robot)
    radii = default_link_radii(robot)
    return [_LinkShape(_ops_points(between[b]), float(radii[b - 1])) for b in range(1, robot.n_joints + 1)]


def _shoulder_height(robot: Robot) -> float:
    """Height along base z of joint 2's origin at the controller's zero pose (m)."""
    between, _ = _chain_ops(robot)
    if robot.n_joints < 2:
        return 0.0
    theta = robot.model_angles(np.zeros(robot.n_joints))
    T = _ops_transform(between[0]) @ rot_z(theta[0]) @ _ops_transform(between[1])
    return float(T[2, 3])


def _excluded_link_pairs(robot: Robot) -> list[tuple[int, int]]:
    """Chain-index pairs (0 = link0, n = linkN with flange and tool) whose collisions are ignored."""
    n = robot.n_joints
    shapes = _link_shapes(robot)
    r0, h0 = _base_size(robot)
    radius = [r0 + h0] + [s.radius for s in shapes]  # link0: its disc, reaching r0 + h0 from the origin
    pairs = [(i, i + 1) for i in range(n)]
    for i in range(0, n + 1):
        for j in range(i + 2, n + 1):
            gap = sum(shapes[k - 1].length for k in range(i + 1, j))
            if gap < 1.05 * (radius[i] + radius[j]):
                pairs.append((i, j))
    return pairs


def _base_size(robot: Robot) -> tuple[float, float]:
    """Radius and height of link0's disc on the mounting plane."""
    r1 = float(default_link_radii(robot)[0])
    return 1.35 * r1, max(0.4 * r1, 1e-3)


# --------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------

_ARM_RGBA = (0.96, 0.45, 0.05, 1.0)
_WRIST_RGBA = (0.25, 0.25, 0.27, 1.0)
_TOOL_RGBA = (0.55, 0.58, 0.62, 1.0)


def _f(v: float) -> str:
    return f"{float(v):.17g}"


def _origin(T: np.ndarray) -> str:
    with warnings.catch_warnings():  # gimbal lock (capsules along x): any valid rpy will do
        warnings.simplefilter("ignore", UserWarning)
        xyz, rpy = transform_to_xyz_rpy(T)
    return f'<origin xyz="{" ".join(map(_f, xyz))}" rpy="{" ".join(map(_f, rpy))}"/>'


def _segment_pose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Pose of a capsule (axis z) centred between p and q."""
    u = (q - p) / np.linalg.norm(q - p)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, u)
    s, c = np.linalg.norm(axis), float(np.dot(z, u))
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * K @ K
    return make_transform(R, 0.5 * (p + q))


def _geometry_xml(kind: str, T: np.ndarray, shape: str, rgba) -> str:
    geometry = f"<geometry>{shape}</geometry>"
    if kind == "visual":
        color = " ".join(map(_f, rgba))
        name = "rgba_" + "_".join(f"{round(255 * c):d}" for c in rgba)
        return (f"<visual>{_origin(T)}{geometry}<material name=\"{name}\">"
                f"<color rgba=\"{color}\"/></material></visual>")
    return f"<collision>{_origin(T)}{geometry}</collision>"


def _path_shapes(points, radius: float, kind: str = "capsule") -> list[tuple[np.ndarray, str]]:
    out = []
    for p, q in zip(points, points[1:]):
        L = float(np.linalg.norm(q - p))
        out.append((_segment_pose(p, q), f'<{kind} radius="{_f(radius)}" length="{_f(L)}"/>'))
    if len(points) == 1:
        out.append((make_transform(np.eye(3), points[0]), f'<sphere radius="{_f(radius)}"/>'))
    return out


def _payload_radius(radii: np.ndarray) -> float:
    return max(0.35 * float(radii[-1]), 0.01)


def _inertial_xml(mass: float, com: np.ndarray, radius: float) -> str:
    if mass <= 0.0:
        return ""
    I = 0.4 * mass * radius ** 2
    return (f'<inertial><origin xyz="{" ".join(map(_f, com))}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(I)}" iyy="{_f(I)}" izz="{_f(I)}" ixy="0" ixz="0" iyz="0"/></inertial>')


def _model_name(robot: Robot) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", robot.name) or "robot"


def _model_limits(robot: Robot, M: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The box that contains the image of the controller limits under M (default the
    joint_map: the box in model space; loose when M couples joints)."""
    M = robot.joint_map if M is None else M
    lo = np.minimum(M * robot.q_min, M * robot.q_max).sum(axis=1)
    hi = np.maximum(M * robot.q_min, M * robot.q_max).sum(axis=1)
    return lo, hi


@dataclass(frozen=True)
class UrdfNames:
    """Names of the links and joints of robot_urdf; ``{}`` in link / joint is the joint
    number (1..n). The default is the plant's own layout (module docstring)."""

    world: str = "world"
    base_joint: str = "base"
    base: str = "link0"
    link: str = "link{}"
    joint: str = "joint{}"
    flange_joint: str = "flange_joint"
    flange: str = "flange"
    tool_joint: str = "tool_joint"
    tool: str = "tool"

    def link_name(self, b: int) -> str:
        return self.base if b == 0 else self.link.format(b)


# ROS-Industrial's frame names (REP-199): base_link, link_1 .. link_n, flange, tool0
ROS_INDUSTRIAL_NAMES = UrdfNames(base_joint="world-base_link", base="base_link", link="link_{}", joint="joint_{}",
                                 flange_joint="joint_{}-flange", flange="flange", tool_joint="flange-tool0", tool="tool0")


def robot_urdf(robot: Robot, names: UrdfNames | None = None, axis_signs: np.ndarray | None = None, *,
               comment: str = "", drake_filters: bool = True, segment: str = "capsule") -> str:
    """A URDF of the robot: DH rows as joint origins, capsules, inertials, flange and tool frames.

    Revolute joint i turns by the model angle (joint_map @ q)_i; theta_offset, beta, the
    base and the tool are fixed transforms. See the module docstring for the layout.

    names: the link and joint names (default: the plant's). axis_signs (n,) of +-1: joint
    i turns about sign_i * z, so that its position is sign_i * (model angle); with the signs
    of joint_map's diagonal, a diagonal joint_map makes the URDF's positions the
    controller's angles (limits and speeds follow). comment: text of an XML comment after
    the robot element's start. drake_filters: write the drake:collision_filter_group
    elements (Drake's parser reads them, other URDF readers skip them). segment: the shape
    of a straight link piece, "capsule" (Drake's) or "cylinder" (what every URDF reader knows).
    """
    names = names or UrdfNames()
    n = robot.n_joints
    between, link_q = _chain_ops(robot)
    shapes = _link_shapes(robot)
    radii = default_link_radii(robot)
    signs = np.ones(n) if axis_signs is None else np.asarray(axis_signs, dtype=float)
    if signs.shape != (n,) or not np.all(np.abs(signs) == 1.0):
        raise ValueError(f"robot_urdf: axis_signs must be {n} values of +1 or -1")
    U = signs[:, None] * robot.joint_map  # URDF positions = U @ controller angles
    lo, hi = _model_limits(robot, U)
    vmax = np.abs(U) @ np.asarray(robot.max_velocity, dtype=float)
    mass = np.zeros(n) if robot.link_mass is None else np.asarray(robot.link_mass, dtype=float)
    com = np.zeros((n, 3)) if robot.link_com is None else np.asarray(robot.link_com, dtype=float)

    lines = ['<?xml version="1.0"?>',
             f'<robot name="{_model_name(robot)}" xmlns:drake="http://drake.mit.edu">']
    if comment:
        lines.append("<!--\n" + comment.replace("--", "- -").rstrip() + "\n-->")

    # link0: the base, a cylinder standing on the mounting plane
    r0, h0 = _base_size(robot)
    base_shape = f'<cylinder radius="{_f(r0)}" length="{_f(h0)}"/>'
    T0 = trans(z=0.5 * h0)
    lines.append(f'<link name="{names.base}">{_geometry_xml("visual", T0, base_shape, _WRIST_RGBA)}'
                 f'{_geometry_xml("collision", T0, base_shape, None)}</link>')
    for b in range(1, n + 1):
        color = _ARM_RGBA if b <= 3 else _WRIST_RGBA if b % 2 else _ARM_RGBA
        body = [f'<link name="{names.link_name(b)}">']
        com_b = (_ops_transform(link_q[b]) @ np.append(com[b - 1], 1.0))[:3]
        body.append(_inertial_xml(mass[b - 1], com_b, radii[b - 1]))
        for T, shape in _path_shapes(shapes[b - 1].points, shapes[b - 1].radius, segment):
            body.append(_geometry_xml("visual", T, shape, color))
            body.append(_geometry_xml("collision", T, shape, None))
        body.append("</link>")
        lines.append("".join(body))
    # flange: a thin disc; the tool: a thin capsule from the flange to the tool point
    rt = 0.35 * radii[-1]
    flange = [f'<link name="{names.flange}">']
    disc = f'<cylinder radius="{_f(0.8 * radii[-1])}" length="{_f(0.1 * radii[-1])}"/>'
    flange.append(_geometry_xml("visual", trans(z=-0.05 * radii[-1]), disc, _TOOL_RGBA))
    tool_points = [np.zeros(3)] + ([robot.tool[:3, 3].copy()] if np.linalg.norm(robot.tool[:3, 3]) > 1e-6 else [])
    if len(tool_points) > 1:
        for T, shape in _path_shapes(tool_points, rt, segment):
            flange.append(_geometry_xml("visual", T, shape, _TOOL_RGBA))
            flange.append(_geometry_xml("collision", T, shape, None))
    flange.append("</link>")
    lines.append("".join(flange))
    lines.append(f'<link name="{names.tool}">'
                 f'{_inertial_xml(robot.payload_mass, robot.payload_com, _payload_radius(radii))}</link>')

    lines.append(f'<joint name="{names.base_joint}" type="fixed"><parent link="{names.world}"/>'
                 f'<child link="{names.base}"/>{_origin(robot.base)}</joint>')
    for b in range(1, n + 1):
        axis = "0 0 1" if signs[b - 1] > 0 else "0 0 -1"
        lines.append(
            f'<joint name="{names.joint.format(b)}" type="revolute"><parent link="{names.link_name(b - 1)}"/>'
            f'<child link="{names.link_name(b)}"/>{_origin(_ops_transform(between[b - 1]))}<axis xyz="{axis}"/>'
            f'<limit lower="{_f(lo[b - 1])}" upper="{_f(hi[b - 1])}" effort="0" velocity="{_f(vmax[b - 1])}"/>'
            f'</joint>')
    lines.append(f'<joint name="{names.flange_joint.format(n)}" type="fixed"><parent link="{names.link_name(n)}"/>'
                 f'<child link="{names.flange}"/>{_origin(_ops_transform(between[n]))}</joint>')
    lines.append(f'<joint name="{names.tool_joint}" type="fixed"><parent link="{names.flange}"/>'
                 f'<child link="{names.tool}"/>{_origin(robot.tool)}</joint>')

    def members(k):
        return [names.base] if k == 0 else [names.link_name(k), names.flange, names.tool] if k == n \
            else [names.link_name(k)]

    for i, j in (_excluded_link_pairs(robot) if drake_filters else []):
        name = f"ignore_{i}_{j}"
        body = "".join(f'<drake:member link="{m}"/>' for m in dict.fromkeys(members(i) + members(j)))
        lines.append(f'<drake:collision_filter_group name="{name}">{body}'
                     f'<drake:ignored_collision_filter_group name="{name}"/></drake:collision_filter_group>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------
# Cells
# --------------------------------------------------------------------------------------

class CellError(DescriptionError):
    """A cell description that cannot be used; the message names the file and the field."""


_CELL_TOP = ("name", "units", "frame", "scale", "reference_reach_mm", "floor", "pedestal", "objects", "notes")
_SHAPES = {"box": 3, "cylinder": 2, "sphere": 1}  # size: box [x, y, z]; cylinder [radius, length]; sphere [radius]


@dataclass
class Cell:
    """A cell description in SI units, before it is placed around a robot (see place_cell)."""

    name: str
    frame: str = "shoulder"  # 'shoulder' or 'base'
    scale: str = "reach"  # 'reach' or 'none'
    reference_reach: float = 1.0  # m
    floor: dict | None = None  # {top_z, size (2,), thickness, color}
    pedestal: dict | None = None  # {radius, color}
    objects: list[dict] = field(default_factory=list)  # {name, shape, size, xyz, rpy, color}
    path: str = "<memory>"


@dataclass
class CellObject:
    """A cell object placed in the world: shape size in m, pose of its centre in the world."""

    name: str
    shape: str
    size: np.ndarray
    pose: np.ndarray  # 4x4, world
    color: tuple
    mount: bool = False  # floor and pedestal: the robot's first links stand on them


def bundled_cells() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("robots").joinpath("cells").iterdir()
                  if p.name.endswith(".yaml"))


def load_cell(cell: str | Path | dict | Cell | None = "reference_cell") -> Cell | None:
    """A bundled cell by name, a cell YAML by path, a dict of the YAML's content, or None."""
    if cell is None or isinstance(cell, Cell):
        return cell
    if isinstance(cell, dict):
        return parse_cell(cell)
    data, origin = load_document(cell, bundled_cells, lambda name: Path(str(resources.files("robots").joinpath(
        "cells", f"{name}.yaml"))), CellError, "cell")
    return parse_cell(data, origin)


def parse_cell(data: Any, origin: str = "<memory>") -> Cell:
    fail = Fields(origin, CellError)

    def numbers(value, count, where):
        return fail.vector(value, count, where, what=f"a list of {count} finite numbers")

    def color(value, where, default):
        if value is None:
            return tuple(default)
        c = numbers(value, 4, where) if isinstance(value, list) and len(value) == 4 else numbers(value, 3, where)
        return tuple(np.append(c, 1.0)) if len(c) == 3 else tuple(c)

    if not isinstance(data, dict):
        fail("top level", "expected a mapping (name, units, floor, objects, ...)")
    for key in data:
        if key not in _CELL_TOP:
            fail(key, f"unknown key (allowed: {', '.join(_CELL_TOP)})")
    for key in ("name", "units"):
        if key not in data:
            fail(key, "missing required key")
    from robots.description import ANGLE_UNITS, LENGTH_UNITS  # noqa: PLC0415
    units = data["units"]
    if not isinstance(units, dict) or units.get("length") not in LENGTH_UNITS or units.get("angle") not in ANGLE_UNITS:
        fail("units", "expected {length: mm|m, angle: deg|rad}")
    L, A = LENGTH_UNITS[units["length"]], ANGLE_UNITS[units["angle"]]
    frame = data.get("frame", "shoulder")
    if frame not in ("shoulder", "base"):
        fail("frame", f"'{frame}' is not one of shoulder, base")
    scale = data.get("scale", "reach")
    if scale not in ("reach", "none"):
        fail("scale", f"'{scale}' is not one of reach, none")
    ref = data.get("reference_reach_mm", 1000.0)
    if not isinstance(ref, (int, float)) or ref <= 0:
        fail("reference_reach_mm", f"expected a positive number, got {ref!r}")

    floor = None
    if data.get("floor") is not None:
        f = data["floor"]
        if not isinstance(f, dict) or set(f) - {"top_z", "size", "thickness", "color"}:
            fail("floor", "expected {top_z, size: [x, y], thickness, color}")
        if "top_z" not in f:
            fail("floor.top_z", "missing required field")
        floor = {"top_z": numbers([f["top_z"]], 1, "floor.top_z")[0] * L,
                 "size": numbers(f.get("size", [6000, 6000]), 2, "floor.size") * L,
                 "thickness": numbers([f.get("thickness", 50)], 1, "floor.thickness")[0] * L,
                 "color": color(f.get("color"), "floor.color", (0.6, 0.6, 0.6, 1.0))}
    pedestal = None
    if data.get("pedestal") is not None:
        p = data["pedestal"]
        if not isinstance(p, dict) or set(p) - {"radius", "color"} or "radius" not in p:
            fail("pedestal", "expected {radius, color}")
        pedestal = {"radius": numbers([p["radius"]], 1, "pedestal.radius")[0] * L,
                    "color": color(p.get("color"), "pedestal.color", (0.3, 0.3, 0.32, 1.0))}
    objects = []
    raw = data.get("objects", []) or []
    if not isinstance(raw, list):
        fail("objects", "expected a list of {name, shape, size, xyz, rpy, color}")
    for i, o in enumerate(raw):
        where = f"objects[{i}]"
        if not isinstance(o, dict):
            fail(where, "expected a mapping {name, shape, size, xyz, rpy, color}")
        for k in o:
            if k not in ("name", "shape", "size", "xyz", "rpy", "color"):
                fail(f"{where}.{k}", "unknown field (allowed: name, shape, size, xyz, rpy, color)")
        for k in ("name", "shape", "size", "xyz"):
            if k not in o:
                fail(f"{where}.{k}", "missing required field")
        if o["shape"] not in _SHAPES:
            fail(f"{where}.shape", f"'{o['shape']}' is not one of {', '.join(_SHAPES)}")
        size = numbers(o["size"], _SHAPES[o["shape"]], f"{where}.size") * L
        if np.any(size <= 0):
            fail(f"{where}.size", "must be positive")
        objects.append({"name": str(o["name"]), "shape": o["shape"], "size": size,
                        "xyz": numbers(o["xyz"], 3, f"{where}.xyz") * L,
                        "rpy": numbers(o.get("rpy", [0, 0, 0]), 3, f"{where}.rpy") * A,
                        "color": color(o.get("color"), f"{where}.color", (0.7, 0.7, 0.7, 1.0))})
    return Cell(name=str(data["name"]), frame=frame, scale=scale, reference_reach=float(ref) * 1e-3,
                floor=floor, pedestal=pedestal, objects=objects, path=origin)


def cell_frame(robot: Robot, cell: Cell) -> tuple[np.ndarray, float]:
    """World pose of the cell frame and the length scale factor for this robot."""
    s = robot.reach() / cell.reference_reach if cell.scale == "reach" else 1.0
    z0 = _shoulder_height(robot) if cell.frame == "shoulder" else 0.0
    return robot.base @ trans(z=z0), s


def place_cell(robot: Robot, cell: Cell | str | Path | dict | None) -> list[CellObject]:
    """The cell's objects in the world, placed and scaled around this robot."""
    cell = load_cell(cell)
    if cell is None:
        return []
    X_WC, s = cell_frame(robot, cell)
    z_shoulder = _shoulder_height(robot) if cell.frame == "shoulder" else 0.0
    # the mounting plane is base z = 0, or lower if the base frame is at shoulder height
    r_max = float(np.max(default_link_radii(robot)))
    mount_base = min(0.0, _shoulder_height(robot) - 2.0 * r_max)
    mount_c = mount_base - z_shoulder
    out = []
    if cell.floor is not None:
        f = cell.floor
        top = min(s * f["top_z"], mount_c)
        size = np.array([s * f["size"][0], s * f["size"][1], s * f["thickness"]])
        out.append(CellObject("floor", "box", size, X_WC @ trans(z=top - 0.5 * size[2]), f["color"], mount=True))
        if cell.pedestal is not None and mount_c - top > 1e-6:
            h = mount_c - top
            out.append(CellObject("pedestal", "cylinder", np.array([s * cell.pedestal["radius"], h]),
                                  X_WC @ trans(z=top + 0.5 * h), cell.pedestal["color"], mount=True))
    for o in cell.objects:
        size = o["size"] * s
        X = X_WC @ xyz_rpy_to_transform(o["xyz"] * s, o["rpy"])
        out.append(CellObject(o["name"], o["shape"], size, X, o["color"]))
    return out


# --------------------------------------------------------------------------------------
# The Drake diagram
# --------------------------------------------------------------------------------------

def _rigid(T: np.ndarray):
    from pydrake.math import RigidTransform, RotationMatrix  # noqa: PLC0415
    return RigidTransform(RotationMatrix(np.asarray(T[:3, :3], dtype=float)), np.asarray(T[:3, 3], dtype=float))


def _drake_shape(o: CellObject):
    from pydrake.geometry import Box, Cylinder, Sphere  # noqa: PLC0415
    if o.shape == "box":
        return Box(*o.size)
    if o.shape == "cylinder":
        return Cylinder(o.size[0], o.size[1])
    return Sphere(o.size[0])


def _spatial_inertia(mass: float, com: np.ndarray, radius: float):
    from pydrake.multibody.tree import SpatialInertia, UnitInertia  # noqa: PLC0415
    if mass <= 0.0:
        return SpatialInertia.Zero()
    return SpatialInertia(mass, np.asarray(com, dtype=float),
                          UnitInertia.SolidSphere(radius).ShiftFromCenterOfMass(-np.asarray(com, dtype=float)))


def _build(robot: Robot, cell, *, renderer: bool = False, meshcat=None):
    """A RobotDiagram of robot and cell (optionally with a VTK renderer or a Meshcat visualizer)."""
    from pydrake.geometry import CollisionFilterDeclaration, GeometrySet  # noqa: PLC0415
    from pydrake.multibody.plant import CoulombFriction  # noqa: PLC0415
    from pydrake.planning import RobotDiagramBuilder  # noqa: PLC0415

    urdf = robot_urdf(robot)
    objects = place_cell(robot, cell)
    builder = RobotDiagramBuilder(time_step=0.0)
    plant, scene_graph = builder.plant(), builder.scene_graph()
    if renderer:
        from pydrake.geometry import MakeRenderEngineVtk  # noqa: PLC0415
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(_vtk_params()))
    (model,) = builder.parser().AddModelsFromString(urdf, "urdf")
    # the cell: objects on the world body, floor and pedestal on a body welded to the world
    # (collision filters must be the same for all geometries of a pair of bodies)
    world = plant.world_body()
    mount = None
    if any(o.mount for o in objects):
        from pydrake.multibody.tree import SpatialInertia  # noqa: PLC0415
        cell_model = plant.AddModelInstance("cell")
        mount = plant.AddRigidBody("mount", cell_model, SpatialInertia.Zero())
        plant.WeldFrames(plant.world_frame(), mount.body_frame())
    mount_ids = []
    for o in objects:
        shape, X = _drake_shape(o), _rigid(o.pose)
        body = mount if o.mount else world
        gid = plant.RegisterCollisionGeometry(body, X, shape, o.name, CoulombFriction(0.5, 0.5))
        plant.RegisterVisualGeometry(body, X, shape, o.name + "_visual", np.asarray(o.color))
        if o.mount:
            mount_ids.append(gid)
    plant.Finalize()
    if mount_ids:
        on_mount = []
        for name in ("link0", "link1"):
            on_mount += plant.GetCollisionGeometriesForBody(plant.GetBodyByName(name, model))
        scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeBetween(GeometrySet(on_mount), GeometrySet(mount_ids)))
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer  # noqa: PLC0415
        MeshcatVisualizer.AddToBuilder(builder.builder(), scene_graph, meshcat)
    diagram = builder.Build()
    return diagram, plant, scene_graph, model, objects, urdf


@dataclass(eq=False)
class RobotPlant:
    """A robot and its cell in Drake. Methods take CONTROLLER angles (rad), like every file.

    ``plant`` positions are model angles without offsets (``plant_positions``); the
    context holds the current configuration and, after ``update_geometry``, the
    updated kinematic parameters.
    """

    robot: Robot
    cell_objects: list[CellObject]
    urdf: str
    diagram: Any
    plant: Any
    scene_graph: Any
    model_instance: Any
    base_frame: Any
    flange_frame: Any
    tool_frame: Any
    context: Any
    plant_context: Any
    scene_graph_context: Any
    joints: list = field(default_factory=list)

    # -- configuration -------------------------------------------------------------
    def plant_positions(self, q_controller) -> np.ndarray:
        return plant_positions(self.robot, q_controller)

    def set_configuration(self, q_controller) -> None:
        q = np.asarray(q_controller, dtype=float)
        if q.shape != (self.robot.n_joints,):
            raise ValueError(f"expected {self.robot.n_joints} joint angles, got shape {q.shape}")
        self.plant.SetPositions(self.plant_context, self.model_instance, self.plant_positions(q))

    def _maybe_set(self, q_controller) -> None:
        if q_controller is not None:
            self.set_configuration(q_controller)

    # -- kinematics ----------------------------------------------------------------
    def frame_pose(self, frame, q_controller=None) -> np.ndarray:
        self._maybe_set(q_controller)
        return frame.CalcPoseInWorld(self.plant_context).GetAsMatrix4()

    def tool_pose(self, q_controller=None) -> np.ndarray:
        """World pose (4x4) of the tool frame by Drake's forward kinematics."""
        return self.frame_pose(self.tool_frame, q_controller)

    def flange_pose(self, q_controller=None) -> np.ndarray:
        return self.frame_pose(self.flange_frame, q_controller)

    def tool_poses(self, q_controller: np.ndarray) -> np.ndarray:
        """Tool poses (N, 4, 4) for configurations (N, n), one Drake FK each."""
        q = np.atleast_2d(q_controller)
        return np.stack([self.tool_pose(qi) for qi in q])

    # -- collisions ----------------------------------------------------------------
    def _query(self):
        return self.scene_graph.get_query_output_port().Eval(self.scene_graph_context)

    def in_collision(self, q_controller=None) -> bool:
        """True if the robot penetrates the cell or itself (filtered pairs excepted)."""
        self._maybe_set(q_controller)
        return bool(self._query().HasCollisions())

    def _name(self, inspector, gid) -> str:
        body = self.plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body is None or body.model_instance() != self.model_instance:
            return inspector.GetName(gid).split("::")[-1]  # a cell object
        return body.name()

    def distances(self, q_controller=None, max_distance: float = 10.0) -> list[tuple[str, str, float]]:
        """Signed distances (m) of all checked geometry pairs closer than max_distance,
        as (body or cell object, body or cell object, distance), closest first."""
        self._maybe_set(q_controller)
        query = self._query()
        inspector = query.inspector()
        pairs = [(self._name(inspector, r.id_A), self._name(inspector, r.id_B), float(r.distance))
                 for r in query.ComputeSignedDistancePairwiseClosestPoints(max_distance)]
        return sorted(pairs, key=lambda p: p[2])

    def min_distance(self, q_controller=None, max_distance: float = 10.0) -> float:
        """Smallest signed distance (m; negative = penetration) over the checked pairs,
        or max_distance if none is closer."""
        d = self.distances(q_controller, max_distance)
        return d[0][2] if d else float(max_distance)

    def collision_pairs(self, q_controller=None) -> list[tuple[str, str, float]]:
        """The pairs in contact or penetration, with their (negative) signed distance."""
        return [p for p in self.distances(q_controller, 0.0) if p[2] <= 0.0]

    # -- gravity -------------------------------------------------------------------
    def gravity_torques(self, q_controller=None) -> np.ndarray:
        """Generalized gravity forces (n,) in MODEL joint space, N m: the torques gravity
        applies to the joints (Drake's CalcGravityGeneralizedForces; a motor must hold
        the negative). Controller-space torques are joint_map.T @ this (virtual work)."""
        self._maybe_set(q_controller)
        tau = self.plant.CalcGravityGeneralizedForces(self.plant_context)
        return np.array([tau[j.velocity_start()] for j in self.joints])

    # -- geometry updates ----------------------------------------------------------
    def update_geometry(self, robot: Robot) -> None:
        """Apply changed DH values, base, tool, masses and payload to the context, no rebuild.

        The collision and visual shapes keep the sizes of the robot the plant was built for.
        The number of joints and the convention must not change.
        """
        if robot.n_joints != self.robot.n_joints or robot.convention != self.robot.convention:
            raise ValueError("update_geometry: the number of joints and the convention must not change; build a new plant")
        plant, ctx, n = self.plant, self.plant_context, robot.n_joints
        between, link_q = _chain_ops(robot)
        base_joint = plant.GetJointByName("base", self.model_instance)
        base_joint.frame_on_parent().SetPoseInParentFrame(ctx, _rigid(robot.base))
        for b, joint in enumerate(self.joints, start=1):
            joint.frame_on_parent().SetPoseInParentFrame(ctx, _rigid(_ops_transform(between[b - 1])))
        plant.GetJointByName("flange_joint", self.model_instance).frame_on_parent().SetPoseInParentFrame(
            ctx, _rigid(_ops_transform(between[n])))
        plant.GetJointByName("tool_joint", self.model_instance).frame_on_parent().SetPoseInParentFrame(
            ctx, _rigid(robot.tool))
        radii = default_link_radii(self.robot)
        mass = np.zeros(n) if robot.link_mass is None else np.asarray(robot.link_mass, dtype=float)
        com = np.zeros((n, 3)) if robot.link_com is None else np.asarray(robot.link_com, dtype=float)
        for b in range(1, n + 1):
            com_b = (_ops_transform(link_q[b]) @ np.append(com[b - 1], 1.0))[:3]
            plant.GetBodyByName(f"link{b}", self.model_instance).SetSpatialInertiaInBodyFrame(
                ctx, _spatial_inertia(mass[b - 1], com_b, radii[b - 1]))
        plant.GetBodyByName("tool", self.model_instance).SetSpatialInertiaInBodyFrame(
            ctx, _spatial_inertia(robot.payload_mass, robot.payload_com, _payload_radius(radii)))
        self.robot = robot


def _make_robot_plant(robot: Robot, diagram, plant, scene_graph, model, objects, urdf) -> RobotPlant:
    context = diagram.CreateDefaultContext()
    joints = [plant.GetJointByName(f"joint{b}", model) for b in range(1, robot.n_joints + 1)]
    rp = RobotPlant(
        robot=robot, cell_objects=objects, urdf=urdf, diagram=diagram, plant=plant,
        scene_graph=scene_graph, model_instance=model,
        base_frame=plant.GetFrameByName("link0", model),
        flange_frame=plant.GetFrameByName("flange", model),
        tool_frame=plant.GetFrameByName("tool", model),
        context=context, plant_context=plant.GetMyContextFromRoot(context),
        scene_graph_context=scene_graph.GetMyContextFromRoot(context), joints=joints)
    rp.update_geometry(robot)  # exact transforms, not their 17-digit rpy text
    rp.set_configuration(np.zeros(robot.n_joints))
    return rp


_CACHE: "collections.OrderedDict[str, RobotPlant]" = collections.OrderedDict()
_CACHE_SIZE = 16


def _cell_key(robot: Robot, cell) -> str:
    return json.dumps([(o.name, o.shape, o.size.tolist(), o.pose.tolist(), list(o.color), o.mount)
                       for o in place_cell(robot, cell)])


def build_plant(robot: Robot, cell: str | Path | dict | Cell | None = "reference_cell", *,
                cache: bool = True) -> RobotPlant:
    """The robot (and the cell, placed around it; None for no cell) in a Drake diagram.

    With cache=True a plant built earlier for the same robot geometry and cell is returned
    (its configuration and kinematic parameters reset to this robot's): one plant per
    robot per process, shared by its callers. Use cache=False for a private one.
    """
    key = robot_urdf(robot) + _cell_key(robot, cell)
    if cache and key in _CACHE:
        rp = _CACHE[key]
        _CACHE.move_to_end(key)
        rp.update_geometry(robot)
        rp.set_configuration(np.zeros(robot.n_joints))
        return rp
    rp = _make_robot_plant(robot, *_build(robot, cell))
    if cache:
        _CACHE[key] = rp
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return rp


def collision_checker(robot: Robot, cell: str | Path | dict | Cell | None = "reference_cell", *,
                      edge_step_size: float = 0.05, padding: float = 0.0):
    """A pydrake.planning.SceneGraphCollisionChecker of robot and cell, for planners (OMPL).

    Its configurations are PLANT positions: convert controller angles with
    ``plant_positions(robot, q)``. It owns a fresh diagram of its own (same filters).
    """
    from pydrake.planning import SceneGraphCollisionChecker  # noqa: PLC0415
    diagram, plant, scene_graph, model, objects, urdf = _build(robot, cell)
    return SceneGraphCollisionChecker(model=diagram, robot_model_instances=[model],
                                      edge_step_size=edge_step_size,
                                      env_collision_padding=padding, self_collision_padding=padding)


# --------------------------------------------------------------------------------------
# Pictures and Meshcat
# --------------------------------------------------------------------------------------

def _vtk_params():
    from pydrake.geometry import LightParameter, RenderEngineVtkParams  # noqa: PLC0415
    params = RenderEngineVtkParams(backend="EGL")
    params.default_clear_color = [0.93, 0.95, 0.98]
    params.lights = [
        LightParameter(type="directional", frame="world", direction=[-0.4, 0.5, -1.0], intensity=0.9),
        LightParameter(type="directional", frame="camera", direction=[0.0, 0.0, 1.0], intensity=0.5),
    ]
    return params


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Drake camera pose (x right, y down, z forward) at eye looking at target, world z up."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def _camera_view(robot: Robot, objects: list[CellObject], fov_y: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose in front and to the side of the robot, seeing robot and table."""
    reach = robot.reach()
    base = robot.base[:3, 3]
    pts = [base, robot.base @ np.array([0, 0, _shoulder_height(robot), 1.0])]
    pts = [p[:3] for p in pts] + [o.pose[:3, 3] for o in objects if not o.mount]
    target = np.mean(pts, axis=0)
    target[2] = base[2] + 0.35 * reach
    fwd = robot.base[:3, 0].copy()
    fwd[2] = 0.0
    fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-6 else np.array([1.0, 0.0, 0.0])
    side = np.cross([0.0, 0.0, 1.0], fwd)
    direction = 0.75 * fwd - 0.95 * side + 0.55 * np.array([0.0, 0.0, 1.0])
    distance = 0.95 * reach / np.tan(0.5 * fov_y)
    eye = target + distance * direction / np.linalg.norm(direction)
    return eye, target


def render_image(robot: Robot, q_controller, cell="reference_cell", *, width: int = 800,
                 height: int = 600) -> np.ndarray:
    """An RGB picture (height, width, 3) uint8 of the robot in its cell, by Drake's VTK renderer."""
    from pydrake.geometry import ClippingRange, ColorRenderCamera, RenderCameraCore  # noqa: PLC0415
    from pydrake.systems.sensors import CameraInfo  # noqa: PLC0415
    from pydrake.math import RigidTransform  # noqa: PLC0415

    diagram, plant, scene_graph, model, objects, urdf = _build(robot, cell, renderer=True)
    rp = _make_robot_plant(robot, diagram, plant, scene_graph, model, objects, urdf)
    rp.set_configuration(np.asarray(q_controller, dtype=float))
    fov_y = np.deg2rad(40.0)
    eye, target = _camera_view(robot, objects, fov_y)
    reach = robot.reach()
    core = RenderCameraCore("vtk", CameraInfo(width, height, fov_y),
                            ClippingRange(0.01 * reach, 30.0 * reach), RigidTransform())
    image = rp._query().RenderColorImage(ColorRenderCamera(core, False), scene_graph.world_frame_id(),
                                         _rigid(_look_at(eye, target)))
    return np.array(image.data, copy=True)[..., :3]


def _render_matplotlib(robot: Robot, q_controller, objects: list[CellObject], path: Path,
                       width: int, height: int) -> None:
    """A fallback picture: link centre lines and cell boxes with matplotlib's 3-D axes."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # noqa: PLC0415
    from robots.kinematics import link_frames  # noqa: PLC0415

    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_subplot(projection="3d")
    between, _ = _chain_ops(robot)
    theta = plant_positions(robot, q_controller)
    T = robot.base.copy()
    radii = default_link_radii(robot)
    for b in range(robot.n_joints + 1):
        if b > 0:
            T = T @ rot_z(theta[b - 1])
        pts = np.array([(T @ np.append(p, 1))[:3] for p in _ops_points(between[b])])
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color=_ARM_RGBA[:3], lw=max(2, 60 * radii[min(b, len(radii) - 1)]),
                solid_capstyle="round")
        T = T @ _ops_transform(between[b])
    tool = link_frames(robot, np.atleast_2d(q_controller))[0, -1] @ robot.tool
    ax.scatter(*tool[:3, 3], color="k", s=10)
    for o in objects:
        if o.shape != "box" or o.name == "floor":
            continue
        hx, hy, hz = 0.5 * o.size
        corners = np.array([[sx * hx, sy * hy, sz * hz, 1] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        c = (o.pose @ corners.T).T[:, :3]
        for i in range(8):
            for j in range(i + 1, 8):
                if bin(i ^ j).count("1") == 1:
                    ax.plot(*c[[i, j]].T, color=o.color[:3], lw=1)
    reach = robot.reach()
    centre = robot.base[:3, 3]
    ax.set_xlim(centre[0] - reach, centre[0] + reach)
    ax.set_ylim(centre[1] - reach, centre[1] + reach)
    ax.set_zlim(centre[2] - 0.5 * reach, centre[2] + 1.5 * reach)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title(robot.name)
    fig.savefig(path)


def _write_png_atomic(path: Path, write) -> None:
    import os  # noqa: PLC0415
    import tempfile  # noqa: PLC0415
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def render_png(robot: Robot, q_controller, path: str | Path, cell="reference_cell", *,
               width: int = 800, height: int = 600, backend: str = "auto") -> str:
    """Write a still picture of the robot at controller angles q in its cell to a PNG file.

    backend: 'vtk' (Drake's RenderEngineVtk, EGL), 'matplotlib' (line drawing), or 'auto'
    (vtk, falling back to matplotlib if VTK cannot render here). Returns the backend used.
    The file is written atomically.
    """
    if backend not in ("auto", "vtk", "matplotlib"):
        raise ValueError(f"backend '{backend}' is not one of auto, vtk, matplotlib")
    path = Path(path)
    q = np.asarray(q_controller, dtype=float)
    if backend in ("auto", "vtk"):
        try:
            rgb = render_image(robot, q, cell, width=width, height=height)
            if rgb.size == 0 or rgb.std() == 0:
                raise RuntimeError("VTK rendered an empty picture")
        except Exception:
            if backend == "vtk":
                raise
        else:
            import matplotlib.image  # noqa: PLC0415
            _write_png_atomic(path, lambda p: matplotlib.image.imsave(p, rgb, format="png"))
            return "vtk"
    objects = place_cell(robot, cell)
    _write_png_atomic(path, lambda p: _render_matplotlib(robot, q, objects, p, width, height))
    return "matplotlib"


_MESHCAT: dict[str, Any] = {}


def meshcat_view(robot: Robot, q_controller=None, cell="reference_cell") -> str:
    """Show the robot at controller angles q (default zeros) and its cell in Meshcat.

    Starts one Meshcat server per process (kept alive while the process runs), publishes
    the scene once and returns its URL without blocking.
    """
    meshcat, rp, _ = _published_scene(robot, q_controller, cell)
    _MESHCAT["view"] = rp  # keep the diagram alive with the server
    return meshcat.web_url()


def _published_scene(robot: Robot, q_controller, cell):
    """(the process's Meshcat, the robot plant, the cell's objects) with the scene published once at controller
    angles q_controller (zeros when None): one Meshcat server per process, cleared first."""
    from pydrake.geometry import StartMeshcat  # noqa: PLC0415
    if "meshcat" not in _MESHCAT:
        _MESHCAT["meshcat"] = StartMeshcat()
    meshcat = _MESHCAT["meshcat"]
    meshcat.Delete()
    diagram, plant, scene_graph, model, objects, urdf = _build(robot, cell, meshcat=meshcat)
    rp = _make_robot_plant(robot, diagram, plant, scene_graph, model, objects, urdf)
    rp.set_configuration(np.zeros(robot.n_joints) if q_controller is None else np.asarray(q_controller, dtype=float))
    diagram.ForcedPublish(rp.context)
    return meshcat, rp, objects


def meshcat_static_html(robot: Robot, q_controller=None, cell="reference_cell", *, arrows=(),
                        scale: float = 100.0) -> str:
    """A self-contained HTML page of the robot at controller angles q in its cell, as Meshcat
    draws it (three.js inline: it opens offline), with optional error vectors: arrows is a
    list of (name, points (N, 3, world, m), vectors (N, 3, m), rgba); each vector is drawn
    from its point, scale times its length, with a dot at the point."""
    from pydrake.geometry import Rgba  # noqa: PLC0415
    meshcat, rp, objects = _published_scene(robot, q_controller, cell)
    for name, points, vectors, rgba in arrows:
        p = np.asarray(points, dtype=float)
        if not len(p):
            continue
        v = np.asarray(vectors, dtype=float) * scale
        meshcat.SetLineSegments(f"/errors/{name}", p.T.copy(), (p + v).T.copy(), 3.0, Rgba(*rgba))
        meshcat.SetLineSegments(f"/errors/{name}_points", p.T.copy(), (p + 2e-3).T.copy(), 6.0, Rgba(0.1, 0.1, 0.1, 1.0))
    # look at the robot (the world frame may be an instrument's, metres away); no grid at the world's z = 0
    eye, target = _camera_view(robot, objects, np.deg2rad(75.0))
    meshcat.SetCameraPose(eye, target)
    meshcat.SetProperty("/Grid", "visible", False)
    page = meshcat.StaticHtml()
    meshcat.Delete()
    return page


__all__ = [
    "Cell", "CellError", "CellObject", "RobotPlant", "build_plant", "bundled_cells", "cell_frame",
    "collision_checker", "default_link_radii", "joint_origins", "load_cell", "meshcat_static_html", "meshcat_view",
    "parse_cell", "place_cell",
    "plant_positions", "render_image", "render_png", "robot_urdf", "UrdfNames", "ROS_INDUSTRIAL_NAMES",
]
