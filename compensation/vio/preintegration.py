"""IMU preintegration on the manifold (Forster et al., TRO 2017), as VINS-Mono uses it.

Between two frame times t_i < t_j the gyro and accelerometer samples are summarised by

    dR = R_i^T R_j
    dv = R_i^T (v_j - v_i - g dt)
    dp = R_i^T (p_j - p_i - v_i dt - 1/2 g dt^2)          dt = t_j - t_i

computed from the measurements alone, given linearisation biases (b_g, b_a). The
measurement model is  w~ = w + b_g + n_g,  f~ = R^T (a - g) + b_a + n_a  (body frame),
with n_g, n_a white.

Integration scheme (one scheme, used for the deltas, their Jacobians and covariance)
-----------------------------------------------------------------------------------
*Exact integration of a piecewise-constant signal whose value on each sub-step is the
mean of its two end values* ("midpoint values, exact zero-order-hold integration").
The sub-steps of [t_i, t_j] have as nodes t_i, every IMU sample strictly inside, and t_j;
the signal at t_i and t_j is linearly interpolated between the samples that bracket
them. On a sub-step of length h with constant bias-corrected rate w and specific force a,
the motion is integrated in closed form (phi = w h):

    dR <- dR Exp(phi)
    dv <- dv + h   dR Gamma1(phi) a        Gamma1 = int_0^1 Exp(s phi) ds   (= left Jacobian)
    dp <- dp + h dv + h^2 dR Gamma2(phi) a  Gamma2 = int_0^1 (1 - s) Exp(s phi) ds

so constant body rate and constant body-frame specific force are integrated exactly
(to rounding), and smooth motion with a global error O(h^2).

Error state, covariance and noise
---------------------------------
Everything 9-dimensional is ordered like the paper's residual, ``[p, v, theta]``:
dR_true = dR Exp(d_theta), dv_true = dv + d_v, dp_true = dp + d_p (right perturbation of
the rotation). Noise densities are continuous-time (Kalibr / EuRoC ``sensor.yaml``):
``gyroscope_noise_density`` [rad/s/sqrt(Hz)], ``accelerometer_noise_density``
[m/s^2/sqrt(Hz)], and the bias random walks [rad/s^2/sqrt(Hz)], [m/s^3/sqrt(Hz)]. A
sample of an IMU with period T has the discrete white-noise variance density^2 / T; the
samples' noises are independent. Because an interior sample enters two neighbouring
sub-steps (and an interpolated end value mixes two samples), the covariance is
propagated with the cross-covariance between the running delta and the noise of the
sample it shares with the next sub-step: it is the exact first-order covariance of the
scheme above under that noise model, not the usual independent-per-step approximation.
(Consecutive intervals share their boundary samples; like every preintegration
implementation, that small correlation between neighbouring intervals is not modelled.)

Bias Jacobians (``bias_jacobian``, 9x6, rows ``[p, v, theta]``, columns ``[b_a, b_g]``
like the state) give the first-order bias update without re-integration (Forster et al.):

    dR(b_g + db_g) ~ dR Exp(J_R_bg db_g)
    dv(b + db)     ~ dv + J_v_bg db_g + J_v_ba db_a
    dp(b + db)     ~ dp + J_p_bg db_g + J_p_ba db_a

They are the exact derivatives of the discrete scheme (including the dependence of the
closed-form step on the rate), so the first-order correction errs by O(|db|^2).

Times: pass times relative to an epoch (seconds since the start of the log); float64
seconds since 1970 resolve only ~0.2 us.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from compensation.vio import kernels
from compensation.vio.kernels import as_rows
from robots.transforms import matrix_to_rotvec, rotvec_to_matrix, skew, so3_series_coefficients

# 9-dimensional error-state slices of a preintegrated delta (the residual's order)
P, V, THETA = slice(0, 3), slice(3, 6), slice(6, 9)
# columns of the bias Jacobian (the state's order)
BA, BG = slice(0, 3), slice(3, 6)


# ---------------------------------------------------------------------------------------
# the Gamma functions of a sub-step (SO(3) series and Jacobians: robots.transforms)
# ---------------------------------------------------------------------------------------

def _gammas(phi: np.ndarray, a: np.ndarray):
    """Gamma1 = int_0^1 Exp(s phi) ds, Gamma2 = int_0^1 (1-s) Exp(s phi) ds, the right
    Jacobian Jr(phi), and the derivatives d(Gamma1 a)/dphi, d(Gamma2 a)/dphi. Batched. (The
    reference for the compiled sub-step of ``kernels.integrate``: tests/test_vio_kernels.py.)"""
    k = so3_series_coefficients(np.linalg.norm(phi, axis=-1))
    c2, c3, c4 = (k[n][..., None, None] for n in ("c2", "c3", "c4"))
    d2, d3, d4 = (k[n][..., None, None] for n in ("d2", "d3", "d4"))
    I = np.eye(3)
    K = skew(phi)
    KK = K @ K
    G1 = I + c2 * K + c3 * KK
    G2 = 0.5 * I + c3 * K + c4 * KK
    Jr = I - c2 * K + c3 * KK
    # d/dphi of  beta(theta) phi x a + gamma(theta) phi x (phi x a)
    pxa = np.einsum("...ij,...j->...i", K, a)
    pxpxa = np.einsum("...ij,...j->...i", K, pxa)
    A = skew(a)
    pa = np.einsum("...i,...i->...", phi, a)[..., None, None]
    dquad = pa * I + phi[..., :, None] * a[..., None, :] - 2 * a[..., :, None] * phi[..., None, :]
    outer_pxa = pxa[..., :, None] * phi[..., None, :]
    outer_pxpxa = pxpxa[..., :, None] * phi[..., None, :]
    D1 = -c2 * A + d2 * outer_pxa + c3 * dquad + d3 * outer_pxpxa
    D2 = -c3 * A + d3 * outer_pxa + c4 * dquad + d4 * outer_pxpxa
    return G1, G2, Jr, D1, D2


# ---------------------------------------------------------------------------------------
# Noise model
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (the Kalibr / EuRoC ``sensor.yaml`` fields).

    Scalars (isotropic) or 3-vectors (per axis). ``sample_period`` [s] converts the
    white-noise densities to the per-sample variance density^2 / sample_period; None
    takes the median spacing of the samples given to the preintegration.
    """

    gyroscope_noise_density: float | np.ndarray          # rad/s/sqrt(Hz)
    accelerometer_noise_density: float | np.ndarray      # m/s^2/sqrt(Hz)
    gyroscope_random_walk: float | np.ndarray            # rad/s^2/sqrt(Hz)
    accelerometer_random_walk: float | np.ndarray        # m/s^3/sqrt(Hz)
    sample_period: float | None = None

    def sample_variances(self, period: float) -> np.ndarray:
        """Per-sample noise variances, ordered [accel x3, gyro x3] (the bias order)."""
        qa = np.broadcast_to(np.asarray(self.accelerometer_noise_density, float) ** 2, (3,))
        qg = np.broadcast_to(np.asarray(self.gyroscope_noise_density, float) ** 2, (3,))
        return np.concatenate([qa, qg]) / period

    def bias_walk_variances(self, dt: np.ndarray) -> np.ndarray:
        """Bias random-walk variances over dt, shape (..., 6) ordered [b_a x3, b_g x3]."""
        wa = np.broadcast_to(np.asarray(self.accelerometer_random_walk, float) ** 2, (3,))
        wg = np.broadcast_to(np.asarray(self.gyroscope_random_walk, float) ** 2, (3,))
        return np.asarray(dt, float)[..., None] * np.concatenate([wa, wg])


