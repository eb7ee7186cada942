"""The visual-inertial estimator (compensation.vio): the reprojection residual's Jacobians,
the marginalisation prior, TUM files, and the estimator on a short rendered log of the
reference cell (real images, real AprilTag detection): accuracy against the ground truth,
the extrinsic and time offset against the log's truth within 3 sigma, and bad input."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from compensation.vio.imu_model import ImuData
from compensation.estimation.robust import huber_cost, huber_sqrt_weights
from compensation.vio.camera_residual import camera_jacobians, camera_residual, predicted_image_velocity
from compensation.vio.estimator import run_vio
from compensation.vio.frames import compose_preintegrated
from compensation.vio.options import FLAG_BITS, VioOptions, flag_names
from compensation.vio.marginalization import MarginalPrior, schur_complement
from compensation.vio.preintegration import ImuNoise, Preintegrated
from compensation.io.tum import read_covariance, read_tum, write_covariance, write_tum
from robots.transforms import make_transform, matrix_to_rotvec, rotvec_to_matrix, so3_exp, so3_log

# ------------------------------------------------------------------------------------
# the reprojection residual


def _random_views(rng, n=40):
    R = rotvec_to_matrix(rng.normal(0, 0.5, 3))
    p = rng.normal(0, 0.2, 3)
    R_bc = rotvec_to_matrix(rng.normal(0, 0.3, 3))
    p_bc = rng.normal(0, 0.05, 3)
    R_wc, p_wc = R @ R_bc, p + R @ p_bc
    P_c = np.column_stack([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.4, 0.9, n)])
    P_w = P_c @ R_wc.T + p_wc
    z = P_c[:, :2] / P_c[:, 2:] + rng.normal(0, 1e-3, (n, 2))
    vel = rng.normal(0, 0.2, (n, 2))
    S = rng.normal(0, 1, (n, 2, 2)) + 3 * np.eye(2)
    td_ref = np.full(n, 0.002)
    return p, R, p_bc, R_bc, 0.0031, P_w, z, vel, td_ref, S


def test_camera_residual_jacobians_match_finite_differences(rng):
    p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, S = _random_views(rng)
    n = len(P_w)
    bp, bR = np.broadcast_to(p, (n, 3)), np.broadcast_to(R, (n, 3, 3))
    J = camera_jacobians(bp, bR, p_bc, R_bc, td, P_w, z, vel, td_ref, S)
    r0 = camera_residual(bp, bR, p_bc, R_bc, td, P_w, z, vel, td_ref, S)
    assert np.allclose(J.r, r0)
    h = 1e-6

    def num(dim, f):   # central differences along each perturbation direction
        return np.stack([(f(e) - f(-e)) / (2 * h) for e in h * np.eye(dim)], axis=-1)

    def res(p_, R_, pbc_, Rbc_, td_, P_):
        return camera_residual(np.broadcast_to(p_, (n, 3)), np.broadcast_to(R_, (n, 3, 3)), pbc_, Rbc_, td_, P_,
                               z, vel, td_ref, S)
    d_pose = num(6, lambda e: res(p + e[:3], R @ rotvec_to_matrix(e[3:]), p_bc, R_bc, td, P_w))
    d_ext = num(6, lambda e: res(p, R, p_bc + e[:3], R_bc @ rotvec_to_matrix(e[3:]), td, P_w))
    d_td = num(1, lambda e: res(p, R, p_bc, R_bc, td + e[0], P_w))[..., 0]
    scale = np.abs(J.pose).max()
    assert np.abs(d_pose - J.pose).max() < 1e-6 * scale
    assert np.abs(d_ext - J.extrinsic).max() < 1e-6 * scale
    assert np.abs(d_td - J.td).max() < 1e-6 * np.abs(J.td).max()
    for i in range(3):  # the landmark: each observation's own point
        e = np.zeros((n, 3))
        e[:, i] = h
        d_P = (res(p, R, p_bc, R_bc, td, P_w + e) - res(p, R, p_bc, R_bc, td, P_w - e)) / (2 * h)
        assert np.abs(d_P - J.point[:, :, i]).max() < 1e-6 * scale
    assert np.all(J.depth > 0)


def test_predicted_image_velocity_is_the_derivative_of_the_projection(rng):
    p, R, p_bc, R_bc, _, P_w, *_ = _random_views(rng)
    v = np.array([0.2, -0.1, 0.05])
    w = np.array([0.3, -0.2, 0.4])
    u = predicted_image_velocity(p, R, v, w, p_bc, R_bc, P_w)
    h = 1e-6

    def proj(t):
        Rt, pt = R @ rotvec_to_matrix(w * t), p + v * t
        P_c = ((P_w - pt) @ Rt - p_bc) @ R_bc
        return P_c[:, :2] / P_c[:, 2:]
    assert np.allclose(u, (proj(h) - proj(-h)) / (2 * h), atol=1e-7)


def test_huber_weights_give_the_gradient_of_the_robust_cost(rng):
    r = rng.normal(0, 3, (50, 2))
    k = 2.0
    w = huber_sqrt_weights(r, k)
    # d rho(|r|^2) / d r = 2 rho' r = 2 w^2 r
    h = 1e-6
    for i in range(2):
        e = np.zeros_like(r)
        e[:, i] = h
        num = (huber_cost(r + e, k) - huber_cost(r - e, k)) / (2 * h)
        assert np.allclose(num, 2 * w ** 2 * r[:, i], atol=1e-6)
    assert np.all(w[np.linalg.norm(r, axis=1) <= k] == 1.0)


# ------------------------------------------------------------------------------------
# marginalisation and composition


def test_marginalization_prior_is_the_schur_complement_of_a_known_problem(rng):
    A = rng.normal(size=(12, 7))
    H = A.T @ A + np.diag(rng.uniform(0.1, 1, 7))
    g = rng.normal(size=7)
    c = 3.0
    marg, keep = np.array([0, 3, 5]), np.array([1, 2, 4, 6])
    Hn, gn, cn = schur_complement(H, g, marg, keep, c)
    # closed form
    Hmm, Hmk = H[np.ix_(marg, marg)], H[np.ix_(marg, keep)]
    assert np.allclose(Hn, H[np.ix_(keep, keep)] - Hmk.T @ np.linalg.solve(Hmm, Hmk))
    assert np.allclose(gn, g[keep] - Hmk.T @ np.linalg.solve(Hmm, g[marg]))
    # the prior is the cost minimised over the marginalised variables
    x_k = rng.normal(size=4)
    x = np.zeros(7)
    x[keep] = x_k
    x[marg] = -np.linalg.solve(Hmm, g[marg] + Hmk @ x_k)
    assert np.isclose(c + 2 * g @ x + x @ H @ x, cn + 2 * gn @ x_k + x_k @ Hn @ x_k)
    # and its covariance is the marginal covariance of the Gaussian
    assert np.allclose(np.linalg.inv(Hn), np.linalg.inv(H)[np.ix_(keep, keep)])
    # MarginalPrior: dropping keys is the same Schur complement; evaluate moves the expansion point
    prior = MarginalPrior(["a", "b", "c"], [3, 2, 2], H, g, c, {"a": 0, "b": 0, "c": 0})
    prior.marginalize_keys(["a"])
    Hm, gm, cm = schur_complement(H, g, np.arange(3), np.arange(3, 7), c)
    assert prior.keys == ["b", "c"] and np.allclose(prior.H, Hm) and np.allclose(prior.g, gm)
    d = rng.normal(size=4)
    Hd, gd, cd = prior.evaluate(d)
    assert np.allclose(gd, gm + Hm @ d) and np.isclose(cd, cm + 2 * gm @ d + d @ Hm @ d)


def test_schur_complement_of_a_singular_block_keeps_what_is_constrained():
    # x0 is unconstrained: eliminating it leaves the rest untouched
    H = np.diag([0.0, 2.0, 3.0])
    H[1, 2] = H[2, 1] = 0.5
    g = np.array([0.0, 1.0, -1.0])
    Hn, gn, _ = schur_complement(H, g, np.array([0]), np.array([1, 2]))
    assert np.allclose(Hn, H[1:, 1:]) and np.allclose(gn, g[1:])


def test_composed_preintegration_matches_integrating_the_union():
    t = np.arange(0.0, 0.2001, 0.005)
    gyro = np.column_stack([0.3 * np.sin(5 * t), 0.2 * np.cos(3 * t), 0.1 + 0 * t])
    accel = np.column_stack([0.5 * np.cos(4 * t), 0.2 + 0 * t, 9.81 + 0.3 * np.sin(2 * t)])
    noise = ImuNoise(1.7e-4, 2e-3, 2e-5, 3e-3, sample_period=0.005)
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.0, -0.03])
    a = Preintegrated.from_samples(t, gyro, accel, 0.0125, 0.085, bg, ba, noise)   # split on a sample
    b = Preintegrated.from_samples(t, gyro, accel, 0.085, 0.1675, bg, ba, noise)
    ab = Preintegrated.from_samples(t, gyro, accel, 0.0125, 0.1675, bg, ba, noise)
    c = compose_preintegrated(a, b)
    assert np.allclose(c.dR, ab.dR, atol=1e-12) and np.allclose(c.dv, ab.dv, atol=1e-12)
    assert np.allclose(c.dp, ab.dp, atol=1e-12) and np.isclose(float(c.dt), float(ab.dt))
    assert np.allclose(c.bias_jacobian, ab.bias_jacobian, rtol=1e-6, atol=1e-9)
    # the covariance leaves out the one sample the two intervals share: close, not equal
    assert np.allclose(c.cov, ab.cov, rtol=0.1, atol=1e-12)


def test_batched_re_integration_and_observations_give_the_one_by_one_numbers(rng):
    """Preintegrated.reintegrate_all (intervals of different sub-step counts padded with
    zero-length steps) against each interval's own reintegrate; observations_of_frames
    against observations frame by frame."""
    t = np.arange(0.0, 0.2001, 0.005)
    gyro = np.column_stack([0.3 * np.sin(5 * t), 0.2 * np.cos(3 * t), 0.1 + 0 * t])
    accel = np.column_stack([0.5 * np.cos(4 * t), 0.2 + 0 * t, 9.81 + 0.3 * np.sin(2 * t)])
    noise = ImuNoise(1.7e-4, 2e-3, 2e-5, 3e-3, sample_period=0.005)
    pres = [Preintegrated.from_samples(t, gyro, accel, a, b, np.zeros(3), np.zeros(3), noise)
            for a, b in ((0.0125, 0.0225), (0.03, 0.0731), (0.1, 0.1041))]
    assert len({p._steps.h.shape[-1] for p in pres}) == 3
    bg, ba = rng.normal(0, 0.01, (3, 3)), rng.normal(0, 0.1, (3, 3))
    for one, batch in zip((p.reintegrate(g, a) for p, g, a in zip(pres, bg, ba)),
                          Preintegrated.reintegrate_all(pres, bg, ba)):
        for name in ("dR", "dv", "dp", "cov", "bias_jacobian", "bg", "ba"):
            assert np.allclose(getattr(batch, name), getattr(one, name), rtol=1e-14, atol=1e-18), name
    from compensation.vision.camera import CameraModel
    from compensation.vision.frontend import observations, observations_of_frames
    cam = CameraModel()
    known = {3: rng.normal(0, 0.1, (4, 3)), 5: rng.normal(0, 0.1, (4, 3))}
    dets = [{3: rng.uniform(100, 900, (4, 2)), 7: rng.uniform(100, 900, (4, 2))}, {},
            {5: rng.uniform(100, 900, (4, 2)), 3: rng.uniform(100, 900, (4, 2))}]
    for one, batch in zip((observations(cam, d, known) for d in dets), observations_of_frames(cam, dets, known)):
        for name in ("tag", "corner", "px", "z", "D", "known", "P_w", "vel"):
            assert np.array_equal(getattr(batch, name), getattr(one, name), equal_nan=name == "P_w"), name


def test_so3_helpers(rng):
    phi = rng.normal(0, 1, (20, 3))
    phi = phi / np.linalg.norm(phi, axis=1, keepdims=True) * rng.uniform(0, 3.0, (20, 1))
    assert np.allclose(so3_exp(phi), rotvec_to_matrix(phi), atol=1e-12)
    assert np.allclose(so3_log(so3_exp(phi)), phi, atol=1e-9)
    small = rng.normal(0, 1e-5, (5, 3))
    assert np.allclose(so3_log(so3_exp(small)), small, atol=1e-15)


# ------------------------------------------------------------------------------------
# TUM files


def test_tum_and_covariance_round_trip(tmp_path, rng):
    n = 7
    t = 1.7e9 + np.arange(n) * 0.01
    T = make_transform(rotvec_to_matrix(rng.normal(0, 1, (n, 3))), rng.normal(0, 1, (n, 3)))
    write_tum(tmp_path / "p.tum", t, T, comments=["a comment"])
    assert (tmp_path / "p.tum").read_text().startswith("# a comment\n")
    t2, T2 = read_tum(tmp_path / "p.tum")
    assert np.allclose(t2, t, atol=1e-6) and np.allclose(T2, T, atol=1e-9)
    A = rng.normal(size=(n, 6, 6))
    C = A @ np.swapaxes(A, 1, 2)
    write_covariance(tmp_path / "c.csv", t, C)
    t3, C3 = read_covariance(tmp_path / "c.csv")
    assert np.allclose(C3, C, rtol=1e-8) and np.allclose(t3, t)
    with pytest.raises(ValueError):
        write_tum(tmp_path / "bad.tum", t, np.full((n, 4, 4), np.nan))
    try:
        from evo.tools import file_interface
    except ImportError:
        return
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "p.tum"))
    assert np.allclose(traj.poses_se3, T, atol=1e-9)


# ------------------------------------------------------------------------------------
# the estimator on a rendered log


SCENARIO = {
    "name": "vio_short",
    "description": "three stops with rotations about every axis (the extrinsic and td need them)",
    "robot": "kuka_kr6_r900",
    "seed": 7,
    "errors": {"seed": 6},
    "tool": {"xyz_mm": [60, 40, 100], "rpy_deg": [0, 0, 0]},
    "poses": {"kind": "file", "path": "poses.csv"},
    "program": {"dwell_s": 0.3, "settle_s": 0.1, "speed": 0.3, "lead_in_s": 0.8, "tail_s": 0.3, "repetitions": 1},
    "camera": {"model": {}, "mount": {"xyz_mm": [0, 80, 50], "rpy_deg": [0, 0, 0]}, "capture": "all"},
    "imu": {"model": {}, "mount": {"xyz_mm": [0, 60, 20], "rpy_deg": [0, 0, 0]}},
    "boards": "default",
}
POSES = "q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n10,-90,100,0,70,0\n14,-87,97,8,62,10\n6,-92,103,-8,76,-10\n"


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A 3.2 s log (319 frames, 100 Hz; IMU 200 Hz) of the reference cell's KR 6 with the
    paper's camera + IMU, rendered and detected for real (~20 s)."""
    from compensation.cell.scenario import load_scenario
    from compensation.cell.run import simulate_run
    from compensation.io.euroc import read_euroc
    from compensation.vision.frontend import FrontendOptions, detect_log
    d = tmp_path_factory.mktemp("vio")
    (d / "poses.csv").write_text(POSES)
    (d / "scenario.yaml").write_text(yaml.safe_dump(SCENARIO))
    simulate_run(load_scenario(d / "scenario.yaml"), d / "log")
    log = read_euroc(d / "log")
    detections, stats = detect_log(log, FrontendOptions(workers=2), cache_dir=d / "log")
    return log, detections, stats


