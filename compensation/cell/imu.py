"""The tool IMU: true angular rate and specific force of a motion, and an ADIS16448-class
sensor model (white noise and bias random walks, turn-on biases, saturation).

Frames and signs
- ``R_world_imu`` maps IMU-frame vectors to the world; the world's z is up, gravity is
  g = (0, 0, -9.81) m/s^2.
- Gyro truth: the IMU's angular velocity in its own frame, omega_b = R^T omega_world.
- Accelerometer truth: specific force in the IMU frame, f = R^T (a - g) (at rest, level:
  f = (0, 0, +9.81)).

Noise model (the Kalibr / EuRoC convention, discrete time at rate 1/dt):
    gyro_k  = omega_k + bg_k + ng_k,   ng_k ~ N(0, (gyro_noise_density)^2 / dt)
    accel_k = f_k     + ba_k + na_k,   na_k ~ N(0, (accel_noise_density)^2 / dt)
    bg_{k+1} = bg_k + N(0, gyro_random_walk^2 dt),  ba likewise with accel_random_walk
bg_0, ba_0 ~ N(0, gyro_bias_sigma^2), N(0, accel_bias_sigma^2) per axis. Optional
scale-factor and misalignment errors (off by default: the reference cell's sensor table
lists the four noise figures only) multiply the truth by (I + E) before the biases.
Readings beyond the range saturate (clipped, and flagged in ``ImuData.saturated``).

The camera-IMU time offset is not the IMU's business: the IMU clock is the reference, the
caller stamps camera frames with t_true + t_offset (see ``compensation.io.euroc``).
"""
from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Callable

import numpy as np

from robots.transforms import matrix_to_rotvec, rotvec_to_matrix, so3_right_jacobian
from compensation.vio.imu_model import G, ImuData, ImuModel


@dataclass
class ImuTruth:
    """The true motion of the IMU at times t and the ideal signals it causes."""

    t: np.ndarray            # (N,) s
    R_world_imu: np.ndarray  # (N, 3, 3)
    p_world: np.ndarray      # (N, 3) m
    v_world: np.ndarray      # (N, 3) m/s
    a_world: np.ndarray      # (N, 3) m/s^2
    gyro: np.ndarray         # (N, 3) rad/s, angular velocity in the IMU frame
    accel: np.ndarray        # (N, 3) m/s^2, specific force in the IMU frame

    @property
    def T_world_imu(self) -> np.ndarray:
        T = np.zeros((len(self.t), 4, 4))
        T[:, :3, :3] = self.R_world_imu
        T[:, :3, 3] = self.p_world
        T[:, 3, 3] = 1.0
        return T


def _gravity_vector(gravity: float) -> np.ndarray:
    return np.array([0.0, 0.0, -gravity])


def _signals(t, R, p, v, a, omega_body, gravity) -> ImuTruth:
    f = np.einsum("nji,nj->ni", R, a - _gravity_vector(gravity))
    return ImuTruth(t, R, p, v, a, omega_body, f)


def true_imu_signals(t: np.ndarray, motion, gravity: float = G, window: int = 3) -> ImuTruth:
    """Ideal gyro and accelerometer signals at times t of a rigid motion of the IMU.

    motion is either
    - a callable ``motion(t) -> (R_world_imu (N,3,3), p (N,3), omega_world (N,3), v (N,3),
      a (N,3))``, vectorised over t: exact (use it when the motion is known analytically,
      e.g. from a joint trajectory's q, qd, qdd and the kinematics); or
    - a pair ``(t_samples, T_world_imu_samples (M,4,4))`` of densely sampled poses:
      position by a quintic interpolating spline (velocity and acceleration from its
      derivatives), attitude by local degree-2*window polynomials of the rotation vector
      relative to the nearest sample (the body rate from the SO(3) right Jacobian). Accurate
      to ~1e-8 relative for smooth motion sampled at 1 kHz; near an acceleration jump the
      error spreads over +-window samples, so sample densely or give the callable.
    """
    t = np.asarray(t, dtype=float)
    if callable(motion):
        R, p, w_world, v, a = (np.asarray(x, dtype=float) for x in motion(t))
        omega_b = np.einsum("nji,nj->ni", R, w_world)
        return _signals(t, R, p, v, a, omega_b, gravity)
    ts, Ts = motion
    ts = np.asarray(ts, dtype=float)
    Ts = np.asarray(Ts, dtype=float)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or len(ts) != len(Ts):
        raise ValueError("true_imu_signals: samples must be (t (M,), T_world_imu (M, 4, 4))")
    if np.any(np.diff(ts) <= 0):
        raise ValueError("true_imu_signals: sample times must increase")
    m = int(window)
    if len(ts) < 2 * m + 1:
        raise ValueError(f"true_imu_signals: needs at least {2 * m + 1} pose samples")
    if t.min() < ts[0] - 1e-12 or t.max() > ts[-1] + 1e-12:
        raise ValueError("true_imu_signals: times outside the sampled motion")
    from scipy.interpolate import make_interp_spline  # noqa: PLC0415

    spline = make_interp_spline(ts, Ts[:, :3, 3], k=5)
    p = spline(t)
    v = spline.derivative(1)(t)
    a = spline.derivative(2)(t)
    # attitude: nearest sample k, window k-m..k+m (shifted inside at the ends)
    k = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    k = np.where(np.abs(ts[k - 1] - t) <= np.abs(ts[k] - t), k - 1, k)
    k = np.clip(k, m, len(ts) - 1 - m)
    offs = np.arange(-m, m + 1)
    idx = k[:, None] + offs[None, :]                       # (N, 2m+1)
    Rk = Ts[k, :3, :3]
    Rj = Ts[idx, :3, :3]
    phi = matrix_to_rotvec(np.einsum("nji,nmjk->nmik", Rk, Rj))   # (N, 2m+1, 3) log(Rk^T Rj)
    scale = np.maximum(ts[np.minimum(k + 1, len(ts) - 1)] - ts[k], 1e-12)[:, None]
    tau = (ts[idx] - ts[k][:, None]) / scale               # scaled for conditioning
    V = tau[..., None] ** np.arange(2 * m + 1)             # (N, 2m+1, 2m+1)
    coef = np.linalg.solve(V, phi)                         # (N, 2m+1, 3)
    tq = ((t - ts[k]) / scale[:, 0])[:, None]
    powers = np.arange(2 * m + 1)
    phi_q = np.einsum("nd,ndc->nc", tq ** powers, coef)
    dphi_q = np.einsum("nd,ndc->nc", np.where(powers > 0, powers * tq ** np.maximum(powers - 1, 0), 0.0), coef) / scale
    R = Rk @ rotvec_to_matrix(phi_q)
    omega_b = np.einsum("nij,nj->ni", so3_right_jacobian(phi_q), dphi_q)
    return _signals(t, R, p, v, a, omega_b, gravity)


