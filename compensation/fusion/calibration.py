"""The camera calibration on observations: first guesses, the decision variables, the robust
solve of the program, k-fold selection of the error layers over the stops, the final solve.

``calibrate_from_camera`` takes PoseObservations (compensation.fusion.frontend, or any source of
camera poses), the encoder stream and the boards' poses (levelled world frame) and returns a
``CameraCalibration``: the state, the final SolveResult and the pieces of the report. The first
guesses of the hand-eye and the board -> base transform come from OpenCV's hand-eye and
robot-world solvers (compensation.vision.handeye, ``closed_form_frames``); the layers are chosen
by compensation.estimation.selection (whole stops dealt to folds, backward elimination on the
held-out stops' residuals, normalised by their covariance). ``FusionOptions`` holds every choice of the calibration and the floors
each observation gets beyond its camera covariance (``set_floors``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np

from robots.description import Robot
from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.transforms import invert_transform

from compensation.calibration.identification import error_statistics
from compensation.calibration.model import FUSION_LAYERS as LAYERS  # the fusion's candidate layers
from compensation.calibration.model import Param
from compensation.calibration.options import say
from compensation.estimation.selection import backward_elimination, group_folds
from compensation.fusion.model import (NUISANCE_GROUPS, CameraDrift, FusionState, board_scale_parameters, camera_poses,
                                       drift_parameters, model_state, pose_residual, tool_point_errors)
from compensation.fusion.observations import FusionError, JointTrajectory, PoseObservations
from compensation.fusion.parameters import camera_parameters
from compensation.fusion.solve import FusionProblem, SolveResult, mahalanobis, solve_program


@dataclass
class FusionOptions:
    layers: tuple[str, ...] | None = None  # None: every layer; k-fold validation drops what does not help
    folds: int = 5
    seed: int = 0
    free_boards: bool = False  # estimate every board's pose but the first (with the survey prior)
    estimate_focal: bool = False  # refine the camera's focal length (relative, prior: priors.focal)
    # the camera's warm-up drift (issue 13): fx = fy and the principal point linear in time over the run, a
    # candidate layer "drift" judged by the k-fold selection like the robot's; it needs the camera's fx
    # (px; fuse fills it from the log's camera) and a prior per run (px, 1 sigma): 1 px, the size of the
    # warm-up drifts reported for industrial and machine-vision cameras (Elias et al., Sensors 20(3) 643, 2020:
    # principal distance and principal point moving by up to about 1-2 px from a cold start; Smith and Cope,
    # ISPRS Archives XXXVIII-5, 2010), not a figure of our cell
    camera_drift: bool = True
    drift_prior_px: float = 1.0
    # each board's print scale (issue 13: a sheet printed 0.05 % large puts the camera 0.05 % too far from it, 0.4 mm
    # at 0.8 m), a candidate layer "board_scale" of the k-fold selection, prior priors.board_scale (data-sheet-style
    # 0.1 %); every board's, the first's too: the metric scale then rests on the robot's nominal geometry and priors
    board_scale: bool = True
    focal_px: float | None = None
    estimate_time: bool | None = None  # None: when frames taken while moving are given
    solver: str = "clarabel"
    max_iterations: int = 30
    huber: float = 4.0
    outlier_threshold: float = 6.0
    camera_floor: tuple[float, float] = (2e-6, 5e-6)  # m, rad: systematic camera error per stop pose
    motion_floor: tuple[float, float] = (2e-4, 1e-4)  # m, rad: what the static model misses while moving
    # (backlash being taken up, the encoders' interpolation): the moving frames then observe the time
    # offset (0.5 m/s x 10 us = 5 um) without outweighing the stops on the robot's parameters
    T_flange_cam: np.ndarray | None = None  # hand-eye first guess (None: compensation.vision.handeye)
    rank_tolerance: float = 1e-6
    priors: ParameterPriors = DEFAULT_PRIORS  # a-priori sizes (robots.priors: data-sheet-style defaults)
    progress: Callable[[str], None] | None = None


def set_floors(robot: Robot, obs: PoseObservations, options: FusionOptions) -> PoseObservations:
    """The per-axis sigma each observation gets beyond its camera covariance: at the stops the
    camera's systematic floor and the robot's repeatability (data sheet, 3 sigma), while moving
    the motion floor."""
    rep = robot.repeatability_mm * 1e-3 / 3.0
    floor = np.empty((len(obs), 6))
    floor[:, :3] = np.hypot(options.camera_floor[0], rep)
    floor[:, 3:] = options.camera_floor[1]
    m = obs.moving
    floor[m, :3] = np.hypot(floor[m, :3], options.motion_floor[0])
    floor[m, 3:] = np.hypot(floor[m, 3:], options.motion_floor[1])
    out = obs.subset(np.arange(len(obs)))
    out.floor = floor
    return out


@dataclass
class CameraCalibration:
    """The result of calibrate_from_camera: the state, the final solve and the report pieces."""

    state: FusionState
    solve: SolveResult
    params: list[Param]
    layers: tuple[str, ...]
    dropped: list[dict]
    identifiability: object
    layer_report: list[dict]
    start: FusionState
    obs: PoseObservations
    notes: list[str]
    seconds: float
    init_method: str
    options: FusionOptions | None = None


def _zero(state: FusionState, layers) -> FusionState:
    out = state.copy()
    t = out.model.terms
    if "compliance" not in layers:
        t.compliance[:] = 0.0
    if "gear" not in layers:
        t.gear[:] = 0.0
    if "gear_high" not in layers:
        t.gear_high[:] = 0.0
    if "backlash" not in layers and getattr(t, "backlash", None) is not None:
        t.backlash[:] = 0.0
    if "drift" not in layers:
        out.drift = None
    if "board_scale" not in layers:
        out.board_scale = None
    return out


def closed_form_frames(robot: Robot, obs: PoseObservations, boards: np.ndarray,
                       T_flange_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """First guesses of the hand-eye X and the board -> base transform Z from the stops:
    compensation.vision.handeye (OpenCV's hand-eye and robot-world solvers, refined by least
    squares) on the nominal flange poses; with X given, Z alone (mean of B X^-1 A^-1)."""
    from compensation.vision.handeye import calibrate_hand_eye, flange_poses  # noqa: PLC0415
    from robots.transforms import mean_pose  # noqa: PLC0415
    stops = obs.stop >= 0
    if stops.sum() < 3:
        raise FusionError(f"{int(stops.sum())} stop observations: at least 3 (better 30+) are needed")
    sub = obs.subset(stops)
    Tb = np.where((sub.board >= 0)[:, None, None], boards[np.clip(sub.board, 0, None)], np.eye(4))
    B = Tb @ sub.T_board_cam
    A = flange_poses(robot, sub.q)
    if T_flange_cam is None:
        he = calibrate_hand_eye(A, B, sigma_flange=(2e-4, 5e-4))
        X = he.T_flange_cam
        method = f"compensation.vision.handeye ({he.method} first guess, refined)"
    else:
        X, method = T_flange_cam.copy(), "given"
    Z = mean_pose(B @ invert_transform(X) @ invert_transform(A))
    return X, Z, method


class _Program:
    """The calibration's program on these observations: its decision variables for a set of
    layers and its solves, with the options' solver settings."""

    def __init__(self, obs: PoseObservations, traj: JointTrajectory | None, start: FusionState, free: tuple,
                 estimate_time: bool, options: FusionOptions):
        self.obs, self.traj, self.start, self.free = obs, traj, start, free
        self.estimate_time, self.options = estimate_time, options
        self.kw = dict(max_iterations=options.max_iterations, huber=options.huber,
                       outlier_threshold=options.outlier_threshold, solver=options.solver)

    def params_for(self, layers):
        o = self.options
        params, dropped, ident = camera_parameters(self.start, self.obs, layers, self.free, self.estimate_time,
                                                   o.rank_tolerance, o.priors, focal=o.estimate_focal)
        if "drift" in layers:
            params = params + drift_parameters()
        if "board_scale" in layers:
            params = params + board_scale_parameters(len(self.start.boards))
        return params, dropped, ident

    def solve(self, params: list[Param], state: FusionState) -> SolveResult:
        return solve_program(FusionProblem(self.obs, self.traj, params, self.start, self.options.priors), state,
                             **self.kw)


