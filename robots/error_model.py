"""Non-geometric error terms and the full forward model that uses them.

The same model serves the simulated true robot and a calibrated model, so a model
identified from measurements predicts with exactly the mechanism that made them:

- joint compliance: the joint deflects by compliance_i * tau_i, tau the gravity torque
  on joint i (link masses and payload; Drake's generalized gravity force convention);
- gear transmission error: delta_i = c1 cos(theta) + s1 sin(theta) + c2 cos(2 theta)
  + s2 sin(2 theta), theta the model joint angle; optionally higher harmonics
  (``gear_high``: c3 cos(3 theta) + s3 sin(3 theta) + c4 cos(4 theta) + s4 sin(4 theta));
- thermal growth: every length of the arm (DH a, d and the tool point) grows by
  cte (T - T_ref), T the row's temperature, so the tool point moves away from the base
  origin by that fraction (one expansion coefficient for the arm); applied only where a
  temperature is given;
- backlash: a dead band of width w_i per controller axis; at rest the joint sits half a
  band behind the direction s_i = +-1 it last moved: q_actual = q_cmd - w_i s_i / 2
  (:func:`backlash_offset`; s_i from the order the poses are visited in,
  :func:`last_move_directions`, or a play operator's state in [-1, 1]). It needs the
  motion's history, so it is applied only where a direction is given.

Deflections are in model (DH) joint space. Gravity torques are computed here in batched
numpy (sum over the links outboard of each joint of m g . (z_i x (c_j - o_i))) because
the correction loop needs them for 1e5 poses at once; tests check them against Drake's
MultibodyPlant.CalcGravityGeneralizedForces on the generated plant.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robots.description import Robot
from robots.kinematics import (_BLOCK, _as_configurations, _blocks, _chain, _cos_sin, _jacobian_block,
                               _model_theta, link_frames)

GRAVITY = np.array([0.0, 0.0, -9.81])
ARCSEC = np.pi / (180.0 * 3600.0)
GEAR_TERMS = ("cos1", "sin1", "cos2", "sin2")
GEAR_HIGH_TERMS = ("cos3", "sin3", "cos4", "sin4")
GEAR_ORDERS, GEAR_HIGH_ORDERS = (1, 2), (3, 4)
PPM = 1e-6


ERROR_KEYS = ("compliance", "gear", "gear_high", "thermal", "targets", "backlash")  # extras ErrorTerms reads and writes


@dataclass
class ErrorTerms:
    """Compliance (rad/(N m)), gear harmonics (rad) and backlash (rad) per joint; zeros mean "not modelled"."""

    compliance: np.ndarray
    gear: np.ndarray  # (n, 4): cos1, sin1, cos2, sin2
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # extra tool points, flange frame, m
    backlash: np.ndarray | None = None  # (n,) dead-band width per controller axis, rad (None: zeros)
    gear_high: np.ndarray | None = None  # (n, 4): cos3, sin3, cos4, sin4, rad (None: zeros)
    cte: float = 0.0  # thermal expansion of the arm's lengths, 1/K (0: not modelled)
    reference_c: float = 20.0  # temperature (deg C) at which the lengths are the model's

    def __post_init__(self):
        if self.backlash is None:
            self.backlash = np.zeros(len(self.compliance))
        if self.gear_high is None:
            self.gear_high = np.zeros((len(self.compliance), len(GEAR_HIGH_TERMS)))

    @classmethod
    def zeros(cls, n_joints: int) -> "ErrorTerms":
        return cls(np.zeros(n_joints), np.zeros((n_joints, 4)))

    def copy(self) -> "ErrorTerms":
        return ErrorTerms(self.compliance.copy(), self.gear.copy(), dict(self.targets), self.backlash.copy(),
                          self.gear_high.copy(), self.cte, self.reference_c)

    @property
    def is_zero(self) -> bool:
        return not (np.any(self.compliance) or np.any(self.gear) or np.any(self.backlash) or np.any(self.gear_high)
                    or self.cte != 0.0)

    def thermal_scale(self, temperature: np.ndarray | None) -> np.ndarray | None:
        """(N,) growth factor - 1 of the arm's lengths at these temperatures (deg C), or None (no thermal term
        or no temperature)."""
        if temperature is None or self.cte == 0.0:
            return None
        return self.cte * (np.asarray(temperature, dtype=float) - self.reference_c)

    def to_extras(self) -> dict:
        out = {}
        if np.any(self.compliance):
            out["compliance"] = {"unit": "deg/kNm", "values": [float(v) for v in np.rad2deg(self.compliance) * 1e3]}
        if np.any(self.gear):
            out["gear"] = {"unit": "arcsec", "terms": list(GEAR_TERMS),
                           "values": [[float(v) for v in row] for row in self.gear / ARCSEC]}
        if np.any(self.gear_high):
            out["gear_high"] = {"unit": "arcsec", "terms": list(GEAR_HIGH_TERMS),
                                "values": [[float(v) for v in row] for row in self.gear_high / ARCSEC]}
        if self.cte != 0.0:
            out["thermal"] = {"cte_ppm_per_k": float(self.cte / PPM), "reference_c": float(self.reference_c)}
        if self.targets:
            out["targets"] = {name: {"xyz_mm": [float(v) for v in 1e3 * np.asarray(p)]} for name, p in self.targets.items()}
        if np.any(self.backlash):
            out["backlash"] = {"unit": "deg", "width": [float(v) for v in np.rad2deg(self.backlash)]}
        return out


def error_terms_of(robot: Robot) -> ErrorTerms:
    """The error terms a (calibrated) robot description carries under its extra keys."""
    n = robot.n_joints
    terms = ErrorTerms.zeros(n)
    comp = robot.extras.get("compliance")
    if comp is not None:
        values = np.asarray(comp.get("values", []), dtype=float)
        if comp.get("unit") != "deg/kNm" or values.shape != (n,):
            raise ValueError(f"{robot.path}: compliance: expected {{unit: deg/kNm, values: [{n} numbers]}}")
        terms.compliance = np.deg2rad(values) * 1e-3
    gear = robot.extras.get("gear")
    if gear is not None:
        values = np.asarray(gear.get("values", []), dtype=float)
        if gear.get("unit") != "arcsec" or values.shape != (n, 4):
            raise ValueError(f"{robot.path}: gear: expected {{unit: arcsec, values: {n} rows of [cos1, sin1, cos2, sin2]}}")
        terms.gear = values * ARCSEC
    high = robot.extras.get("gear_high")
    if high is not None:
        values = np.asarray(high.get("values", []) if isinstance(high, dict) else [], dtype=float)
        if not isinstance(high, dict) or high.get("unit") != "arcsec" or values.shape != (n, 4):
            raise ValueError(f"{robot.path}: gear_high: expected {{unit: arcsec, values: {n} rows of "
                             "[cos3, sin3, cos4, sin4]}")
        terms.gear_high = values * ARCSEC
    thermal = robot.extras.get("thermal")
    if thermal is not None:
        try:
            terms.cte = float(thermal["cte_ppm_per_k"]) * PPM
            terms.reference_c = float(thermal["reference_c"])
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{robot.path}: thermal: expected {{cte_ppm_per_k: number, reference_c: number}}") from None
        if not (np.isfinite(terms.cte) and np.isfinite(terms.reference_c)):
            raise ValueError(f"{robot.path}: thermal: cte_ppm_per_k and reference_c must be finite numbers")
    targets = robot.extras.get("targets")
    if targets is not None:
        if not isinstance(targets, dict):
            raise ValueError(f"{robot.path}: targets: expected a mapping name -> {{xyz_mm: [x, y, z]}}")
        for name, spec in targets.items():
            xyz = np.asarray(spec.get("xyz_mm", []) if isinstance(spec, dict) else [], dtype=float)
            if xyz.shape != (3,):
                raise ValueError(f"{robot.path}: targets.{name}: expected {{xyz_mm: [x, y, z]}}")
            terms.targets[str(name)] = xyz * 1e-3
    found = _backlash_spec(robot)
    if found is not None:
        where, spec = found
        values = np.asarray(spec.get("width", []) if isinstance(spec, dict) else [], dtype=float)
        if not isinstance(spec, dict) or spec.get("unit") != "deg" or values.shape != (n,):
            raise ValueError(f"{robot.path}: {where}: expected {{unit: deg, width: [{n} numbers]}}")
        terms.backlash = np.deg2rad(values)
    return terms


def _backlash_spec(robot: Robot) -> tuple[str, object] | None:
    """Where a description keeps its backlash: the top-level ``backlash`` key, or (files
    written before it existed) ``calibration.backlash`` of a calibrated model or
    ``calibration.truth.backlash`` of a true-robot file."""
    if "backlash" in robot.extras:
        return "backlash", robot.extras["backlash"]
    cal = robot.extras.get("calibration")
    if isinstance(cal, dict):
        if isinstance(cal.get("backlash"), dict):
            return "calibration.backlash", cal["backlash"]
        truth = cal.get("truth")
        if isinstance(truth, dict) and isinstance(truth.get("backlash"), dict):
            return "calibration.truth.backlash", truth["backlash"]
    return None


def with_error_terms(robot: Robot, terms: ErrorTerms) -> Robot:
    """The robot with these error terms under its extras keys (replacing what it had)."""
    out = robot.copy()
    for key in ERROR_KEYS:
        out.extras.pop(key, None)
    cal = out.extras.get("calibration")
    if isinstance(cal, dict):
        cal.pop("backlash", None)  # the key's old home: it lives at the top level now
    out.extras.update(terms.to_extras())
    if "backlash" not in out.extras and _backlash_spec(out) is not None:
        # a true-robot record (calibration.truth) is kept as written; say the model has none
        out.extras["backlash"] = {"unit": "deg", "width": [0.0] * robot.n_joints}
    return out


def last_move_directions(q: np.ndarray, initial: float | np.ndarray | None = 1.0, eps: float = 1e-9) -> np.ndarray:
    """(N, n) +1/-1: the direction each joint last moved before each row, the rows visited in order.

    A joint that moves less than eps (rad) from the row before keeps its earlier direction
    (so the rows of several targets measured at one visit share it). initial: the direction
    before the first row, per joint or for all (+1: trajectories.motion's convention;
    0: unknown, which gives no backlash offset until the joint moves; None: +1).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    N, n = q.shape
    sign = np.zeros((N, n))
    if N:
        sign[0] = np.broadcast_to(np.sign(np.asarray(1.0 if initial is None else initial, dtype=float)), (n,))
        step = np.diff(q, axis=0)
        sign[1:] = np.where(step > eps, 1.0, np.where(step < -eps, -1.0, 0.0))
    # forward fill: each row takes the sign of the last row (at or before it) where the joint moved
    last = np.maximum.accumulate(np.where(sign != 0, np.arange(N)[:, None], 0), axis=0)
    return np.take_along_axis(sign, last, axis=0)


