"""Robot descriptions: the YAML schema of DESIGN.md section 3, loaded into SI arrays.

A description file is also the format of a calibrated model: identified extras
(compliance, gear terms, targets, backlash, calibration metadata) live under keys of their own
and every command that loads a robot accepts them.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .transforms import xyz_rpy_to_transform, transform_to_xyz_rpy


class DescriptionError(ValueError):
    """A robot description that cannot be used; the message names the file and the field."""


LENGTH_UNITS = {"mm": 1e-3, "m": 1.0}
ANGLE_UNITS = {"deg": np.pi / 180.0, "rad": 1.0}
CONVENTIONS = ("dh", "mdh")

REQUIRED_TOP = ("name", "convention", "units", "joints")
OPTIONAL_TOP = (
    "vendor", "model", "payload", "joint_map", "base", "tool", "repeatability_mm",
    "source", "notes", "max_reach_mm",
    # identified extras written by calibration; each has its own reader in the error model
    "compliance", "gear", "targets", "backlash", "calibration", "residual_gp",
)
# carried through load and save unchanged; the error model reads the identified ones
EXTRA_KEYS = ("compliance", "gear", "targets", "backlash", "calibration", "notes", "max_reach_mm", "residual_gp")
JOINT_REQUIRED = ("a", "alpha", "d", "theta_offset", "min", "max")
JOINT_OPTIONAL = ("beta", "max_velocity", "max_acceleration", "mass", "com", "radius")
FRAME_KEYS = ("xyz", "rpy")


@dataclass
class Robot:
    """A serial robot in SI units: lengths in m, angles in rad, model (DH) joint angles.

    Controller angles, as the pendant shows them, map onto the DH chain by
    ``q_model = joint_map @ q_controller``; every file carries controller angles.
    """

    name: str
    convention: str
    a: np.ndarray
    alpha: np.ndarray
    d: np.ndarray
    theta_offset: np.ndarray
    beta: np.ndarray
    q_min: np.ndarray  # controller angles, rad
    q_max: np.ndarray
    joint_map: np.ndarray = None
    base: np.ndarray = field(default_factory=lambda: np.eye(4))
    tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    vendor: str = ""
    model: str = ""
    max_velocity: np.ndarray | None = None  # rad/s, controller axes
    max_acceleration: np.ndarray | None = None  # rad/s^2
    link_mass: np.ndarray | None = None  # kg, link moved by joint i
    link_com: np.ndarray | None = None  # (n, 3) m, in the frame after joint i's DH transform
    link_radius: np.ndarray | None = None  # m, collision capsule radius (optional override)
    payload_mass: float = 0.0
    payload_com: np.ndarray = field(default_factory=lambda: np.zeros(3))  # in the tool frame
    repeatability_mm: float = 0.0
    source: str = ""
    extras: dict[str, Any] = field(default_factory=dict)
    path: str = "<memory>"

    def __post_init__(self):
        n = len(self.a)
        if self.joint_map is None:
            self.joint_map = np.eye(n)
        if self.max_velocity is None:
            self.max_velocity = np.full(n, np.deg2rad(180.0))
        if self.max_acceleration is None:
            self.max_acceleration = 3.0 * np.asarray(self.max_velocity)

    @property
    def n_joints(self) -> int:
        return len(self.a)

    @property
    def has_masses(self) -> bool:
        return self.link_mass is not None and np.any(self.link_mass > 0)

    def model_angles(self, q_controller: np.ndarray) -> np.ndarray:
        return np.asarray(q_controller, dtype=float) @ self.joint_map.T

    def controller_angles(self, q_model: np.ndarray) -> np.ndarray:
        return np.asarray(q_model, dtype=float) @ np.linalg.inv(self.joint_map).T

    def within_limits(self, q_controller: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = np.asarray(q_controller, dtype=float)
        return np.all((q >= self.q_min + margin) & (q <= self.q_max - margin), axis=-1)

    def copy(self) -> "Robot":
        return copy.deepcopy(self)

    def replace(self, **changes) -> "Robot":
        return dataclasses.replace(self.copy(), **changes)

    def reach(self) -> float:
        """Sum of link lengths: an upper bound of the distance from the first axis to the flange."""
        return float(np.sum(np.abs(self.a)) + np.sum(np.abs(self.d[1:])) + np.linalg.norm(self.tool[:3, 3]))


def bundled_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("robots").joinpath("library").iterdir()
                  if p.name.endswith(".yaml"))


def bundled_path(name: str) -> Path:
    return Path(str(resources.files("robots").joinpath("library", f"{name}.yaml")))


def load_robot(name_or_path: str | Path) -> Robot:
    """Load a bundled robot by name, or any description / calibrated model YAML by path."""
    text = str(name_or_path)
    path = Path(text)
    if not path.exists():
        if text in bundled_names():
            path = bundled_path(text)
        else:
            raise DescriptionError(
                f"{text}: no such file and no bundled robot of that name "
                f"(bundled: {', '.join(bundled_names())})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DescriptionError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return parse_robot(data, str(path))


def parse_robot(data: Any, origin: str = "<memory>") -> Robot:
    def fail(where: str, why: str):
        raise DescriptionError(f"{origin}: {where}: {why}")

    if not isinstance(data, dict):
        fail("top level", "expected a mapping of keys (name, convention, units, joints, ...)")
    for key in REQUIRED_TOP:
        if key not in data:
            fail(key, "missing required key")
    for key in data:
        if key not in REQUIRED_TOP + OPTIONAL_TOP:
            fail(key, f"unknown key (allowed: {', '.join(REQUIRED_TOP + OPTIONAL_TOP)})")
    convention = data["convention"]
    if convention not in CONVENTIONS:
        fail("convention", f"'{convention}' is not one of {', '.join(CONVENTIONS)}")
    units = data["units"]
    if not isinstance(units, dict) or set(units) - {"length", "angle"}:
        fail("units", "expected {length: mm|m, angle: deg|rad}")
    if units.get("length") not in LENGTH_UNITS:
        fail("units.length", f"unknown unit '{units.get('length')}' (use mm or m)")
    if units.get("angle") not in ANGLE_UNITS:
        fail("units.angle", f"unknown unit '{units.get('angle')}' (use deg or rad)")
    L, A = LENGTH_UNITS[units["length"]], ANGLE_UNITS[units["angle"]]

    joints = data["joints"]
    if not isinstance(joints, list) or not joints:
        fail("joints", "expected a non-empty list, one row per joint")
    n = len(joints)
    cols = {k: np.zeros(n) for k in JOINT_REQUIRED + ("beta", "max_velocity", "max_acceleration", "mass", "radius")}
    com = np.zeros((n, 3))
    has = {k: False for k in JOINT_OPTIONAL}
    for i, row in enumerate(joints):
        where = f"joints[{i}] (joint {i + 1})"
        if not isinstance(row, dict):
            fail(where, "expected a mapping like {a: .., alpha: .., d: .., theta_offset: .., min: .., max: ..}")
        for k in JOINT_REQUIRED:
            if k not in row:
                fail(f"{where}.{k}", "missing required field")
        for k in row:
            if k not in JOINT_REQUIRED + JOINT_OPTIONAL:
                fail(f"{where}.{k}", f"unknown field (allowed: {', '.join(JOINT_REQUIRED + JOINT_OPTIONAL)})")
        for k in JOINT_REQUIRED + ("beta", "max_velocity", "max_acceleration", "mass", "radius"):
            if k in row:
                value = row[k]
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                    fail(f"{where}.{k}", f"expected a finite number, got {value!r}")
                cols[k][i] = float(value)
                if k in has:
                    has[k] = True
        if "com" in row:
            value = row["com"]
            if not (isinstance(value, list) and len(value) == 3
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
                fail(f"{where}.com", f"expected [x, y, z], got {value!r}")
            com[i] = np.asarray(value, dtype=float) * L
            has["com"] = True
        if cols["min"][i] > cols["max"][i]:
            fail(f"{where}.min", f"min {cols['min'][i]:g} is greater than max {cols['max'][i]:g}")
        if "mass" in row and cols["mass"][i] < 0:
            fail(f"{where}.mass", "must not be negative")
        for k in ("max_velocity", "max_acceleration", "radius"):
            if k in row and cols[k][i] <= 0:
                fail(f"{where}.{k}", "must be positive")

    joint_map = _parse_joint_map(data.get("joint_map", "identity"), n, fail)
    base = _parse_frame(data.get("base"), "base", L, A, fail)
    tool = _parse_frame(data.get("tool"), "tool", L, A, fail)

    payload_mass, payload_com = 0.0, np.zeros(3)
    if "payload" in data:
        p = data["payload"]
        if not isinstance(p, dict) or set(p) - {"mass", "com"}:
            fail("payload", "expected {mass: kg, com: [x, y, z]}")
        mass = p.get("mass", 0.0)
        if isinstance(mass, bool) or not isinstance(mass, (int, float)) or not np.isfinite(mass) or mass < 0:
            fail("payload.mass", f"expected a non-negative number of kg, got {mass!r}")
        payload_mass = float(mass)
        com_value = p.get("com", [0, 0, 0])
        if not (isinstance(com_value, list) and len(com_value) == 3
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in com_value)):
            fail("payload.com", f"expected [x, y, z], got {com_value!r}")
        payload_com = np.asarray(com_value, dtype=float) * L

    rep = data.get("repeatability_mm", 0.0)
    if not isinstance(rep, (int, float)) or rep < 0:
        fail("repeatability_mm", f"expected a non-negative number, got {rep!r}")

    extras = {k: copy.deepcopy(data[k]) for k in EXTRA_KEYS if k in data}
    return Robot(
        name=str(data["name"]), convention=convention,
        a=cols["a"] * L, alpha=cols["alpha"] * A, d=cols["d"] * L,
        theta_offset=cols["theta_offset"] * A, beta=cols["beta"] * A,
        q_min=cols["min"] * A, q_max=cols["max"] * A, joint_map=joint_map,
        base=base, tool=tool, vendor=str(data.get("vendor", "")), model=str(data.get("model", "")),
        max_velocity=cols["max_velocity"] * A if has["max_velocity"] else None,
        max_acceleration=cols["max_acceleration"] * A if has["max_acceleration"] else None,
        link_mass=cols["mass"] if has["mass"] else None,
        link_com=com if has["com"] or has["mass"] else None,
        link_radius=cols["radius"] * L if has["radius"] else None,
        payload_mass=payload_mass, payload_com=payload_com,
        repeatability_mm=float(rep), source=str(data.get("source", "")),
        extras=extras, path=origin,
    )


def _parse_joint_map(value, n, fail) -> np.ndarray:
    if value in (None, "identity"):
        return np.eye(n)
    try:
        M = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        fail("joint_map", "expected 'identity' or an N x N matrix of numbers")
    if M.shape != (n, n):
        fail("joint_map", f"expected a {n} x {n} matrix, got shape {M.shape}")
    if abs(np.linalg.det(M)) < 1e-9:
        fail("joint_map", "matrix is singular: controller angles could not be recovered")
    return M


def _parse_frame(value, key, L, A, fail) -> np.ndarray:
    if value is None:
        return np.eye(4)
    if not isinstance(value, dict) or set(value) - set(FRAME_KEYS):
        fail(key, "expected {xyz: [x, y, z], rpy: [roll, pitch, yaw]}")
    xyz = np.asarray(value.get("xyz", [0, 0, 0]), dtype=float)
    rpy = np.asarray(value.get("rpy", [0, 0, 0]), dtype=float)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        fail(f"{key}.xyz", "expected three finite numbers")
    if rpy.shape != (3,) or not np.all(np.isfinite(rpy)):
        fail(f"{key}.rpy", "expected three finite numbers")
    return xyz_rpy_to_transform(xyz * L, rpy * A)


def robot_to_dict(robot: Robot, length_unit: str = "mm", angle_unit: str = "deg") -> dict:
    """The YAML form of a robot, in the given units; extras are carried through unchanged."""
    L, A = 1.0 / LENGTH_UNITS[length_unit], 1.0 / ANGLE_UNITS[angle_unit]
    joints = []
    for i in range(robot.n_joints):
        row = {
            "a": float(robot.a[i] * L), "alpha": float(robot.alpha[i] * A), "d": float(robot.d[i] * L),
            "theta_offset": float(robot.theta_offset[i] * A),
            "min": float(robot.q_min[i] * A), "max": float(robot.q_max[i] * A),
        }
        if robot.beta[i] != 0.0:
            row["beta"] = float(robot.beta[i] * A)
        row["max_velocity"] = float(robot.max_velocity[i] * A)
        row["max_acceleration"] = float(robot.max_acceleration[i] * A)
        if robot.link_mass is not None:
            row["mass"] = float(robot.link_mass[i])
            row["com"] = [float(v * L) for v in robot.link_com[i]]
        if robot.link_radius is not None:
            row["radius"] = float(robot.link_radius[i] * L)
        joints.append(row)
    out: dict[str, Any] = {"name": robot.name}
    if robot.vendor:
        out["vendor"] = robot.vendor
    if robot.model:
        out["model"] = robot.model
    out["convention"] = robot.convention
    out["units"] = {"length": length_unit, "angle": angle_unit}
    out["joints"] = joints
    if robot.payload_mass or np.any(robot.payload_com):
        out["payload"] = {"mass": float(robot.payload_mass), "com": [float(v * L) for v in robot.payload_com]}
    if not np.allclose(robot.joint_map, np.eye(robot.n_joints)):
        out["joint_map"] = robot.joint_map.tolist()
    for key, T in (("base", robot.base), ("tool", robot.tool)):
        xyz, rpy = transform_to_xyz_rpy(T)
        out[key] = {"xyz": [float(v * L) for v in xyz], "rpy": [float(v * A) for v in rpy]}
    out["repeatability_mm"] = float(robot.repeatability_mm)
    if robot.source:
        out["source"] = robot.source
    out.update(copy.deepcopy(robot.extras))
    return out


def save_robot(robot: Robot, path: str | Path) -> None:
    from .io import atomic_write_text  # noqa: PLC0415  (io sits beside, imported late to stay light)
    atomic_write_text(Path(path), yaml.safe_dump(robot_to_dict(robot), sort_keys=False))
