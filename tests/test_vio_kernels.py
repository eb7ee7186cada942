"""The VIO's compiled kernels (compensation/vio/kernels.py, window_kernels.py) against the numpy formulas they
carry: the integrator's sub-steps against preintegration._gammas, the IMU residual's bias
correction against Preintegrated.corrected, the normal-equation assembly (with
factors.camera_map), the IMU factors' quadratics (their tilt column by finite
differences), the corner quadratics per frame and the staleness tests.

(The residuals' Jacobians and the preintegration are also checked against finite
differences and exact motion in test_vio.py and test_preintegration.py.)"""
from __future__ import annotations

import numpy as np
import pytest

from compensation.vio import kernels, window_kernels
from compensation.vio.factors import camera_map
from compensation.vio.imu_residual import ImuState, imu_residual, imu_sqrt_information, whitened
from compensation.vio.options import PERM
from compensation.vio.preintegration import ImuNoise, _gammas, preintegrate_intervals
from robots.transforms import matrix_to_rotvec, rotvec_to_matrix, skew, so3_log_small


@pytest.fixture
def rng():
    return np.random.default_rng(17)


def _near(rng, R, sigma):
    return R @ rotvec_to_matrix(rng.normal(0, sigma, (len(R), 3)))


def _spd(rng, m, n):
    A = rng.normal(size=(m, n + 2, n))
    return np.swapaxes(A, 1, 2) @ A


