"""The calibration's model: its parameters, state, prediction and Jacobian columns.

The measurement model is the one the product predicts with (robots.error_model): the rigid DH
chain at the effective joint angles q + joint_map^-1 (gear(theta) + c * tau(q)), the measured
point at a per-target offset in the flange frame, the base anywhere in the tracker (world)
frame, one base frame per tracker station. Here: the layers and their parameters (``Param``,
``candidate_parameters``), the state a fit moves (``ModelState``, ``apply_step``), the
predicted positions and poses (``predict``, ``pose_rows``) with their analytic Jacobian
(``predict_and_jacobian``, ``model_parameter_columns``), and the closed-form start
(``initial_state``, ``initial_frames``). The fit (compensation.calibration.fitting) and the
calibration's pipeline (compensation.calibration.pipeline) use it; the fusion
(compensation.fusion) uses it too.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from compensation.calibration.kernels import (COLUMN_BACKLASH, COLUMN_CHART, COLUMN_COMPLIANCE, COLUMN_GEAR,
                                               joint_deflection, parameter_columns)
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from robots.description import Robot
from robots.error_model import GEAR_HIGH_ORDERS, GEAR_HIGH_TERMS, GEAR_ORDERS, GEAR_TERMS, ErrorTerms, \
    backlash_offset, error_terms_of, gear_basis, gravity_torques, thermal_positions
from robots.kinematics import JOINT_PARAMETERS, flange_and_identification_jacobian, flange_pose, link_frames
from robots.transforms import fit_rigid_transform, matrix_to_rotvec, rotvec_to_matrix

class CalibrationError(ValueError):
    """Data that cannot calibrate the requested model; the message gives the numbers."""


LAYERS = ("geometry", "compliance", "gear", "gear_high", "backlash", "thermal")
# the camera + IMU fusion's candidate layers (compensation.fusion): all but thermal
# (its k-fold selection over the stops keeps them only when they lower the held-out error)
FUSION_LAYERS = ("geometry", "compliance", "gear", "gear_high", "backlash")
# layers that extend others (gear_high: gear; thermal: the lengths): the layer selection judges them first
EXTENSION_LAYERS = ("gear_high", "thermal")
# layers let go first when the data cannot support the whole requested model
REDUCTION_ORDER = ("thermal", "backlash", "gear_high", "gear", "compliance", "geometry")
GROUPS = ("base", "tool") + LAYERS  # what --only may name
DEG = np.pi / 180.0
DEG_PER_KNM = DEG * 1e-3  # compliance unit of the model files: deg/kNm in rad/(N m)

# priority of the pivoted QR: where columns cannot be separated, the higher one is kept
_PRIORITY = {"frame": 1e6, "joint": 1e3, "joint_low": 1.0, "compliance": 1e-3, "gear": 1e-3, "backlash": 1e-3,
             "gear_high": 1e-4, "thermal": 1e-3}

@dataclass(frozen=True)
class Param:
    """One identification parameter: its name, group and where it lives in the model."""

    name: str
    group: str  # joint, base, target, compliance, gear, gear_high, backlash, thermal
    layer: str  # frames, geometry, compliance, gear, gear_high, backlash, thermal
    index: int  # joint/base: column of the kinematic chart; target: 3 k + axis; compliance: joint; gear, gear_high:
    # 4 i + term; thermal: 0
    kind: str  # length, angle, compliance, gear, backlash, thermal
    priority: float = 1.0


def parallel_joints(robot: Robot, tolerance: float = 1e-3) -> list[int]:
    """Joints (0-based) whose axis is parallel to the next one's, where Hayati beta replaces d."""
    s = np.abs(np.sin(robot.alpha))
    if robot.convention == "dh":
        return [i for i in range(robot.n_joints - 1) if s[i] < tolerance]
    return [i for i in range(1, robot.n_joints) if s[i] < tolerance]


def target_parameter_names(target_names: tuple[str, ...]) -> list[str]:
    names = []
    for k, t in enumerate(target_names):
        prefix = "tool" if k == 0 else f"target_{t}"
        names += [f"{prefix}_tx", f"{prefix}_ty", f"{prefix}_tz"]
    return names