def _start_state(robot: Robot, obs: PoseObservations, boards: np.ndarray, options: FusionOptions):
    """The nominal state the priors refer to (hand-eye and board -> base from closed_form_frames,
    no compliance, gear or backlash) and how its frames were found."""
    X0, Z0, init_method = closed_form_frames(robot, obs, boards, options.T_flange_cam)
    model0 = model_state(robot.replace(base=Z0))
    start = FusionState(_zero(FusionState(model0, X0, 0.0, boards), ()).model, X0, 0.0, boards.copy())
    if options.camera_drift and options.focal_px is not None:
        start.drift_model = CameraDrift(float(options.focal_px), float(obs.t.min()), float(obs.t.max()),
                                        float(options.drift_prior_px))
    return start, init_method


def _estimates_time(options: FusionOptions, obs: PoseObservations, traj: JointTrajectory | None, notes: list) -> bool:
    """Whether the time offset is a decision variable: only frames taken while moving observe it."""
    moving = int(obs.moving.sum())
    estimate_time = options.estimate_time if options.estimate_time is not None else True
    if estimate_time and (moving == 0 or traj is None):
        notes.append("time offset: unobservable from stop data (no frames taken while the robot moves): fixed at 0; "
                     "at the stops the camera and the encoders agree whatever the offset")
        estimate_time = False
    elif options.estimate_time is False:
        notes.append("time offset: not estimated (fixed at 0 on request)")
    return estimate_time


