"""The fusion's report: the nuisances with their standard deviations, the faults found on the
way, and the summary written as fusion.json (compensation.io.results.write_fusion_outputs).
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.error_model import ARCSEC
from robots.transforms import transform_to_xyz_rpy

from compensation.calibration.identification import error_statistics, parameter_table
from compensation.calibration.model import FUSION_LAYERS as LAYERS  # the fusion's candidate layers
from compensation.calibration.model import ModelState, Param
from compensation.fusion.calibration import CameraCalibration, FusionOptions
from compensation.fusion.frontend import FrontendReport, FusionInputs
from compensation.fusion.levelling import Levelling
from compensation.fusion.model import NUISANCE_GROUPS, camera_poses, tool_point_errors
from compensation.fusion.observations import JointTrajectory
from compensation.fusion.solve import FusionProblem


class _FitView:
    """What compensation.calibration.identification.parameter_table reads of a fit."""

    def __init__(self, state: ModelState, params: list[Param], std: np.ndarray):
        self.state, self.params, self.std = state, params, std


def _pose_dict(T: np.ndarray) -> dict:
    xyz, rpy = transform_to_xyz_rpy(T)
    return {"xyz_mm": [float(v) for v in xyz * 1e3], "rpy_deg": [float(v) for v in np.degrees(rpy)]}


def nuisance_report(calib: CameraCalibration) -> dict:
    """The hand-eye, the board -> base transform, the time offset and the boards, with their std."""
    s = calib.solve
    std = dict(zip([p.name for p in calib.params], s.std))
    state = calib.state
    out = {
        "T_flange_cam": {**_pose_dict(state.T_flange_cam),
                         "std_mm": [1e3 * std.get(f"handeye_t{a}", np.nan) for a in "xyz"],
                         "std_arcsec": [std.get(f"handeye_r{a}", np.nan) / ARCSEC for a in "xyz"],
                         "chart": "translation along the flange axes; rotation about the camera axes"},
        "T_world_base": {**_pose_dict(state.model.robot.base),
                         "std_mm": [1e3 * std.get(f"base_t{a}", np.nan) for a in "xyz"],
                         "std_arcsec": [std.get(f"base_r{a}", np.nan) / ARCSEC for a in "xyz"],
                         "frame": "the boards' frame levelled by the IMU (z up)",
                         "chart": "translation along, rotation about the world axes (through the base origin)"},
        "time_offset": {"value_ms": state.time_offset * 1e3,
                        "std_ms": std["time_offset"] * 1e3 if "time_offset" in std else None,
                        "estimated": "time_offset" in std,
                        "convention": "camera stamp = encoder (IMU) time + offset"},
    }
    boards = {}
    for j in range(1, len(state.boards)):
        if f"board{j}_tx" in std:
            boards[str(j)] = {**_pose_dict(state.boards[j]),
                              "shift_mm": [float(v) for v in
                                           (state.boards[j][:3, 3] - calib.start.boards[j][:3, 3]) * 1e3],
                              "std_mm": [1e3 * std[f"board{j}_t{a}"] for a in "xyz"],
                              "std_arcsec": [std[f"board{j}_r{a}"] / ARCSEC for a in "xyz"]}
    if boards:
        out["boards"] = boards
    if "focal_scale" in std:
        out["focal_scale"] = {"value": float(state.focal), "std": float(std["focal_scale"]),
                              "meaning": "relative correction of the camera's board distances (depth x (1 + value)): "
                                         "the calibration's focal-length error seen by the robot's geometry"}
    if "board0_scale" in std:
        out["board_scale"] = {"ppm": [float(v) * 1e6 for v in state.scales()],
                              "std_ppm": [float(std.get(f"board{j}_scale", np.nan)) * 1e6 for j in range(len(state.boards))],
                              "meaning": "each board's print scale - 1 (the size of the printed sheet over the drawn one), "
                                         "kept by the k-fold selection over the stops"}
    if "drift_focal" in std:
        out["camera_drift"] = {"px_over_run": [float(v) for v in state.drift_px()],
                               "std_px": [float(std[f"drift_{a}"]) for a in ("focal", "cx", "cy")],
                               "terms": ["fx = fy", "cx", "cy"],
                               "meaning": "the camera's warm-up drift, linear from the run's first camera stamp to its "
                                          "last, kept by the k-fold selection over the stops"}
    return out


def fusion_faults(inputs: FusionInputs, report: FrontendReport, stop_ranges: np.ndarray, calib: CameraCalibration,
                  lev: Levelling | None, vio=None) -> list[dict]:
    """What went wrong on the way and what was left out, one dict per fault: unreadable or converted
    frames, stops without a board, tags and observations rejected, the accelerometer's bias jumps,
    the VIO's flags."""
    faults = []
    if inputs.unreadable:
        u = inputs.unreadable
        faults.append({"kind": "unreadable frames skipped (missing, empty, truncated or corrupt images)",
                       "count": len(u), "first": f"{u[0]['file']}: {u[0]['reason']}",
                       "frames": [int(x["frame"]) for x in u[:50]]})
    if inputs.converted:
        c = inputs.converted
        faults.append({"kind": f"{c[0]['kind']} frames converted to 8-bit grey", "count": len(c),
                       "first": c[0]["file"]})
    for s in report.stops_without_boards:
        a, b = stop_ranges[s]
        faults.append({"kind": "stop without a board in view", "stop": int(s), "from_s": float(a), "to_s": float(b)})
    for st in report.no_tag_stretches:
        over = [int(s) for s, (a, b) in enumerate(stop_ranges) if a <= st["to_s"] and b >= st["from_s"]]
        if over:  # while moving, the camera may just look away from the boards
            faults.append({"kind": "frames without any tag at a stop", **st, "stops": over})
    if report.tags_rejected:
        faults.append({"kind": "tags rejected (corners off the board's fit: a wrongly identified tag?)",
                       "count": int(report.tags_rejected)})
    if report.frames_rejected_at_stops:
        faults.append({"kind": "tag views rejected at the stops (corners off the tag's median over the dwell: a "
                               "wrongly identified tag?)", "count": int(report.frames_rejected_at_stops)})
    for i in np.nonzero(calib.solve.outliers & (calib.obs.stop >= 0))[0]:
        faults.append({"kind": "stop observation rejected by the program (robust sigmas above the threshold)",
                       "observation": calib.obs.labels[i], "normalised": float(calib.solve.normalised[i])})
    n_mov = int((calib.solve.outliers & (calib.obs.stop < 0)).sum())
    if n_mov:
        faults.append({"kind": "moving-frame observations rejected by the program (robust sigmas above the threshold)",
                       "count": n_mov, "of": int((calib.obs.stop < 0).sum())})
    if lev is not None and lev.bias_jump is not None:
        faults.append({"kind": "accelerometer bias jump (levelling models it as a step)", **lev.bias_jump})
    if lev is not None and lev.rejected_stops:
        t_rej = [float(np.mean(stop_ranges[s])) for s in lev.rejected_stops]
        faults.append({"kind": "accelerometer off the gravity fit at some stops (IMU bias jump?)",
                       "stops": lev.rejected_stops, "from_s": min(t_rej), "to_s": max(t_rej)})
    if vio is not None and hasattr(vio, "flag_bits"):
        bits = np.asarray(vio.flag_bits)
        if np.any(bits):
            faults.append({"kind": "VIO flags", "frames_flagged": int(np.count_nonzero(bits))})
    return faults


