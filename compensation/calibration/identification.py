"""Kinematic calibration from measured tool positions: arrays in, a calibrated model out.

The measurement model is the one the product predicts with (robots.error_model): the
rigid DH chain at the effective joint angles q + joint_map^-1 (gear(theta) + c * tau(q)),
the measured point at a per-target offset in the flange frame, the base anywhere in the
tracker (world) frame; its parameters, state, prediction and Jacobian are in
compensation.calibration.model. The steps, each a function of its own:

1. `validate_measurements`: shape, NaN, scale (metres labelled mm), joint limits,
   duplicated poses; one clear message each.
2. `initial_frames`: closed-form base frame (weighted Kabsch,
   robots.transforms.fit_rigid_transform) alternated with linear least squares for every
   target's offset, from the nominal (or given) model; nothing asked of the user.
3. `analyse_identifiability`: the weighted, column-scaled identification Jacobian
   (analytic: robots.kinematics.identification_jacobian plus compliance columns
   J_theta,i * tau_i and gear columns J_theta,i * basis_ik), QR with column pivoting in
   a priority order (frames before joints, the d of a parallel-axis joint last), which
   parameters are fixed and which kept parameters absorb them; condition number and the
   Borm-Menq observability index O1. The structural deficiency is that of the model on
   random poses; data that loses more rank than that is refused with the numbers.
4. `fit`: Levenberg-Marquardt / Gauss-Newton with the analytic Jacobian, weighted by each
   row's own standard deviations where the table has them (x_std_mm ...), else by the
   tracker's error model (sigma = 0.5 (15 um + 6 um/m * distance) per axis), combined with
   the robot's repeatability (position_sigma, measurement_sigma), IRLS with a Huber (or Cauchy) loss on each point's
   normalised residual, then rows above `outlier_threshold` robust sigmas are rejected
   and listed, and the covariance s^2 (J^T W J)^-1 of the inlier fit gives the
   parameter standard deviations.
5. `calibrate`: k-fold cross-validation over the layers (geometry, compliance, gear, and the others of LAYERS):
   a layer that does not lower the held-out error is not kept; the report holds
   training and held-out statistics per layer combination.

Real data (issue 12) added, each chosen by held-out data, nothing set per dataset:
- rows may carry a measured orientation (6-DoF probe): the fit then has six rows per pose,
  the orientation weighted by its own std, the two blocks balanced by variance components,
  and the tool frame's rotation is identified; a `station` per row gives each tracker
  placement its own base frame (shared robot parameters);
- the fit starts with least trimmed squares of the frames (`_trimmed_start`) against 25-40 %
  gross errors, and the "enough poses" rule is applied again to the rows left after rejection;
- poorly identified parameters (geometry, gear, backlash) are pulled to nominal by a prior
  whose strength is chosen by held-out error; compliances that cannot be physical are fixed;
- layers are judged on random folds and on spatially blocked folds (k-means regions of the
  joint space), kept only when they lower the held-out error by more than one standard error,
  and never in place of a nominal model that predicts better;
- two extension layers, judged first by the same backward elimination: higher gear harmonics
  (gear_high: 3 and 4 per revolution, per joint) and thermal growth (one expansion coefficient of
  the arm's lengths relative to the calibration data's mean temperature, a candidate only when the
  rows carry a temperature that varies; kept only with a coefficient in 0 .. max_cte);
- a GP residual layer over the joint angles (compensation.calibration.residual_gp, ARD or additive
  kernel) is kept when it lowers the held-out error; the model records its region of validity;
- frame parameters that the poses cannot separate are fixed at nominal and reported.

Everything here takes arrays (SI: m, rad) and returns arrays and dataclasses; reading
and writing files is the CLI's job (compensation/commands/calibrate.py).
"""
from __future__ import annotations

import dataclasses
import datetime
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np
import scipy.linalg

from compensation.calibration.region import region_record
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from compensation.estimation.damped import damped_step
from compensation.estimation.robust import CHI_MEDIAN, robust_scale, robust_weight
from compensation.estimation.selection import (backward_elimination, group_folds, heldout_score, significantly_better,
                                               spatial_blocks)
from robots.description import Robot, with_nominal
from robots.error_model import ARCSEC, PPM, ErrorTerms, \
    gravity_torques, with_error_terms
from robots.identifiability import absorption, kept_spectrum, pivoted_columns
from robots.error_model import last_move_directions as directions_from_sequence  # noqa: F401  (the old name)
from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.kinematics import JOINT_PARAMETERS, link_frames
from robots.transforms import matrix_to_rotvec, transform_to_xyz_rpy

from compensation.calibration.model import (_torques, _with_tool, apply_step, CalibrationError, candidate_parameters, DEG,
    DEG_PER_KNM, EXTENSION_LAYERS, GROUPS, initial_frames, initial_state, LAYERS, ModelState, parallel_joints, Param,
    pose_rows, predict, REDUCTION_ORDER, target_parameter_names, uses_orientation)

# a-priori sizes of each kind of parameter: robots.priors (data-sheet-style, shared with the
# fusion; CalibrationOptions.priors overrides them). They scale the observability index, the
# "poorly determined" flags and the pose planner's information matrix, nothing else

# generous upper sizes: a column whose effect at this size stays below 1e-3 of the noise is "no effect"
PLAUSIBLE_SCALE = {"length": 1e-3, "angle": 1e-3, "compliance": 1e-6, "gear": 3e-4, "backlash": 1e-4, "thermal": 1e-4}
TYPICAL_SIGMA = 20e-6  # m: weights of the structural analysis on random poses



# --------------------------------------------------------------------------- data


@dataclass
class CalibrationOptions:
    terms: tuple[str, ...] | None = None  # layers to consider; None: all that the data supports (without
    # selection, folds < 2: all but the EXTENSION_LAYERS)
    only: tuple[str, ...] | None = None  # refit only these groups (base, tool, geometry, compliance, gear)
    folds: int = 5  # k-fold cross-validation of the layers; 0 keeps every requested layer
    seed: int = 0
    loss: str = "huber"  # huber, cauchy or linear
    loss_scale: float = 3.0  # robust sigmas where the loss starts to down-weight
    outlier_threshold: float = 5.0  # rows above this many robust sigmas are rejected and listed
    tracker_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    include_repeatability: bool = True  # add the robot's repeatability (3 sigma) to the tracker's sigma
    rank_tolerance: float = 1e-6
    max_iterations: int = 60
    residual_gp: bool = True  # consider a GP residual layer over the joint angles (kept only if held-out error drops)
    gp_kernels: tuple[str, ...] = ("ard", "additive")  # kernels tried for it (compensation.calibration.residual_gp)
    prior_strengths: tuple[float, ...] = (1.0,)  # candidate prior widths (x PRIOR_SCALE), chosen by held-out error
    prior_strength: float | None | str = "auto"  # "auto": chosen among None and prior_strengths; else this one
    blocked_folds: bool = True  # judge layers on spatially blocked folds too (extrapolation), beside random ones
    # the largest thermal expansion coefficient of an arm's structure, 1/K (aluminium 23e-6, magnesium 26e-6,
    # steel 12e-6): a thermal layer fitted above it (or below 0) is not kept
    max_cte: float = 30e-6
    priors: ParameterPriors = DEFAULT_PRIORS  # a-priori sizes (robots.priors: data-sheet-style defaults)
    progress: Callable[[str], None] | None = None


def tracker_sigma(p: np.ndarray, tracker_position=np.zeros(3), constant: float = 15e-6,
                  per_metre: float = 6e-6) -> np.ndarray:
    """1-sigma per-axis error of a laser tracker point (AT960 MPE +-(15 um + 6 um/m), sigma = MPE / 2), m."""
    distance = np.linalg.norm(np.atleast_2d(p) - tracker_position, axis=1)
    return 0.5 * (constant + per_metre * distance)


def position_sigma(data: Measurements, tracker_position=np.zeros(3)) -> np.ndarray:
    """(N,) 1-sigma per axis of each measured position, m: the row's own standard deviations (the RMS of
    its x, y, z std, as the tracker reported them) where the table has them, the tracker's data-sheet
    model (tracker_sigma) for rows without (no std columns, or a NaN / non-positive std)."""
    sigma = tracker_sigma(data.p, tracker_position)
    if data.position_std is not None:
        std = np.sqrt(np.mean(np.asarray(data.position_std, dtype=float) ** 2, axis=1))
        given = np.isfinite(std) & np.all(np.asarray(data.position_std) > 0, axis=1)
        sigma = np.where(given, std, sigma)
    return sigma