def backlash_offset(width: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Controller-angle offset (N, n) of the dead band: -direction x width / 2.

    direction: +1/-1 per joint (the sign of its last motion), (N, n) or (n,); values in
    between (a play operator's state, compensation.cell.true_robot.backlash_state) take up part of the band.
    """
    d = np.asarray(direction, dtype=float)
    if np.any(np.abs(d) > 1.0 + 1e-12):
        raise ValueError("backlash direction must hold values in [-1, 1] (+1/-1: the sign of the last motion)")
    return -0.5 * np.asarray(width, dtype=float) * d


def gravity_torques(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Generalized gravity forces in model joint space, (N, n), N m.

    Compiled (robots.kernels.torques_and_jacobian, one pass down the chain a row); the
    numpy of _gravity_torques below is the same math, and the reference it is tested against."""
    from robots.kernels import torques_and_jacobian  # noqa: PLC0415  (robots.kernels imports this module)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    N, n = q.shape
    if not robot.has_masses and robot.payload_mass == 0:
        return np.zeros((N, n))
    return torques_and_jacobian(robot, q, None)[0]


def mass_layout(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The masses (n + 1,) of the links and the payload (last), their centres of mass (n + 1, 3),
    each in the frame after its joint (the payload's in the flange frame), and the mass outboard
    of each joint (n + 1,): what gravity torques are made of."""
    n = robot.n_joints
    masses = np.zeros(n + 1)
    com = np.zeros((n + 1, 3))
    if robot.link_mass is not None:
        masses[:n] = robot.link_mass
        com[:n] = robot.link_com
    masses[n] = robot.payload_mass
    com[n] = robot.tool[:3, :3] @ robot.payload_com + robot.tool[:3, 3]  # payload in the flange frame
    return masses, com, np.cumsum(masses[::-1])[::-1]


def _gravity_torques(robot: Robot, q: np.ndarray, tool: np.ndarray | None = None):
    """gravity_torques() (N, n), and, given a tool (4, 4) on the flange, the geometric
    Jacobian (N, 6, n) of its point (robots.kinematics.geometric_jacobian of the robot with
    that tool) from the same pass down the chain; else None."""
    N, n = q.shape
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    chain = _chain(robot, frames=True, tool=False)
    masses, com, outboard_mass = mass_layout(robot)
    g = GRAVITY
    out = np.empty((n, N))
    J = None if tool is None else np.empty((N, 6, n))
    joint_map = None if np.array_equal(robot.joint_map, np.eye(n)) else robot.joint_map
    m0 = min(N, _BLOCK)
    frames = np.empty((n + 1, 3, 4, m0))
    axes = np.empty((n, 3, 2, m0))
    for b in _blocks(N):
        m = b.stop - b.start
        Fr, Ax = frames[..., :m], axes[..., :m]
        chain.run(c[:, b], s[:, b], frames=Fr, axes=Ax)
        moment = np.zeros((3, m))  # sum over the links outboard of m_j c_j
        arm = np.empty((3, m))
        cross = np.empty((3, m))
        for i in range(n - 1, -1, -1):
            for j in ((n, i) if i == n - 1 else (i,)):  # link i (frame i + 1), and the payload (flange)
                if masses[j] != 0.0:
                    F = Fr[min(j + 1, n)]
                    cj = F[:, 3] + F[:, 0] * com[j, 0] + F[:, 1] * com[j, 1] + F[:, 2] * com[j, 2]
                    cj *= masses[j]
                    moment += cj
            z, o = Ax[i, :, 0], Ax[i, :, 1]
            np.multiply(o, outboard_mass[i], out=arm)
            np.subtract(moment, arm, out=arm)
            np.subtract(z[1] * arm[2], z[2] * arm[1], out=cross[0])
            np.subtract(z[2] * arm[0], z[0] * arm[2], out=cross[1])
            np.subtract(z[0] * arm[1], z[1] * arm[0], out=cross[2])
            out[i, b] = g[0] * cross[0] + g[1] * cross[1] + g[2] * cross[2]
        if tool is not None:
            F = Fr[n]
            p = F[:, 3] + F[:, 0] * tool[0, 3] + F[:, 1] * tool[1, 3] + F[:, 2] * tool[2, 3]
            J[b] = _jacobian_block(Ax, p, joint_map).transpose(2, 0, 1)
    return np.ascontiguousarray(out.T), J


def joint_deflection(robot: Robot, terms: ErrorTerms, q: np.ndarray) -> np.ndarray:
    """Model-space joint error (N, n) rad from compliance and gear terms at controller angles q."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    delta = np.zeros_like(q)
    if np.any(terms.gear):
        theta = robot.model_angles(q)
        delta += np.einsum("nik,ik->ni", gear_basis(theta), terms.gear)
    if np.any(terms.gear_high):
        delta += np.einsum("nik,ik->ni", gear_basis(robot.model_angles(q), GEAR_HIGH_ORDERS), terms.gear_high)
    if np.any(terms.compliance):
        delta += terms.compliance * gravity_torques(robot, q)
    return delta


def gear_basis(theta: np.ndarray, orders=GEAR_ORDERS) -> np.ndarray:
    """(N, n, 2 k) harmonic basis cos, sin of each order times theta (default: theta and 2 theta).

    One cos and sin of theta; the orders by the angle-addition recurrence."""
    if list(orders) != sorted(orders) or min(orders) < 1:
        raise ValueError("gear_basis: orders must be increasing positive integers")
    theta = np.asarray(theta, dtype=float)
    c1, s1 = np.cos(theta), np.sin(theta)
    out = np.empty(theta.shape + (2 * len(orders),))
    c, s = c1, s1
    k = 1
    for j, o in enumerate(orders):
        while k < o:
            c, s = c * c1 - s * s1, s * c1 + c * s1
            k += 1
        out[..., 2 * j], out[..., 2 * j + 1] = c, s
    return out


def thermal_positions(robot: Robot, p: np.ndarray, scale: np.ndarray | None) -> np.ndarray:
    """World positions (N, 3) of points of the arm after its lengths grew by the fractions scale (N,)
    (ErrorTerms.thermal_scale): they move away from the robot's base origin by that fraction."""
    if scale is None:
        return p
    origin = robot.base[:3, 3]
    return origin + (1.0 + np.asarray(scale, dtype=float))[:, None] * (p - origin)


def effective_angles(robot: Robot, terms: ErrorTerms, q: np.ndarray, direction: np.ndarray | None = None) -> np.ndarray:
    """Controller angles that the rigid kinematics see once the joints have deflected, and,
    given the direction (N, n) each joint last moved, lag behind in their backlash."""
    delta = joint_deflection(robot, terms, q)
    q_eff = np.atleast_2d(q) + robot.controller_angles(delta) if np.any(delta) else np.atleast_2d(np.asarray(q, float))
    if direction is not None and np.any(terms.backlash):
        q_eff = q_eff + backlash_offset(terms.backlash, direction)
    return q_eff


def tool_pose_with_errors(robot: Robot, terms: ErrorTerms, q: np.ndarray, target: str | None = None,
                          direction: np.ndarray | None = None, temperature: np.ndarray | None = None) -> np.ndarray:
    """World pose of the tool (or of a named target point) with all error terms, (N, 4, 4);
    backlash only where the direction (N, n) each joint last moved is given, thermal growth only
    where the temperature (N,) deg C of each row is given."""
    q_eff = effective_angles(robot, terms, q, direction)
    frames = link_frames(robot, q_eff)
    if target is None:
        out = frames[:, -1] @ robot.tool
    else:
        if target not in terms.targets:
            raise KeyError(f"unknown target '{target}' (model has: {', '.join(terms.targets) or 'none'})")
        T = np.eye(4)
        T[:3, 3] = terms.targets[target]
        out = frames[:, -1] @ T
    scale = terms.thermal_scale(temperature)
    if scale is not None:
        out[:, :3, 3] = thermal_positions(robot, out[:, :3, 3], np.broadcast_to(scale, (len(out),)))
    return out


def predict_poses(robot: Robot, q: np.ndarray, target: str | None = None,
                  direction: np.ndarray | None = None, temperature: np.ndarray | None = None) -> np.ndarray:
    """The model's prediction of the tool pose at controller angles q, using every term it has
    (its backlash given the direction (N, n) each joint last moved, e.g. last_move_directions(q);
    its thermal growth given each row's temperature, deg C)."""
    return tool_pose_with_errors(robot, error_terms_of(robot), q, target, direction, temperature)


BACKLASH_TAKE_UP = 3.0  # the band is taken up over this many times its own travel (soft play)


def backlash_state(q_from: np.ndarray, q_to: np.ndarray, state_from: np.ndarray, width: np.ndarray,
                   take_up: float = BACKLASH_TAKE_UP) -> np.ndarray:
    """Backlash state after a monotonic joint move q_from -> q_to, a fraction in [-1, 1].

    The joint output sits at ``cmd - state x width / 2``: state +1 after a motion in +
    (the output lags by half the band), -1 after one in -. On a move in direction d the
    state goes from s0 to d as a quintic smoothstep of the distance x the command has
    moved, over L = take_up x |d - s0| x width / 2. A hard play (take_up = 1) would hold the
    output still and then release it with a velocity step (an acceleration impulse in the
    IMU); with take_up = 3 the output keeps moving forward at 0.375 to 1 times the command's
    velocity and its velocity and acceleration stay continuous. After a move longer than
    L the state is d exactly; shorter reversals leave it in between. Evaluated at the
    command of any instant of a move it gives the state along the move. Joints without
    backlash keep state 0. Works on (..., n) arrays.
    """
    width = np.asarray(width, dtype=float)
    q_from, q_to = np.asarray(q_from, dtype=float), np.asarray(q_to, dtype=float)
    s0 = np.asarray(state_from, dtype=float)
    d = np.sign(q_to - q_from)
    travel = np.abs(d - s0)
    L = take_up * travel * 0.5 * width
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.clip(np.abs(q_to - q_from) / np.where(L > 0, L, 1.0), 0.0, 1.0)
    smooth = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    s = np.where((d != 0) & (L > 0), s0 + (d - s0) * smooth, s0)
    return np.where(width > 0, np.clip(s, -1.0, 1.0), 0.0)


def backlash_sequence(q: np.ndarray, width: np.ndarray, initial: np.ndarray | None = None,
                      take_up: float = BACKLASH_TAKE_UP) -> np.ndarray:
    """(N, n) backlash state at each row of q (N, n) when the rows are run in order: the
    play operator ``backlash_state`` applied from row to row, starting from ``initial``
    (default: every joint has last moved in +) and no move into the first row.

    The same numbers as the loop over the rows, faster: from a full state (+-1) a row that
    does not move, moves the way the state points, or reverses by at least the take-up
    (take_up x width) ends exactly at the sign of its motion, so such stretches are the
    forward-filled signs of the moves. Only the rows after a shorter reversal, until the
    state is full again, go through backlash_state one at a time."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    width = np.asarray(width, dtype=float)
    N, n = q.shape
    out = np.empty_like(q)
    if N == 0:
        return out
    state = np.ones(n) if initial is None else np.asarray(initial, dtype=float)
    step = np.diff(q, axis=0, prepend=q[:1])
    sign = np.sign(step)
    has = np.broadcast_to(width > 0, (n,))
    # the comparison backlash_state makes for a full reversal: L = take_up x |d - s0| x width / 2
    full_reversal = np.abs(step) >= take_up * 2.0 * 0.5 * width
    out[0] = state = backlash_state(q[0], q[0], state, width, take_up)
    k, span = 1, 32  # span: rows looked at in one go; doubles while the stretch goes on
    while k < N:
        d = sign[k]
        if np.all((np.abs(state) == 1.0) & ((d == 0) | (d == state) | full_reversal[k]) | ~has):
            end = min(N, k + span)
            d = sign[k:end]
            rows = np.where(d != 0, np.arange(k, end)[:, None], -1)
            last = np.maximum.accumulate(rows, axis=0)  # the last row that moved each joint
            filled = np.where(last >= 0, sign[np.maximum(last, 0), np.arange(n)], state)
            before = np.concatenate([state[None], filled[:-1]])
            exact = (d == 0) | (d == before) | full_reversal[k:end] | ~has
            bad = np.nonzero(~np.all(exact, axis=1))[0]
            stop = k + (int(bad[0]) if len(bad) else end - k)
            span = 32 if len(bad) else min(2 * span, 4096)
            if stop > k:
                out[k:stop] = np.where(has, filled[:stop - k], 0.0)
                state = out[stop - 1]
                k = stop
                continue
        out[k] = state = backlash_state(q[k - 1], q[k], state, width, take_up)
        k += 1
    return out
