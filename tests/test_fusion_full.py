"""The fusion's higher gear harmonics (issue 13, the full demo): the gear_high layer (orders 3 and 4
of each joint's transmission error, compensation.calibration.model.FUSION_LAYERS) as a decision
variable of the camera program and a candidate of its k-fold selection over the stops.

The camera poses are the model's own (tests.test_fusion._synthetic: a true state drawn at the
priors' sizes on the structurally identifiable parameters), so the tests check the program's
columns and the selection, not the cell.
"""
from __future__ import annotations

import numpy as np

from compensation.calibration.model import FUSION_LAYERS
from compensation.fusion.calibration import FusionOptions, calibrate_from_camera
from compensation.fusion.model import camera_pose_jacobian, camera_poses, pose_residual, apply_fusion_step, \
    tool_point_errors

from tests.test_fusion import _synthetic, views  # noqa: F401  (the module's fixture)

HIGH = ("geometry", "gear", "gear_high")


def _predicted_error_mm(res, truth, views):  # noqa: F811
    """Largest tool-point error (mm) of the fitted state at configurations the fit did not see."""
    q = views[2][1::3] + 0.03
    d = np.ones_like(q)
    return 1e3 * float(np.max(tool_point_errors(truth, camera_poses(res.state, q, d), camera_poses(truth, q, d))))


def test_the_higher_harmonics_columns_are_the_poses_derivatives(views):  # noqa: F811
    robot, obs, B, truth, params, _ = _synthetic(views, HIGH, seed=1)
    high = [c for c, p in enumerate(params) if p.group == "gear_high"]
    assert len(high) == 24  # orders 3 and 4, cos and sin, six joints: all identifiable from camera poses
    T, J = camera_pose_jacobian(truth, obs.q, obs.direction, params)
    h = 1e-7
    for c in high:
        step = np.zeros(len(params))
        step[c] = h
        numeric = pose_residual(camera_poses(apply_fusion_step(truth, params, step), obs.q, obs.direction), T) / h
        assert np.max(np.abs(numeric - J[:, :, c])) < 1e-5 * np.max(np.abs(J[:, :, c])), params[c].name


def test_exact_poses_with_higher_harmonics_are_fitted_and_predicted(views):  # noqa: F811
    """Truth with gear harmonics of orders 1-4: with the layer the fit predicts unseen poses to the
    micrometre; without it (the fusion's layers before) the same poses miss by tens of micrometres."""
    robot, obs, B, truth, params, _ = _synthetic(views, HIGH, seed=1)
    opts = dict(folds=0, camera_floor=(0.0, 0.0))
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=HIGH, **opts))
    assert np.max(np.abs(res.solve.residuals[:, :3])) < 1e-6  # m
    assert np.max(np.abs(res.state.model.terms.gear_high)) > 0
    without = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry", "gear"), **opts))
    e_with, e_without = _predicted_error_mm(res, truth, views), _predicted_error_mm(without, truth, views)
    assert e_with < 0.002, e_with
    assert e_without > 0.02, e_without  # the fitted family misses orders 3 and 4


def test_the_selection_keeps_the_higher_harmonics_when_the_robot_has_them(views):  # noqa: F811
    """Default layers (every one of FUSION_LAYERS), 3-fold selection over 60 noisy stops of a robot
    with harmonics of orders 1-4: gear_high is a candidate and is kept."""
    assert "gear_high" in FUSION_LAYERS
    robot, obs, B, truth, params, _ = _synthetic(views, HIGH, seed=2, sigma=(20e-6, 2e-5))
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(folds=3, camera_drift=False))
    assert "gear_high" in res.layers, res.layer_report
    rms = {tuple(r["layers"]): r["heldout_stops"]["rms_mm"] for r in res.layer_report}
    without = tuple(x for x in res.layers if x != "gear_high")
    assert rms[without] > 1.2 * rms[res.layers], rms


GRID = np.array([[x, y, 0.0] for x in np.linspace(0.0, 0.24, 7) for y in np.linspace(0.0, 0.16, 5)])  # board frame


def _printed_log(cases, scales, seed=5, pixel_sigma=0.05):
    """The synthetic views (geometry errors) of boards printed (1 + scales[j]) times their drawn size: the
    printed corners projected through the camera, then OpenCV's PnP (compensation.vision.pnp) on the DRAWN
    corners, as the product's front end does."""
    import cv2  # noqa: PLC0415
    from compensation.fusion.observations import PoseObservations  # noqa: PLC0415
    from compensation.vision.camera import CameraModel  # noqa: PLC0415
    from compensation.vision.pnp import solve_pnp  # noqa: PLC0415
    from robots.transforms import invert_transform  # noqa: PLC0415
    robot, obs, B, truth, params, _ = _synthetic(cases, ("geometry",), seed=seed)
    K = CameraModel().K
    rng = np.random.default_rng(seed)
    T_est = np.empty_like(obs.T_board_cam)
    for n, T_bc in enumerate(obs.T_board_cam):
        T_cb = invert_transform(T_bc)
        printed = GRID * (1.0 + scales[obs.board[n]])
        uv = cv2.projectPoints(printed, cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], K, None)[0].reshape(-1, 2)
        T_est[n] = solve_pnp(GRID, uv + rng.normal(scale=pixel_sigma, size=uv.shape), K)  # T_board_cam
    cov = np.broadcast_to(np.diag([3e-5] * 3 + [3e-5] * 3) ** 2, (len(obs), 6, 6)).copy()
    return robot, PoseObservations(obs.t, obs.board, T_est, cov, obs.stop, obs.q, obs.direction), B, truth


def test_printed_board_scales_are_selected_and_recovered_from_pnp_poses(views):  # noqa: F811
    """Four boards printed -0.06 % ... +0.08 % off their drawn size (a printer's error): the program's
    board_scale layer is kept by the 3-fold selection, finds each scale within 3 sigma, and the fitted robot
    predicts unseen poses better than without it."""
    scales = np.array([4e-4, -6e-4, 8e-4, -2e-4])
    robot, log, B, truth = _printed_log(views, scales)
    opts = dict(layers=("geometry", "board_scale"), folds=3, camera_drift=False)
    res = calibrate_from_camera(robot, log, None, B, FusionOptions(**opts))
    assert "board_scale" in res.layers, res.layer_report
    std = dict(zip([p.name for p in res.params], res.solve.std))
    sig = np.array([std[f"board{j}_scale"] for j in range(len(scales))])
    assert np.all(np.abs(res.state.scales() - scales) < 3 * sig), (res.state.scales(), sig)
    assert np.all(sig < 2e-4), sig  # measured, not held by the 0.1 % prior
    plain = calibrate_from_camera(robot, log, None, B, FusionOptions(**{**opts, "board_scale": False}))
    assert plain.state.board_scale is None
    named = calibrate_from_camera(robot, log, None, B, FusionOptions(**{**opts, "folds": 0}))  # asked for by name
    assert named.layers == ("geometry", "board_scale")
    assert np.allclose(named.state.scales(), res.state.scales(), atol=1e-6)  # the same program, no selection
    e_scaled, e_plain = _predicted_error_mm(res, truth, views), _predicted_error_mm(plain, truth, views)
    assert e_scaled < 0.5 * e_plain, (e_scaled, e_plain)