def _truth_td(log) -> float:
    return float(log.cam_extras["time_offset_truth"]["timeshift_cam_imu_s"])


def _gt_at(log, t):
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp
    gt = log.groundtruth
    tg = log.time_s(gt.stamps_ns)
    p = CubicSpline(tg, gt.T_world_imu[:, :3, 3], axis=0)(t)
    R = Slerp(tg, Rotation.from_matrix(gt.T_world_imu[:, :3, :3]))(t).as_matrix()
    return make_transform(R, p)


def _compared(log, res) -> np.ndarray:
    """The supported frames inside the ground truth's span."""
    tg = log.time_s(log.groundtruth.stamps_ns)
    with np.errstate(invalid="ignore"):
        return res.supported & (res.t_s >= tg[0]) & (res.t_s <= tg[-1])


def _ate(T_ref, T_est) -> float:
    """Translation rms after an SE(3) Umeyama alignment (written out here, independent of
    analysis.trajectory)."""
    a, b = T_est[:, :3, 3], T_ref[:, :3, 3]
    ma, mb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    e = (a - ma) @ R.T + mb - b
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


PERTURBATION = make_transform(rotvec_to_matrix(np.deg2rad([0.4, -0.3, 0.2])), [0.003, -0.002, 0.002])


@pytest.fixture(scope="module")
def estimate(short_log):
    log, detections, _ = short_log
    options = VioOptions(T_imu_cam=log.T_imu_cam @ PERTURBATION)   # start 4 mm / 0.5 deg off the truth
    return run_vio(log, options, detections=detections)


