"""Kinematic calibration from measured tool positions: arrays in, a calibrated model out (``calibrate``).

The measurement model is the one the product predicts with (robots.error_model): the rigid DH
chain at the effective joint angles q + joint_map^-1 (gear(theta) + c * tau(q)), the measured
point at a per-target offset in the flange frame, the base anywhere in the tracker (world)
frame; its parameters, state, prediction and Jacobian are in compensation.calibration.model.
The steps, each in the module of its concept:

1. `validation.validate_measurements`: shape, NaN, scale (metres labelled mm), joint limits,
   duplicated poses; one clear message each. `noise`: each row's sigma.
2. `model.initial_frames`: closed-form base frame (weighted Kabsch,
   robots.transforms.fit_rigid_transform) alternated with linear least squares for every
   target's offset, from the nominal (or given) model; nothing asked of the user.
3. `identification`: the structural identifiability of the model (random poses) fixes the
   parameterisation; data that loses more rank than that is refused with the numbers
   (`problem.CalibrationProblem.refusal`), or the layers are reduced when they were not asked for.
4. `fitting.fit`: robust Levenberg-Marquardt with the analytic Jacobian, outlier rejection,
   the covariance of the inlier fit; the richest supported model on all rows finds the outliers.
5. `layer_selection`: k-fold cross-validation over the layers (geometry, compliance, gear, and
   the others of LAYERS), random and spatially blocked folds: a layer that does not lower the
   held-out error is not kept; the prior strength and a GP residual layer chosen the same way.
6. `report`: the calibrated description, the parameter table and the summary (training and
   held-out statistics per layer combination, what was fixed and why).

Real data (issue 12) added, each chosen by held-out data, nothing set per dataset:
- rows may carry a measured orientation (6-DoF probe): the fit then has six rows per pose,
  the orientation weighted by its own std, the two blocks balanced by variance components,
  and the tool frame's rotation is identified; a `station` per row gives each tracker
  placement its own base frame (shared robot parameters);
- the fit starts with least trimmed squares of the frames against 25-40 % gross errors, and
  the "enough poses" rule is applied again to the rows left after rejection;
- poorly identified parameters (geometry, gear, backlash) are pulled to nominal by a prior
  whose strength is chosen by held-out error; compliances that cannot be physical are fixed;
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
from dataclasses import dataclass, field

import numpy as np

from compensation.calibration.fitting import Fit, fit
from compensation.calibration.identification import (Identifiability, data_identifiability,
                                                     structural_identifiability, unseparated_frames)
from compensation.calibration.layer_selection import (Selection, final_rows_for, prior_for, reselect_without,
                                                      select_layers, select_residual_gp, zero_layers)
from compensation.calibration.model import (DEG_PER_KNM, EXTENSION_LAYERS, GROUPS, LAYERS, CalibrationError,
                                            ModelState, candidate_parameters, initial_frames, initial_state, predict,
                                            uses_orientation)
from compensation.calibration.noise import measurement_sigma
from compensation.calibration.options import CalibrationOptions, combo_name, say
from compensation.calibration.problem import CalibrationProblem
from compensation.calibration.report import result_summary
from compensation.calibration.validation import row_list, validate_measurements
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from robots.description import Robot
from robots.error_model import PPM, gravity_torques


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


def calibrate(robot: Robot, data: Measurements, options: CalibrationOptions | None = None) -> CalibrationResult:
    """Calibrate robot (a description, or a calibrated model to refit) from tool-point measurements.

    Raises CalibrationError with the numbers when the data cannot identify the requested model.
    """
    options = options or CalibrationOptions()
    notes = validate_measurements(robot, data)
    ids = data.pose_ids()
    frames, requested, explicit = _requested_layers(robot, data, options, notes)
    problem = CalibrationProblem(robot, data, options, measurement_sigma(robot, data, options), notes,
                                 int(len(np.unique(ids))), len(data) - len(np.unique(ids * len(data.target_names)
                                                                                      + data.target)),
                                 frames, requested, explicit)
    _starting_model(problem)
    _parameterise(problem)
    full = problem.requested
    if problem.refusal(full):
        if explicit:
            raise CalibrationError(problem.refusal(full))
        full = problem.reduced(full)
    fit_full, reject, full = _fit_all_rows(problem, full)

    select = options.folds >= 2 and not options.only and len(full) > 0
    if select:
        if problem.check_poses < 2 * options.folds:
            raise CalibrationError(f"{problem.check_poses} distinct poses are too few for {options.folds}-fold "
                                   "cross-validation (use --folds 0 to keep every requested layer)")
        sel = select_layers(problem, full, fit_full, reject)
    else:
        sel = Selection(chosen=full)
    chosen, final, vetoes = _final_fit(problem, sel, full, fit_full, reject)
    residual_gp, gp_report, gp_dropped = None, None, []
    if select and options.residual_gp and problem.check_poses >= 4 * options.folds:
        residual_gp, gp_report, gp_dropped = select_residual_gp(problem, sel, chosen, final, reject)
    final_params = problem.params_for(chosen)
    last = final_rows_for(final, final_params)  # the fit's own last evaluation at its state, when of these parameters
    ident, _ = data_identifiability(final.state, data, final_params, problem.sigma, options.rank_tolerance, robot,
                                    options.priors, jacobian=None if last is None else last[2])
    final.identifiability = ident
    summary, parts = result_summary(problem, sel, chosen, final, residual_gp, gp_report, gp_dropped, vetoes)
    return CalibrationResult(parts["robot"], final.state, final, chosen, parts["layers"], parts["parameters"],
                             parts["dropped"], ident, notes, data, problem.sigma, summary)


def _requested_layers(robot: Robot, data: Measurements, options: CalibrationOptions, notes: list[str]):
    """(frames, layers, explicit) to identify: from --only or --terms (explicit: refuse rather than reduce),
    else every layer the data can carry (thermal needs a temperature that varies, compliance link masses)."""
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
    return frames, requested, explicit


def _starting_model(problem: CalibrationProblem):
    """The starting model (problem.start): the description's, its layers zeroed, frames in closed form; the frame
    parameters the poses cannot separate fixed at nominal; refused when no rigid placement fits the rows."""
    robot, data, options, notes = problem.robot, problem.data, problem.options, problem.notes
    start = initial_state(robot, data)
    problem.nominal = start.copy()
    if not options.only:
        zero_layers(start, problem.requested)  # a calibration identifies its layers afresh
    if "thermal" in problem.requested and not options.only:  # lengths at the data's mean temperature
        start.terms.reference_c = float(np.mean(data.temperature))
    problem.six = uses_orientation(data)
    # frame parameters these poses cannot separate (one tool orientation: the tool offset goes with the
    # base translation) are fixed at their nominal values and reported; refused only if none is left
    problem.fixed_frames = unseparated_frames(start, data, problem.frames, problem.six, problem.sigma, options, robot)
    if problem.fixed_frames:
        notes.append("fixed at their nominal values (the poses cannot separate them): " +
                     "; ".join(d["reason"] for d in problem.fixed_frames))
    fit_targets = "tool" in problem.frames and not any(d["name"].startswith(("tool_t", "target_"))
                                                       for d in problem.fixed_frames)
    start = initial_frames(start, data, problem.sigma, fit_base="base" in problem.frames, fit_targets=fit_targets)
    problem.start = start
    rms0 = float(np.sqrt(np.mean(np.sum((data.p - predict(start, data)) ** 2, axis=1))))
    say(options, f"{len(data)} measurements, {problem.n_poses} distinct poses, {len(data.target_names)} target(s); "
                 f"closed-form frames: RMS {rms0 * 1e3:.3f} mm with the starting model")
    if rms0 > 0.05 * max(robot.reach(), 0.1):
        off = np.linalg.norm(data.p - predict(start, data), axis=1)
        worst = np.argsort(off)[::-1][:max(1, len(data) // 10)]
        worst = worst[off[worst] > 5 * np.median(off) + 1e-3]  # a few rows far off the rest: name them
        if worst.size:
            raise CalibrationError(
                f"{'row' if worst.size == 1 else 'rows'} {row_list(data.rows[np.sort(worst)])} "
                f"{'is' if worst.size == 1 else 'are'} "
                f"{off[worst].max() * 1e3:.1f} mm off the best rigid placement, the median row "
                f"{np.median(off) * 1e3:.1f} mm: a mistyped or mis-associated measurement? (remove the row)")
        raise CalibrationError(
            f"the measured positions do not fit {robot.name}'s kinematics: RMS {rms0 * 1e3:.1f} mm after the best "
            "rigid placement (wrong robot, joint order, joint_map or units?)")


def _parameterise(problem: CalibrationProblem):
    """The model's own identifiability (random poses) fixes the parameterisation (problem.keep)."""
    start, data, options = problem.start, problem.data, problem.options
    problem.candidates = candidate_parameters(start.robot, data.target_names, problem.requested, problem.frames,
                                              problem.six, data.n_stations)
    problem.structural = structural_identifiability(start, problem.candidates, len(data.target_names),
                                                    options.rank_tolerance, orientation=problem.six,
                                                    n_stations=data.n_stations)
    problem.keep = {problem.candidates[j].name for j in problem.structural.kept} - \
        {d["name"] for d in problem.fixed_frames}
    problem.tilt_only = _tilt_only_compliance(start.robot, data.q) if "compliance" in problem.requested else []
    say(options, f"model: {len(problem.candidates)} candidate parameters, structural rank {problem.structural.rank} "
                 "from positions")