def _requested_layers(robot: Robot, options: FusionOptions, notes: list) -> tuple[str, ...]:
    requested = LAYERS if options.layers is None else tuple(x for x in LAYERS if x in options.layers)
    if "compliance" in requested and not (robot.has_masses or robot.payload_mass > 0):
        requested = tuple(x for x in requested if x != "compliance")
        notes.append("compliance layer not considered: the description has no link masses or payload")
    if options.camera_drift and options.focal_px is None:
        notes.append("camera drift not considered: the camera's focal length (px) was not given")
    elif options.camera_drift:
        requested = requested + ("drift",)
    return requested


def _select_layers(program: _Program, full: SolveResult, requested: tuple[str, ...]):
    """(chosen layers, layer report): backward elimination over the layers on the k-fold held-out
    stops (whole stops to a fold; the full solve's outliers left out), scored by the RMS of the
    held-out residuals' Mahalanobis norms in the program's own metric (each camera pose through its
    covariance and floors, as the fit weighs it); the tool-point errors of the same held-out poses
    are reported beside it.

    Why not the tool point's mm: it weighs a held-out pose's position and hardly its rotation (the
    camera sits 88 mm from the KR 210's tool point), while the camera measures its roll about the
    optical axis best. On the quick demo's realistic log with the camera drift on (30 stops, 3 folds)
    the gear layer shows there: held-out roll 20.5 arcsec RMS with it, 45.2 without (stated sigma
    about 3), while the positions (0.16-0.24 mm RMS an axis, 7-9 stated sigmas) were mixed; the
    tool-point RMS dropped the layer (0.349 mm with it, 0.340 without) that the
    tracker's held-out poses need (0.209 -> 0.100 mm mean), the normalised RMS keeps it (23.9 with,
    30.1 without)."""
    obs, options = program.obs, program.options
    fold = group_folds(obs.stop, options.folds, options.seed)  # whole stops; moving frames -1
    cache: dict = {}

    # the stops alone (the time offset, which only the moves see, stays at the full solve's value)
    at_stop = obs.stop >= 0
    obs_s, fold_s, reject_s = obs.subset(at_stop), fold[at_stop], full.outliers.copy()[at_stop]

    def heldout(layers):
        if layers in cache:
            return cache[layers]
        ps = [p for p in program.params_for(layers)[0] if p.group != "time"]
        s0 = _zero(full.state, layers)
        err = np.full(len(obs_s), np.nan)
        norm = np.full(len(obs_s), np.nan)
        for k in range(options.folds):
            test = fold_s == k
            pr = FusionProblem(obs_s, None, ps, program.start, options.priors)
            res = solve_program(pr, s0, exclude=test | reject_s, **program.kw)
            T_pred = camera_poses(res.state, obs_s.q[test], obs_s.direction[test])
            T_meas = pr.measured_world(res.state)[test]
            err[test] = tool_point_errors(res.state, T_pred, T_meas)
            norm[test] = mahalanobis(pose_residual(T_pred, T_meas), pr.information(res.state)[test])
        keep = ~reject_s
        cache[layers] = (error_statistics(err[keep]), float(np.sqrt(np.mean(norm[keep] ** 2))), len(ps))
        return cache[layers]

    def score(layers):
        return heldout(layers)[1]

    # backward elimination; geometry is always kept, and so is the last layer; a layer stays when
    # removing it raises the held-out score at all
    chosen = backward_elimination(
        requested, score, lambda current, smaller, _: score(smaller) > score(current),
        admissible=lambda layers: len(layers) >= 1 and ("geometry" in layers or "geometry" not in requested))
    layer_report = [{"layers": list(layers), "n_parameters": n_par, "heldout_normalised_rms": norm,
                     "heldout_stops": stats, "kept": layers == chosen}
                    for layers, (stats, norm, n_par) in cache.items()]
    say(options, "held-out stops (k-fold), normalised RMS (tool-point RMS mm): " +
         ", ".join(f"{'+'.join(r['layers'])} {r['heldout_normalised_rms']:.3f} ({r['heldout_stops']['rms_mm']:.4f})"
                   for r in layer_report) + f"; kept {'+'.join(chosen)}")
    return chosen, layer_report