def test_detections_of_the_rendered_log(short_log):
    log, detections, stats = short_log
    n_tags = np.array([len(d) for d in detections])
    assert len(detections) == len(log.cam_stamps_ns) and n_tags.min() >= 20      # two 6 x 4 boards at 0.5-0.8 m
    assert stats["seconds_per_frame"] < 0.2


def test_trajectory_against_ground_truth(short_log, estimate):
    """Bounds, measured on this log (seed 7) and why they hold:
    - camera poses: the tags pin them; 125 corners of 0.018 px rms a frame at 0.5-0.8 m give
      ~10 um per frame (measured 10-20 um ATE): bound 0.05 mm;
    - IMU poses (camera poses x the estimated extrinsic): after an SE(3) alignment what is
      left of the extrinsic's error (1-1.5 mm, its std here ~1 mm) is its change with the
      body's +-8 deg rotations, ~0.15 of it (measured 0.08-0.12 mm): bound 0.3 mm;
    - frame-to-frame (RPE over 10 ms): a few um (measured 5-6 um): bound 0.02 mm."""
    log, _, _ = short_log
    res = estimate
    ok = _compared(log, res)
    assert ok.mean() > 0.97
    T_ref = _gt_at(log, res.t_s[ok])
    ate = _ate(T_ref, res.T_world_imu[ok])
    cam_ref = T_ref @ log.T_imu_cam
    ate_cam = _ate(cam_ref, res.T_world_cam[ok])
    assert ate < 0.3e-3, ate
    assert ate_cam < 0.05e-3, ate_cam
    rel = np.linalg.norm(np.diff(res.T_world_imu[ok, :3, 3] - T_ref[:, :3, 3], axis=0), axis=1)
    assert np.sqrt(np.mean(rel ** 2)) < 0.02e-3
    # the reported uncertainty covers the unaligned camera-pose errors (std of a few um)
    e = res.T_world_cam[ok, :3, 3] - cam_ref[:, :3, 3]
    sd = np.sqrt(np.einsum("nii->ni", res.cov_cam[ok][:, :3, :3]))
    assert np.mean(np.abs(e) / sd < 3) > 0.9
    # tracking quality
    s = res.summary
    assert s["frames_without_tags"] == 0 and s["tags_per_frame"]["mean"] > 20
    assert 0.01 < s["reprojection_rms_px"] < 0.03