def candidate_parameters(robot: Robot, target_names: tuple[str, ...], layers: tuple[str, ...],
                         frames: tuple[str, ...] = ("base", "tool"), orientation: bool = False,
                         n_stations: int = 1) -> list[Param]:
    """Every parameter the requested layers could identify, before the identifiability analysis.

    orientation: the rows measure the tool's orientation too (6-DoF), so the tool frame's
    rotation is identified (tool_rx, tool_ry, tool_rz, about the tool axes). n_stations: one
    base frame per tracker placement; the base_* parameters are the first station's, the
    others' are station_<k>_*."""
    n = robot.n_joints
    parallel = parallel_joints(robot)
    params: list[Param] = []
    if "base" in frames:
        for k, p in enumerate(("tx", "ty", "tz", "rx", "ry", "rz")):
            params.append(Param(f"base_{p}", "base", "frames", 5 * n + k, "length" if k < 3 else "angle",
                                _PRIORITY["frame"]))
        for st in range(1, n_stations):
            for k, p in enumerate(("tx", "ty", "tz", "rx", "ry", "rz")):
                params.append(Param(f"station{st + 1}_{p}", "station", "frames", 6 * st + k,
                                    "length" if k < 3 else "angle", _PRIORITY["frame"]))
    if "tool" in frames:
        for j, name in enumerate(target_parameter_names(target_names)):
            params.append(Param(name, "target", "frames", j, "length", _PRIORITY["frame"]))
        if orientation:
            for k, p in enumerate(("rx", "ry", "rz")):
                params.append(Param(f"tool_{p}", "tool_rot", "frames", 5 * n + 9 + k, "angle", _PRIORITY["frame"]))
    if "geometry" in layers:
        for i in range(n):
            for j, p in enumerate(JOINT_PARAMETERS):
                if p == "beta" and i not in parallel:
                    continue
                low = p == "d" and i in parallel
                params.append(Param(f"{p}{i + 1}", "joint", "geometry", 5 * i + j,
                                    "length" if p in ("a", "d") else "angle",
                                    _PRIORITY["joint_low" if low else "joint"]))
    if "compliance" in layers:
        for i in range(n):
            params.append(Param(f"c{i + 1}", "compliance", "compliance", i, "compliance", _PRIORITY["compliance"]))
    if "gear" in layers:
        for i in range(n):
            for k, t in enumerate(GEAR_TERMS):
                params.append(Param(f"gear{i + 1}_{t}", "gear", "gear", 4 * i + k, "gear", _PRIORITY["gear"]))
    if "gear_high" in layers:
        for i in range(n):
            for k, t in enumerate(GEAR_HIGH_TERMS):
                params.append(Param(f"gear{i + 1}_{t}", "gear_high", "gear_high", 4 * i + k, "gear",
                                    _PRIORITY["gear_high"]))
    if "backlash" in layers:
        for i in range(n):
            params.append(Param(f"backlash{i + 1}", "backlash", "backlash", i, "backlash", _PRIORITY["backlash"]))
    if "thermal" in layers:
        params.append(Param("cte", "thermal", "thermal", 0, "thermal", _PRIORITY["thermal"]))
    return params


# --------------------------------------------------------------------------- model


@dataclass
class ModelState:
    """The model being identified: rigid geometry (with base and tool), target offsets, error
    terms (compliance, gear and backlash; the offsets stand for the terms' targets)."""

    robot: Robot
    offsets: np.ndarray  # (K, 3) target points in the flange frame, m; offsets[0] is robot.tool's translation
    terms: ErrorTerms
    target_names: tuple[str, ...] | None = None  # names of the offsets' rows
    stations: np.ndarray | None = None  # (S, 4, 4) station k's frame <- station 0's (robot.base's world); [0] = I

    def copy(self) -> "ModelState":
        return ModelState(self.robot, self.offsets.copy(), self.terms.copy(), self.target_names,
                          None if self.stations is None else self.stations.copy())

    def station_frames(self, data: "Measurements") -> np.ndarray | None:
        """(N, 4, 4) per row: its station's frame from station 0's, or None when all rows are station 0."""
        if self.stations is None or not np.any(data.station):
            return None
        return self.stations[data.station]

    def target_index(self, data: "Measurements") -> np.ndarray:
        """Row of offsets for each measurement: by name when the data names its targets differently."""
        if self.target_names is None or not data.named_targets or tuple(data.target_names) == self.target_names:
            return data.target
        known = {t: k for k, t in enumerate(self.target_names)}
        missing = [t for t in data.target_names if t not in known]
        if missing:
            raise CalibrationError(f"unknown target '{missing[0]}' (the model has: {', '.join(self.target_names)})")
        return np.array([known[t] for t in data.target_names], dtype=int)[data.target]

    def effective_angles(self, data: "Measurements", tau: np.ndarray | None, high: bool = False):
        """Controller angles the rigid chain sees: deflection (gear, compliance) and backlash applied;
        the gear basis (high: with the higher harmonics)."""
        delta, basis = _deflection(self, data.q, tau, high)
        q_eff = data.q + self.robot.controller_angles(delta)
        if np.any(self.terms.backlash):
            q_eff = q_eff + backlash_offset(self.terms.backlash, data.direction)
        return q_eff, basis