def measurement_sigma(robot: Robot, data: Measurements, options: CalibrationOptions) -> np.ndarray:
    """(N,) 1-sigma per axis of each row's position, m: position_sigma combined with the robot's repeatability."""
    sigma = position_sigma(data, options.tracker_position)
    if options.include_repeatability and robot.repeatability_mm > 0:
        sigma = np.sqrt(sigma ** 2 + (robot.repeatability_mm * 1e-3 / 3.0) ** 2)
    return sigma


# --------------------------------------------------------------------------- parameters


def validate_measurements(robot: Robot, data: Measurements) -> list[str]:
    """Refuse data that cannot be right (one clear message); return notes on data that is odd but usable."""
    notes = []
    if data.q.ndim != 2 or data.q.shape[1] != robot.n_joints:
        raise CalibrationError(f"joint angles have {data.q.shape[-1]} columns but {robot.name} has {robot.n_joints} joints")
    if data.p.shape != (len(data), 3):
        raise CalibrationError("positions must be an (N, 3) array, one row per joint configuration")
    bad = ~(np.all(np.isfinite(data.q), axis=1) & np.all(np.isfinite(data.p), axis=1))
    if np.any(bad):
        rows = data.rows[bad]
        raise CalibrationError(f"{bad.sum()} rows have NaN or infinite values (rows {_row_list(rows)}); "
                               "remove them (a beam break?) or re-measure")
    if len(data) < 4:
        raise CalibrationError(f"{len(data)} measurements: at least 4 are needed even to place the base frame")
    margin = 1.0 * DEG
    outside = ~robot.within_limits(data.q, margin=-margin)
    if outside.mean() > 0.1:
        raise CalibrationError(
            f"{outside.sum()} of {len(data)} rows have joint angles outside {robot.name}'s limits "
            f"(first: row {data.rows[outside][0]}): wrong robot, or joint units wrong (degrees labelled rad?)")
    if outside.any():
        notes.append(f"{outside.sum()} rows have joint angles outside the limits (rows {_row_list(data.rows[outside])})")
    # scale: the spread of the measured points against the spread the joint angles give
    x = link_frames(robot, data.q)[:, -1] @ robot.tool
    x = x[:, :3, 3]
    def spread(v):  # around each station's centre: each tracker placement has a frame of its own
        c = np.zeros_like(v)
        for st in np.unique(data.station):
            c[data.station == st] = v[data.station == st].mean(axis=0)
        return np.sqrt(np.mean(np.sum((v - c) ** 2, axis=1)))

    spread_model, spread_meas = spread(x), spread(data.p)
    if spread_model > 1e-3:
        ratio = spread_meas / spread_model
        if not 0.5 < ratio < 2.0:
            hint = ""
            if 5e-4 < ratio < 2e-3:
                hint = ": the file looks like metres labelled mm"
            elif 500 < ratio < 2000:
                hint = ": the file looks like mm labelled metres"
            elif 0.02 < ratio < 0.06:
                hint = ": inches labelled mm?"
            raise CalibrationError(
                f"measured positions spread {spread_meas * 1e3:.4g} mm around their centre but {robot.name}'s "
                f"joint angles move the tool {spread_model * 1e3:.4g} mm (ratio {ratio:.3g}){hint}; "
                "check the position units (x_mm vs x_m) and that the file belongs to this robot")
    ids = data.pose_ids()
    key = ids * max(1, len(data.target_names)) + data.target
    n_unique = len(np.unique(key))
    if n_unique < len(data):
        notes.append(f"{len(data) - n_unique} rows repeat a pose already measured with the same target "
                     f"({len(np.unique(ids))} distinct poses in {len(data)} rows)")
    return notes


def _row_list(rows, limit: int = 12) -> str:
    rows = [int(r) for r in rows]
    text = ", ".join(str(r) for r in rows[:limit])
    return text + (f" and {len(rows) - limit} more" if len(rows) > limit else "")


# --------------------------------------------------------------------------- identifiability


@dataclass
class Identifiability:
    kept: list[int]  # indices into the candidate list
    dropped: list[dict]  # {name, absorbed_by: [names], coefficients: [..], reason}
    condition_number: float
    observability: float  # O1 of Borm & Menq on the prior-scaled, weighted Jacobian
    singular_values: np.ndarray
    rank: int