def test_extrinsic_and_time_offset_within_three_sigma(short_log, estimate):
    log, _, _ = short_log
    res = estimate
    p_std, r_std = res.extrinsic_std
    e_p = res.T_imu_cam[:3, 3] - log.T_imu_cam[:3, 3]
    e_r = matrix_to_rotvec(log.T_imu_cam[:3, :3].T @ res.T_imu_cam[:3, :3])
    assert np.all(np.abs(e_p) < 3 * p_std), (e_p, p_std)
    assert np.all(np.abs(e_r) < 3 * r_std), (e_r, r_std)
    # the start was off by 3-4 mm and 0.5 deg: the estimate moved towards the truth
    e0 = np.linalg.norm(PERTURBATION[:3, 3])
    assert np.linalg.norm(e_p) < 0.7 * e0 and np.linalg.norm(e_r) < 0.3 * np.deg2rad(0.54)
    td = _truth_td(log)
    assert abs(res.time_offset_s - td) < 3 * res.time_offset_std_s, (res.time_offset_s, td, res.time_offset_std_s)
    assert res.time_offset_std_s < 1e-4


def test_held_extrinsic_and_time_offset(short_log):
    log, detections, _ = short_log
    res = run_vio(log, VioOptions(estimate_extrinsic=False, estimate_time_offset=False, time_offset_s=_truth_td(log)),
                  detections=detections)
    assert np.allclose(res.T_imu_cam, log.T_imu_cam) and res.time_offset_s == _truth_td(log)
    assert np.all(res.T_imu_cam_cov == 0) and res.time_offset_std_s == 0
    ok = _compared(log, res)
    # with the true extrinsic the IMU poses are as good as the camera's (unaligned, ~15 um)
    e = res.T_world_imu[ok, :3, 3] - _gt_at(log, res.t_s[ok])[:, :3, 3]
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.05e-3