# ---------------------------------------------------------------------------------------
# Sub-steps of the intervals
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Steps:
    """Sub-steps of a batch of intervals, padded to a common count with zero-length steps.

    h (N, M) lengths; gyro, accel (N, M, 3) the held (midpoint) raw measurements;
    w (N, M, 2) the weights of the held value on the two local samples it mixes
    (step m mixes local samples m and m+1; w sums to 1).
    """

    h: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    w: np.ndarray

    def __getitem__(self, index) -> "_Steps":
        return _Steps(self.h[index], self.gyro[index], self.accel[index], self.w[index])

    @staticmethod
    def stack(steps: list["_Steps"]) -> "_Steps":
        """The sub-steps of single intervals as a batch, padded with zero-length steps (identity
        transitions with no input: the padded intervals integrate to the same numbers)."""
        M = max(s.h.shape[-1] for s in steps)

        def pad(name, tail):
            out = np.zeros((len(steps), M) + tail)
            for k, s in enumerate(steps):
                a = getattr(s, name)
                out[k, :a.shape[0]] = a
            return out
        return _Steps(pad("h", ()), pad("gyro", (3,)), pad("accel", (3,)), pad("w", (2,)))


def _build_steps(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, frame_times: np.ndarray):
    """The sub-steps of the consecutive intervals [T_k, T_k+1], vectorised over k."""
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    T = np.asarray(frame_times, dtype=float)
    if t.ndim != 1 or gyro.shape != (t.size, 3) or accel.shape != (t.size, 3):
        raise ValueError(f"IMU samples must be t (K,), gyro (K, 3), accel (K, 3); got "
                         f"{t.shape}, {gyro.shape}, {accel.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("IMU timestamps must be at least two and strictly increasing")
    if T.ndim != 1 or T.size < 2 or np.any(np.diff(T) <= 0):
        raise ValueError("frame times must be at least two and strictly increasing")
    if T[0] < t[0] or T[-1] > t[-1]:
        raise ValueError(f"IMU samples [{t[0]:.6f}, {t[-1]:.6f}] s do not cover the frames "
                         f"[{T[0]:.6f}, {T[-1]:.6f}] s")
    Ti, Tj = T[:-1], T[1:]
    s = np.searchsorted(t, Ti, side="right")            # first sample > T_i
    s = np.minimum(s, t.size - 1)                       # T_i == t[-1] cannot start an interval
    e = np.searchsorted(t, Tj, side="left")             # first sample >= T_j
    M = e - s + 1                                       # sub-steps per interval
    n = np.arange(M.max())[None, :]
    valid = n < M[:, None]
    last = t.size - 1
    left = np.clip(s[:, None] - 1 + n, 0, last)         # local sample m
    right = np.clip(left + 1, 0, last)                  # local sample m + 1
    a0 = (Ti - t[s - 1]) / (t[s] - t[s - 1])            # interpolation at T_i
    aM = (Tj - t[e - 1]) / (t[e] - t[e - 1])            # interpolation at T_j
    first = n == 0
    final = n == (M[:, None] - 1)
    tau0 = np.where(first, Ti[:, None], t[left])
    tau1 = np.where(final, Tj[:, None], t[right])
    h = np.where(valid, tau1 - tau0, 0.0)
    # node m as weights on (local m, local m+1), node m+1 likewise
    lw0 = np.where(first, 1 - a0[:, None], 1.0)
    lw1 = np.where(first, a0[:, None], 0.0)
    rw0 = np.where(final, 1 - aM[:, None], 0.0)
    rw1 = np.where(final, aM[:, None], 1.0)
    w = 0.5 * np.stack([lw0 + rw0, lw1 + rw1], axis=-1) * valid[..., None]
    held_g = w[..., :1] * gyro[left] + w[..., 1:] * gyro[right]
    held_a = w[..., :1] * accel[left] + w[..., 1:] * accel[right]
    gap = np.where(valid, t[right] - t[left], 0.0).max(axis=1)
    return _Steps(h, held_g, held_a, w), Tj - Ti, gap


# ---------------------------------------------------------------------------------------
# The integrator
# ---------------------------------------------------------------------------------------

def _integrate(steps: _Steps, bg: np.ndarray, ba: np.ndarray, q: np.ndarray):
    """Deltas, 9x9 covariance and 9x6 bias Jacobian of a batch of intervals (compiled:
    ``kernels.integrate``).

    bg, ba (N, 3); q (6,) per-sample variances [accel, gyro]. The error-state transition
    of a sub-step is A (9x9, rows/cols [p, v, theta]) and its input matrix B (9x6, inputs
    [accel, gyro]), with the delta before the step (dR Exp(dth) x ~ dR x - dR [x]x dth):

        A = I + h [P, V] - h^2 dR [Gamma2 a]x [P, THETA] - h dR [Gamma1 a]x [V, THETA],
        A[THETA, THETA] = Exp(phi)^T
        B[P] = [h^2 dR Gamma2, h^3 dR D2],  B[V] = [h dR Gamma1, h^2 dR D1],  B[THETA] = [0, h Jr]

    the bias Jacobian follows J <- A J - B, and the covariance
    P <- A P A^T + w0 (A C B^T + B C^T A^T) + (w0^2 + w1^2) B Q B^T with C = Cov(delta,
    noise of the sample shared with the next step) <- w1 B Q.
    """
    N, M = steps.h.shape
    return kernels.integrate(as_rows(steps.h, M), as_rows(steps.gyro, M, 3), as_rows(steps.accel, M, 3),
                             as_rows(steps.w, M, 2), as_rows(bg, 3), as_rows(ba, 3), as_rows(q, 6)[0])


# ---------------------------------------------------------------------------------------
# The preintegrated measurement
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Preintegrated:
    """Preintegrated IMU measurement of one interval, or of a batch of N intervals.

    Array fields carry an optional leading batch dimension (N, ...): ``dR`` (3, 3),
    ``dv``, ``dp`` (3,), ``dt`` (), ``cov`` (9, 9) ordered [p, v, theta],
    ``bias_jacobian`` (9, 6) rows [p, v, theta] x columns [b_a, b_g], ``bg``/``ba`` the
    linearisation biases, ``max_sample_gap`` the longest IMU sample spacing used (s).
    Build one with ``Preintegrated.from_samples`` or many with ``preintegrate_intervals``.
    """

    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    dt: np.ndarray
    cov: np.ndarray
    bias_jacobian: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    noise: ImuNoise
    sample_period: float
    max_sample_gap: np.ndarray
    _steps: _Steps = field(repr=False)

    # --- construction ---------------------------------------------------------------
    @classmethod
    def from_samples(cls, t, gyro, accel, t_i: float, t_j: float, bg, ba,
                     noise: ImuNoise) -> "Preintegrated":
        """Preintegrate the samples (t (K,), gyro (K, 3) rad/s, accel (K, 3) m/s^2) over
        [t_i, t_j] at the linearisation biases bg, ba (3,). The samples must bracket
        both frame times; only the ones needed are used."""
        t = np.asarray(t, dtype=float)
        lo = max(int(np.searchsorted(t, t_i, side="right")) - 1, 0)
        hi = int(np.searchsorted(t, t_j, side="left")) + 1
        period = _period(noise, t)
        return preintegrate_intervals(t[lo:hi], np.asarray(gyro)[lo:hi], np.asarray(accel)[lo:hi],
                                      [t_i, t_j], bg, ba, replace(noise, sample_period=period))[0]

    # --- batch access -----------------------------------------------------------------
    @property
    def batched(self) -> bool:
        return np.ndim(self.dt) == 1

    def __len__(self) -> int:
        if not self.batched:
            raise TypeError("a single Preintegrated has no length")
        return self.dt.shape[0]

    def __getitem__(self, index) -> "Preintegrated":
        if not self.batched:
            raise TypeError("a single Preintegrated cannot be indexed")
        return Preintegrated(self.dR[index], self.dv[index], self.dp[index], self.dt[index],
                             self.cov[index], self.bias_jacobian[index], self.bg[index],
                             self.ba[index], self.noise, self.sample_period,
                             self.max_sample_gap[index], self._steps[index])

    # --- bias Jacobians -------------------------------------------------------------
    @property
    def J_R_bg(self) -> np.ndarray:
        return self.bias_jacobian[..., THETA, BG]

    @property
    def J_v_bg(self) -> np.ndarray:
        return self.bias_jacobian[..., V, BG]

    @property
    def J_v_ba(self) -> np.ndarray:
        return self.bias_jacobian[..., V, BA]

    @property
    def J_p_bg(self) -> np.ndarray:
        return self.bias_jacobian[..., P, BG]

    @property
    def J_p_ba(self) -> np.ndarray:
        return self.bias_jacobian[..., P, BA]

    # --- bias updates ---------------------------------------------------------------
    def corrected(self, bg, ba) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dR, dv, dp) at biases (bg, ba), first order from the linearisation biases. (The
        reference for the compiled correction inside ``kernels.imu_residual_jacobians``:
        tests/test_vio_kernels.py.)"""
        db = np.concatenate([np.asarray(ba, float) - self.ba, np.asarray(bg, float) - self.bg], axis=-1)
        d = (self.bias_jacobian @ db[..., None])[..., 0]        # rows [p, v, theta], one product
        return self.dR @ rotvec_to_matrix(d[..., THETA]), self.dv + d[..., V], self.dp + d[..., P]

    def reintegrate(self, bg, ba) -> "Preintegrated":
        """The same samples integrated again at new linearisation biases (bg, ba)."""
        steps = self._steps if self.batched else self._steps[None]
        shape = self.dt.shape
        bg = np.broadcast_to(np.asarray(bg, float), shape + (3,)).reshape(-1, 3)
        ba = np.broadcast_to(np.asarray(ba, float), shape + (3,)).reshape(-1, 3)
        out = _integrate(steps, bg, ba, self.noise.sample_variances(self.sample_period))
        if not self.batched:
            out = tuple(x[0] for x in out)
            bg, ba = bg[0], ba[0]
        dR, dv, dp, cov, J = out
        return replace(self, dR=dR, dv=dv, dp=dp, cov=cov, bias_jacobian=J,
                       bg=bg.copy(), ba=ba.copy())

    @staticmethod
    def reintegrate_all(pres: list["Preintegrated"], bg: np.ndarray, ba: np.ndarray) -> list["Preintegrated"]:
        """``reintegrate`` of single intervals pres[k] at biases (bg[k], ba[k]) (m, 3), in one batch
        (intervals of one noise model and sample period)."""
        p0 = pres[0]
        bg = np.asarray(bg, float).reshape(-1, 3)
        ba = np.asarray(ba, float).reshape(-1, 3)
        dR, dv, dp, cov, J = _integrate(_Steps.stack([p._steps for p in pres]), bg, ba,
                                        p0.noise.sample_variances(p0.sample_period))
        return [replace(p, dR=dR[k], dv=dv[k], dp=dp[k], cov=cov[k], bias_jacobian=J[k], bg=bg[k].copy(),
                        ba=ba[k].copy()) for k, p in enumerate(pres)]

    def error(self, dR, dv, dp) -> np.ndarray:
        """The error state [p, v, theta] of deltas (dR, dv, dp) against these:
        dp - self.dp, dv - self.dv, Log(self.dR^T dR)."""
        return np.concatenate([np.asarray(dp) - self.dp, np.asarray(dv) - self.dv,
                               matrix_to_rotvec(np.swapaxes(self.dR, -1, -2) @ dR)], axis=-1)


def _period(noise: ImuNoise, t: np.ndarray) -> float:
    if noise.sample_period is not None:
        if not noise.sample_period > 0:
            raise ValueError("ImuNoise.sample_period must be positive")
        return float(noise.sample_period)
    if np.size(t) < 2:
        raise ValueError("at least two IMU samples are needed")
    return float(np.median(np.diff(t)))


def preintegrate_intervals(t, gyro, accel, frame_times, bg, ba, noise: ImuNoise) -> Preintegrated:
    """Preintegrate every interval [frame_times[k], frame_times[k+1]] at once.

    t (K,), gyro (K, 3), accel (K, 3): one IMU stream covering the frames; frame_times
    (N+1,) strictly increasing; bg, ba (3,) or (N, 3) linearisation biases per interval.
    Returns a batched ``Preintegrated`` of N intervals (index it for one). The sub-steps are
    built vectorised over the intervals and integrated in one compiled loop (``kernels.integrate``).
    """
    steps, dt, gap = _build_steps(t, gyro, accel, frame_times)
    N = dt.shape[0]
    bg = np.broadcast_to(np.asarray(bg, float), (N, 3)).copy()
    ba = np.broadcast_to(np.asarray(ba, float), (N, 3)).copy()
    period = _period(noise, np.asarray(t, float))
    dR, dv, dp, cov, J = _integrate(steps, bg, ba, noise.sample_variances(period))
    return Preintegrated(dR, dv, dp, dt, cov, J, bg, ba, noise, period, gap, steps)