def robot_parameter_table(calib: CameraCalibration) -> list:
    """The robot's identified parameters with their std (compensation.calibration.identification.
    parameter_table; the nuisances are nuisance_report's)."""
    state = calib.state
    robot_rows = [k for k, p in enumerate(calib.params) if p.group not in NUISANCE_GROUPS]
    fit_view = _FitView(state.model, [calib.params[k] for k in robot_rows], calib.solve.std[robot_rows])
    return parameter_table(fit_view, calib.start.model)


def residual_summary(calib: CameraCalibration, traj: JointTrajectory) -> dict:
    """The inliers' residuals: camera position and rotation at the stops, the implied tool-point
    error at the stops, camera position while moving, the variance factor."""
    state = calib.state
    inl = ~calib.solve.outliers
    r = calib.solve.residuals
    stop_rows = inl & (calib.obs.stop >= 0)
    mov_rows = inl & (calib.obs.stop < 0)
    T_pred = camera_poses(state, *FusionProblem(calib.obs, traj, [], state).joint_angles(state)[::2])
    T_meas = FusionProblem(calib.obs, traj, [], state).measured_world(state)
    tool_err = tool_point_errors(state, T_pred, T_meas)
    return {
        "stops_position": error_statistics(np.linalg.norm(r[stop_rows, :3], axis=1)),
        "stops_rotation_arcsec_rms": float(np.sqrt(np.mean(np.sum(r[stop_rows, 3:] ** 2, axis=1))) / ARCSEC)
        if stop_rows.any() else None,
        "stops_tool_point": error_statistics(tool_err[stop_rows]),
        "moving_position": error_statistics(np.linalg.norm(r[mov_rows, :3], axis=1)),
        "variance_factor": calib.solve.variance_factor,
    }


