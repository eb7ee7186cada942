"""The whole fusion: camera + IMU + encoders -> a calibrated robot model, its nuisances and the
fused trajectory (``fuse``, what `compensate fuse` runs).

The steps, each in its module: the camera observations of the log (compensation.fusion.frontend,
or a VIO result's poses), the vertical from the accelerometer (compensation.fusion.levelling),
the camera calibration in the levelled frame (compensation.fusion.calibration), the fused
trajectory (compensation.fusion.trajectory), then the calibrated model (the description's schema
with its hand_eye key) and the report (compensation.fusion.report).
"""
from __future__ import annotations

import dataclasses
import datetime
import time
from dataclasses import dataclass

import numpy as np

from robots.description import Robot, with_nominal
from robots.error_model import ARCSEC

from compensation.calibration.identification import calibrated_robot
from compensation.io.measurements import Measurements
from compensation.fusion.calibration import CameraCalibration, FusionOptions, calibrate_from_camera
from compensation.fusion.frontend import (FrontendReport, FrontendSettings, FusionInputs, observations_from_inputs,
                                          observations_from_vio)
from compensation.fusion.levelling import Levelling, level_from_imu
from compensation.fusion.model import rotate_covariance
from compensation.fusion.observations import FusionError, PoseObservations
from compensation.fusion.report import fusion_faults, fusion_summary
from compensation.fusion.trajectory import FusedTrajectory, fused_trajectory


@dataclass
class FusionResult:
    robot: Robot  # the calibrated model (model.yaml)
    calibration: CameraCalibration
    levelling: Levelling | None
    frontend: FrontendReport
    trajectory: FusedTrajectory | None
    faults: list
    summary: dict
    R_level: np.ndarray

    def residual_table(self) -> dict:
        """Columns of residuals.csv: one row per camera observation (model - measured camera pose)."""
        s, obs = self.calibration.solve, self.calibration.obs
        r = s.residuals
        return {"observation": obs.labels, "stop": obs.stop, "board": obs.board, "t_s": obs.t,
                "dx_mm": r[:, 0] * 1e3, "dy_mm": r[:, 1] * 1e3, "dz_mm": r[:, 2] * 1e3,
                "drx_arcsec": r[:, 3] / ARCSEC, "dry_arcsec": r[:, 4] / ARCSEC, "drz_arcsec": r[:, 5] / ARCSEC,
                "position_mm": np.linalg.norm(r[:, :3], axis=1) * 1e3, "normalised": s.normalised,
                "outlier": s.outliers.astype(int)}


def _camera_observations(inputs: FusionInputs, settings: FrontendSettings, vio, camera: str):
    """(observations, encoder trajectory, front-end report) from the boards' tags or the VIO's poses."""
    if camera == "vio":
        if vio is None:
            raise FusionError("camera='vio' needs a VIO result (compensation.vio.estimator.run_vio)")
        return observations_from_vio(vio, inputs, settings)
    if camera == "boards":
        return observations_from_inputs(inputs, settings)
    raise FusionError(f"camera must be boards or vio, got {camera!r}")


def _levelled(inputs: FusionInputs, obs: PoseObservations, R_level: np.ndarray):
    """(boards' poses, observations) in the levelled frame: the boards rotated by R_level, and the
    poses given in the world frame itself (VIO) with them."""
    L = np.eye(4)
    L[:3, :3] = R_level
    boards = np.stack([L @ b.T_world_board for b in inputs.boards])
    obs_l = obs
    if (obs.board < 0).any():  # poses in the world frame itself (VIO) move with the levelling
        obs_l = obs.subset(np.arange(len(obs)))
        w = obs_l.board < 0
        obs_l.T_board_cam[w] = L @ obs_l.T_board_cam[w]
        obs_l.cov[w] = rotate_covariance(obs_l.cov[w], np.broadcast_to(R_level, (int(w.sum()), 3, 3)))
    return boards, obs_l