def calibrate_from_camera(robot: Robot, obs: PoseObservations, traj: JointTrajectory | None, boards: np.ndarray,
                          options: FusionOptions | None = None) -> CameraCalibration:
    """The whole camera calibration on observations: first guesses, identifiability, robust
    solve of the program, k-fold selection of the layers over the stops, final solve."""
    options = options or FusionOptions()
    started = time.perf_counter()
    notes: list[str] = []
    obs = set_floors(robot, obs, options)
    boards = np.asarray(boards, dtype=float).reshape(-1, 4, 4)
    n_stops = len(np.unique(obs.stop[obs.stop >= 0]))
    start, init_method = _start_state(robot, obs, boards, options)
    estimate_time = _estimates_time(options, obs, traj, notes)
    free = tuple(range(1, len(boards))) if options.free_boards else ()
    requested = _requested_layers(robot, options, notes)
    can_select = options.folds >= 2 and n_stops >= 2 * options.folds
    if options.board_scale and (options.layers is None or "board_scale" in options.layers) and (obs.board >= 0).any():
        requested = requested + ("board_scale",)  # the boards' print scale: a nuisance layer like the drift
    for layer, what in (("drift", "camera drift"), ("board_scale", "boards' print scale")):
        named = layer == "board_scale" and options.layers is not None  # asked for by name: kept without a selection
        if layer in requested and not can_select and not named:  # else only when the held-out stops can judge it
            requested = tuple(x for x in requested if x != layer)
            notes.append(f"{what} not considered: {n_stops} stops are too few for {options.folds}-fold selection")
    say(options, f"{len(obs)} camera observations ({n_stops} stops, {int(obs.moving.sum())} moving frames), "
                  f"{len(boards)} boards; hand-eye and board -> base first guesses: {init_method}")
    program = _Program(obs, traj, start, free, estimate_time, options)
    params, dropped, ident = program.params_for(requested)
    n_robot = sum(p.group not in NUISANCE_GROUPS for p in params)
    say(options, f"program: {len(params)} decision variables ({n_robot} "
                  f"robot, {sum(p.group == 'handeye' for p in params)} hand-eye, {int(estimate_time)} time offset, "
                  f"{6 * len(free)} board); rank {ident.rank}, condition {ident.condition_number:.3g}")
    full = program.solve(params, start)
    say(options, f"solved {', '.join(requested)}: {full.iterations} iterations, {full.seconds:.2f} s ({full.solver}), "
                  f"{int(full.outliers.sum())} outliers, variance factor {full.variance_factor:.3g}")
    layer_report = []
    chosen, final = requested, full
    if can_select and len(requested) > 1:
        chosen, layer_report = _select_layers(program, full, requested)
    if chosen != requested:
        params, dropped, ident = program.params_for(chosen)
        final = program.solve(params, _zero(full.state, chosen))
        for x in requested:
            if x not in chosen:
                dropped.append({"name": x, "absorbed_by": [], "coefficients": [], "kind": "layer",
                                "reason": f"layer {x} not kept: it did not lower the held-out error over the stops"})
    seconds = time.perf_counter() - started
    return CameraCalibration(final.state, final, params, chosen, dropped, ident, layer_report, start, obs, notes,
                             seconds, init_method, options)