def test_corner_noise_is_estimated_from_the_data(short_log, estimate):
    """No corner noise is typed in: the estimator takes it from the log (robust scale of the
    per-board PnP residuals). Our renderer's corners scatter 0.016 px; real AprilTag corners
    0.25-0.4 px: the same log with 0.3 px of seeded noise added to every corner must give
    0.3 px, and the poses' reported uncertainty must follow."""
    from compensation.vision.corner_noise import reprojection_scale
    log, detections, _ = short_log
    s = estimate.summary
    assert s["corner_sigma_source"].startswith("estimated")
    assert 0.012 < s["corner_sigma_px"] < 0.022, s["corner_sigma_px"]     # renderer: 0.016-0.018
    rng = np.random.default_rng(11)
    noisy = [{i: c + rng.normal(0.0, 0.3, c.shape) for i, c in d.items()} for d in detections]
    est = reprojection_scale(log.camera, noisy, log.boards)
    assert abs(est.sigma_px - 0.3) < 0.03, est
    res = run_vio(log, VioOptions(), detections=noisy)
    assert abs(res.summary["corner_sigma_px"] - 0.3) < 0.03
    ok = _compared(log, res)
    cam_ref = _gt_at(log, res.t_s[ok]) @ log.T_imu_cam
    e = res.T_world_cam[ok, :3, 3] - cam_ref[:, :3, 3]
    sd = np.sqrt(np.einsum("nii->ni", res.cov_cam[ok][:, :3, :3]))
    sd0 = np.sqrt(np.einsum("nii->ni", estimate.cov_cam[_compared(log, estimate)][:, :3, :3]))
    # 19x the corner noise; the IMU then carries more of the pose (measured 5.2x the std): with a
    # typed-in 0.016 px the std would stay where it was and miss the errors below
    assert np.median(sd) > 3 * np.median(sd0)
    assert np.mean(np.abs(e) / sd < 3) > 0.9


