"""The camera's warm-up drift in the fusion (issue 13): fx = fy and the principal point linear in
time over the run, a candidate layer of the k-fold selection.

The camera poses here come from pixels: the board's corners projected through a camera whose
intrinsics drift over the run, then OpenCV's PnP (compensation.vision.pnp) with the cold camera's
intrinsics, as the product's front end does; so the test checks the program's model of what a
drift does to a PnP pose (a depth scale, and a turn of the camera for the principal point), not
that model against itself.
"""
from __future__ import annotations

import numpy as np
import pytest

from compensation.fusion.calibration import FusionOptions, calibrate_from_camera
from compensation.fusion.observations import PoseObservations
from compensation.vision.camera import CameraModel
from compensation.vision.pnp import solve_pnp
from robots.transforms import invert_transform

from tests.test_fusion import _pose_error_mm, _synthetic, views  # noqa: F401  (the module's fixture)

GRID = np.array([[x, y, 0.0] for x in np.linspace(-0.12, 0.12, 7) for y in np.linspace(-0.08, 0.08, 5)])


def _pnp_log(cases, drift_px, seed=4, pixel_sigma=0.05):
    """The synthetic views (geometry errors, tests.test_fusion._synthetic) seen through a camera
    whose fx, fy grow by drift_px[0] and whose principal point moves by drift_px[1:] px linearly
    over the run, posed by PnP with the cold camera's K."""
    import cv2  # noqa: PLC0415
    robot, obs, B, truth, params, _ = _synthetic(cases, ("geometry",), seed=seed)
    cam = CameraModel()
    K0 = cam.K
    rng = np.random.default_rng(seed)
    s = (obs.t - obs.t.min()) / (obs.t.max() - obs.t.min())
    T_est = np.empty_like(obs.T_board_cam)
    for n, T_bc in enumerate(obs.T_board_cam):
        T_cb = invert_transform(T_bc)
        K = K0.copy()
        K[0, 0] += drift_px[0] * s[n]
        K[1, 1] += drift_px[0] * s[n]
        K[0, 2] += drift_px[1] * s[n]
        K[1, 2] += drift_px[2] * s[n]
        rvec = cv2.Rodrigues(T_cb[:3, :3])[0]
        uv = cv2.projectPoints(GRID, rvec, T_cb[:3, 3], K, None)[0].reshape(-1, 2)
        uv = uv + rng.normal(scale=pixel_sigma, size=uv.shape)
        T_est[n] = solve_pnp(GRID, uv, K0)  # T_board_cam
    cov = np.broadcast_to(np.diag([3e-5] * 3 + [3e-5] * 3) ** 2, (len(obs), 6, 6)).copy()
    log = PoseObservations(obs.t, obs.board, T_est, cov, obs.stop, obs.q, obs.direction)
    return robot, log, B, truth, cam


def _calibrate(robot, log, B, cam, drift: bool):
    return calibrate_from_camera(robot, log, None, B, FusionOptions(layers=("geometry",), folds=5, camera_drift=drift,
                                                                   focal_px=cam.fx))


def test_a_drifting_camera_is_selected_and_its_drift_recovered(views):  # noqa: F811
    drift = np.array([0.3, 0.25, -0.17])  # px over the run: fx = fy, cx, cy (the cell's 0.3 px)
    robot, log, B, truth, cam = _pnp_log(views, drift)
    res = _calibrate(robot, log, B, cam, True)
    assert "drift" in res.layers, res.layer_report
    std = dict(zip([p.name for p in res.params], res.solve.std))
    sig = np.array([std["drift_focal"], std["drift_cx"], std["drift_cy"]])
    est = res.state.drift_px()
    assert np.all(np.abs(est - drift) < 3 * sig), (est, sig)
    assert np.all(sig < 0.1), sig  # the drift is measured, not just held by its 1 px prior
    fixed = _calibrate(robot, log, B, cam, False)
    assert "drift" not in fixed.layers
    e_drift, e_fixed = _pose_error_mm(res, truth, views), _pose_error_mm(fixed, truth, views)
    assert e_drift < 0.6 * e_fixed, (e_drift, e_fixed)  # here 0.056 vs 0.108 mm (0.046 with a still camera)


def test_a_still_camera_keeps_the_model_without_drift(views):  # noqa: F811
    robot, log, B, truth, cam = _pnp_log(views, np.zeros(3))
    res = _calibrate(robot, log, B, cam, True)
    fixed = _calibrate(robot, log, B, cam, False)
    assert "drift" not in res.layers, res.layer_report
    assert res.state.drift is None
    assert _pose_error_mm(res, truth, views) == pytest.approx(_pose_error_mm(fixed, truth, views), rel=1e-9)
