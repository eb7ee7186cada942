"""IMU preintegration (compensation.vio.preintegration) and the equation-3 residual.

Truths come from analytic trajectories, never from the integrator under test:
- constant body rate w and constant body-frame specific force f: R(t) = R0 Exp(w t) and
  v, p in elementary sin/cos (in a basis whose z axis is w). The scheme (midpoint values
  integrated exactly over each sub-step) reproduces such motion exactly, so the 1e-9
  claim is a rounding claim, checked with irregular sample times, frame times between
  samples, steps of 0.005 to 1.5 rad and intervals of 0.01 to 0.5 s.
- a general smooth motion (sinusoidal position, Z-Y-X Euler angles with the textbook
  Euler-rate formula for the body rate): the scheme is second order, so the error is
  checked to fall 4x per halving of the sample period, below a tolerance C h^2.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from compensation.vio.imu_residual import (GRAVITY, ImuState, imu_covariance,
                                           imu_information, imu_residual,
                                           imu_residual_jacobians, imu_sqrt_information,
                                           whitened)
from compensation.vio.preintegration import ImuNoise, Preintegrated, _gammas, preintegrate_intervals
from robots.transforms import (matrix_to_rotvec, rot_x, rot_y, rot_z, rotation_error, rotvec_to_matrix,
                               so3_left_jacobian, so3_right_jacobian, so3_right_jacobian_inv)

EUROC = ImuNoise(gyroscope_noise_density=1.6968e-4, accelerometer_noise_density=2.0e-3,
                 gyroscope_random_walk=1.9393e-5, accelerometer_random_walk=3.0e-3)
G = GRAVITY


# ---------------------------------------------------------------------------------------
# Analytic trajectories
# ---------------------------------------------------------------------------------------

class ConstantRate:
    """Constant body rate w (rad/s) and constant body specific force f (m/s^2)."""

    def __init__(self, R0, p0, v0, w, f):
        self.R0, self.p0, self.v0 = R0, np.asarray(p0, float), np.asarray(v0, float)
        self.w, self.f = np.asarray(w, float), np.asarray(f, float)
        self.rate = np.linalg.norm(self.w)
        n = self.w / self.rate
        # an orthonormal basis Q with Q e_z = n (Gram-Schmidt, no rotation helpers)
        x = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
        x = x - n * (n @ x)
        x /= np.linalg.norm(x)
        self.Q = np.column_stack([x, np.cross(n, x), n])

    def state(self, t):
        w, (fx, fy, fz) = self.rate, self.Q.T @ self.f
        c, s = np.cos(w * t), np.sin(w * t)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        S1, C1 = s / w, (1 - c) / w
        C2, S2 = (1 - c) / w**2, (t - s / w) / w
        I1 = self.Q @ np.array([fx * S1 - fy * C1, fx * C1 + fy * S1, fz * t])
        I2 = self.Q @ np.array([fx * C2 - fy * S2, fx * S2 + fy * C2, fz * t**2 / 2])
        R = self.R0 @ self.Q @ Rz @ self.Q.T
        v = self.v0 + G * t + self.R0 @ I1
        p = self.p0 + self.v0 * t + 0.5 * G * t**2 + self.R0 @ I2
        return R, v, p

    def imu(self, t):
        t = np.asarray(t, float)
        return np.tile(self.w, (t.size, 1)), np.tile(self.f, (t.size, 1))


class Smooth:
    """p(t) sinusoids; R(t) = Rz(yaw) Ry(pitch) Rx(roll), each angle a sinusoid."""

    amp = np.array([0.30, 0.20, 0.15]); freq = np.array([0.9, 1.3, 0.7]); ph = np.array([0.1, 0.5, 1.0])
    eamp = np.array([0.8, 0.4, 0.6]); efreq = np.array([0.6, 1.1, 0.8]); eph = np.array([0.3, 0.0, 0.7])

    def _sin(self, a, f, ph, t, k):
        t = np.asarray(t, float)[..., None]
        wt = 2 * np.pi * f
        return a * wt**k * np.sin(wt * t + ph + k * np.pi / 2)   # k-th derivative

    def state(self, t):
        p = self._sin(self.amp, self.freq, self.ph, t, 0)
        v = self._sin(self.amp, self.freq, self.ph, t, 1)
        return self.rotation(t), v, p

    def rotation(self, t):
        y, pch, r = self._sin(self.eamp, self.efreq, self.eph, t, 0).T
        return rot_z(y)[..., :3, :3] @ rot_y(pch)[..., :3, :3] @ rot_x(r)[..., :3, :3]

    def imu(self, t):
        y, pch, r = self._sin(self.eamp, self.efreq, self.eph, t, 0).T
        yd, pd, rd = self._sin(self.eamp, self.efreq, self.eph, t, 1).T
        Rx, Ry = rot_x(r)[..., :3, :3], rot_y(pch)[..., :3, :3]
        ez = np.broadcast_to([0.0, 0, 1], Rx.shape[:-1])
        ey = np.broadcast_to([0.0, 1, 0], Rx.shape[:-1])
        ex = np.broadcast_to([1.0, 0, 0], Rx.shape[:-1])
        mv = lambda M, x: np.einsum("...ji,...j->...i", M, x)  # M^T x  # noqa: E731
        w = mv(Rx, mv(Ry, ez * yd[..., None])) + mv(Rx, ey * pd[..., None]) + ex * rd[..., None]
        acc = self._sin(self.amp, self.freq, self.ph, t, 2)
        f = np.einsum("...ji,...j->...i", self.rotation(t), acc - G)
        return w, f


def relative_truth(traj, ti, tj):
    Ri, vi, pi = traj.state(ti)
    Rj, vj, pj = traj.state(tj)
    dt = tj - ti
    return Ri.T @ Rj, Ri.T @ (vj - vi - G * dt), Ri.T @ (pj - pi - vi * dt - 0.5 * G * dt**2)


def true_states(traj, times, ba, bg):
    R, v, p = zip(*(traj.state(t) for t in times))
    n = len(times)
    return ImuState(np.array(p), np.array(v), np.array(R), np.tile(ba, (n, 1)), np.tile(bg, (n, 1)))


def errors(pre, truth):
    dR, dv, dp = truth
    return (np.linalg.norm(rotation_error(pre.dR, dR)), np.linalg.norm(pre.dv - dv),
            np.linalg.norm(pre.dp - dp))


def random_rotation(rng):
    return rotvec_to_matrix(rng.normal(size=3))


# ---------------------------------------------------------------------------------------
# SO(3) helpers
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 1e-5, 0.05, 0.3, 0.999, 1.001, 2.5])
def test_so3_jacobians_and_gamma_derivatives_match_finite_differences(angle, rng):
    axis = rng.normal(size=3)
    phi = angle * axis / np.linalg.norm(axis)
    a = rng.normal(size=3)
    eps = 1e-6
    Jr, Jri, Jl = so3_right_jacobian(phi), so3_right_jacobian_inv(phi), so3_left_jacobian(phi)
    G1, G2, Jr2, D1, D2 = _gammas(phi, a)
    fd_r = np.zeros((3, 3)); fd_l = np.zeros((3, 3)); fd_d1 = np.zeros((3, 3)); fd_d2 = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3); d[k] = eps
        fd_r[:, k] = (matrix_to_rotvec(rotvec_to_matrix(phi).T @ rotvec_to_matrix(phi + d))
                      - matrix_to_rotvec(rotvec_to_matrix(phi).T @ rotvec_to_matrix(phi - d))) / (2 * eps)
        fd_l[:, k] = (matrix_to_rotvec(rotvec_to_matrix(phi + d) @ rotvec_to_matrix(phi).T)
                      - matrix_to_rotvec(rotvec_to_matrix(phi - d) @ rotvec_to_matrix(phi).T)) / (2 * eps)
        fd_d1[:, k] = (_gammas(phi + d, a)[0] @ a - _gammas(phi - d, a)[0] @ a) / (2 * eps)
        fd_d2[:, k] = (_gammas(phi + d, a)[1] @ a - _gammas(phi - d, a)[1] @ a) / (2 * eps)
    np.testing.assert_allclose(Jr, fd_r, atol=1e-8)
    np.testing.assert_allclose(Jr2, Jr, atol=1e-15)
    np.testing.assert_allclose(Jl, fd_l, atol=1e-8)
    np.testing.assert_allclose(Jri @ Jr, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(D1, fd_d1, atol=1e-8)
    np.testing.assert_allclose(D2, fd_d2, atol=1e-8)
    # Gamma1, Gamma2 against their defining integrals (Gauss-Legendre, 30 nodes)
    s, wq = np.polynomial.legendre.leggauss(30)
    s, wq = 0.5 * (s + 1), 0.5 * wq
    E = rotvec_to_matrix(s[:, None] * phi)
    np.testing.assert_allclose(G1, np.einsum("k,kij->ij", wq, E), atol=1e-14)
    np.testing.assert_allclose(G2, np.einsum("k,kij->ij", wq * (1 - s), E), atol=1e-14)


# ---------------------------------------------------------------------------------------
# Noise-free accuracy
# ---------------------------------------------------------------------------------------

CONSTANT_CASES = [
    # rate (rad/s), imu Hz, t_i, t_j, jitter: steps of 0.005 .. 1.5 rad
    (1.0, 200.0, 0.0, 0.01, 0.0),
    (2.0, 200.0, 0.0123, 0.0731, 0.3),
    (1.5, 200.0, 0.0017, 0.5013, 0.3),
    (3.0, 400.0, 0.1, 0.6, 0.0),
    (30.0, 20.0, 0.011, 0.49, 0.2),
]


@pytest.mark.parametrize("rate, hz, ti, tj, jitter", CONSTANT_CASES)
def test_constant_rate_motion_is_reproduced_to_1e9(rate, hz, ti, tj, jitter, rng):
    axis = rng.normal(size=3)
    w = rate * axis / np.linalg.norm(axis)
    f = np.array([0.7, -1.2, 9.6])
    traj = ConstantRate(random_rotation(rng), [0.4, -0.2, 1.1], [0.3, 0.1, -0.2], w, f)
    h = 1 / hz
    t = np.arange(-2, int((tj + 0.1) * hz) + 2) * h
    t = t + jitter * h * rng.uniform(-0.5, 0.5, t.size) * (np.arange(t.size) % 3 != 0)
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.1, -0.08])
    gyro, accel = traj.imu(t)
    pre = Preintegrated.from_samples(t, gyro + bg, accel + ba, ti, tj, bg, ba, EUROC)
    e_R, e_v, e_p = errors(pre, relative_truth(traj, ti, tj))
    assert pre.dt == pytest.approx(tj - ti, abs=1e-15)
    assert e_R < 1e-9 and e_v < 1e-9 and e_p < 1e-9, (e_R, e_v, e_p)


def _second_order_bounds(traj, ti, tj):
    """Leading-order error bounds / h^2 of the scheme over [ti, tj] for a smooth motion.

    The held value of a sub-step is the mean of its end values: a trapezoid-type rule,
    whose global error on an integral of g over T is at most T h^2 max|g''| / 12. For the
    rotation, g is the body rate w, plus the Magnus commutator w x w' the piecewise-
    constant rate misses (also h^3/12 per step); for the velocity, g = R f, plus the
    rotation error acting on the specific force (|f| T e_R); the position integrates the
    velocity error once more (T e_v). The derivatives are taken by finite differences of
    the analytic trajectory on a 0.1 ms grid.
    """
    T = tj - ti
    tt = np.linspace(ti, tj, 5001)
    d = tt[1] - tt[0]
    w, f = traj.imu(tt)
    g = np.einsum("nij,nj->ni", traj.rotation(tt), f)
    second = lambda x: np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=1).max() / d**2  # noqa: E731
    w_dot = (w[2:] - w[:-2]) / (2 * d)
    commutator = np.linalg.norm(np.cross(w[1:-1], w_dot), axis=1).max()
    b_R = T / 12 * (second(w) + commutator)
    b_v = T / 12 * second(g) + np.linalg.norm(f, axis=1).max() * T * b_R
    return b_R, b_v, T * b_v


def test_smooth_motion_converges_at_second_order():
    """Error of dR, dv, dp over 0.5 s of a brisk motion (up to 3 rad/s, 2 m/s^2 besides
    gravity) against the analytic truth, sampled at 100 .. 1600 Hz: below the leading-order
    bound C h^2 of ``_second_order_bounds`` at every rate, and falling 4x per halving of h.
    (At 200 Hz: about 1.7e-4 rad, 1.2e-3 m/s, 2.7e-4 m; at 1600 Hz 64x less.)"""
    traj = Smooth()
    ti, tj = 0.2037, 0.7037
    truth = relative_truth(traj, ti, tj)
    bounds = np.array(_second_order_bounds(traj, ti, tj))
    errs = []
    for hz in (100, 200, 400, 800, 1600):
        h = 1 / hz
        t = np.arange(int(1.0 * hz) + 1) * h
        gyro, accel = traj.imu(t)
        pre = Preintegrated.from_samples(t, gyro, accel, ti, tj, np.zeros(3), np.zeros(3), EUROC)
        errs.append(errors(pre, truth))
        assert np.all(np.array(errs[-1]) < bounds * h**2), (hz, errs[-1], bounds * h**2)
    errs = np.array(errs)
    order = np.log2(errs[:-1] / errs[1:])          # per halving of h, each of R, v, p
    assert np.all((order > 1.9) & (order < 2.1)), order


def test_batched_intervals_match_single_ones_and_compose(rng):
    traj = Smooth()
    t = np.arange(0, 1.2, 1 / 200)
    gyro, accel = traj.imu(t)
    gyro = gyro + rng.normal(0, 1e-3, gyro.shape)
    frames = np.arange(0.02, 1.0, 0.01) + 0.0013                    # between the samples
    bg, ba = np.array([1e-3, 2e-3, -1e-3]), np.array([0.02, -0.01, 0.03])
    batch = preintegrate_intervals(t, gyro, accel, frames, bg, ba, EUROC)
    assert len(batch) == frames.size - 1
    for k in (0, 7, len(batch) - 1):
        one = Preintegrated.from_samples(t, gyro, accel, frames[k], frames[k + 1], bg, ba, EUROC)
        for name in ("dR", "dv", "dp", "dt", "cov", "bias_jacobian"):
            np.testing.assert_allclose(getattr(batch[k], name), getattr(one, name), rtol=1e-12, atol=1e-18)
    # frames on sample times: two intervals compose into the one spanning both
    f3 = t[[10, 13, 19]]
    a, b = preintegrate_intervals(t, gyro, accel, f3, bg, ba, EUROC)
    ab = Preintegrated.from_samples(t, gyro, accel, f3[0], f3[2], bg, ba, EUROC)
    np.testing.assert_allclose(a.dR @ b.dR, ab.dR, atol=1e-14)
    np.testing.assert_allclose(a.dv + a.dR @ b.dv, ab.dv, atol=1e-14)
    np.testing.assert_allclose(a.dp + a.dv * b.dt + a.dR @ b.dp, ab.dp, atol=1e-14)


def test_bad_input_is_refused():
    t = np.arange(10) * 0.005
    g = np.zeros((10, 3))
    with pytest.raises(ValueError, match="cover"):
        Preintegrated.from_samples(t, g, g, 0.01, 0.06, np.zeros(3), np.zeros(3), EUROC)
    with pytest.raises(ValueError, match="increasing"):
        preintegrate_intervals(t[::-1], g, g, [0.01, 0.02], np.zeros(3), np.zeros(3), EUROC)
    with pytest.raises(ValueError, match="increasing"):
        preintegrate_intervals(t, g, g, [0.02, 0.01], np.zeros(3), np.zeros(3), EUROC)


# ---------------------------------------------------------------------------------------
# Bias correction
# ---------------------------------------------------------------------------------------

def test_bias_correction_is_first_order_with_quadratic_error(rng):
    traj = Smooth()
    t = np.arange(0, 1.0, 1 / 200)
    gyro, accel = traj.imu(t)
    bg0, ba0 = np.array([0.01, -0.005, 0.02]), np.array([0.1, -0.05, 0.08])
    pre = Preintegrated.from_samples(t, gyro, accel, 0.1013, 0.6013, bg0, ba0, EUROC)
    direction = rng.normal(size=6)
    scale = np.array([0.3] * 3 + [0.05] * 3)              # m/s^2, rad/s
    residuals = []
    for eps in (1e-1, 1e-2, 1e-3):
        d = eps * scale * direction
        bg, ba = bg0 + d[3:], ba0 + d[:3]
        dR, dv, dp = pre.corrected(bg, ba)
        exact = pre.reintegrate(bg, ba)
        residuals.append(np.linalg.norm(exact.error(dR, dv, dp)))
    residuals = np.array(residuals)
    ratio = residuals[:-1] / residuals[1:]
    assert np.all((ratio > 80) & (ratio < 120)), (residuals, ratio)
    assert residuals[-1] < 1e-8
    # the Jacobian itself against central differences of the re-integration
    fd = np.zeros((9, 6))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6); d[k] = h
        plus = pre.reintegrate(bg0 + d[3:], ba0 + d[:3])
        minus = pre.reintegrate(bg0 - d[3:], ba0 - d[:3])
        fd[:, k] = (pre.error(plus.dR, plus.dv, plus.dp) - pre.error(minus.dR, minus.dv, minus.dp)) / (2 * h)
    np.testing.assert_allclose(pre.bias_jacobian, fd, atol=1e-8)
    assert np.all(pre.bias_jacobian[6:, 0:3] == 0)                        # dR does not see b_a


# ---------------------------------------------------------------------------------------
# Covariance consistency (Monte Carlo)
# ---------------------------------------------------------------------------------------

def test_covariance_is_consistent_nees_chi_square():
    """500 seeded runs of white sample noise (variance density^2 / period) on a rotating,
    accelerating motion, frame times between samples (interpolated ends). The error of
    (p, v, theta) against the noise-free preintegration of the same samples, normalised by
    the predicted covariance, averages to 9 within the two-sided 99% chi-square interval
    for 500 x 9 degrees of freedom."""
    rng = np.random.default_rng(20240905)
    noise = ImuNoise(EUROC.gyroscope_noise_density * 5, EUROC.accelerometer_noise_density * 5,
                     EUROC.gyroscope_random_walk, EUROC.accelerometer_random_walk)
    traj = Smooth()
    hz = 200.0
    t = np.arange(0, 0.5, 1 / hz)
    gyro, accel = traj.imu(t)
    ti, tj = 0.0523, 0.3571
    bg, ba = np.zeros(3), np.zeros(3)
    clean = Preintegrated.from_samples(t, gyro, accel, ti, tj, bg, ba, noise)
    sg = noise.gyroscope_noise_density * np.sqrt(hz)
    sa = noise.accelerometer_noise_density * np.sqrt(hz)
    runs = 500
    nees = np.empty(runs)
    block_nees = np.empty((runs, 3))                       # p, v, theta on their own
    for k in range(runs):
        noisy = Preintegrated.from_samples(t, gyro + rng.normal(0, sg, gyro.shape),
                                           accel + rng.normal(0, sa, accel.shape), ti, tj, bg, ba, noise)
        e = noisy.error(clean.dR, clean.dv, clean.dp)
        nees[k] = e @ np.linalg.solve(noisy.cov, e)
        for b in range(3):
            eb, cb = e[3 * b:3 * b + 3], noisy.cov[3 * b:3 * b + 3, 3 * b:3 * b + 3]
            block_nees[k, b] = eb @ np.linalg.solve(cb, eb)
    lo, hi = chi2.ppf([0.005, 0.995], 9 * runs) / runs
    print(f"NEES mean {nees.mean():.3f}, 99% interval [{lo:.3f}, {hi:.3f}]; "
          f"blocks p, v, theta {np.round(block_nees.mean(axis=0), 3)}")
    assert lo < nees.mean() < hi
    lo3, hi3 = chi2.ppf([0.005, 0.995], 3 * runs) / runs
    assert np.all((lo3 < block_nees.mean(axis=0)) & (block_nees.mean(axis=0) < hi3)), (lo3, hi3)


# ---------------------------------------------------------------------------------------
# The equation-3 residual
# ---------------------------------------------------------------------------------------

def _interval_setup(rng, n_frames=6):
    axis = rng.normal(size=3)
    traj = ConstantRate(random_rotation(rng), [0.4, -0.2, 1.1], [0.3, 0.1, -0.2],
                        1.3 * axis / np.linalg.norm(axis), [0.7, -1.2, 9.6])
    t = np.arange(-5, 200) * 0.005
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.1, -0.08])
    gyro, accel = traj.imu(t)
    frames = 0.0131 + 0.1 * np.arange(n_frames)
    return traj, t, gyro + bg, accel + ba, frames, bg, ba


def test_residual_is_zero_for_true_states(rng):
    traj, t, gyro, accel, frames, bg, ba = _interval_setup(rng)
    pre = preintegrate_intervals(t, gyro, accel, frames, bg, ba, EUROC)
    x = true_states(traj, frames, ba, bg)
    xi = ImuState(x.p[:-1], x.v[:-1], x.R[:-1], x.ba[:-1], x.bg[:-1])
    xj = ImuState(x.p[1:], x.v[1:], x.R[1:], x.ba[1:], x.bg[1:])
    r = imu_residual(pre, xi, xj)
    assert r.shape == (len(pre), 15)
    assert np.abs(r).max() < 1e-9
    # linearised at other biases, the first-order correction leaves a second-order residual
    pre_off = preintegrate_intervals(t, gyro, accel, frames, bg + 1e-3, ba - 1e-2, EUROC)
    assert np.abs(imu_residual(pre_off, xi, xj)).max() < 1e-6


def _perturbed_pair(rng, traj, frames, ba, bg):
    x = true_states(traj, frames[:2], ba, bg)
    pert = lambda k: np.concatenate([rng.normal(0, 0.05, 6), rng.normal(0, 0.1, 3),  # noqa: E731
                                     rng.normal(0, 0.05, 3), rng.normal(0, 0.02, 3)])
    xi = ImuState(x.p[0], x.v[0], x.R[0], x.ba[0], x.bg[0]).retract(pert(0))
    xj = ImuState(x.p[1], x.v[1], x.R[1], x.ba[1], x.bg[1]).retract(pert(1))
    return xi, xj


def test_residual_jacobians_match_manifold_finite_differences(rng):
    traj, t, gyro, accel, frames, bg, ba = _interval_setup(rng)
    pre = Preintegrated.from_samples(t, gyro, accel, frames[0], frames[1], bg, ba, EUROC)
    for _ in range(3):
        xi, xj = _perturbed_pair(rng, traj, frames, ba, bg)
        r, Ji, Jj = imu_residual_jacobians(pre, xi, xj)
        np.testing.assert_allclose(r, imu_residual(pre, xi, xj), atol=0)
        eps = 1e-6
        for x, J, which in ((xi, Ji, "i"), (xj, Jj, "j")):
            fd = np.zeros((15, 15))
            for k in range(15):
                d = np.zeros(15); d[k] = eps
                args_p = (x.retract(d), xj) if which == "i" else (xi, x.retract(d))
                args_m = (x.retract(-d), xj) if which == "i" else (xi, x.retract(-d))
                fd[:, k] = (imu_residual(pre, *args_p) - imu_residual(pre, *args_m)) / (2 * eps)
            np.testing.assert_allclose(J, fd, atol=1e-7, err_msg=f"J_{which}")


def test_batched_residual_jacobians_and_whitening(rng):
    traj, t, gyro, accel, frames, bg, ba = _interval_setup(rng, n_frames=4)
    pre = preintegrate_intervals(t, gyro, accel, frames, bg, ba, EUROC)
    pairs = [_perturbed_pair(rng, traj, frames[k:k + 2], ba, bg) for k in range(len(pre))]
    stack = lambda xs: ImuState(*(np.array([getattr(x, f) for x in xs]) for f in ("p", "v", "R", "ba", "bg")))  # noqa: E731
    xi, xj = stack([p[0] for p in pairs]), stack([p[1] for p in pairs])
    r, Ji, Jj = imu_residual_jacobians(pre, xi, xj)
    wr, wJi, wJj = whitened(pre, xi, xj)
    info = imu_information(pre)
    cov = imu_covariance(pre)
    for k in range(len(pre)):
        r1, Ji1, Jj1 = imu_residual_jacobians(pre[k], pairs[k][0], pairs[k][1])
        np.testing.assert_allclose(r[k], r1, atol=1e-15)
        np.testing.assert_allclose(Ji[k], Ji1, atol=1e-15)
        np.testing.assert_allclose(Jj[k], Jj1, atol=1e-15)
        assert wr[k] @ wr[k] == pytest.approx(r1 @ info[k] @ r1, rel=1e-9)
        Lt = imu_sqrt_information(pre[k])
        assert np.allclose(np.tril(Lt, -1), 0)                            # L^T is upper
        np.testing.assert_allclose(Lt.T @ Lt, info[k], rtol=1e-9, atol=1e-12 * np.abs(info[k]).max())
        np.testing.assert_allclose(wJi[k], Lt @ Ji1, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(info[k] @ cov[k], np.eye(15), atol=1e-8)
        dt = pre.dt[k]
        np.testing.assert_allclose(np.diag(cov[k])[9:12], EUROC.accelerometer_random_walk**2 * dt)
        np.testing.assert_allclose(np.diag(cov[k])[12:], EUROC.gyroscope_random_walk**2 * dt)