def same_values(a: ModelState, b: ModelState) -> bool:
    """Whether two models have the same geometry (the same robot), targets, stations and error terms: the same
    values, as predictions see them."""
    ta, tb = a.terms, b.terms
    return a.robot is b.robot and a.target_names == b.target_names and np.array_equal(a.offsets, b.offsets) and \
        all(np.array_equal(getattr(ta, k), getattr(tb, k)) for k in ("compliance", "gear", "gear_high", "backlash")) \
        and ta.cte == tb.cte and ta.reference_c == tb.reference_c and \
        ((a.stations is None and b.stations is None) or
         (a.stations is not None and b.stations is not None and np.array_equal(a.stations, b.stations)))


def _with_tool(robot: Robot, offset: np.ndarray) -> Robot:
    """The robot with its tool point moved to offset (flange frame); the payload stays where it is on the flange
    (its centre of mass is given in the tool frame, so it is re-expressed)."""
    T = robot.tool.copy()
    T[:3, 3] = offset
    com = robot.payload_com + robot.tool[:3, :3].T @ (robot.tool[:3, 3] - T[:3, 3])
    return dataclasses.replace(robot, tool=T, payload_com=com)


_BASIS_MEMO: dict = {}  # (the rows' angles, joint_map, orders) -> their gear basis, the last _BASIS_MEMO_SIZE
_BASIS_MEMO_SIZE = 8
_BASIS_LAST: list = [None]  # (q, a copy of its values, joint_map, orders, basis) of the last call


def _gear_basis_of(robot: Robot, q: np.ndarray, orders: tuple[int, ...]) -> np.ndarray:
    """gear_basis of the model angles at controller angles q (N, n), read-only: remembered for the last few sets of
    rows (by their bytes: a fit and its folds predict the same rows at every step, and the basis depends on the
    angles and the joint_map alone)."""
    q = np.ascontiguousarray(q, dtype=float)
    joint_map, orders = np.asarray(robot.joint_map).tobytes(), tuple(orders)
    last = _BASIS_LAST[0]  # the same rows as the last call (the same array, its values unchanged): no hash
    if last is not None and last[0] is q and last[2] == joint_map and last[3] == orders and np.array_equal(q, last[1]):
        return last[4]
    key = (q.shape, hashlib.blake2b(q.tobytes(), digest_size=16).digest(), joint_map, orders)
    basis = _BASIS_MEMO.pop(key, None)
    if basis is None:
        basis = gear_basis(robot.model_angles(q), orders)
        basis.setflags(write=False)
        if len(_BASIS_MEMO) >= _BASIS_MEMO_SIZE:
            _BASIS_MEMO.pop(next(iter(_BASIS_MEMO)))
    _BASIS_MEMO[key] = basis  # the most recent last
    _BASIS_LAST[0] = (q, q.copy(), joint_map, orders, basis)
    return basis


def _deflection(state: ModelState, q: np.ndarray, tau: np.ndarray | None, high: bool = False):
    """Model-space joint deflection (N, n) and the gear basis (N, n, 4) at commanded angles q, or
    (N, n, 8) with the higher harmonics (orders 3 and 4) when the model has them or high is set
    (kernels.joint_deflection)."""
    terms = state.terms
    high = high or bool(np.any(terms.gear_high))
    basis = _gear_basis_of(state.robot, q, GEAR_ORDERS + GEAR_HIGH_ORDERS if high else GEAR_ORDERS)
    f64 = np.float64
    delta = joint_deflection(basis, np.ascontiguousarray(terms.gear, f64), np.ascontiguousarray(terms.gear_high, f64),
                             np.ascontiguousarray(terms.compliance, f64),
                             np.zeros((0, basis.shape[1])) if tau is None else np.ascontiguousarray(tau, f64))
    return delta, basis


def _torques(state: ModelState, q: np.ndarray, needed: bool) -> np.ndarray | None:
    robot = state.robot
    if not needed or not (robot.has_masses or robot.payload_mass > 0):
        return None
    return gravity_torques(robot, q)