def _error_matrix(rng: np.random.Generator, scale_sigma: float, mis_sigma: float) -> np.ndarray:
    E = np.eye(3)
    if scale_sigma > 0:
        E = E + np.diag(rng.normal(0.0, scale_sigma, 3))
    if mis_sigma > 0:
        off = rng.normal(0.0, mis_sigma, (3, 3))
        np.fill_diagonal(off, 0.0)
        E = E + off
    return E


def simulate_imu(t: np.ndarray, signals, model: ImuModel, rng: np.random.Generator,
                 gyro_bias0: np.ndarray | None = None, accel_bias0: np.ndarray | None = None) -> ImuData:
    """Readings of the IMU model for true signals at times t (an ImuTruth, or a pair
    (gyro (N, 3), accel (N, 3)) in the IMU frame). Turn-on biases are drawn from the model
    unless given. Noise per sample uses the nominal rate; the bias walk uses the actual dt."""
    t = np.asarray(t, dtype=float)
    if isinstance(signals, ImuTruth):
        w, f = signals.gyro, signals.accel
    else:
        w, f = (np.asarray(x, dtype=float) for x in signals)
    n = len(t)
    if w.shape != (n, 3) or f.shape != (n, 3):
        raise ValueError(f"simulate_imu: signals must be ({n}, 3)")
    if n > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("simulate_imu: times must increase")
    dt = np.diff(t, prepend=t[0])  # dt[0] = 0: the walk starts at the turn-on bias
    bg0 = rng.normal(0.0, model.gyro_bias_sigma, 3) if gyro_bias0 is None else np.asarray(gyro_bias0, float)
    ba0 = rng.normal(0.0, model.accel_bias_sigma, 3) if accel_bias0 is None else np.asarray(accel_bias0, float)
    steps_g = rng.standard_normal((n, 3)) * (model.gyro_random_walk * np.sqrt(dt))[:, None]
    steps_a = rng.standard_normal((n, 3)) * (model.accel_random_walk * np.sqrt(dt))[:, None]
    bg = bg0 + np.cumsum(steps_g, axis=0)
    ba = ba0 + np.cumsum(steps_a, axis=0)
    Eg = _error_matrix(rng, model.gyro_scale_sigma, model.gyro_misalignment_sigma)
    Ea = _error_matrix(rng, model.accel_scale_sigma, model.accel_misalignment_sigma)
    gyro = w @ Eg.T + bg + rng.standard_normal((n, 3)) * model.gyro_sigma_discrete
    accel = f @ Ea.T + ba + rng.standard_normal((n, 3)) * model.accel_sigma_discrete
    sat = (np.abs(gyro) >= model.gyro_range).any(axis=1) | (np.abs(accel) >= model.accel_range).any(axis=1)
    gyro = np.clip(gyro, -model.gyro_range, model.gyro_range)
    accel = np.clip(accel, -model.accel_range, model.accel_range)
    return ImuData(t, gyro, accel, bg, ba, sat)


def integrate_imu(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, R0: np.ndarray, p0: np.ndarray,
                  v0: np.ndarray, gravity: float = G):
    """Strapdown dead reckoning (exact SO(3) step on the mean rate, trapezoidal velocity and
    position), for checks: returns R (N,3,3), p (N,3), v (N,3)."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    R[0], p[0], v[0] = R0, p0, v0
    g = _gravity_vector(gravity)
    for k in range(n - 1):
        dt = t[k + 1] - t[k]
        R[k + 1] = R[k] @ rotvec_to_matrix(0.5 * (gyro[k] + gyro[k + 1]) * dt)
        a0 = R[k] @ accel[k] + g
        a1 = R[k + 1] @ accel[k + 1] + g
        v[k + 1] = v[k] + 0.5 * (a0 + a1) * dt
        p[k + 1] = p[k] + v[k] * dt + (2.0 * a0 + a1) / 6.0 * dt * dt
    return R, p, v


def allan_deviation(x: np.ndarray, dt: float, taus) -> np.ndarray:
    """Overlapping Allan deviation of a rate signal x (N,) or (N, k) at averaging times taus."""
    x = np.asarray(x, dtype=float)
    theta = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0) * dt])
    out = []
    for tau in np.atleast_1d(taus):
        m = int(round(tau / dt))
        if m < 1 or 2 * m >= len(theta):
            out.append(np.full(x.shape[1:], np.nan))
            continue
        d = theta[2 * m:] - 2.0 * theta[m:-m] + theta[:-2 * m]
        out.append(np.sqrt(0.5 * np.mean(d ** 2, axis=0)) / (m * dt))
    return np.array(out)


MotionFn = Callable[[np.ndarray], tuple]