def test_imu_sample_delay_comes_from_the_log(short_log, estimate):
    """The IMU's lag is what its sensor.yaml states (the cell's averaging IMU: half a period,
    2.5 ms at 200 Hz), not a default of the estimator: without the statement the samples are
    taken at their stamps and the unexplained 2.5 ms lands in the estimated time offset."""
    log, detections, _ = short_log
    assert log.imu_extras["sample_delay_s"] == pytest.approx(0.5 / log.imu_model.rate_hz)
    bare = dataclasses.replace(log, imu_extras={k: v for k, v in log.imu_extras.items() if k != "sample_delay_s"})
    res = run_vio(bare, VioOptions(T_imu_cam=log.T_imu_cam @ PERTURBATION), detections=detections)
    shift = res.time_offset_s - estimate.time_offset_s
    assert abs(abs(shift) - 0.0025) < 0.0005, shift


def test_keyframe_policy_and_causal_output(short_log, estimate):
    log, detections, _ = short_log
    for options in (VioOptions(keyframes="motion"), VioOptions(output="newest", frames_per_solve=1)):
        res = run_vio(log, options, detections=detections)
        ok = _compared(log, res)
        assert ok.mean() > 0.95
        assert _ate(_gt_at(log, res.t_s[ok]), res.T_world_cam[ok] @ np.linalg.inv(log.T_imu_cam)) < 0.1e-3
        assert abs(res.time_offset_s - _truth_td(log)) < 3 * res.time_offset_std_s


def test_moving_start_initialises_without_a_static_phase(short_log):
    """Cut the log to start in the middle of a move: the visual-inertial alignment (gyro
    bias, velocity from PnP) starts it."""
    log, detections, _ = short_log
    t = log.cam_times_s
    gt = log.groundtruth
    v = np.linalg.norm(gt.v_world, axis=1)
    t_move = log.time_s(gt.stamps_ns)[np.argmax(v > 0.05)] + 0.05
    keep = t >= t_move
    i0 = int(np.argmax(keep))
    imu = log.imu
    m = imu.t >= t_move - 0.01
    cut = dataclasses.replace(log, cam_stamps_ns=log.cam_stamps_ns[keep],
                              image_paths=[p for p, k in zip(log.image_paths, keep) if k],
                              imu=ImuData(imu.t[m], imu.gyro[m], imu.accel[m], None, None,
                                          None if imu.saturated is None else imu.saturated[m]),
                              imu_stamps_ns=log.imu_stamps_ns[m])
    messages = []
    res = run_vio(cut, VioOptions(), detections=detections[i0:], progress=messages.append)
    assert any("moving start" in mm for mm in messages)
    ok = _compared(log, res)
    assert ok.mean() > 0.9
    assert _ate(_gt_at(log, res.t_s[ok]), res.T_world_cam[ok] @ np.linalg.inv(log.T_imu_cam)) < 0.05e-3
    # the alignment estimates td with the gyro bias: started at 0 (truth 1.76 ms), it ends within
    # 0.1 ms (measured 1.81 +- 0.011 ms here: a 45 us bias of a start in mid-move, see the report)
    assert abs(res.time_offset_s - _truth_td(log)) < 1e-4


# ------------------------------------------------------------------------------------
# bad input: the estimator keeps going and says where it is weak


def _subset(log, detections, keep):
    idx = np.nonzero(keep)[0]
    return dataclasses.replace(log, cam_stamps_ns=log.cam_stamps_ns[idx],
                               image_paths=[log.image_paths[i] for i in idx]), [detections[i] for i in idx]


def _bits(res, name):
    return (res.flag_bits & FLAG_BITS[name]) != 0


def test_dropped_frames_are_flagged_and_bridged(short_log):
    log, detections, _ = short_log
    keep = np.ones(len(detections), bool)
    keep[150:156] = False
    sub, det = _subset(log, detections, keep)
    res = run_vio(sub, VioOptions(), detections=det)
    assert np.nonzero(_bits(res, "dropped_frame"))[0].tolist() == [150]
    assert res.supported[148:154].all()