def predict(state: ModelState, data: Measurements, tau: np.ndarray | None = None) -> np.ndarray:
    """Predicted positions of every row's target, (N, 3) m. tau: gravity torques if known."""
    return predict_pose(state, data, tau, rotation=False)[0]


def predict_pose(state: ModelState, data: Measurements, tau: np.ndarray | None = None, rotation: bool = True):
    """Predicted positions (N, 3) m of every row's target, in its station's frame, and the tool
    frame's orientation (N, 3, 3) (None when rotation is False: positions alone)."""
    robot = state.robot
    if tau is None:
        tau = _torques(state, data.q, bool(np.any(state.terms.compliance)))
    q_eff, _ = state.effective_angles(data, tau)
    F = flange_pose(robot, q_eff)
    p = np.einsum("nij,nj->ni", F[:, :3, :3], state.offsets[state.target_index(data)]) + F[:, :3, 3]
    p = thermal_positions(robot, p, state.terms.thermal_scale(data.temperature))
    R = F[:, :3, :3] @ robot.tool[:3, :3] if rotation else None
    S = state.station_frames(data)
    if S is not None:
        p = np.einsum("nij,nj->ni", S[:, :3, :3], p) + S[:, :3, 3]
        R = S[:, :3, :3] @ R if rotation else None
    return p, R


def _rotation_residual(R_meas: np.ndarray, R_pred: np.ndarray) -> np.ndarray:
    """(N, 3) world rotation vectors log(R_meas R_pred^T), rad."""
    return matrix_to_rotvec(R_meas @ np.swapaxes(R_pred, 1, 2))


def uses_orientation(data: Measurements) -> bool:
    """Orientation rows enter the fit when measured for a single target (the tool frame's)."""
    return data.orientation is not None and len(data.target_names) == 1


def pose_rows(state: ModelState, data: Measurements, params: list[Param], tau: np.ndarray | None = None,
              jacobian: bool = True):
    """Residuals measured - predicted (N, m) and their Jacobian d predicted / d params (N, m, P):
    m = 3 (positions, m) or 6 (positions, then the orientation's world rotation vector, rad)
    when the rows measure orientation (uses_orientation)."""
    six = uses_orientation(data)
    if not jacobian:
        p, R = predict_pose(state, data, tau, rotation=six)
        e = data.p - p
        return (np.concatenate([e, _rotation_residual(data.orientation, R)], axis=1) if six else e), None
    if not six:
        p, J = predict_and_jacobian(state, data, params, tau)
        return data.p - p, J
    p, J, R = predict_and_jacobian(state, data, params, tau, orientation=True)
    return np.concatenate([data.p - p, _rotation_residual(data.orientation, R)], axis=1), J


def predict_and_jacobian(state: ModelState, data: Measurements, params: list[Param],
                         tau: np.ndarray | None = None, orientation: bool = False):
    """Predicted positions (N, 3) and their derivatives w.r.t. params (N, 3, P).

    The compliance columns are J_theta,i * tau_i (the torques' own, second-order dependence
    on the geometry is left out); tau: gravity torques at data.q if already computed.
    orientation: also the tool frame's orientation, and 6 Jacobian rows (positions, then the
    world rotation vector): returns (positions, J (N, 6, P), rotations (N, 3, 3))."""
    robot = state.robot
    if tau is None:
        need_tau = any(p.group == "compliance" for p in params) or bool(np.any(state.terms.compliance))
        tau = _torques(state, data.q, need_tau)
    q_eff, basis = state.effective_angles(data, tau, high=any(p.group == "gear_high" for p in params))
    target = state.target_index(data)
    # one pass down the chain: the flange frames and the chart Jacobian of every row's own target point
    F, J_chart = flange_and_identification_jacobian(robot, q_eff, state.offsets[target],
                                                    orientation=orientation)
    positions = np.einsum("nij,nj->ni", F[:, :3, :3], state.offsets[target]) + F[:, :3, 3]
    J = model_parameter_columns(J_chart, params, robot, tau, basis, data.direction)
    for c, p in enumerate(params):
        if p.group == "target":
            k, axis = divmod(p.index, 3)
            rows = target == k
            J[rows, :3, c] = F[rows, :3, axis]
        elif p.group == "thermal":  # the point moves away from the base origin by cte (T - T_ref)
            J[:, :3, c] = (data.temperature - state.terms.reference_c)[:, None] * (positions - robot.base[:3, 3])
    # thermal growth (the other columns' own factor 1 + cte dT, a few 1e-5, is left out)
    positions = thermal_positions(robot, positions, state.terms.thermal_scale(data.temperature))
    R = F[:, :3, :3] @ robot.tool[:3, :3] if orientation else None
    S = state.station_frames(data)
    if S is not None:  # rows of other stations: everything seen through that station's frame
        Rs = S[:, :3, :3]
        positions = np.einsum("nij,nj->ni", Rs, positions) + S[:, :3, 3]
        R = Rs @ R if orientation else None
        J[:, :3] = np.einsum("nij,njp->nip", Rs, J[:, :3])
        if orientation:
            J[:, 3:] = np.einsum("nij,njp->nip", Rs, J[:, 3:])
    for c, p in enumerate(params):
        if p.group == "station":
            st, k = divmod(p.index, 6)
            rows = data.station == st
            axis = np.zeros(3)
            axis[k % 3] = 1.0
            if k < 3:
                J[rows, :3, c] = axis
            else:
                J[rows, :3, c] = np.cross(axis, positions[rows])
                if orientation:
                    J[rows, 3:, c] = axis
    if orientation:
        return positions, J, R
    return positions, J


