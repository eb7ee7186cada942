"""The window's compiled bookkeeping (compensation/vio/window_kernels.py, kernels.py) against the
numpy formulas it replaced: the IMU factors' re-linearisation in one pass (imu_quadratics)
against imu_residual.whitened + imu_normal_equations, the prior's offsets against the
boxminus of each block, the prior's scatter, the window's step, the emitted frames' pose
covariances, the IMU prediction of a new frame and the gyro rate at a frame's time."""
from __future__ import annotations

import numpy as np
import pytest

from compensation.vio import kernels, window_kernels
from compensation.vio.imu_residual import ImuState, imu_sqrt_information, whitened
from compensation.vio.options import PERM
from compensation.vio.preintegration import ImuNoise, preintegrate_intervals
from robots.transforms import rotvec_to_matrix, skew, so3_log


@pytest.fixture
def rng():
    return np.random.default_rng(23)


def _rot(rng, n, sigma=1.0):
    return rotvec_to_matrix(rng.normal(0, sigma, (n, 3)))


def test_imu_quadratics_match_the_whitened_numpy_path(rng):
    t = np.arange(0.0, 0.1001, 0.005)
    gyro = np.column_stack([0.3 * np.sin(5 * t), 0.2 + 0 * t, 0.1 * np.cos(3 * t)])
    accel = np.column_stack([0.5 * np.cos(4 * t), 0.2 + 0 * t, 9.81 + 0.3 * np.sin(2 * t)])
    noise = ImuNoise(1.7e-4, 2e-3, 2e-5, 3e-3, sample_period=0.005)
    pre = preintegrate_intervals(t, gyro, accel, np.array([0.012, 0.031, 0.052, 0.083]), rng.normal(0, 0.01, 3),
                                 rng.normal(0, 0.05, 3), noise)
    m = len(pre)
    W = m + 1       # a window of m + 1 frames (rows), its m IMU factors
    p, v, R = rng.normal(0, 1, (W, 3)), rng.normal(0, 0.1, (W, 3)), _rot(rng, W)
    ba, bg = rng.normal(0, 0.05, (W, 3)), rng.normal(0, 0.005, (W, 3))
    R_g = rotvec_to_matrix([0.02, -0.01, 0.0])
    gravity = R_g @ np.array([0.0, 0.0, -9.81])
    G = np.ascontiguousarray(-(R_g @ skew([0.0, 0.0, -9.81]))[:, :2])      # Window.gravity_jacobian
    Lt = imu_sqrt_information(pre)
    rows = tuple(np.ascontiguousarray(a, dtype=float) for a in (pre.dR, pre.dv, pre.dp, pre.dt, pre.bias_jacobian,
                                                               pre.bg, pre.ba, Lt))
    todo = np.array([2, 0], np.int64)           # any order, any subset
    H, g, c = np.zeros((m, 32, 32)), np.zeros((m, 32)), np.zeros(m)
    lin = tuple(np.zeros((m,) + s) for s in [(3,), (3, 3), (3,), (3,), (3,), (3,), (3, 3), (3,), (3,), (3,), (3, 3)])
    far = window_kernels.imu_quadratics(todo, *rows, p, v, R, ba, bg, R_g, gravity, G, PERM, np.zeros((2, 3)),
                                        np.zeros(2, bool), H, g, c, *lin, np.empty((2, 3, 3)))
    assert not far.any()
    xi = ImuState(p[:-1], v[:-1], R[:-1], ba[:-1], bg[:-1])
    xj = ImuState(p[1:], v[1:], R[1:], ba[1:], bg[1:])
    r, Ji, Jj = whitened(pre, xi, xj, gravity, Lt)
    H_ref, g_ref, c_ref = window_kernels.imu_normal_equations(r, Ji, Jj, Lt, pre.dt, R[:-1], G, PERM)
    for f in todo:
        np.testing.assert_allclose(H[f], H_ref[f], rtol=1e-12, atol=1e-12 * np.abs(H_ref[f]).max())
        np.testing.assert_allclose(g[f], g_ref[f], rtol=1e-12, atol=1e-12 * np.abs(g_ref[f]).max())
        assert c[f] == pytest.approx(c_ref[f], rel=1e-12)
    assert not H[1].any() and c[1] == 0.0           # a factor not asked for is left as it was
    pi0, Ri0, vi0, bai0, bgi0, pj0, Rj0, vj0, baj0, bgj0, Rg0 = lin
    for f in todo:                                   # the linearisation point of each factor written
        assert np.array_equal(pi0[f], p[f]) and np.array_equal(Rj0[f], R[f + 1]) and np.array_equal(Rg0[f], R_g)
        assert np.array_equal(bgi0[f], bg[f]) and np.array_equal(vj0[f], v[f + 1]) and np.array_equal(baj0[f], ba[f + 1])


