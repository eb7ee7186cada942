"""What the data identifies: the identifiability analysis of the calibration's parameters, and what
was identified, in the forms a user reads (the parameter table, the calibrated description, error
statistics); the camera + IMU fusion (compensation.fusion) uses all of them too.

`analyse_identifiability`: the weighted, column-scaled identification Jacobian (analytic:
robots.kinematics.identification_jacobian plus compliance columns J_theta,i * tau_i and gear
columns J_theta,i * basis_ik), QR with column pivoting in a priority order (frames before joints,
the d of a parallel-axis joint last), which parameters are fixed and which kept parameters absorb
them; condition number and the Borm-Menq observability index O1. `structural_identifiability`
is the same analysis on random poses (the model's own deficiency); `data_identifiability` on the
rows at hand, and `unseparated_frames` names the frame parameters these poses cannot separate.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from compensation.calibration.model import (DEG, DEG_PER_KNM, CalibrationError, ModelState, Param, _with_tool,
                                            candidate_parameters, parallel_joints, pose_rows, target_parameter_names)
from compensation.calibration.noise import orientation_sigma
from compensation.calibration.validation import pose_summary
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from robots.description import Robot
from robots.error_model import ARCSEC, PPM, ErrorTerms, with_error_terms
from robots.identifiability import absorption, kept_spectrum, pivoted_columns
from robots.kinematics import JOINT_PARAMETERS
from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.transforms import matrix_to_rotvec

if TYPE_CHECKING:
    from compensation.calibration.fitting import Fit
    from compensation.calibration.options import CalibrationOptions

# a-priori sizes of each kind of parameter: robots.priors (data-sheet-style, shared with the
# fusion; CalibrationOptions.priors overrides them). They scale the observability index, the
# "poorly determined" flags and the pose planner's information matrix, nothing else

# generous upper sizes: a column whose effect at this size stays below 1e-3 of the noise is "no effect"
PLAUSIBLE_SCALE = {"length": 1e-3, "angle": 1e-3, "compliance": 1e-6, "gear": 3e-4, "backlash": 1e-4, "thermal": 1e-4}
TYPICAL_SIGMA = 20e-6  # m: weights of the structural analysis on random poses


@dataclass
class Identifiability:
    kept: list[int]  # indices into the candidate list
    dropped: list[dict]  # {name, absorbed_by: [names], coefficients: [..], reason}
    condition_number: float
    observability: float  # O1 of Borm & Menq on the prior-scaled, weighted Jacobian
    singular_values: np.ndarray
    rank: int


def analyse_identifiability(A: np.ndarray, params: list[Param], tolerance: float = 1e-6,
                            n_poses: int | None = None, robot: Robot | None = None,
                            priors: ParameterPriors = DEFAULT_PRIORS) -> Identifiability:
    """Which columns of the weighted Jacobian A (rows, P) the data separates, and what absorbs the rest.

    Columns are scaled to unit norm; QR with column pivoting on the priority-weighted columns
    gives the order, and a column whose distance from the span of the columns before it is below
    `tolerance` is fixed. Its explanation: its least-squares expansion on the kept columns.
    """
    P = A.shape[1]
    norms = np.linalg.norm(A, axis=0)
    plausible = np.array([PLAUSIBLE_SCALE[p.kind] for p in params])
    zero = (np.abs(A).max(axis=0) if A.size else np.zeros(P)) * plausible < 1e-3
    As = np.where(zero, 0.0, A / np.where(zero, 1.0, norms))
    prio = np.array([p.priority for p in params])
    kept, dropped_idx = pivoted_columns(As, prio, tolerance, zero)
    dropped = []
    gram = As.T @ As
    for j in dropped_idx:
        name = params[j].name
        if zero[j]:
            reason = f"{name} has no effect on the measured positions"
            if params[j].group == "compliance":
                reason = (f"{name}: gravity loads joint {params[j].index + 1} too little to see its compliance "
                          "(axis vertical, or the mass outboard sits on the axis)")
            elif params[j].group == "target":
                reason = f"{name}: the point is not measured"
            elif params[j].group in ("gear", "backlash"):
                reason = f"{name}: joint {params[j].index // 4 + 1 if params[j].group == 'gear' else params[j].index + 1} " \
                         "does not move the measured point (it sits on the joint's axis?)"
            dropped.append({"name": name, "absorbed_by": [], "coefficients": [], "reason": reason})
            continue
        coef, explained = absorption(gram, kept, j)
        big = np.argsort(-np.abs(coef))
        top = [b for b in big[:4] if abs(coef[b]) >= 0.25 * abs(coef[big[0]])]
        absorbers = [params[kept[b]].name for b in top]
        reason = f"{name} is absorbed by {' + '.join(absorbers)}"
        if params[j].name.startswith("d") and robot is not None and params[j].group == "joint":
            i = params[j].index // 5
            if i in parallel_joints(robot):
                ax = (i + 1, i + 2) if robot.convention == "dh" else (i, i + 1)
                reason += f" (axes {ax[0]} and {ax[1]} are parallel; beta{i + 1} models their misalignment instead)"
        dropped.append({"name": name, "absorbed_by": absorbers,
                        "coefficients": [float(coef[b]) for b in top], "reason": reason,
                        "explained": float(explained)})
    # observability index O1 on the prior-scaled weighted Jacobian
    scales = np.array([priors.of_kind(params[j].kind) for j in kept]) * norms[kept]
    s, cond, o1 = kept_spectrum(gram[np.ix_(kept, kept)], scales, n_poses or max(1, A.shape[0] // 3))
    return Identifiability(kept, dropped, cond, o1, s, len(kept))


def structural_identifiability(state: ModelState, params: list[Param], n_targets: int, tolerance: float,
                               n_samples: int | None = None, seed: int = 7, orientation: bool = False,
                               n_stations: int = 1) -> Identifiability:
    """Identifiability of the model itself: the same analysis on random poses within the joint limits."""
    robot = state.robot
    rng = np.random.default_rng(seed)
    n_samples = n_samples or max(80, 2 * len(params))
    q = rng.uniform(robot.q_min, robot.q_max, size=(n_samples, robot.n_joints))
    target = np.arange(n_samples) % max(1, n_targets)
    fake = Measurements(q, np.zeros((n_samples, 3)), target, tuple(f"t{k}" for k in range(max(1, n_targets))))
    if any(p.group == "thermal" for p in params):  # temperatures spread about the reference
        fake.temperature = state.terms.reference_c + rng.uniform(-1.0, 1.0, n_samples)
    if orientation:
        fake.orientation = np.broadcast_to(np.eye(3), (n_samples, 3, 3)).copy()
    if n_stations > 1:
        fake.attach(station=[f"s{k % n_stations}" for k in range(n_samples)])
        if state.stations is None or len(state.stations) < n_stations:
            state = state.copy()
            state.stations = np.broadcast_to(np.eye(4), (n_stations, 4, 4)).copy()
    _, J = pose_rows(state, fake, params)
    A = _whitened_matrix(J, np.full(n_samples, TYPICAL_SIGMA),
                         np.full(n_samples, TYPICAL_SIGMA / TYPICAL_LEVER) if orientation else None)
    return analyse_identifiability(A, params, tolerance, n_samples, robot)


TYPICAL_LEVER = 0.1  # m: orientation rows of the structural analysis weigh as a position 0.1 m out


def _whitened_matrix(J: np.ndarray, sigma: np.ndarray, sigma_r: np.ndarray | None) -> np.ndarray:
    """The Jacobian (N, m, P) with each row divided by its sigma, as a (N m, P) matrix."""
    if J.shape[1] == 3 or sigma_r is None:
        return (J[:, :3] / sigma[:, None, None]).reshape(-1, J.shape[-1])
    return np.concatenate([J[:, :3] / sigma[:, None, None], J[:, 3:] / sigma_r[:, None, None]],
                          axis=1).reshape(-1, J.shape[-1])


def data_identifiability(state: ModelState, data: Measurements, params: list[Param], sigma: np.ndarray,
                tolerance: float, robot: Robot, priors: ParameterPriors = DEFAULT_PRIORS,
                jacobian: np.ndarray | None = None) -> tuple[Identifiability, list[int]]:
    """Identifiability of the (structurally identifiable) params with this data, and the ones it loses;
    jacobian: pose_rows' Jacobian of data's rows at state, when already evaluated."""
    J = pose_rows(state, data, params)[1] if jacobian is None else jacobian
    A = _whitened_matrix(J, sigma, orientation_sigma(data))
    ident = analyse_identifiability(A, params, tolerance, len(np.unique(data.pose_ids())), robot, priors)
    lost = [j for j in range(len(params)) if j not in ident.kept]
    return ident, lost


def unseparated_frames(state: ModelState, data: Measurements, frames: tuple[str, ...], six: bool,
                        sigma: np.ndarray, options: CalibrationOptions, robot: Robot) -> list[dict]:
    """The frame parameters (base, tool) that these poses cannot separate, each with what absorbs it.

    A target's translation is fixed as a whole when any of its axes is lost (a tool offset
    measured at one tool orientation only moves with the base translation). Raises
    CalibrationError when no frame parameter at all is identifiable."""
    params = candidate_parameters(state.robot, data.target_names, (), frames, six, data.n_stations)
    if not params:
        return []
    # where the base and a tool offset cannot be told apart, the base is kept (it is what the rows place)
    params = [dataclasses.replace(p, priority=p.priority * 1e-2) if p.group in ("target", "tool_rot") else p
              for p in params]
    ident, lost = data_identifiability(state, data, params, sigma, options.rank_tolerance, robot, options.priors)
    if not lost:
        return []
    if len(lost) == len(params):
        raise CalibrationError(f"the {len(data)} rows identify none of the {len(params)} frame parameters: nothing "
                               f"useful can be calibrated ({pose_summary(data)})")
    why = {d["name"]: d for d in ident.dropped}
    names = {params[j].name for j in lost}
    for k, _name in enumerate(data.target_names):
        axes = target_parameter_names(data.target_names)[3 * k:3 * k + 3]
        if names & set(axes):
            names |= set(axes)
    out = []
    for p in params:
        if p.name not in names:
            continue
        d = why.get(p.name, {})
        absorbed = d.get("absorbed_by", [])
        reason = f"{p.name} (absorbed by {' + '.join(absorbed)})" if absorbed else \
            f"{p.name} (fixed with the other axes of its target)"
        out.append({"name": p.name, "absorbed_by": absorbed, "coefficients": d.get("coefficients", []),
                    "reason": reason, "kind": "data"})
    return out


# --------------------------------------------------------------------------- what was identified


def error_statistics(norms_m: np.ndarray) -> dict:
    """mean, RMS, P95 and max of position errors, in mm."""
    x = np.asarray(norms_m, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0, "mean_mm": None, "rms_mm": None, "p95_mm": None, "max_mm": None}
    return {"n": int(x.size), "mean_mm": float(x.mean()), "rms_mm": float(np.sqrt(np.mean(x ** 2))),
            "p95_mm": float(np.percentile(x, 95)), "max_mm": float(x.max())}


def readable_value(p: Param, state: ModelState, nominal: ModelState):
    """(value, nominal, unit, delta_factor, delta_unit, std_factor) of a parameter in readable units.

    delta = (value - nominal) * delta_factor in delta_unit; std (SI) * std_factor in delta_unit."""
    r, r0 = state.robot, nominal.robot
    n = r.n_joints
    mm = (1e3, "mm")
    if p.group == "joint":
        i, j = divmod(p.index, 5)
        attr = JOINT_PARAMETERS[j]
        v, v0 = getattr(r, attr)[i], getattr(r0, attr)[i]
        if attr in ("a", "d"):
            return v * 1e3, v0 * 1e3, "mm", 1.0, "mm", 1e3
        return v / DEG, v0 / DEG, "deg", 3600.0, "arcsec", 1 / ARCSEC
    if p.group == "tool_rot":
        k = p.index - 5 * n - 9
        rv = matrix_to_rotvec(r0.tool[:3, :3].T @ r.tool[:3, :3])
        return rv[k] / DEG, 0.0, "deg", 3600.0, "arcsec", 1 / ARCSEC
    if p.group == "station":
        st, k = divmod(p.index, 6)
        T = state.stations[st]
        T0 = nominal.stations[st] if nominal.stations is not None and len(nominal.stations) > st else np.eye(4)
        if k < 3:
            return T[k, 3] * 1e3, T0[k, 3] * 1e3, "mm", 1.0, "mm", 1e3
        rv = matrix_to_rotvec(T[:3, :3] @ T0[:3, :3].T)
        return rv[k - 3] / DEG, 0.0, "deg", 3600.0, "arcsec", 1 / ARCSEC
    if p.group == "base":
        k = p.index - 5 * n
        if k < 3:
            return r.base[k, 3] * 1e3, r0.base[k, 3] * 1e3, "mm", 1.0, "mm", 1e3
        rv = matrix_to_rotvec(r.base[:3, :3] @ r0.base[:3, :3].T)
        return rv[k - 3] / DEG, 0.0, "deg", 3600.0, "arcsec", 1 / ARCSEC
    if p.group == "target":
        k, axis = divmod(p.index, 3)
        return state.offsets[k, axis] * 1e3, nominal.offsets[k, axis] * 1e3, "mm", 1.0, "mm", mm[0]
    if p.group == "compliance":
        return (state.terms.compliance[p.index] / DEG_PER_KNM, nominal.terms.compliance[p.index] / DEG_PER_KNM,
                "deg/kNm", 1.0, "deg/kNm", 1 / DEG_PER_KNM)
    if p.group == "backlash":
        return (state.terms.backlash[p.index] / DEG, nominal.terms.backlash[p.index] / DEG, "deg", 3600.0, "arcsec",
                1 / ARCSEC)
    if p.group == "thermal":
        return state.terms.cte / PPM, nominal.terms.cte / PPM, "ppm/K", 1.0, "ppm/K", 1 / PPM
    gear, gear0 = (state.terms.gear_high, nominal.terms.gear_high) if p.group == "gear_high" else \
        (state.terms.gear, nominal.terms.gear)
    return gear.flat[p.index] / ARCSEC, gear0.flat[p.index] / ARCSEC, "arcsec", 1.0, "arcsec", 1 / ARCSEC


def parameter_table(fit_: Fit, nominal: ModelState) -> list[dict]:
    """Identified parameters in readable units: value and nominal, delta and std in delta_unit.

    Base rotations are rotations about the world axes from the description's base (deg);
    angles' deltas and std devs are in arcsec, lengths in mm, compliance in deg/kNm."""
    out = []
    for p, s in zip(fit_.params, fit_.std):
        value, value0, unit, dfac, dunit, sfac = readable_value(p, fit_.state, nominal)
        out.append({"name": p.name, "layer": p.layer, "unit": unit, "nominal": float(value0), "value": float(value),
                    "delta": float((value - value0) * dfac), "std": float(s * sfac), "delta_unit": dunit})
    return out


def calibrated_robot(state: ModelState, data: Measurements, layers: tuple[str, ...]) -> Robot:
    """The description of the identified model: geometry, frames, and the error terms
    (compliance, gear, targets, backlash) under their keys (robots.error_model)."""
    terms = ErrorTerms(state.terms.compliance.copy() if "compliance" in layers else np.zeros_like(state.terms.compliance),
                       state.terms.gear.copy() if "gear" in layers else np.zeros_like(state.terms.gear),
                       backlash=state.terms.backlash.copy() if "backlash" in layers else None,
                       gear_high=state.terms.gear_high.copy() if "gear_high" in layers else None,
                       cte=state.terms.cte if "thermal" in layers else 0.0,
                       reference_c=state.terms.reference_c if "thermal" in layers else 20.0)
    if data.named_targets:
        terms.targets = {name: state.offsets[k].copy() for k, name in enumerate(data.target_names)}
    robot = _with_tool(state.robot, state.offsets[0]).copy()
    robot.extras.pop("calibration", None)
    return with_error_terms(robot, terms)