def _calibrated_model(robot: Robot, calib: CameraCalibration, report: FrontendReport) -> Robot:
    """The calibrated description (model.yaml): the identified layers, the hand-eye under its own key,
    how it was made, and its nominal robot."""
    state = calib.state
    dummy = Measurements(np.zeros((1, robot.n_joints)), np.zeros((1, 3)))
    robot_layers = tuple(x for x in calib.layers if x not in ("drift", "board_scale"))  # the camera's and the boards'
    # layers are not the robot's
    model = calibrated_robot(state.model, dummy, robot_layers)
    model.hand_eye = state.T_flange_cam.copy()  # its own key of the schema (robots.description.hand_eye_of)
    model.extras["calibration"] = {
        "method": "camera + IMU fusion (compensate fuse)", "terms": list(robot_layers),
        "frame": "base in the boards' frame levelled by the IMU; register it to a tracker with "
                 "`compensate calibrate --model model.yaml --measurements M.csv --only base,tool` (10 poses)",
        "tool": "the description's tool point (the camera does not see it)",
        "camera": {"hand_eye": "the model's hand_eye key", "time_offset_ms": float(state.time_offset * 1e3),
                   "time_offset_convention": "camera stamp = encoder (IMU) time + offset"},
        "stops": int(report.stops_used),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    with_nominal(model, robot)
    return model


def fuse(robot: Robot, inputs: FusionInputs, options: FusionOptions | None = None,
         settings: FrontendSettings | None = None, vio=None, trajectory: bool = True,
         camera: str = "boards") -> FusionResult:
    """Camera + IMU + encoders -> a calibrated robot model, its nuisances and the fused trajectory.

    camera: where the program's camera poses come from: "boards" (the tags' corners of the
    frames, per-board PnP, averaged at the stops: the default) or "vio" (the VIO's poses, averaged
    at the stops). vio: a VIO result; with it the fused trajectory combines the model with the
    VIO's poses."""
    options = options or FusionOptions()
    if options.camera_drift and options.focal_px is None:  # the drift's pixels through the log's camera
        options = dataclasses.replace(options, focal_px=float(inputs.camera.fx))
    settings = settings or FrontendSettings()
    say = options.progress or (lambda _m: None)
    t0 = time.perf_counter()
    obs, traj, report = _camera_observations(inputs, settings, vio, camera)
    stop_ranges = np.array(report.stop_intervals).reshape(-1, 2)
    t_front = time.perf_counter() - t0
    say(f"front end: {report.stops_used} of {report.stops} stops with a board in view, {report.moving_used} moving "
        f"frame poses; {report.tags_rejected} tags rejected; corner scatter {report.corner_scatter_px:.3f} px "
        f"({t_front:.1f} s)")
    lev = level_from_imu(inputs, obs, stop_ranges)
    R_level = lev.R_level if lev is not None else np.eye(3)
    if lev is not None:
        say(f"IMU: the boards' frame is tilted {lev.tilt_deg:.4f} deg from the vertical (std {lev.std_deg:.4f}); "
            f"accelerometer bias {np.round(lev.accel_bias, 4).tolist()} m/s^2")
    boards, obs_l = _levelled(inputs, obs, R_level)
    t1 = time.perf_counter()
    calib = calibrate_from_camera(robot, obs_l, traj, boards, options)
    solve_seconds = time.perf_counter() - t1
    say(f"solve: {solve_seconds:.1f} s")
    fused = fused_trajectory(calib, inputs, traj, stop_ranges, R_level, vio) if trajectory else None
    model = _calibrated_model(robot, calib, report)
    faults = fusion_faults(inputs, report, stop_ranges, calib, lev, vio)
    summary = fusion_summary(robot, inputs, options, calib, report, lev, traj, camera, faults,
                             {"solve": solve_seconds, "frontend": t_front})
    return FusionResult(model, calib, lev, report, fused, faults, summary, R_level)