def test_imu_gap_is_flagged_and_bridged(short_log):
    log, detections, _ = short_log
    imu = log.imu
    m = ~((imu.t > 1.5) & (imu.t < 1.56))          # 11 samples missing (55 ms)
    gap = dataclasses.replace(log, imu=ImuData(imu.t[m], imu.gyro[m], imu.accel[m], None, None, None),
                              imu_stamps_ns=log.imu_stamps_ns[m])
    res = run_vio(gap, VioOptions(), detections=detections)
    flagged = np.nonzero(_bits(res, "imu_gap"))[0]
    assert len(flagged) >= 4 and np.all(np.abs(res.t_s[flagged] - 1.53) < 0.06)
    assert res.supported[flagged].all()                       # the camera carries the gap
    ok = _compared(log, res)
    assert _ate(_gt_at(log, res.t_s[ok]), res.T_world_cam[ok] @ np.linalg.inv(log.T_imu_cam)) < 0.1e-3


def test_frames_without_tags_go_imu_only_then_unsupported(short_log):
    log, detections, _ = short_log
    t = log.cam_times_s
    blind = (t > 1.0) & (t < 2.6)                   # 1.6 s without a tag in view
    det = [({} if b else d) for d, b in zip(detections, blind)]
    res = run_vio(log, VioOptions(max_imu_only_s=1.0), detections=det)
    assert _bits(res, "no_tags")[blind].all() and _bits(res, "imu_only")[blind].all()
    late = blind & (t > 1.0 + 1.0 + 0.02)            # past max_imu_only_s: never supported
    early = blind & (t < 1.0 + 0.3)                   # the IMU alone holds a few tenths of a second
    assert _bits(res, "not_supported")[late].all() and not res.supported[late].any()
    assert res.supported[early].all()
    # the uncertainty grows while the IMU is alone (beyond max_position_std_m: not supported),
    # and comes back down with the tags
    std = np.sqrt(np.linalg.eigvalsh(res.cov_cam[:, :3, :3])[:, -1])
    i_blind = np.nonzero(blind)[0]
    assert std[i_blind].max() > 20 * std[i_blind[0] - 5]       # (its ends are held by the tags around it)
    assert np.all(_bits(res, "not_supported")[blind] >= (std[blind] > 5e-3))
    after = np.nonzero(t > 2.8)[0]
    # back down from > 20x to the level of the tags (the log's last frames have neighbours on one
    # side only: measured 1.7x the mid-run std over the last 0.4 s, 3x at the very last frame)
    assert res.supported[after].all() and np.median(std[after]) < 3 * std[i_blind[0] - 5]
    # every supported pose is accurate to its covariance, in the blind stretch too
    ok = _compared(log, res)
    Tr = _gt_at(log, res.t_s[ok]) @ log.T_imu_cam
    e = res.T_world_cam[ok, :3, 3] - Tr[:, :3, 3]
    sd = np.sqrt(np.einsum("nii->ni", res.cov_cam[ok][:, :3, :3]))
    assert np.mean(np.abs(e) < 3 * sd + 20e-6) > 0.95
    inside = blind[ok]
    assert inside.sum() > 10 and np.all(np.linalg.norm(e[inside], axis=1) < 5e-3)
    assert res.summary["frames_without_tags"] == int(blind.sum())


def test_out_of_order_frames_are_skipped(short_log):
    log, detections, _ = short_log
    stamps = log.cam_stamps_ns.copy()
    stamps[[100, 101]] = stamps[[101, 100]]          # two frames swapped
    stamps[200] = stamps[150]                         # one stamp from the past
    res = run_vio(dataclasses.replace(log, cam_stamps_ns=stamps), VioOptions(), detections=detections)
    assert _bits(res, "out_of_order")[[101, 200]].all() and not res.supported[[101, 200]].any()
    assert np.isnan(res.T_world_imu[[101, 200], 0, 0]).all()
    assert res.supported[[99, 100, 102, 199, 201]].all()
    assert res.flags[101] != "ok" and "out_of_order" in res.flags[200]


def test_saturated_imu_sample_is_flagged_and_dropped(short_log):
    log, detections, _ = short_log
    imu = log.imu
    accel = imu.accel.copy()
    k = int(np.searchsorted(imu.t, 1.7))
    accel[k] = [log.imu_model.accel_range, 0.0, 0.0]   # at the end of its range
    sat = np.zeros(len(imu.t), bool)
    sat[k] = True
    bad = dataclasses.replace(log, imu=ImuData(imu.t, imu.gyro, accel, None, None, sat))
    res = run_vio(bad, VioOptions(), detections=detections)
    flagged = np.nonzero(_bits(res, "imu_saturated"))[0]
    assert 1 <= len(flagged) <= 3 and np.all(np.abs(res.t_s[flagged] - imu.t[k]) < 0.02)
    assert res.supported[flagged].all()
    ok = _compared(log, res)
    assert _ate(_gt_at(log, res.t_s[ok]), res.T_world_cam[ok] @ np.linalg.inv(log.T_imu_cam)) < 0.1e-3