def test_integrator_steps_and_bias_correction_match_their_numpy_references(rng):
    """kernels.integrate against the scheme of preintegration._integrate's docstring written
    with the numpy Gammas; the IMU residual (compiled bias correction) against the numpy
    Preintegrated.corrected."""
    N, M = 3, 4
    h = rng.uniform(0.001, 0.006, (N, M))
    h[0, -1] = 0.0                                     # a padded (zero-length) step
    gyro, accel = rng.normal(0, 2.0, (N, M, 3)), rng.normal(0, 5.0, (N, M, 3)) + [0, 0, 9.81]
    w = rng.uniform(0.2, 0.8, (N, M, 2))
    bg, ba, q = rng.normal(0, 0.01, (N, 3)), rng.normal(0, 0.1, (N, 3)), rng.uniform(1e-6, 1e-3, 6)
    dR, dv, dp, cov, J = kernels.integrate(h, gyro, accel, w, bg, ba, q)
    for n in range(N):
        R, v, pp, P, C, Jn = np.eye(3), np.zeros(3), np.zeros(3), np.zeros((9, 9)), np.zeros((9, 6)), np.zeros((9, 6))
        for m in range(M):
            hm, a = h[n, m], accel[n, m] - ba[n]
            phi = (gyro[n, m] - bg[n]) * hm
            G1, G2, Jr, D1, D2 = _gammas(phi, a)
            A, B = np.eye(9), np.zeros((9, 6))
            A[0:3, 3:6] = hm * np.eye(3)
            A[0:3, 6:9] = -hm ** 2 * R @ skew(G2 @ a)
            A[3:6, 6:9] = -hm * R @ skew(G1 @ a)
            A[6:9, 6:9] = rotvec_to_matrix(phi).T
            B[0:3] = np.hstack([hm ** 2 * R @ G2, hm ** 3 * R @ D2])
            B[3:6] = np.hstack([hm * R @ G1, hm ** 2 * R @ D1])
            B[6:9, 3:6] = hm * Jr
            pp, v, R = pp + hm * v + hm ** 2 * R @ G2 @ a, v + hm * R @ G1 @ a, R @ rotvec_to_matrix(phi)
            Jn = A @ Jn - B
            w0, w1 = w[n, m]
            ACB = A @ C @ B.T
            P = A @ P @ A.T + w0 * (ACB + ACB.T) + (w0 ** 2 + w1 ** 2) * (B * q) @ B.T
            C = w1 * (B * q)
        for got, want in ((dR[n], R), (dv[n], v), (dp[n], pp), (J[n], Jn), (cov[n], 0.5 * (P + P.T))):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14 * max(1.0, np.abs(want).max()))
    # the residual's bias-corrected deltas: r_p, r_v, r_theta at biases away from the linearisation
    t = np.arange(0.0, 0.1001, 0.005)
    sig = np.column_stack([np.sin(7 * t), np.cos(5 * t), 0.3 + 0 * t])
    pre = preintegrate_intervals(t, 0.4 * sig, 2.0 * sig + [0, 0, 9.81], np.array([0.011, 0.043, 0.092]),
                                 np.zeros(3), np.zeros(3), ImuNoise(1.7e-4, 2e-3, 2e-5, 3e-3, sample_period=0.005))
    m = len(pre)
    xi = ImuState(rng.normal(0, 1, (m, 3)), rng.normal(0, 0.1, (m, 3)), rotvec_to_matrix(rng.normal(0, 1, (m, 3))),
                  rng.normal(0, 0.2, (m, 3)), rng.normal(0, 0.02, (m, 3)))
    xj = ImuState(xi.p + 0.01, xi.v + 0.02, _near(rng, xi.R, 0.01), xi.ba + 1e-3, xi.bg + 1e-4)
    g = np.array([0.0, 0.0, -9.81])
    r = imu_residual(pre, xi, xj, g)
    dRc, dvc, dpc = pre.corrected(xi.bg, xi.ba)
    dt = pre.dt[:, None]
    Rit = np.swapaxes(xi.R, 1, 2)
    np.testing.assert_allclose(r[:, 0:3], np.einsum("nij,nj->ni", Rit, xj.p - xi.p - xi.v * dt - 0.5 * g * dt ** 2)
                               - dpc, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(r[:, 3:6], np.einsum("nij,nj->ni", Rit, xj.v - xi.v - g * dt) - dvc, rtol=1e-10,
                               atol=1e-13)
    np.testing.assert_allclose(r[:, 6:9], matrix_to_rotvec(np.swapaxes(dRc, 1, 2) @ Rit @ xj.R), rtol=1e-10,
                               atol=1e-13)


def test_window_normal_equations_match_the_numpy_assembly(rng):
    W = 5
    g0 = 15 * W
    N = g0 + 9
    R = rotvec_to_matrix(rng.normal(0, 1, (W, 3)))
    p, v, ba, bg = (rng.normal(0, s, (W, 3)) for s in (1.0, 0.1, 0.05, 0.005))
    R_bc, p_bc = rotvec_to_matrix(rng.normal(0, 1, 3)), rng.normal(0, 0.05, 3)
    R_fej, p_fej = _near(rng, R_bc[None], 0.01)[0], p_bc + rng.normal(0, 1e-3, 3)
    R_g, td = rotvec_to_matrix([0.01, -0.02, 0.0]), 0.003
    # cached visual quadratics at camera poses near the current ones
    R_wc, p_wc = R @ R_bc, p + R @ p_bc
    Rc0, pc0, td0 = _near(rng, R_wc, 1e-3), p_wc + rng.normal(0, 1e-3, (W, 3)), td + rng.normal(0, 1e-4, W)
    Hc, gc, cc = _spd(rng, W, 7), rng.normal(size=(W, 7)), rng.uniform(1, 2, W)
    # cached IMU quadratics of the factors (k, k + 1) at states near the current ones
    fi = np.arange(W - 1)
    i, j = fi, fi + 1
    lin = dict(pi0=p[i] + 1e-4, Ri0=_near(rng, R[i], 1e-3), vi0=v[i] - 1e-4, bai0=ba[i] * 0.9, bgi0=bg[i] * 1.1,
               pj0=p[j] - 1e-4, Rj0=_near(rng, R[j], 1e-3), vj0=v[j] + 2e-4, baj0=ba[j] * 1.1, bgj0=bg[j] * 0.9,
               Rg0=_near(rng, np.broadcast_to(R_g, (W - 1, 3, 3)), 1e-3))
    Hq, gq, cq = _spd(rng, W - 1, 32), rng.normal(size=(W - 1, 32)), rng.uniform(1, 2, W - 1)
    sv = np.array([0, 2, 3, 4])
    H, g = np.zeros((N, N)), np.zeros(N)
    index = np.arange(N)
    cost_v, cost_q = window_kernels.normal_equations(
        H, g, index, g0, sv, p, R, v, ba, bg, p_bc, R_bc, td, R_g, pc0, Rc0, td0, Hc, gc, cc, R_fej, p_fej, fi,
        *(lin[k] for k in ("pi0", "Ri0", "vi0", "bai0", "bgi0", "pj0", "Rj0", "vj0", "baj0", "bgj0", "Rg0")),
        Hq, gq, cq)
    # the same in numpy (the formulas of factors.WindowFactors before they were compiled)
    He, ge = np.zeros((N, N)), np.zeros(N)
    d = np.concatenate([p_wc[sv] - pc0[sv], so3_log_small(np.swapaxes(Rc0[sv], 1, 2) @ R_wc[sv]),
                        (td - td0[sv])[:, None]], axis=1)
    Hd = np.einsum("nij,nj->ni", Hc[sv], d)
    M = camera_map(R_wc[sv], R_fej, p_fej)
    MT = np.swapaxes(M, 1, 2)
    Hv, gv = MT @ Hc[sv] @ M, np.einsum("nij,nj->ni", MT, gc[sv] + Hd)
    for k, s in enumerate(sv):
        idx = np.concatenate([15 * s + np.arange(6), g0 + np.arange(7)])
        He[np.ix_(idx, idx)] += Hv[k]
        ge[idx] += gv[k]
    th = [so3_log_small(np.swapaxes(lin[a], 1, 2) @ b) for a, b in (("Ri0", R[i]), ("Rj0", R[j]),
                                                                     ("Rg0", np.broadcast_to(R_g, (W - 1, 3, 3))))]
    dq = np.concatenate([p[i] - lin["pi0"], th[0], v[i] - lin["vi0"], ba[i] - lin["bai0"], bg[i] - lin["bgi0"],
                         p[j] - lin["pj0"], th[1], v[j] - lin["vj0"], ba[j] - lin["baj0"], bg[j] - lin["bgj0"],
                         th[2][:, :2]], axis=1)
    Hdq = np.einsum("nij,nj->ni", Hq, dq)
    for k, f in enumerate(fi):
        idx = np.concatenate([15 * f + np.arange(30), g0 + np.array([7, 8])])
        He[np.ix_(idx, idx)] += Hq[k]
        ge[idx] += gq[k] + Hdq[k]
    np.testing.assert_allclose(H, He, rtol=1e-12, atol=1e-12 * np.abs(He).max())
    np.testing.assert_allclose(g, ge, rtol=1e-12, atol=1e-12 * np.abs(ge).max())
    assert cost_v == pytest.approx(cc[sv].sum() + np.sum(d * (2 * gc[sv] + Hd)), rel=1e-12)
    assert cost_q == pytest.approx(cq.sum() + np.sum(dq * (2 * gq + Hdq)), rel=1e-12)
    # a map to local indices (marginalisation) moves the same numbers
    perm = rng.permutation(N)
    Hp, gp = np.zeros((N, N)), np.zeros(N)
    window_kernels.normal_equations(
        Hp, gp, perm, g0, sv, p, R, v, ba, bg, p_bc, R_bc, td, R_g, pc0, Rc0, td0, Hc, gc, cc, R_fej, p_fej, fi,
        *(lin[k] for k in ("pi0", "Ri0", "vi0", "bai0", "bgi0", "pj0", "Rj0", "vj0", "baj0", "bgj0", "Rg0")),
        Hq, gq, cq)
    np.testing.assert_array_equal(Hp[np.ix_(perm, perm)], H)
    np.testing.assert_array_equal(gp[perm], g)


def test_imu_normal_equations_carry_the_tilt_column_of_the_whitened_residual(rng):
    t = np.arange(0.0, 0.1001, 0.005)
    gyro = np.column_stack([0.3 * np.sin(5 * t), 0.2 + 0 * t, 0.1 * np.cos(3 * t)])
    accel = np.column_stack([0.5 * np.cos(4 * t), 0.2 + 0 * t, 9.81 + 0.3 * np.sin(2 * t)])
    noise = ImuNoise(1.7e-4, 2e-3, 2e-5, 3e-3, sample_period=0.005)
    pre = preintegrate_intervals(t, gyro, accel, np.array([0.012, 0.031, 0.052, 0.083]), np.zeros(3), np.zeros(3),
                                 noise)
    m = len(pre)
    xi = ImuState(rng.normal(0, 1, (m, 3)), rng.normal(0, 0.1, (m, 3)), rotvec_to_matrix(rng.normal(0, 1, (m, 3))),
                  rng.normal(0, 0.05, (m, 3)), rng.normal(0, 0.005, (m, 3)))
    xj = ImuState(xi.p + 0.01, xi.v + 0.02, _near(rng, xi.R, 0.01), xi.ba + 1e-3, xi.bg + 1e-4)
    R_g0, g_level = rotvec_to_matrix([0.02, -0.01, 0.0]), np.array([0.0, 0.0, -9.81])
    G = np.ascontiguousarray(-(R_g0 @ skew(g_level))[:, :2])       # Window.gravity_jacobian
    Lt = imu_sqrt_information(pre)
    r, Ji, Jj = whitened(pre, xi, xj, R_g0 @ g_level, Lt)
    H, gv, c = window_kernels.imu_normal_equations(r, Ji, Jj, Lt, pre.dt, xi.R, G, PERM)
    h = 1e-6
    Jg = np.stack([(whitened(pre, xi, xj, R_g0 @ rotvec_to_matrix([e[0], e[1], 0.0]) @ g_level, Lt)[0]
                    - whitened(pre, xi, xj, R_g0 @ rotvec_to_matrix([-e[0], -e[1], 0.0]) @ g_level, Lt)[0]) / (2 * h)
                   for e in h * np.eye(2)], axis=-1)
    J = np.concatenate([Ji[..., PERM], Jj[..., PERM], Jg], axis=2)
    JT = np.swapaxes(J, 1, 2)
    np.testing.assert_allclose(H, JT @ J, rtol=1e-6, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(gv, np.einsum("nij,nj->ni", JT, r), rtol=1e-6, atol=1e-6 * np.abs(gv).max())
    np.testing.assert_allclose(c, np.sum(r * r, axis=1), rtol=1e-14)
    # the frame blocks exactly (no finite differences there)
    np.testing.assert_allclose(H[:, :30, :30], (JT @ J)[:, :30, :30], rtol=1e-12, atol=1e-12 * np.abs(H).max())


def test_frame_normal_equations_and_staleness_tests(rng):
    n, counts = 23, np.array([5, 0, 11, 7])
    starts = np.concatenate([[0], np.cumsum(counts)])
    pose, Jtd, r, w = rng.normal(size=(n, 2, 6)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.uniform(0.2, 1, n)
    H, g = window_kernels.frame_normal_equations(pose, Jtd, r, w, starts)
    A = np.concatenate([pose, Jtd[:, :, None]], axis=2) * w[:, None, None]
    for s, (a, b) in enumerate(zip(starts[:-1], starts[1:])):
        Af = A[a:b].reshape(-1, 7)
        np.testing.assert_allclose(H[s], Af.T @ Af, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(g[s], Af.T @ (r[a:b] * w[a:b, None]).ravel(), rtol=1e-13, atol=1e-13)
    # staleness: each threshold on its own, just below and just above it
    W, lim_m, lim_r = 3, 1e-4, 2e-4
    R, p = rotvec_to_matrix(rng.normal(0, 1, (W, 3))), rng.normal(0, 1, (W, 3))
    R_bc, p_bc = rotvec_to_matrix(rng.normal(0, 1, 3)), rng.normal(0, 0.05, 3)
    slots = np.arange(W)
    pc0, Rc0 = p + R @ p_bc, R @ R_bc
    pc0[1] += [0.99 * lim_m, 0, 0]
    pc0[2] += [0, 1.01 * lim_m, 0]
    assert window_kernels.moved_cameras(p, R, p_bc, R_bc, slots, pc0, Rc0, lim_m, lim_r).tolist() == [False, False, True]
    Rc0 = Rc0 @ rotvec_to_matrix(np.array([[0, 0, 0], [0, 0, 0.99], [1.01, 0, 0]]) * lim_r)
    pc0 = p + R @ p_bc
    assert window_kernels.moved_cameras(p, R, p_bc, R_bc, slots, pc0, Rc0, lim_m, lim_r).tolist() == [False, False, True]
    v, bg, R_g = rng.normal(0, 0.1, (W, 3)), rng.normal(0, 0.01, (W, 3)), np.eye(3)
    fi = np.arange(W - 1)
    args = dict(pi0=p[:-1].copy(), Ri0=R[:-1].copy(), vi0=v[:-1].copy(), bgi0=bg[:-1].copy(), pj0=p[1:].copy(),
                Rj0=R[1:].copy(), Rg0=np.tile(R_g, (W - 1, 1, 1)))
    order = ("pi0", "Ri0", "vi0", "bgi0", "pj0", "Rj0", "Rg0")

    def moved(**change):
        a = {k: x.copy() for k, x in args.items()}
        for k, (row, value) in change.items():
            a[k][row] = value
        return window_kernels.moved_intervals(p, R, v, bg, R_g, fi, *(a[k] for k in order), lim_m, lim_r).tolist()
    assert moved() == [False, False]
    assert moved(pj0=(1, p[2] + [0, 0, 1.01 * lim_m])) == [False, True]
    assert moved(vi0=(0, v[0] + [0, 99 * lim_m, 0])) == [False, False]
    assert moved(vi0=(0, v[0] + [0, 101 * lim_m, 0])) == [True, False]
    assert moved(Rj0=(0, R[1] @ rotvec_to_matrix([0, 1.01 * lim_r, 0]))) == [True, False]
    assert moved(Ri0=(1, rotvec_to_matrix([0, 0, 4.9 * lim_r]) @ R[1]), Rj0=(1, rotvec_to_matrix(
        [0, 0, 4.9 * lim_r]) @ R[2])) == [False, False]     # a common turn: the loose threshold
    assert moved(bgi0=(1, bg[1] + [5.1 * lim_r, 0, 0])) == [False, True]
    assert moved(Rg0=(0, rotvec_to_matrix([5.1 * lim_r, 0, 0]))) == [True, False]