def _weighted_matrix(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (np.sqrt(w)[:, None, None] * J).reshape(-1, J.shape[-1])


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


# --------------------------------------------------------------------------- solver


@dataclass
class Fit:
    state: ModelState
    params: list[Param]
    residuals: np.ndarray  # (N, 3) measured - predicted, m
    weights: np.ndarray  # (N,) final weights (1/sigma^2 for inliers, 0 for rejected rows)
    outliers: np.ndarray  # (N,) bool
    normalised: np.ndarray  # (N,) residual norm / (sigma * robust scale)
    covariance: np.ndarray  # (P, P) in the units of the parameters (m, rad, rad/(N m))
    variance_factor: float
    iterations: int
    jacobian_evaluations: int
    identifiability: Identifiability | None = None
    orientation_residuals: np.ndarray | None = None  # (N, 3) rad, world rotation vectors, for 6-DoF rows
    orientation_scale: float = 1.0  # the orientation sigma's multiplier found by variance-component estimation

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


CHI3_MEDIAN = CHI_MEDIAN[3]
ORIENTATION_SIGMA = 1.7e-4  # rad: a 6-DoF probe's orientation sigma (data-sheet class 0.01 deg) when the file has none


def _robust_scale(u: np.ndarray, mask: np.ndarray, dof: int = 3) -> float:
    """Per-axis robust sigma multiplier from the normalised residual norms (chi_dof under the model)."""
    return robust_scale(u, dof, mask)


def orientation_sigma(data: Measurements) -> np.ndarray | None:
    """(N,) 1-sigma per axis of the measured orientation, rad (the file's std, or the data-sheet default)."""
    if not uses_orientation(data):
        return None
    sigma = np.full(len(data), ORIENTATION_SIGMA)
    if data.orientation_std is not None:  # the row's own std where given, the data-sheet value for the others
        std = np.sqrt(np.mean(np.asarray(data.orientation_std, dtype=float) ** 2, axis=1))
        given = np.isfinite(std) & np.all(np.asarray(data.orientation_std) > 0, axis=1)
        sigma = np.where(given, std, sigma)
    return sigma


def fit(state: ModelState, data: Measurements, params: list[Param], sigma: np.ndarray, *,
        loss: str = "huber", loss_scale: float = 3.0, outlier_threshold: float = 5.0,
        max_iterations: int = 60, exclude: np.ndarray | None = None, robust: bool = True,
        prior: np.ndarray | None = None, high_breakdown: bool = False, tolerance: float = 1e-9,
        final_jacobian: bool = True) -> Fit:
    """Robust weighted Levenberg-Marquardt with analytic Jacobians, then an inlier fit with covariance.

    Rows are positions (sigma per axis) and, where measured, orientations (their own sigma,
    orientation_sigma); the two blocks are balanced by variance-component estimation (each
    block's robust scale of its normalised residuals), so neither dominates by a wrong sigma.
    high_breakdown: first a least-trimmed-squares start (C-steps: fit the half of the rows
    that fits best, re-pick that half, until it is stable) from which rows far out (above
    outlier_threshold robust sigmas of the trimmed fit) are set aside before the robust stage.
    Stage 1 (robust): IRLS, each iteration re-weights every point by the loss of its
    normalised residual norm |e_i| / (sigma_i s), s the robust (median) scale, and takes one
    damped Gauss-Newton step on the column-scaled weighted normal equations. Stage 2: rows
    above outlier_threshold robust sigmas are rejected, the rest refitted with weights
    1/sigma^2 until the rejected set is stable; the covariance is s^2 (J^T W J + prior)^-1 of that fit.
    tolerance: the least-squares stage stops when a step lowers the cost by less than this fraction.
    final_jacobian: False when only the fitted state is wanted (a fold's fit): the Jacobian is not
    evaluated again at the last step, so the covariance is that of the step before (residuals are the last).
    exclude: rows known to be bad (not used; reported as outliers). prior: (P,) 1-sigma of each
    parameter's deviation from its starting value (np.inf: none); poorly identified parameters
    stay near their start instead of wandering.
    """
    N = len(data)
    P = len(params)
    exclude = np.zeros(N, dtype=bool) if exclude is None else exclude.copy()
    counters = {"iterations": 0, "jacobians": 0}
    need_tau = any(p.group == "compliance" for p in params) or bool(np.any(state.terms.compliance))
    sig_r = orientation_sigma(data)
    dof = 6 if sig_r is not None else 3
    D = np.zeros(P) if prior is None else np.where(np.isfinite(prior), 1.0 / np.maximum(prior, 1e-300) ** 2, 0.0)
    blocks = {"k": 1.0}  # orientation block's sigma multiplier (variance components)
    deviation = np.zeros(P)  # parameters minus their starting values, in the step chart

    def whiten(e):
        if sig_r is None:
            return e / sigma[:, None]
        return np.concatenate([e[:, :3] / sigma[:, None], e[:, 3:] / (sig_r[:, None] * blocks["k"])], axis=1)

    def whiten_jacobian(J):
        if sig_r is None:
            return J / sigma[:, None, None]
        return np.concatenate([J[:, :3] / sigma[:, None, None], J[:, 3:] / (sig_r[:, None, None] * blocks["k"])],
                              axis=1)

    def balance(e, mask):
        """Re-estimate the orientation block's scale from the current residuals of the rows in mask."""
        if sig_r is None or not np.any(mask):
            return
        sp = np.median(np.linalg.norm(e[mask, :3], axis=1) / sigma[mask])
        sr = np.median(np.linalg.norm(e[mask, 3:], axis=1) / sig_r[mask])
        if sp > 0 and sr > 0:
            blocks["k"] = float(sr / sp)

    def solve(state, active, robust_on, iterations, deviation):
        tau = _torques(state, data.q, need_tau)
        lam = 1e-6
        e, J = pose_rows(state, data, params, tau)
        counters["jacobians"] += 1
        balance(e, active)
        r, Jw = whiten(e), whiten_jacobian(J)
        # the prior weighs against the data at the data's actual scatter (robust variance factor),
        # not at the instrument's sigma alone
        Ds = D * (_robust_scale(np.linalg.norm(r, axis=1), active, dof) ** 2 if np.any(D) else 1.0)
        previous_cost = np.inf
        for _ in range(iterations):
            counters["iterations"] += 1
            u = np.linalg.norm(r, axis=1)
            w = robust_weight(u / _robust_scale(u, active, dof), loss, loss_scale) if robust_on else np.ones(N)
            w[~active] = 0.0
            A = (np.sqrt(w)[:, None, None] * Jw).reshape(-1, P)
            b = (np.sqrt(w)[:, None] * r).reshape(-1)
            cn = np.linalg.norm(A, axis=0)
            cn[cn == 0] = 1.0
            As = A / cn
            H = As.T @ As + np.diag(Ds / cn ** 2)
            g = As.T @ b - Ds * deviation / cn
            cost = float(b @ b) + float(np.sum(Ds * deviation ** 2))

            def solve_damped(lam):  # Marquardt: the damping scales with the diagonal
                try:
                    return scipy.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g, assume_a="pos")
                except (np.linalg.LinAlgError, scipy.linalg.LinAlgError, ValueError):
                    return None

            def try_step(step_s):
                trial = apply_step(state, params, step_s / cn)
                e_trial = pose_rows(trial, data, params, tau, jacobian=False)[0]
                dev_trial = deviation + step_s / cn
                cost_trial = float(np.sum(w * np.sum(whiten(e_trial) ** 2, axis=1))) + float(np.sum(Ds * dev_trial ** 2))
                return trial, cost_trial, e_trial, dev_trial

            step_s, accepted, lam = damped_step(solve_damped, try_step, cost, lam, tries=12, raise_floor=1e-6)
            if step_s is None:
                break
            state, cost_trial, e_trial, deviation = accepted
            converged = np.max(np.abs(step_s)) < 1e-4 or \
                (not robust_on and cost - cost_trial < tolerance * cost) or \
                (robust_on and abs(previous_cost - cost_trial) < 1e-6 * cost_trial)
            previous_cost = cost_trial
            if converged and not final_jacobian:  # the caller wants the state alone: no Jacobian at the end
                e = e_trial
                break
            if tau is not None:  # the torques follow the geometry and base (gravity direction)
                tau = _torques(state, data.q, True)
            e, J = pose_rows(state, data, params, tau)
            counters["jacobians"] += 1
            r, Jw = whiten(e), whiten_jacobian(J)
            if converged:
                break
        return state, e, J, deviation

    active = ~exclude
    if robust and loss != "linear" and high_breakdown:
        state, far = _trimmed_start(state, data, params, sigma, active, whiten, dof, outlier_threshold,
                                    max_iterations)
        active = active & ~far
    if robust and loss != "linear":
        state, e, J, deviation = solve(state, active, True, max_iterations, deviation)
    outliers = np.zeros(N, dtype=bool)
    base_active = ~exclude
    for it in range(4):
        mask = (active if it == 0 else base_active) & ~outliers
        state, e, J, deviation = solve(state, mask, False, max_iterations, deviation)
        if not robust:
            break
        # gross errors are judged on the positions (what is measured to 0.01 mm and predicted): an
        # orientation block of a model that is somewhat worse there would otherwise cost whole rows
        u = np.linalg.norm(e[:, :3], axis=1) / sigma
        # every row not excluded by the caller is judged against the refined model (rows set aside by
        # the trimmed start come back when they fit it)
        new = (u / _robust_scale(u, mask, 3) > outlier_threshold) & base_active
        if np.array_equal(new, outliers) and it > 0:
            break
        outliers = new
    inlier = base_active & ~outliers
    w = np.where(inlier, 1.0, 0.0)
    Jw = whiten_jacobian(J)
    r = whiten(e)
    A = (np.sqrt(w)[:, None, None] * Jw).reshape(-1, P)
    b = (np.sqrt(w)[:, None] * r).reshape(-1)
    dof_fit = max(r.shape[1] * int(inlier.sum()) - P, 1)
    variance_factor = float(b @ b) / dof_fit
    cn = np.linalg.norm(A, axis=0)
    cn[cn == 0] = 1.0
    As = A / cn
    Dv = D * variance_factor
    try:
        cov_s = np.linalg.inv(As.T @ As + np.diag(Dv / cn ** 2))
    except np.linalg.LinAlgError:
        cov_s = np.linalg.pinv(As.T @ As + np.diag(Dv / cn ** 2))
    cov = variance_factor * cov_s / np.outer(cn, cn)
    u = np.linalg.norm(e[:, :3], axis=1) / sigma
    z = u / _robust_scale(u, inlier, 3)
    out = Fit(state, params, e[:, :3], w / sigma ** 2, outliers | exclude, z, cov, variance_factor,
              counters["iterations"], counters["jacobians"])
    if sig_r is not None:
        out.orientation_residuals = e[:, 3:]
        out.orientation_scale = blocks["k"]
    return out