def fusion_summary(robot: Robot, inputs: FusionInputs, options: FusionOptions, calib: CameraCalibration,
                   report: FrontendReport, lev: Levelling | None, traj: JointTrajectory, camera: str, faults: list,
                   seconds: dict) -> dict:
    """fusion.json: the run, the layers, the parameters and nuisances with their std, what was
    fixed and why, the identifiability, the residuals, the levelling, the front end, the solver and
    its timings (seconds: {"solve", "frontend"}), the faults and the notes; robot is the nominal
    description."""
    ident = calib.identifiability
    return {
        "robot": robot.name,
        "log": inputs.root,
        "run": {"duration_s": float(inputs.t_joints[-1] - inputs.t_joints[0]),
                "duration_min": float(inputs.t_joints[-1] - inputs.t_joints[0]) / 60.0,
                "stops": int(report.stops), "stops_used": int(report.stops_used),
                "frames": int(len(inputs.t_frames)), "frames_detected": int(len(inputs.detections)),
                "moving_frame_poses": int(report.moving_used)},
        "terms": {"requested": list(options.layers or LAYERS), "kept": list(calib.layers)},
        "layers": calib.layer_report,
        "parameters": robot_parameter_table(calib),
        "nuisances": nuisance_report(calib),
        "dropped": calib.dropped,
        "identifiability": {"n_parameters": len(calib.params), "rank": ident.rank,
                            "condition_number": ident.condition_number, "observability_O1": ident.observability},
        "residuals": residual_summary(calib, traj),
        "levelling": lev.as_dict() if lev is not None else None,
        "frontend": report.as_dict(),
        "camera_observations": "VIO poses (compensation.vio), stop averages and moving frames" if camera == "vio"
        else "per-board PnP of the tags' corners (compensation.vision.handeye.board_pose), corners averaged over "
             "each dwell, single frames while moving",
        "solver": {"program": "pydrake MathematicalProgram: the linearised costs (QuadraticCost) and the parameter "
                              "bounds (BoundingBoxConstraint), updated at every Gauss-Newton/LM iteration",
                   "qp_solver": calib.solve.solver, "iterations": calib.solve.iterations,
                   "solve_seconds": seconds["solve"], "final_solve_seconds": calib.solve.seconds,
                   "frontend_seconds": seconds["frontend"], "detection_seconds": inputs.detection_seconds},
        "faults": faults,
        "notes": calib.notes + ([lev.note] if lev is not None and lev.note else []),
    }