def test_prior_offsets_scatter_and_step_match_their_numpy_forms(rng):
    W, nL = 3, 2
    p, v, R = rng.normal(0, 1, (W, 3)), rng.normal(0, 0.1, (W, 3)), _rot(rng, W)
    ba, bg = rng.normal(0, 0.05, (W, 3)), rng.normal(0, 0.005, (W, 3))
    p_bc, R_bc, R_g, td = rng.normal(0, 0.05, 3), _rot(rng, 1)[0], _rot(rng, 1, 0.02)[0], 0.003
    L = rng.normal(0, 1, (nL, 3))
    # the prior's blocks: frame at slot 2 (a 40 degree offset: the closed form), the extrinsic
    # (a small one: the series), td, the tilt, the landmark at row 1
    kind, src = np.array([0, 1, 2, 3, 4], np.int64), np.array([2, 0, 0, 0, 1], np.int64)
    sizes = np.array([15, 6, 1, 2, 3])
    start = (np.cumsum(sizes) - sizes).astype(np.int64)
    P0, R0, V0, BA0, BG0, t0 = (np.zeros((5, 3)), np.zeros((5, 3, 3)), np.zeros((5, 3)), np.zeros((5, 3)),
                                np.zeros((5, 3)), np.zeros(5))
    P0[0], R0[0], V0[0], BA0[0], BG0[0] = p[2] - 0.1, R[2] @ rotvec_to_matrix([0.0, 0.7, 0.0]), v[2] + 0.01, ba[2], bg[2] * 2
    P0[1], R0[1] = p_bc + 0.002, R_bc @ rotvec_to_matrix([1e-3, 0.0, -2e-3])
    t0[2], R0[3], P0[4] = 0.001, R_g @ rotvec_to_matrix([0.01, -0.02, 0.0]), L[1] - 0.3
    d = np.empty(sizes.sum())
    flag = window_kernels.prior_offsets(kind, src, start, p, R, v, ba, bg, p_bc, R_bc, td, R_g, L, P0, R0, V0, BA0,
                                        BG0, t0, d)
    assert not flag.any()
    lg = lambda A, B: so3_log(A.T @ B)  # noqa: E731
    ref = np.concatenate([p[2] - P0[0], lg(R0[0], R[2]), v[2] - V0[0], ba[2] - BA0[0], bg[2] - BG0[0],
                          p_bc - P0[1], lg(R0[1], R_bc), [td - t0[2]], lg(R0[3], R_g)[:2], L[1] - P0[4]])
    np.testing.assert_allclose(d, ref, rtol=1e-9, atol=1e-14)
    # the prior's quadratic into the normal equations, through a window -> local index map
    n = 40
    H, g = rng.normal(size=(n, n)), rng.normal(size=n)
    index = rng.permutation(n).astype(np.int64)
    idx = np.array([3, 7, 8, 20], np.int64)
    Hp, gp = rng.normal(size=(4, 4)), rng.normal(size=4)
    H_ref, g_ref = H.copy(), g.copy()
    H_ref[index[idx][:, None], index[idx]] += Hp
    g_ref[index[idx]] += gp
    window_kernels.scatter_prior(H, g, index, idx, Hp, gp)
    assert np.array_equal(H, H_ref) and np.array_equal(g, g_ref)
    # the window's step: frames' rows in place, the globals and landmarks returned
    dx = rng.normal(0, 0.01, 15 * W + 9 + 3 * nL)
    F, gx = dx[:15 * W].reshape(W, 15), dx[15 * W:15 * W + 9]
    want = (p + F[:, 0:3], R @ rotvec_to_matrix(F[:, 3:6]), v + F[:, 6:9], ba + F[:, 9:12], bg + F[:, 12:15])
    p_bc2, R_bc2, R_g2, L2 = window_kernels.retract(dx, 15 * W, p, R, v, ba, bg, p_bc, R_bc, R_g, L)
    for got, w in zip((p, R, v, ba, bg), want):
        np.testing.assert_allclose(got, w, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(p_bc2, p_bc + gx[:3], atol=1e-16)
    np.testing.assert_allclose(R_bc2, R_bc @ rotvec_to_matrix(gx[3:6]), atol=1e-15)
    np.testing.assert_allclose(R_g2, R_g @ rotvec_to_matrix([gx[7], gx[8], 0.0]), atol=1e-15)
    np.testing.assert_allclose(L2, L + dx[15 * W + 9:].reshape(-1, 3), atol=1e-16)


def test_pose_covariances_prediction_and_gyro_rate_match_their_numpy_forms(rng):
    m = 3
    A = rng.normal(size=(6 * m + 6, 6 * m + 10))
    Call = A @ A.T
    held = np.array([False, False, True, False, False, False])
    R, R_bc, R_bc_fej = _rot(rng, m), _rot(rng, 1)[0], _rot(rng, 1)[0]
    p_bc_fej = rng.normal(0, 0.05, 3)
    rows = np.array([4, 0, 2], np.int64)
    cov, cov_cam = np.full((5, 6, 6), np.nan), np.full((5, 6, 6), np.nan)
    window_kernels.pose_covariances(Call, held, R, R_bc, p_bc_fej, R_bc_fej, rows, cov, cov_cam)
    for a in range(m):
        sel = np.r_[6 * a:6 * a + 6, 6 * m:6 * m + 6]
        C = Call[np.ix_(sel, sel)]
        C[6 + 2, :] = 0.0
        C[:, 6 + 2] = 0.0
        M = np.zeros((6, 12))
        M[:3, :3], M[3:, 3:6] = np.eye(3), R[a]
        R_wc = R[a] @ R_bc
        R_lin = R_wc @ R_bc_fej.T
        J = np.zeros((6, 12))
        J[:3, :3], J[:3, 3:6], J[:3, 6:9] = np.eye(3), -R_lin @ skew(p_bc_fej), R_lin
        J[3:, 3:6], J[3:, 9:12] = R_lin, R_wc
        np.testing.assert_allclose(cov[rows[a]], M @ C @ M.T, rtol=1e-12, atol=1e-12 * np.abs(C).max())
        np.testing.assert_allclose(cov_cam[rows[a]], J @ C @ J.T, rtol=1e-12, atol=1e-12 * np.abs(C).max())
    assert np.isnan(cov[1]).all() and np.isnan(cov_cam[3]).all()      # rows not emitted left alone
    # the IMU prediction of a new frame, and the gyro rate between samples
    p, v, R0, dR, dv, dp = rng.normal(size=3), rng.normal(size=3), _rot(rng, 1)[0], _rot(rng, 1, 0.1)[0], \
        rng.normal(size=3), rng.normal(size=3)
    grav, dt = np.array([0.1, -0.2, -9.8]), 0.01
    pn, vn, Rn = kernels.predict_state(p, v, R0, dR, dv, dp, dt, grav)
    np.testing.assert_allclose(Rn, R0 @ dR, atol=1e-15)
    np.testing.assert_allclose(vn, v + grav * dt + R0 @ dv, atol=1e-14)
    np.testing.assert_allclose(pn, p + v * dt + 0.5 * grav * dt * dt + R0 @ dp, atol=1e-14)
    imu_t = np.arange(10) * 0.005
    gyro, bg = rng.normal(size=(10, 3)), rng.normal(0, 0.01, 3)
    for t in (0.0123, -0.001, 0.05):               # inside, before and after the samples
        w = kernels.gyro_at(t, int(np.searchsorted(imu_t, t)), imu_t, gyro, bg)
        want = np.array([np.interp(t, imu_t, gyro[:, i], left=np.nan, right=np.nan) for i in range(3)]) - bg
        if 0 <= t <= imu_t[-1]:
            np.testing.assert_allclose(w, want, atol=1e-14)
        else:                                        # extrapolated along the end samples' interval
            k = 1 if t < 0 else 9
            slope = (gyro[k] - gyro[k - 1]) / 0.005
            np.testing.assert_allclose(w, gyro[k - 1] + slope * (t - imu_t[k - 1]) - bg, atol=1e-12)