MODEL_GROUPS = ("joint", "base", "compliance", "gear", "gear_high", "backlash", "thermal")  # the robot model's parameters


def model_parameter_columns(J_chart: np.ndarray, params: list[Param], robot: Robot, tau: np.ndarray | None,
                            basis: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """The Jacobian (N, m, P) of a pose quantity w.r.t. params, filled in the columns of the
    robot model's parameters (MODEL_GROUPS) from the chart Jacobian J_chart (N, m, 5 n + 12 ...)
    of robots.kinematics.identification_jacobian at the effective angles, and zero in the
    others (targets, hand-eye, time: their callers fill them). Compliance and gear act
    through the joint angle (their columns are the theta column times the torque tau (N, n)
    or the gear basis (N, n, 4)); backlash shifts the controller angle by -width / 2 times
    the direction (N, n) each joint last moved."""
    N, n = len(J_chart), robot.n_joints
    kind = np.zeros(len(params), dtype=np.int64)
    index = np.zeros(len(params), dtype=np.int64)
    term = np.zeros(len(params), dtype=np.int64)
    for c, p in enumerate(params):
        if p.group in ("joint", "base", "tool_rot"):
            kind[c], index[c] = COLUMN_CHART, p.index
        elif p.group == "compliance":
            kind[c], index[c] = COLUMN_COMPLIANCE, p.index
        elif p.group in ("gear", "gear_high"):  # gear_high: basis columns 4..7, orders 3 and 4
            kind[c] = COLUMN_GEAR
            index[c], term[c] = divmod(p.index, 4)
            term[c] += 4 if p.group == "gear_high" else 0
        elif p.group == "backlash":
            kind[c], index[c] = COLUMN_BACKLASH, p.index
    f64 = np.float64
    return parameter_columns(np.ascontiguousarray(J_chart, f64), kind, index, term,
                             np.zeros((N, n)) if tau is None else np.ascontiguousarray(tau, f64),
                             np.ascontiguousarray(basis, f64),
                             np.zeros((N, n)) if direction is None else np.ascontiguousarray(direction, f64),
                             np.ascontiguousarray(robot.joint_map, f64))


def apply_step(state: ModelState, params: list[Param], step: np.ndarray) -> ModelState:
    """The state with a parameter step applied in the chart of predict_and_jacobian."""
    from robots.kinematics import apply_parameter_update  # noqa: PLC0415

    robot = state.robot
    n = robot.n_joints
    chart = np.zeros(5 * n + 12)
    out = state.copy()
    station_step = {}
    for p, d in zip(params, step):
        if p.group in ("joint", "base", "tool_rot"):
            chart[p.index] += d
        elif p.group == "station":
            st, k = divmod(p.index, 6)
            station_step.setdefault(st, np.zeros(6))[k] += d
        elif p.group == "target":
            k, axis = divmod(p.index, 3)
            out.offsets[k, axis] += d
        elif p.group == "compliance":
            out.terms.compliance[p.index] += d
        elif p.group == "backlash":
            out.terms.backlash[p.index] += d
        elif p.group == "gear":
            out.terms.gear.flat[p.index] += d
        elif p.group == "gear_high":
            out.terms.gear_high.flat[p.index] += d
        elif p.group == "thermal":
            out.terms.cte += d
        else:
            raise ValueError(f"apply_step: parameter {p.name} of group '{p.group}' is not one of the model's "
                             f"({', '.join(MODEL_GROUPS + ('target',))})")
    if np.any(chart):
        robot = apply_parameter_update(robot, chart)
    out.robot = _with_tool(robot, out.offsets[0])
    for st, d in station_step.items():
        T = out.stations[st]
        Rd = rotvec_to_matrix(d[3:])
        out.stations[st] = np.block([[Rd @ T[:3, :3], (Rd @ T[:3, 3] + d[:3])[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    return out


def initial_state(robot: Robot, data: Measurements) -> ModelState:
    """The starting model: the description's geometry and terms, targets at their known or nominal offsets."""
    terms = error_terms_of(robot)
    offsets = np.array([terms.targets.get(name, robot.tool[:3, 3]) for name in data.target_names],
                       dtype=float).reshape(-1, 3)
    return ModelState(_with_tool(robot, offsets[0]), offsets,
                      ErrorTerms(terms.compliance, terms.gear, backlash=terms.backlash, gear_high=terms.gear_high,
                                 cte=terms.cte, reference_c=terms.reference_c), tuple(data.target_names))


# --------------------------------------------------------------------------- initialisation and checks


def initial_frames(state: ModelState, data: Measurements, sigma: np.ndarray | None = None,
                   fit_base: bool = True, fit_targets: bool = True, iterations: int = 30) -> ModelState:
    """Closed-form base frame (weighted Kabsch) alternated with linear target offsets.

    measured p = R_base (R_flange,i o_k + t_flange,i) + t_base, flange poses in the robot's
    base frame from the model's kinematics (with its error terms).
    """
    robot = state.robot
    w = np.ones(len(data)) if sigma is None else 1.0 / sigma ** 2
    tau = _torques(state, data.q, bool(np.any(state.terms.compliance)))
    q_eff, _ = state.effective_angles(data, tau)
    F = link_frames(dataclasses.replace(robot, base=np.eye(4)), q_eff)[:, -1]  # flange in the base frame
    Rf, tf = F[:, :3, :3], F[:, :3, 3]
    S = data.n_stations
    # station k's robot base: the given one where known (state.stations), else fitted
    bases = np.empty((S, 4, 4))
    for st in range(S):
        known = state.stations[st] if state.stations is not None and st < len(state.stations) else np.eye(4)
        bases[st] = known @ robot.base
    offsets = state.offsets.copy()
    present = [st for st in range(S) if np.any(data.station == st)]
    for _ in range(iterations):
        previous = (bases.copy(), offsets.copy())
        if fit_base:
            x = np.einsum("nij,nj->ni", Rf, offsets[data.target]) + tf
            for st in present:
                rows = data.station == st
                bases[st], _ = fit_rigid_transform(x[rows], data.p[rows], w[rows])
        if fit_targets:
            Rb, tb = bases[data.station, :3, :3], bases[data.station, :3, 3]
            for k in range(len(data.target_names)):
                rows = data.target == k
                if not np.any(rows):
                    continue
                A = Rb[rows] @ Rf[rows]  # (m, 3, 3)
                b = data.p[rows] - tb[rows] - np.einsum("nij,nj->ni", Rb[rows], tf[rows])
                sw = np.sqrt(w[rows])[:, None]
                offsets[k] = np.linalg.lstsq((A * sw[:, :, None]).reshape(-1, 3), (b * sw).reshape(-1), rcond=None)[0]
        if not (fit_base and fit_targets):
            break
        change = np.abs(bases[:, :3, 3] - previous[0][:, :3, 3]).max() + np.abs(offsets - previous[1]).max()
        if change < 1e-10:
            break
    out = state.copy()
    tool = robot.tool.copy()
    if fit_targets and uses_orientation(data):  # the tool frame's rotation: chordal mean of R_flange^T R_measured
        M = np.einsum("nji,njk->ik", bases[data.station, :3, :3] @ Rf, data.orientation)
        U, _, Vt = np.linalg.svd(M)
        tool[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out.robot = _with_tool(dataclasses.replace(robot, base=bases[0], tool=tool), offsets[0])
    out.offsets = offsets
    if S > 1:
        out.stations = np.stack([bases[st] @ np.linalg.inv(bases[0]) for st in range(S)])
    return out