def _fit_all_rows(problem: CalibrationProblem, full: tuple[str, ...]) -> tuple[Fit, np.ndarray, tuple[str, ...]]:
    """The richest supported model on all rows, which finds the outliers most reliably: (its fit, the rows
    rejected, the layers still supported by the rows that are left)."""
    data, options, notes, sigma = problem.data, problem.options, problem.notes, problem.sigma
    say(options, f"fitting {combo_name(full)} ({len(problem.params_for(full))} parameters)")
    # the trimmed (high-breakdown) start for calibrations; a re-registration of a calibrated model's frames
    # (--only base,tool, often 10-20 rows) starts from the closed-form frames: with so few rows per frame
    # parameter, a trimmed half can be fitted to fit unusually well and the model's own error in the
    # other rows would be taken for gross errors
    frames_only_refit = bool(options.only) and set(options.only) <= {"base", "tool"}
    fit_full = fit(problem.start, data, problem.params_for(full), sigma, high_breakdown=not frames_only_refit,
                   **problem.fit_kw)
    reject = fit_full.outliers.copy()
    if not reject.any():
        return fit_full, reject, full
    say(options, f"{reject.sum()} measurements rejected as outliers (rows {row_list(data.rows[reject])})")
    # the "enough poses" rule again, on the rows that are left
    problem.judge_support_on(~reject)
    why = problem.refusal(full)
    if why and not full:
        # frames only: each pose gives three equations, so fewer poses than frame parameters still
        # determine them when the rank says so (a 10-row re-registration with 2 rows rejected)
        _, lost_f = data_identifiability(problem.start, problem.check_data, problem.params_for(()),
                                         problem.check_sigma, options.rank_tolerance, problem.robot)
        if not lost_f:
            notes.append(f"after rejecting {reject.sum()} outlier rows, {problem.check_poses} poses remain for the "
                         f"{len(problem.params_for(()))} frame parameters: they still determine them (three equations "
                         "per pose)")
            why = None
    if why:
        if problem.explicit:
            raise CalibrationError(f"after rejecting {reject.sum()} outlier rows: {why}")
        full = problem.reduced(full, f" after rejecting {reject.sum()} outlier rows",
                               f"after rejecting {reject.sum()} outlier rows: ")
        say(options, f"refitting {combo_name(full)} ({len(problem.params_for(full))} parameters) without the outliers")
        fit_full = fit(problem.start, data, problem.params_for(full), sigma, exclude=reject, **problem.fit_kw)
        reject = fit_full.outliers.copy()
    return fit_full, reject, full