def _trimmed_start(state, data, params, sigma, active, whiten, dof, threshold, max_iterations):
    """High-breakdown start: least trimmed squares (Rousseeuw's C-steps) of the frames alone.

    The base and tool frames (params of layer "frames") are fitted to the h = (N + p + 1) / 2
    active rows that fit the current (nominal) model best, p the rows that many frame
    parameters need; the h best rows of that fit are re-picked until the set stops changing.
    The trimmed set's robust scale then marks rows far out (above threshold sigmas), which the
    robust refinement leaves aside; the final outlier test judges every row again against the
    refined model, so a good row set aside here comes back. With up to half the rows bad, the
    half that fits is the good one as long as the model's own error is smaller than the gross
    errors, which is the case for a nominal model against shifted or mis-measured rows.
    Returns the state with its frames fitted, and the rows set aside."""
    frames = [p for p in params if p.layer == "frames"]
    idx = np.nonzero(active)[0]
    n_act = len(idx)
    p_rows = -(-len(frames) // 3)
    h = min(n_act, max((n_act + p_rows + 1) // 2, p_rows + 1))
    e = pose_rows(state, data, [], None, jacobian=False)[0]
    u = np.linalg.norm(e[:, :3], axis=1) / sigma  # positions: their sigma is known
    chosen = idx[np.argsort(u[idx])[:h]]
    for _ in range(8):
        if frames:
            keep = np.zeros(len(data), dtype=bool)
            keep[chosen] = True
            state = fit(state, data, frames, sigma, loss="linear", robust=False, exclude=~keep,
                        max_iterations=max_iterations).state
        e = pose_rows(state, data, [], None, jacobian=False)[0]
        u = np.linalg.norm(e[:, :3], axis=1) / sigma  # positions: their sigma is known
        new = idx[np.argsort(u[idx])[:h]]
        if set(new.tolist()) == set(chosen.tolist()) or not frames:
            break
        chosen = new
    # the trimmed set holds the smallest fraction h / N of the norms: its median estimates the
    # (h / 2N)-quantile of the chi distribution, which makes the scale consistent for all rows
    scale = _consistent_scale(u[chosen], h / max(n_act, 1), 3)
    far = (u / scale > threshold) & active
    return state, far


def _consistent_scale(u_trimmed: np.ndarray, fraction: float, dof: int) -> float:
    """Robust sigma multiplier from the smallest `fraction` of chi_dof-distributed norms: their median
    estimates the fraction/2-quantile of chi_dof."""
    from scipy.special import gammaincinv  # noqa: PLC0415  (scipy.stats costs 2.5 s to import)
    q = float(np.sqrt(2.0 * gammaincinv(dof / 2.0, min(max(fraction, 0.05), 1.0) / 2.0)))  # chi_dof quantile
    return max(float(np.median(u_trimmed)) / q, 1e-9)


# --------------------------------------------------------------------------- statistics and reports


def error_statistics(norms_m: np.ndarray) -> dict:
    """mean, RMS, P95 and max of position errors, in mm."""
    x = np.asarray(norms_m, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0, "mean_mm": None, "rms_mm": None, "p95_mm": None, "max_mm": None}
    return {"n": int(x.size), "mean_mm": float(x.mean()), "rms_mm": float(np.sqrt(np.mean(x ** 2))),
            "p95_mm": float(np.percentile(x, 95)), "max_mm": float(x.max())}


def _readable(p: Param, state: ModelState, nominal: ModelState):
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
        value, value0, unit, dfac, dunit, sfac = _readable(p, fit_.state, nominal)
        out.append({"name": p.name, "layer": p.layer, "unit": unit, "nominal": float(value0), "value": float(value),
                    "delta": float((value - value0) * dfac), "std": float(s * sfac), "delta_unit": dunit})
    return out


def frames_report(state: ModelState, target_names: tuple[str, ...], station_names: tuple[str, ...] = ("",)) -> dict:
    xyz, rpy = transform_to_xyz_rpy(state.robot.base)
    out = {"base": {"xyz_mm": [float(v) for v in xyz * 1e3], "rpy_deg": [float(v) for v in rpy / DEG]},
           "targets": {name: {"xyz_mm": [float(v) for v in state.offsets[k] * 1e3]}
                       for k, name in enumerate(target_names)},
           "tool_rpy_deg": [float(v) for v in transform_to_xyz_rpy(state.robot.tool)[1] / DEG]}
    if state.stations is not None and len(station_names) > 1:
        out["stations"] = {}
        for k, name in enumerate(station_names):
            xyz, rpy = transform_to_xyz_rpy(state.stations[k] @ state.robot.base)
            out["stations"][name] = {"base_xyz_mm": [float(v) for v in xyz * 1e3],
                                     "base_rpy_deg": [float(v) for v in rpy / DEG]}
    return out


# --------------------------------------------------------------------------- the whole calibration


@dataclass
class CalibrationResult:
    robot: Robot  # the calibrated description (with_error_terms and a `calibration` extras key)
    state: ModelState
    fit: Fit
    layers: tuple[str, ...]  # the layers kept
    layer_report: list[dict]  # per combination: layers, n_parameters, training, heldout, kept
    parameters: list[dict]
    dropped: list[dict]
    identifiability: Identifiability
    notes: list[str]
    data: Measurements
    sigma: np.ndarray
    summary: dict = field(default_factory=dict)

    def residual_table(self) -> dict:
        """Columns of residuals.csv: one row per measurement."""
        e = self.fit.residuals * 1e3
        return {"row": self.data.rows, "target": [self.data.target_names[k] for k in self.data.target],
                "dx_mm": e[:, 0], "dy_mm": e[:, 1], "dz_mm": e[:, 2], "norm_mm": np.linalg.norm(e, axis=1),
                "sigma_mm": self.sigma * 1e3, "normalised": self.fit.normalised,
                "weight": self.fit.weights * self.sigma ** 2, "outlier": self.fit.outliers.astype(int)}

    def report(self) -> dict:
        return self.summary


def _say(options: CalibrationOptions, text: str):
    if options.progress:
        options.progress(text)


def combo_name(layers) -> str:
    return "+".join(layers) if layers else "nominal"


def _data_check(state: ModelState, data: Measurements, params: list[Param], sigma: np.ndarray,
                tolerance: float, robot: Robot, priors: ParameterPriors = DEFAULT_PRIORS
                ) -> tuple[Identifiability, list[int]]:
    """Identifiability of the (structurally identifiable) params with this data, and the ones it loses."""
    _, J = pose_rows(state, data, params)
    A = _whitened_matrix(J, sigma, orientation_sigma(data))
    ident = analyse_identifiability(A, params, tolerance, len(np.unique(data.pose_ids())), robot, priors)
    lost = [j for j in range(len(params)) if j not in ident.kept]
    return ident, lost


def _pose_summary(data: Measurements) -> str:
    span = np.rad2deg(data.q.max(axis=0) - data.q.min(axis=0))
    return "joint ranges covered: " + ", ".join(f"q{i + 1} {s:.0f} deg" for i, s in enumerate(span))


# a fold's fit starts at the all-rows optimum and stops once a step gains less than this fraction of the cost:
# its held-out errors then differ from the converged ones by a few parts per million
FOLD_TOLERANCE = 1e-6


class _CrossValidator:
    """Held-out errors of layer combinations; folds are whole poses, seeded, computed on demand.

    Two kinds of folds: random (k-fold) and spatially blocked (k regions of the joint space,
    spatial_blocks), so a layer is judged on interpolation and on extrapolation to a region its
    fit did not see."""

    def __init__(self, start: ModelState, data: Measurements, sigma: np.ndarray, options: CalibrationOptions,
                 reject: np.ndarray, frames: tuple[str, ...]):
        self.data, self.sigma, self.options, self.reject = data, sigma, options, reject
        ids = data.pose_ids()
        first = np.unique(ids, return_index=True)[1]
        block_of_pose = spatial_blocks(start.robot, data.q[first], options.folds, options.seed)
        self.splits = {"random": group_folds(ids, options.folds, options.seed)}
        if options.blocked_folds:
            self.splits["blocked"] = block_of_pose[ids]
        self.starts = {}
        for kind, fold in self.splits.items():
            for k in range(options.folds):
                train = fold != k
                self.starts[kind, k] = initial_frames(start, data.subset(train), sigma[train],
                                                      fit_base="base" in frames, fit_targets="tool" in frames)
        self.cache: dict[tuple, dict] = {}
        self.states: dict[tuple, ModelState] = {}

    def heldout(self, combo: tuple, params: list[Param], prior: np.ndarray | None = None,
                warm: ModelState | None = None) -> dict:
        """Held-out position error (N,) m of every row per kind of fold, each predicted by the fit without its fold.

        warm: the same model fitted to all rows; each fold's fit starts from it (the fold's own
        optimum is found from there in a few iterations; its frames are the fold's closed-form ones)."""
        key = (combo, None if prior is None else tuple(np.round(prior, 12)))
        if key in self.cache:
            return self.cache[key]
        o, data = self.options, self.data
        result = {}
        for kind, fold in self.splits.items():
            out = np.full(len(data), np.nan)
            for k in range(o.folds):
                test, train = fold == k, fold != k
                if warm is not None:
                    s0 = warm.copy()
                    s0.robot = dataclasses.replace(s0.robot, base=self.starts[kind, k].robot.base)
                    s0.stations = None if self.starts[kind, k].stations is None else self.starts[kind, k].stations.copy()
                else:
                    s0 = self.starts[kind, k].copy()
                _zero_layers(s0, [layer for layer in LAYERS if layer not in combo])
                # the rows were judged on all data (reject): a fold refits the others by least squares
                f = fit(s0, data.subset(train), params, self.sigma[train], loss=o.loss, loss_scale=o.loss_scale,
                        outlier_threshold=o.outlier_threshold, max_iterations=o.max_iterations,
                        exclude=self.reject[train], prior=prior, robust=False, tolerance=FOLD_TOLERANCE,
                        final_jacobian=False)
                out[test] = np.linalg.norm(data.p[test] - predict(f.state, data.subset(test)), axis=1)
                self.states[key, kind, k] = f.state
            result[kind] = out
        self.cache[key] = result
        return result

    def residual_layer(self, combo: tuple, prior: np.ndarray | None, fit_layer, apply_layer) -> dict:
        """Held-out errors (per kind of fold) of the fold fits of combo with a residual layer on top:
        fit_layer(q, residuals, sigma) on each fold's training rows, apply_layer(layer, q) -> (M, 3) on its test rows."""
        key = (combo, None if prior is None else tuple(np.round(prior, 12)))
        data, result = self.data, {}
        for kind, fold in self.splits.items():
            out = np.full(len(data), np.nan)
            for k in range(self.options.folds):
                test, train = fold == k, fold != k
                state = self.states[key, kind, k]
                use = train & ~self.reject
                R = state.robot.base[:3, :3]  # the layer works in the robot's base frame
                layer = fit_layer(data.q[use], (data.p[use] - predict(state, data.subset(use))) @ R, self.sigma[use])
                pred = predict(state, data.subset(test)) + apply_layer(layer, data.q[test]) @ R.T
                out[test] = np.linalg.norm(data.p[test] - pred, axis=1)
            result[kind] = out
        return result


PRIOR_GROUPS = ("joint", "gear", "gear_high", "backlash")  # pulled to nominal; frames free, compliance and thermal physical


def prior_for(params: list[Param], strength: float | None, priors: ParameterPriors = DEFAULT_PRIORS
              ) -> np.ndarray | None:
    """(P,) prior 1-sigma of each parameter's deviation from nominal: strength x its a-priori size
    (robots.priors) for the groups in PRIOR_GROUPS, none (inf) for the others; None without priors."""
    if strength is None:
        return None
    return np.array([strength * priors.of_kind(p.kind) if p.group in PRIOR_GROUPS else np.inf for p in params])


def _zero_layers(state: ModelState, layers):
    """Switch layers off in a state (their values to zero)."""
    for layer in layers:
        if layer == "compliance":
            state.terms.compliance[:] = 0.0
        elif layer == "gear":
            state.terms.gear[:] = 0.0
        elif layer == "gear_high":
            state.terms.gear_high[:] = 0.0
        elif layer == "backlash":
            state.terms.backlash[:] = 0.0
        elif layer == "thermal":
            state.terms.cte = 0.0


def _tilt_only_compliance(robot: Robot, q: np.ndarray) -> list[int]:
    """Joints (0-based) whose gravity torque vanishes at every row when the base stands level
    (its axis parallel to gravity): their torque, and so their compliance, is seen only through
    the base's tilt."""
    if not (robot.has_masses or robot.payload_mass > 0):
        return []
    level = dataclasses.replace(robot, base=np.eye(4))
    tau = np.abs(gravity_torques(level, q))
    top = tau.max()
    if top <= 0:
        return []
    return [i for i in range(robot.n_joints) if tau[:, i].max() <= 1e-9 * top]


def _implausible_compliance(f: Fit, tilt_only: list[int]) -> list[tuple[str, str]]:
    """(name, why) of the fitted compliances that cannot be physical (see calibrate)."""
    values = {p.index: f.state.terms.compliance[p.index] for p in f.params if p.group == "compliance"}
    loaded = [v for i, v in values.items() if i not in tilt_only]
    out = []
    for i, v in values.items():
        if v < 0:
            out.append((f"c{i + 1}", f"a negative compliance ({v / DEG_PER_KNM:.3g} deg/kNm) is not physical"))
        elif i in tilt_only and loaded and v > max(loaded):
            out.append((f"c{i + 1}", f"joint {i + 1}'s axis is vertical on a level base (its gravity torque comes "
                                     f"only from the base's tilt) and its fitted compliance {v / DEG_PER_KNM:.3g} "
                                     "deg/kNm exceeds every weight-carrying joint's: it stands in for other errors "
                                     f"periodic in q{i + 1}"))
    return out


def _unseparated_frames(state: ModelState, data: Measurements, frames: tuple[str, ...], six: bool,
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
    ident, lost = _data_check(state, data, params, sigma, options.rank_tolerance, robot, options.priors)
    if not lost:
        return []
    if len(lost) == len(params):
        raise CalibrationError(f"the {len(data)} rows identify none of the {len(params)} frame parameters: nothing "
                               f"useful can be calibrated ({_pose_summary(data)})")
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


def calibrate(robot: Robot, data: Measurements, options: CalibrationOptions | None = None) -> CalibrationResult:
    """Calibrate robot (a description, or a calibrated model to refit) from tool-point measurements.

    Raises CalibrationError with the numbers when the data cannot identify the requested model.
    """
    options = options or CalibrationOptions()
    notes = validate_measurements(robot, data)
    sigma = measurement_sigma(robot, data, options)
    ids = data.pose_ids()
    n_poses = int(len(np.unique(ids)))
    repeats = len(data) - len(np.unique(ids * len(data.target_names) + data.target))
    fit_kw = dict(loss=options.loss, loss_scale=options.loss_scale, outlier_threshold=options.outlier_threshold,
                  max_iterations=options.max_iterations)

    # what to identify
    if options.only:
        bad = [g for g in options.only if g not in GROUPS]
        if bad:
            raise CalibrationError(f"--only: unknown group '{bad[0]}' (use {', '.join(GROUPS)})")
        frames = tuple(g for g in ("base", "tool") if g in options.only)
        requested = tuple(layer for layer in LAYERS if layer in options.only)
    else:
        frames = ("base", "tool")
        requested = LAYERS if options.terms is None else tuple(options.terms)
        bad = [t for t in requested if t not in LAYERS]
        if bad:
            raise CalibrationError(f"--terms: unknown layer '{bad[0]}' (use {', '.join(LAYERS)})")
        requested = tuple(layer for layer in LAYERS if layer in requested)
    explicit = options.terms is not None or bool(options.only)
    if not explicit and options.folds < 2:
        # no layer selection to judge them: the extensions only when asked for (--terms)
        requested = tuple(layer for layer in requested if layer not in EXTENSION_LAYERS)
    if "thermal" in requested:
        temperature = data.temperature
        if temperature is None or not np.all(np.isfinite(temperature)) or np.ptp(temperature) <= 0:
            why = ("the measurements have no temperature_c column" if temperature is None else
                   "the temperature_c column has missing values" if not np.all(np.isfinite(temperature)) else
                   "the temperature did not vary")
            if explicit:
                raise CalibrationError(f"the thermal layer needs the temperature of each row: {why}")
            requested = tuple(layer for layer in requested if layer != "thermal")
            if temperature is not None:
                notes.append(f"thermal layer not considered: {why}")
    if "compliance" in requested and not (robot.has_masses or robot.payload_mass > 0):
        if explicit:
            raise CalibrationError(f"{robot.name} has no link masses or payload in its description: the compliance "
                                   "layer needs gravity torques (give mass and com per joint)")
        requested = tuple(layer for layer in requested if layer != "compliance")
        notes.append("compliance layer not considered: the description has no link masses or payload")

    start = initial_state(robot, data)
    nominal = start.copy()
    if not options.only:
        _zero_layers(start, requested)  # a calibration identifies its layers afresh
    if "thermal" in requested and not options.only:  # lengths at the data's mean temperature; growth relative to it
        start.terms.reference_c = float(np.mean(data.temperature))
    six = uses_orientation(data)
    # frame parameters these poses cannot separate (one tool orientation: the tool offset goes with the
    # base translation) are fixed at their nominal values and reported; refused only if none is left
    fixed_frames = _unseparated_frames(start, data, frames, six, sigma, options, robot)
    if fixed_frames:
        notes.append("fixed at their nominal values (the poses cannot separate them): " +
                     "; ".join(d["reason"] for d in fixed_frames))
    fit_targets = "tool" in frames and not any(d["name"].startswith(("tool_t", "target_")) for d in fixed_frames)
    start = initial_frames(start, data, sigma, fit_base="base" in frames, fit_targets=fit_targets)
    rms0 = float(np.sqrt(np.mean(np.sum((data.p - predict(start, data)) ** 2, axis=1))))
    _say(options, f"{len(data)} measurements, {n_poses} distinct poses, {len(data.target_names)} target(s); "
                  f"closed-form frames: RMS {rms0 * 1e3:.3f} mm with the starting model")
    if rms0 > 0.05 * max(robot.reach(), 0.1):
        off = np.linalg.norm(data.p - predict(start, data), axis=1)
        worst = np.argsort(off)[::-1][:max(1, len(data) // 10)]
        worst = worst[off[worst] > 5 * np.median(off) + 1e-3]  # a few rows far off the rest: name them
        if worst.size:
            raise CalibrationError(
                f"{'row' if worst.size == 1 else 'rows'} {_row_list(data.rows[np.sort(worst)])} "
                f"{'is' if worst.size == 1 else 'are'} "
                f"{off[worst].max() * 1e3:.1f} mm off the best rigid placement, the median row "
                f"{np.median(off) * 1e3:.1f} mm: a mistyped or mis-associated measurement? (remove the row)")
        raise CalibrationError(
            f"the measured positions do not fit {robot.name}'s kinematics: RMS {rms0 * 1e3:.1f} mm after the best "
            "rigid placement (wrong robot, joint order, joint_map or units?)")

    # the model's own identifiability (random poses) fixes the parameterisation
    candidates = candidate_parameters(start.robot, data.target_names, requested, frames, six, data.n_stations)
    structural = structural_identifiability(start, candidates, len(data.target_names), options.rank_tolerance,
                                            orientation=six, n_stations=data.n_stations)
    keep = {candidates[j].name for j in structural.kept} - {d["name"] for d in fixed_frames}
    tilt_only = _tilt_only_compliance(start.robot, data.q) if "compliance" in requested else []
    _say(options, f"model: {len(candidates)} candidate parameters, structural rank {structural.rank} from positions")

    def params_for(layers) -> list[Param]:
        return [p for p in candidate_parameters(start.robot, data.target_names, tuple(layers), frames, six,
                                                data.n_stations) if p.name in keep]

    support_cache: dict[tuple, str | None] = {}
    check = {"data": data, "sigma": sigma, "n_poses": n_poses}  # the rows the support is judged on

    def refusal(layers) -> str | None:
        """None if the data identifies this combination, else why not."""
        if layers in support_cache:
            return support_cache[layers]
        ps = params_for(layers)
        why = None
        cd, npo = check["data"], check["n_poses"]
        if npo < len(ps):
            why = (f"{npo} distinct poses for the {len(ps)} parameters of {combo_name(layers)}: need at least "
                   f"{len(ps)} poses" + (f" ({repeats} of the {len(data)} rows repeat a pose)" if repeats else ""))
        else:
            ident, lost = _data_check(start, cd, ps, check["sigma"], options.rank_tolerance, robot, options.priors)
            if lost:
                reasons = "; ".join(d["reason"] for d in ident.dropped[:3])
                why = (f"the {npo} poses identify only {ident.rank} of the {len(ps)} parameters of "
                       f"{combo_name(layers)} (the model's structural rank); they cannot separate "
                       f"{', '.join(ps[j].name for j in lost[:6])} ({reasons}): too few or too similar poses, "
                       f"{_pose_summary(cd)}")
        support_cache[layers] = why
        return why

    full = requested
    if refusal(full):
        if explicit:
            raise CalibrationError(refusal(full))
        reduced = full
        for layer in REDUCTION_ORDER:
            if layer in reduced and refusal(reduced):
                notes.append(f"layer {layer} not considered: {refusal(reduced)}")
                reduced = tuple(x for x in reduced if x != layer)
        if refusal(reduced):
            raise CalibrationError(refusal(reduced))
        full = reduced

    # the richest supported model on all data finds the outliers most reliably
    _say(options, f"fitting {combo_name(full)} ({len(params_for(full))} parameters)")
    # the trimmed (high-breakdown) start for calibrations; a re-registration of a calibrated model's frames
    # (--only base,tool, often 10-20 rows) starts from the closed-form frames: with so few rows per frame
    # parameter, a trimmed half can be fitted to fit unusually well and the model's own error in the
    # other rows would be taken for gross errors
    frames_only_refit = bool(options.only) and set(options.only) <= {"base", "tool"}
    fit_full = fit(start, data, params_for(full), sigma, high_breakdown=not frames_only_refit, **fit_kw)
    reject = fit_full.outliers.copy()
    if reject.any():
        _say(options, f"{reject.sum()} measurements rejected as outliers (rows {_row_list(data.rows[reject])})")
        # the "enough poses" rule again, on the rows that are left
        check["data"] = data.subset(~reject)
        check["sigma"] = sigma[~reject]
        check["n_poses"] = int(len(np.unique(check["data"].pose_ids())))
        support_cache.clear()
        why = refusal(full)
        if why and not full:
            # frames only: each pose gives three equations, so fewer poses than frame parameters still
            # determine them when the rank says so (a 10-row re-registration with 2 rows rejected)
            ident_f, lost_f = _data_check(start, check["data"], params_for(()), check["sigma"],
                                          options.rank_tolerance, robot)
            if not lost_f:
                notes.append(f"after rejecting {reject.sum()} outlier rows, {check['n_poses']} poses remain for the "
                             f"{len(params_for(()))} frame parameters: they still determine them (three equations "
                             "per pose)")
                why = None
        if why:
            if explicit:
                raise CalibrationError(f"after rejecting {reject.sum()} outlier rows: {why}")
            reduced = full
            for layer in REDUCTION_ORDER:
                if layer in reduced and refusal(reduced):
                    notes.append(f"layer {layer} not considered after rejecting {reject.sum()} outlier rows: "
                                 f"{refusal(reduced)}")
                    reduced = tuple(x for x in reduced if x != layer)
            if refusal(reduced):
                raise CalibrationError(f"after rejecting {reject.sum()} outlier rows: {refusal(reduced)}")
            full = reduced
            _say(options, f"refitting {combo_name(full)} ({len(params_for(full))} parameters) without the outliers")
            fit_full = fit(start, data, params_for(full), sigma, exclude=reject, **fit_kw)
            reject = fit_full.outliers.copy()
    n_poses_used = check["n_poses"]

    layer_rows: dict[tuple, dict] = {}
    chosen = full
    select = options.folds >= 2 and not options.only and len(full) > 0
    if select:
        if n_poses_used < 2 * options.folds:
            raise CalibrationError(f"{n_poses_used} distinct poses are too few for {options.folds}-fold cross-validation "
                                   "(use --folds 0 to keep every requested layer)")
        cv = _CrossValidator(start, data, sigma, options, reject, frames)
        fits = {full: fit_full}
        # how hard poorly identified parameters are pulled to their nominal values: chosen by the
        # held-out error of the richest model (none, or PRIOR_SCALE times a strength)
        prior_scores, prior_rows = {}, {}
        for strength in ((None,) + tuple(options.prior_strengths) if options.prior_strength == "auto"
                         else (options.prior_strength,)):
            ps = params_for(full)
            helds = cv.heldout(full, ps, prior_for(ps, strength, options.priors), warm=fit_full.state)
            prior_scores[strength] = heldout_score(helds, reject) * 1e3
            prior_rows[strength] = np.concatenate([v[~reject] for v in helds.values()])
            _say(options, f"priors {'none' if strength is None else f'{strength:g} x a-priori sizes'}: held-out RMS "
                          f"{prior_scores[strength]:.4f} mm ({combo_name(full)})")
        # the strongest prior whose held-out error is within one standard error of the best one
        best = min(prior_scores, key=prior_scores.get)
        prior_strength = best
        for strength in reversed(list(prior_scores)):
            if strength == best or not significantly_better(prior_rows[best], prior_rows[strength]):
                prior_strength = strength
                break
        if prior_strength is not None:
            fits = {}
        held_rows: dict[tuple, np.ndarray] = {}
        held_kinds: dict[tuple, dict] = {}

        def evaluate(combo):
            if combo in layer_rows:
                return layer_rows[combo]["score_mm"]
            ps = params_for(combo)
            _say(options, f"cross-validating {combo_name(combo)} ({len(ps)} parameters, {options.folds} folds"
                          + (", random and spatially blocked)" if options.blocked_folds else ")"))
            if combo not in fits:
                s0 = start.copy()
                _zero_layers(s0, [x for x in LAYERS if x not in combo])
                fits[combo] = fit(s0, data, ps, sigma, exclude=reject,
                                  prior=prior_for(ps, prior_strength, options.priors), **fit_kw)
            f = fits[combo]
            helds = cv.heldout(combo, ps, prior_for(ps, prior_strength, options.priors), warm=f.state)
            held = helds["random"]
            inl = ~(f.outliers | reject)
            layer_rows[combo] = {
                "layers": list(combo), "name": combo_name(combo), "n_parameters": len(ps),
                "training": error_statistics(np.linalg.norm(f.residuals[inl], axis=1)),
                "heldout": error_statistics(held[~reject]), "variance_factor": f.variance_factor,
                "score_mm": heldout_score(helds, reject) * 1e3,
            }
            if "blocked" in helds:
                layer_rows[combo]["heldout_blocked"] = error_statistics(helds["blocked"][~reject])
            held_rows[combo] = np.concatenate([v[~reject] for v in helds.values()])
            held_kinds[combo] = {kind: v[~reject] for kind, v in helds.items()}
            return layer_rows[combo]["score_mm"]

        def keeps(current, smaller, extensions):
            # keep the layer only if it lowers the held-out error by more than one standard error of the
            # paired difference (the one-standard-error rule): a layer that helps by noise is left out; an
            # extension must do so on each kind of fold on its own (random and blocked: the pooled rows hold
            # every row twice, which makes the pooled standard error too small)
            if extensions:
                return all(significantly_better(held_kinds[current][k], held_kinds[smaller][k])
                           for k in held_kinds[current])
            return significantly_better(held_rows[current], held_rows[smaller])

        # backward elimination: drop the layer whose removal lowers the held-out error most, until none does;
        # the extensions (EXTENSION_LAYERS: higher gear harmonics, thermal growth) are judged first, each on top
        # of everything else, and once they have shown their worth the other layers are judged as before
        current = backward_elimination(full, evaluate, keeps, admissible=lambda combo: refusal(combo) is None,
                                       first=EXTENSION_LAYERS)
        chosen = current
        for baseline in ((), ("geometry",)):  # what the user has today, and plain DH calibration
            if baseline not in layer_rows and (not baseline or "geometry" in requested) and refusal(baseline) is None:
                evaluate(baseline)
        # never worse than nominal on its own cross-validation: the frames-only model is the floor
        if () in layer_rows and chosen != () and layer_rows[()]["score_mm"] < layer_rows[chosen]["score_mm"]:
            warning = (f"the calibrated layers ({combo_name(chosen)}) predict held-out poses worse than the nominal "
                       f"model (held-out RMS {layer_rows[chosen]['score_mm']:.4f} mm against "
                       f"{layer_rows[()]['score_mm']:.4f} mm): kept the nominal model with its frames fitted")
            notes.append("warning: " + warning)
            _say(options, "warning: " + warning)
            chosen = ()
        summary_line = ", ".join(f"{r['name']} {r['heldout']['rms_mm']:.4f}"
                                 + (f"/{r['heldout_blocked']['rms_mm']:.4f}" if "heldout_blocked" in r else "")
                                 for r in layer_rows.values())
        _say(options, f"held-out RMS (mm{', random/blocked folds' if options.blocked_folds else ''}): "
                      f"{summary_line}; kept: {combo_name(chosen)}")

    if not select:
        prior_strength, prior_scores = None, {}

    def fit_of(combo) -> Fit:
        """The fit of a combination on all rows: the one made already, else a new one."""
        if combo == full and prior_strength is None:
            return fit_full
        if select and combo in fits:
            return fits[combo]
        s0 = start.copy()
        _zero_layers(s0, [x for x in LAYERS if x not in combo and x in requested])
        ps = params_for(combo)
        return fit(s0, data, ps, sigma, prior=prior_for(ps, prior_strength, options.priors), **fit_kw)

    final_params = params_for(chosen)
    final = fit_of(chosen)
    # thermal growth kept only with a coefficient a structure can have (0 .. options.max_cte): a larger one
    # stands in for something else that drifted with the temperature (time, the tracker's air model)
    layer_vetoes: dict[str, str] = {}
    if "thermal" in chosen and not 0.0 <= final.state.terms.cte <= options.max_cte:
        layer_vetoes["thermal"] = (f"layer thermal not kept: its fitted expansion coefficient "
                                   f"{final.state.terms.cte / PPM:.3g} ppm/K is outside 0 .. {options.max_cte / PPM:.3g} "
                                   "ppm/K (CalibrationOptions.max_cte), what an arm's structure can have: it stands in for "
                                   "other errors that drifted with the temperature")
        notes.append(layer_vetoes["thermal"])
        chosen = tuple(x for x in chosen if x != "thermal")
        final_params = params_for(chosen)
        final = fit_of(chosen)
    # compliance kept only where physically plausible: no joint is negatively compliant, and a joint whose
    # gravity torque comes only from the base's tilt (axis vertical on a level base) is not softer than
    # every joint that carries the arm's weight; the others are fixed at zero and the model refitted
    implausible = _implausible_compliance(final, tilt_only) if "compliance" in chosen else []
    if implausible:
        for name, why in implausible:
            notes.append(f"{name} fixed at 0: {why}")
            keep.discard(name)
        final_params = params_for(chosen)
        s0 = start.copy()
        _zero_layers(s0, [x for x in LAYERS if x not in chosen and x in requested])
        final = fit(s0, data, final_params, sigma, exclude=reject,
                    prior=prior_for(final_params, prior_strength, options.priors),
                    **fit_kw)
    # a Gaussian-process residual layer over the joint angles, kept only when it lowers the held-out error
    residual_gp, gp_report, gp_dropped = None, None, []
    if select and options.residual_gp and n_poses_used >= 4 * options.folds:
        from compensation.calibration.residual_gp import fit_residual_gp  # noqa: PLC0415
        prior_c = prior_for(params_for(chosen), prior_strength, options.priors)
        key = (chosen, None if prior_c is None else tuple(np.round(prior_c, 12)))
        if key not in cv.cache:
            cv.heldout(chosen, params_for(chosen), prior_c)
        without = cv.cache[key]
        seed = options.seed
        inl = ~final.outliers
        R = final.state.robot.base[:3, :3]
        e_base = (data.p[inl] - predict(final.state, data.subset(inl))) @ R  # residuals in the base frame
        b = np.concatenate([v[~reject] for v in without.values()])
        gp_report = {"kept": None, "heldout_without": {k: error_statistics(v[~reject]) for k, v in without.items()},
                     "kernels": {}}
        best_kernel, best_rows = None, b
        for kernel in options.gp_kernels:
            _say(options, f"cross-validating a GP residual layer ({kernel} kernel) on {combo_name(chosen)}")
            # hyperparameters from all rows (seeded restarts), re-optimised in each fold from there
            full_gp = fit_residual_gp(data.q[inl], e_base, sigma[inl], seed=seed, kernel=kernel)
            if float(np.max(full_gp.signal)) <= full_gp.noise:  # no structure above the noise: nothing to validate
                gp_report["kernels"][kernel] = {"admissible": False, "signal_mm": [float(v) for v in
                                                np.atleast_1d(full_gp.signal) * 1e3], "noise_mm": full_gp.noise * 1e3}
                _say(options, f"GP residual layer ({kernel}): its signal is below its noise, not kept")
                continue
            with_gp = cv.residual_layer(chosen, prior_c, lambda q, e, sg, g0=full_gp: fit_residual_gp(
                q, e, sg, seed=seed, start=g0), lambda g, q: g.predict(q))
            a = np.concatenate([v[~reject] for v in with_gp.values()])
            # kept when it found structure (its signal above its noise), lowers the pooled held-out error by
            # more than one standard error, and makes neither kind of fold (random, blocked) worse
            ok = float(np.max(full_gp.signal)) > full_gp.noise and significantly_better(a, b) and all(
                np.sqrt(np.mean(with_gp[k][~reject] ** 2)) <= np.sqrt(np.mean(without[k][~reject] ** 2))
                for k in with_gp)
            gp_report["kernels"][kernel] = {
                "heldout_with": {k: error_statistics(v[~reject]) for k, v in with_gp.items()}, "admissible": bool(ok),
                "length_deg": [float(v) for v in np.rad2deg(full_gp.length)],
                "signal_mm": [float(v) for v in np.atleast_1d(full_gp.signal) * 1e3],
                "noise_mm": full_gp.noise * 1e3}
            _say(options, f"GP residual layer ({kernel}): held-out RMS " + ", ".join(
                f"{k} {np.sqrt(np.mean(with_gp[k][~reject] ** 2)) * 1e3:.4f} (without "
                f"{np.sqrt(np.mean(without[k][~reject] ** 2)) * 1e3:.4f})" for k in with_gp) + " mm")
            if ok and (best_kernel is None or significantly_better(a, best_rows) or
                       np.mean(a ** 2) < np.mean(best_rows ** 2)):
                best_kernel, best_rows, residual_gp = kernel, a, full_gp
        gp_report["kept"] = best_kernel
        _say(options, f"GP residual layer: {'kept, ' + best_kernel + ' kernel' if best_kernel else 'not kept'}")
        if best_kernel is None:
            gp_dropped.append({"name": "residual_gp", "absorbed_by": [], "coefficients": [], "kind": "layer",
                               "reason": "GP residual layer not kept: it did not lower the held-out error"})
    ident, _ = _data_check(final.state, data, final_params, sigma, options.rank_tolerance, robot, options.priors)
    final.identifiability = ident
    training = error_statistics(np.linalg.norm(final.residuals[~final.outliers], axis=1))
    layer_report = []
    for combo, row in layer_rows.items():
        layer_report.append({**row, "kept": combo == chosen})
    if not layer_report:
        layer_report.append({"layers": list(chosen), "name": combo_name(chosen), "n_parameters": len(final_params),
                             "training": training, "heldout": None, "variance_factor": final.variance_factor,
                             "kept": True})
    layer_report.sort(key=lambda r: (len(r["layers"]), [LAYERS.index(x) for x in r["layers"]]))
    heldout = layer_rows[chosen]["heldout"] if chosen in layer_rows else None

    # what was fixed, and why
    dropped = list(gp_dropped)
    for d in structural.dropped:
        p = next(c for c in candidates if c.name == d["name"])
        if p.layer == "frames" or p.layer in chosen:
            dropped.append({**d, "kind": "structural"})
    dropped += [{**d, "reason": f"{d['reason']}: fixed at its nominal value, the poses cannot separate it"}
                for d in fixed_frames]
    for layer in requested:
        if layer in layer_vetoes:
            dropped.append({"name": layer, "absorbed_by": [], "coefficients": [], "reason": layer_vetoes[layer],
                            "kind": "layer"})
        elif layer not in chosen:
            with_ = [r for c, r in layer_rows.items() if layer in c]
            text = f"layer {layer} not kept: it did not lower the held-out error"
            if with_ and layer_rows.get(chosen):
                best_with = min(with_, key=lambda r: r["score_mm"])
                text += (f" (held-out RMS {best_with['score_mm']:.4f} mm with it as {best_with['name']}, "
                         f"{layer_rows[chosen]['score_mm']:.4f} mm without; mean of random and blocked folds)"
                         if options.blocked_folds else
                         f" (held-out RMS {best_with['heldout']['rms_mm']:.4f} mm with it as {best_with['name']}, "
                         f"{layer_rows[chosen]['heldout']['rms_mm']:.4f} mm without)")
            dropped.append({"name": layer, "absorbed_by": [], "coefficients": [], "reason": text, "kind": "layer"})
    parameters = parameter_table(final, nominal)
    for row in parameters:
        prior = options.priors.of_kind(next(p.kind for p in final_params if p.name == row["name"]))
        si_std = row["std"] / _readable(next(p for p in final_params if p.name == row["name"]), final.state, nominal)[5]
        row["poorly_determined"] = bool(si_std > prior)
    weak = [r["name"] for r in parameters if r["poorly_determined"] and r["layer"] != "frames"]
    if weak:
        notes.append(f"{len(weak)} parameters have a standard deviation above their a-priori size "
                     f"(little information in these poses): {', '.join(weak[:10])}" + (" ..." if len(weak) > 10 else ""))
    if ident.condition_number > 1e4:
        notes.append(f"condition number {ident.condition_number:.3g}: the poses barely separate some parameters")

    t_final = final.state.terms
    result_layers = chosen if not options.only else tuple(
        x for x in LAYERS if (x == "compliance" and np.any(t_final.compliance)) or
        (x == "gear" and np.any(t_final.gear)) or (x == "backlash" and np.any(t_final.backlash)) or
        (x == "gear_high" and np.any(t_final.gear_high)) or (x == "thermal" and t_final.cte != 0.0))
    result_robot = calibrated_robot(final.state, data, result_layers)
    with_nominal(result_robot, robot)
    result_robot.extras.setdefault("calibration", {})
    result_robot.extras["calibration"].update({
        "terms": list(result_layers),
        "refit": list(options.only) if options.only else None,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "n_poses": n_poses, "n_measurements": int(len(data)),
        "training_rms_mm": round(training["rms_mm"], 5),
        "heldout_rms_mm": None if not heldout else round(heldout["rms_mm"], 5),
        "outliers": int(final.outliers.sum()),
        "region": region_record(data.q[~final.outliers]),
    })
    if residual_gp is not None:
        result_robot.extras["residual_gp"] = residual_gp.to_dict()
    elif not options.only:  # a refit of frames keeps the model's residual layer (it lives in joint space)
        result_robot.extras.pop("residual_gp", None)
    if result_robot.extras["calibration"]["refit"] is None:
        del result_robot.extras["calibration"]["refit"]
    outlier_rows = [{"row": int(data.rows[i]), "target": data.target_names[data.target[i]],
                     "error_mm": float(np.linalg.norm(final.residuals[i]) * 1e3),
                     "normalised": float(final.normalised[i])} for i in np.nonzero(final.outliers)[0]]
    summary = {
        "robot": robot.name,
        "measurements": {"rows": int(len(data)), "distinct_poses": n_poses, "repeated_rows": int(repeats),
                         "targets": list(data.target_names),
                         "sigma_mm": {"min": float(sigma.min() * 1e3), "max": float(sigma.max() * 1e3),
                                      "model": ("the rows' own std (x_std_mm ...)" if data.position_std is not None
                                                else "0.5 (15 um + 6 um/m x distance to the tracker) per axis")
                                               + (", combined with the robot's repeatability / 3"
                                                  if options.include_repeatability and robot.repeatability_mm else "")}},
        "terms": {"requested": list(requested), "kept": list(chosen), "only": list(options.only) if options.only else None},
        "priors": {"strength": prior_strength, "groups": list(PRIOR_GROUPS),
                   "heldout_rms_mm": {("none" if k is None else f"{k:g}"): v for k, v in prior_scores.items()},
                   "definition": "prior 1-sigma of a parameter's deviation from nominal = strength x its a-priori "
                                 "size; the strength with the lowest held-out RMS is used"},
        "layers": layer_report,
        "statistics": {"training": training, "heldout": heldout},
        "parameters": parameters,
        "frames": frames_report(final.state, data.target_names, data.station_names),
        "dropped": dropped,
        "identifiability": {
            "candidate_parameters": len(candidates), "structural_rank": structural.rank,
            "n_parameters": len(final_params), "rank": ident.rank,
            "condition_number": ident.condition_number, "observability_O1": ident.observability,
            "definitions": "condition number of the weighted Jacobian with unit-norm columns; O1 (Borm & Menq) = "
                           "geometric mean of the singular values of the weighted Jacobian with the parameters "
                           "scaled by their a-priori sizes (0.3 mm, 0.03 deg, 1e-7 rad/Nm, 30 arcsec, 0.005 deg), "
                           "over sqrt(poses)",
        },
        "solver": {"method": "Levenberg-Marquardt with analytic Jacobians, IRLS robust loss, then inlier refit",
                   "loss": options.loss, "iterations": final.iterations,
                   "jacobian_evaluations": final.jacobian_evaluations, "variance_factor": final.variance_factor,
                   "outlier_threshold_sigma": options.outlier_threshold},
        "outliers": outlier_rows,
        "residual_gp": gp_report,
        "notes": notes,
    }
    return CalibrationResult(result_robot, final.state, final, chosen, layer_report, parameters, dropped, ident,
                             notes, data, sigma, summary)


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