def test_no_known_board_in_view_is_not_initialised(short_log):
    log, detections, _ = short_log
    res = run_vio(log, VioOptions(), detections=[{} for _ in detections])
    assert not res.supported.any() and _bits(res, "not_initialised").all()
    assert res.summary["frames_estimated"] == 0


def test_flag_names_and_options():
    assert flag_names(0) == "ok"
    assert flag_names(FLAG_BITS["no_tags"] | FLAG_BITS["imu_only"]) == "no_tags|imu_only"
    for bad in ({"window": 1}, {"keyframes": "some"}, {"output": "late"}, {"frames_per_solve": 8},
                {"corner_sigma_px": 0.0}):
        with pytest.raises(ValueError):
            VioOptions(**bad)


# ------------------------------------------------------------------------------------
# unknown tags become landmarks


def test_tags_off_the_known_boards_become_landmarks(short_log):
    """Declare the second board unknown: its tags are triangulated from the poses the first
    board gives and estimated in the window; they end where the board truly is."""
    log, detections, _ = short_log
    boards = log.cam_extras["boards"]
    extras = dict(log.cam_extras, boards=boards[:1])
    one = dataclasses.replace(log, cam_extras=extras)
    truth = {int(i): c for i, c in log.boards[1].corners_by_id().items()}
    res = run_vio(one, VioOptions(), detections=detections)
    assert res.supported.mean() > 0.95
    assert len(res.landmarks) >= 40
    e = np.array([L["P_w"] - truth[L["tag"]][L["corner"]] for L in res.landmarks.values()])
    sd = np.array([np.sqrt(np.diag(L["cov"])) for L in res.landmarks.values()])
    err = np.linalg.norm(e, axis=1)
    # measured 0.05-0.2 mm (a common offset along the board's normal: the views' parallax is a
    # few degrees at 0.7 m, and their poses' correlated errors are not in the triangulation's
    # covariance, which is optimistic by up to ~3x)
    assert np.median(err) < 0.3e-3 and err.max() < 0.6e-3, np.sort(err)
    assert np.all(np.isfinite(sd)) and np.mean(np.abs(e) < 10 * sd) > 0.9
    # the extrinsic stays within 3 sigma with one board known
    assert np.all(np.abs(res.T_imu_cam[:3, 3] - log.T_imu_cam[:3, 3]) < 3 * res.extrinsic_std[0])


# ------------------------------------------------------------------------------------
# compensate vio


def test_compensate_vio_writes_poses_covariance_flags_and_summary(short_log, tmp_path):
    from compensation.cli import main
    log, _, _ = short_log
    out = tmp_path / "vio"
    out.mkdir()
    (out / "detections.npz").write_bytes((Path(log.root) / "detections.npz").read_bytes())   # the fixture's cache
    assert main(["vio", "--log", str(log.root), "--out", str(out)]) == 0
    t, T = read_tum(out / "poses.tum")
    tc, Tc = read_tum(out / "camera_poses.tum")
    tv, C = read_covariance(out / "covariance.csv")
    assert len(t) == len(tc) == len(tv) > 300 and np.allclose(t, tc)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    import pandas as pd
    flags = pd.read_csv(out / "flags.csv")
    assert len(flags) == len(log.cam_stamps_ns) and flags["in_poses_tum"].sum() == len(t)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_without_tags"] == 0 and summary["detection"]["cached"]
    gt = summary["ground_truth"]
    assert gt["ate"]["rmse"] < 0.3e-3 and gt["rpe_translation"]["rmse"] < 0.02e-3
    assert abs(summary["time_offset_error_s"]) < 3 * summary["time_offset_std_s"]
    # the poses are on the IMU clock in s since 1970, as the ground truth converted from the log
    assert abs(t[0] - (log.t0_ns * 1e-9 + 0.0)) < 0.05
    try:
        from evo.tools import file_interface
    except ImportError:
        return
    est = file_interface.read_tum_trajectory_file(str(out / "poses.tum"))
    assert est.num_poses == len(t)


def test_compensate_vio_help_and_bad_log(tmp_path, capsys):
    from click.testing import CliRunner

    from compensation.cli import cli, main
    result = CliRunner().invoke(cli, ["vio", "--help"])
    assert result.exit_code == 0 and "Example" in result.output and "poses.tum" in result.output
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exc:
        main(["vio", "--log", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert exc.value.code != 0
    assert "error" in capsys.readouterr().err