def _final_fit(problem: CalibrationProblem, sel: Selection, full: tuple[str, ...], fit_full: Fit,
               reject: np.ndarray) -> tuple[tuple[str, ...], Fit, dict[str, str]]:
    """The chosen layers' fit on all rows, with the physical vetoes: thermal growth only with a coefficient a
    structure can have, compliances that cannot be physical fixed at zero. (layers, fit, vetoed layers)."""
    options, notes, chosen = problem.options, problem.notes, sel.chosen

    def fit_of(combo) -> Fit:
        """The fit of a combination on all rows: the one made already, else a new one."""
        if combo == full and sel.prior_strength is None:
            return fit_full
        if sel.selected and combo in sel.fits:
            return sel.fits[combo]
        s0 = problem.start.copy()
        zero_layers(s0, [x for x in LAYERS if x not in combo and x in problem.requested])
        ps = problem.params_for(combo)
        return fit(s0, problem.data, ps, problem.sigma, prior=prior_for(ps, sel.prior_strength, options.priors),
                   **problem.fit_kw)

    final = fit_of(chosen)
    # thermal growth kept only with a coefficient a structure can have (0 .. options.max_cte): a larger one
    # stands in for something else that drifted with the temperature (time, the tracker's air model)
    vetoes: dict[str, str] = {}
    if "thermal" in chosen and not 0.0 <= final.state.terms.cte <= options.max_cte:
        vetoes["thermal"] = (f"layer thermal not kept: its fitted expansion coefficient "
                             f"{final.state.terms.cte / PPM:.3g} ppm/K is outside 0 .. {options.max_cte / PPM:.3g} "
                             "ppm/K (CalibrationOptions.max_cte), what an arm's structure can have: it stands in for "
                             "other errors that drifted with the temperature")
        notes.append(vetoes["thermal"])
        # the other layers judged again without it (what they were judged against included the growth)
        chosen = reselect_without(problem, sel, "thermal") if sel.selected else \
            tuple(x for x in chosen if x != "thermal")
        final = fit_of(chosen)
    # compliance kept only where physically plausible: no joint is negatively compliant, and a joint whose
    # gravity torque comes only from the base's tilt (axis vertical on a level base) is not softer than
    # every joint that carries the arm's weight; the others are fixed at zero and the model refitted
    implausible = _implausible_compliance(final, problem.tilt_only) if "compliance" in chosen else []
    if implausible:
        for name, why in implausible:
            notes.append(f"{name} fixed at 0: {why}")
            problem.keep.discard(name)
        final_params = problem.params_for(chosen)
        s0 = problem.start.copy()
        zero_layers(s0, [x for x in LAYERS if x not in chosen and x in problem.requested])
        final = fit(s0, problem.data, final_params, problem.sigma, exclude=reject,
                    prior=prior_for(final_params, sel.prior_strength, options.priors), **problem.fit_kw)
    return chosen, final, vetoes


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
