"""The estimator's frames (a camera frame's corners, ready for the residual) and IMU factors
(preintegrated intervals with their square-root information and quality flags).

IMU timing: an IMU that averages its internal samples over each output period and stamps
the end of it (the ADIS16448 class, EuRoC's) gives the mean over [t - T, t], which lags its
stamp by T / 2. ``imu_delay_s`` moves the samples back by that lag (default: the
``sample_delay_s`` the log's imu0/sensor.yaml states, from the IMU's data sheet; 0, samples
at their stamps, when it states none); td is then the clock offset alone (an unstated lag
ends up in td, which is estimated).

Bad IMU input: samples that do not increase or saturate are removed, the intervals they
were in are flagged (``imu_gap``, ``imu_saturated``) and their preintegration covariance
inflated by the missing time (``imu_gap_accel_sigma``, ``imu_gap_gyro_sigma``).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from compensation.vio.imu_residual import imu_sqrt_information
from compensation.vio.options import FLAG_BITS, VioOptions
from compensation.vio.preintegration import ImuNoise, Preintegrated, preintegrate_intervals
from compensation.vision.frontend import FrameObservations
from compensation.vision.pnp import solve_pnp
from robots.transforms import skew


def frame_pnp(obs: FrameObservations) -> np.ndarray | None:
    """T_world_cam of a frame from its known corners (normalised coordinates), or None."""
    m = obs.known
    if m.sum() < 8:
        return None
    return solve_pnp(obs.P_w[m], obs.z[m], np.eye(3), None, refine="iterative")


_NO_CORNERS = (np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)))


@dataclass
class Frame:
    index: int                 # frame index in the log
    stamp_ns: int
    t: float                   # state time (IMU clock, s from t0)
    td_ref: float              # td the state time was set with
    _obs: FrameObservations | None
    sigma: float
    flags: int = 0
    loader: Callable | None = None   # builds the observations when first needed
    vision: bool = False       # has usable tags
    # known-board corners, ready for the residual
    kP: np.ndarray = None
    kz: np.ndarray = None
    kvel: np.ndarray = None
    kS: np.ndarray = None
    # unknown corners (landmark candidates)
    ukeys: np.ndarray = None
    uz: np.ndarray = None
    uvel: np.ndarray = None
    uS: np.ndarray = None
    uD: np.ndarray = None

    @property
    def obs(self) -> FrameObservations:
        if self._obs is None:
            self._obs = self.loader(self.index)
        return self._obs

    def release(self):
        """Drop the observation arrays (the frame left the window)."""
        self._obs = None
        self.kP = self.kz = self.kvel = self.kS = None
        self.ukeys = self.uz = self.uvel = self.uS = self.uD = None

    def prepare(self):
        o, m = self.obs, self.obs.known
        if m.all():    # every corner on a known board (the usual case)
            self.kP, self.kz, self.kvel, self.kS = o.P_w, o.z, o.vel, o.D / self.sigma
            self.ukeys, self.uz, self.uvel, self.uD, self.uS = _NO_CORNERS
            return
        self.kP, self.kz, self.kvel, self.kS = o.P_w[m], o.z[m], o.vel[m], o.D[m] / self.sigma
        u = ~m
        self.ukeys, self.uz, self.uvel, self.uD = o.keys()[u], o.z[u], o.vel[u], o.D[u]
        self.uS = self.uD / self.sigma

    @property
    def n_known(self) -> int:
        return 0 if self.kP is None else len(self.kP)


@dataclass
class ImuFactor:
    pre: Preintegrated
    sqrt_info: np.ndarray
    inflation: np.ndarray | None   # 9 x 9 added to the preintegration covariance
    flags: int = 0


def inflated(pre: Preintegrated, inflation: np.ndarray | None) -> Preintegrated:
    return pre if inflation is None else replace(pre, cov=pre.cov + inflation)


def stack_preintegrated(pres: list[Preintegrated]) -> Preintegrated:
    """A batched Preintegrated of single ones (for the batched residual; no sub-steps)."""
    if len(pres) == 1:
        p = pres[0]
        return Preintegrated(p.dR[None], p.dv[None], p.dp[None], np.atleast_1d(p.dt), p.cov[None],
                             p.bias_jacobian[None], p.bg[None], p.ba[None], p.noise, p.sample_period,
                             np.atleast_1d(p.max_sample_gap), None)
    st = lambda name: np.stack([getattr(p, name) for p in pres])  # noqa: E731
    p0 = pres[0]
    return Preintegrated(st("dR"), st("dv"), st("dp"), np.array([float(p.dt) for p in pres]), st("cov"),
                         st("bias_jacobian"), st("bg"), st("ba"), p0.noise, p0.sample_period,
                         np.array([float(p.max_sample_gap) for p in pres]), None)


def compose_preintegrated(a: Preintegrated, b: Preintegrated) -> Preintegrated:
    """The preintegration of [t_i, t_k] from those of [t_i, t_j] and [t_j, t_k] (b first
    corrected to a's linearisation biases): deltas composed, covariance and bias Jacobians
    by the chain rule (error state [p, v, theta], right perturbation). Sub-steps are not
    kept (re-integrate from the samples for a bias change)."""
    dRb, dvb, dpb = b.corrected(a.bg, a.ba)
    dt2 = float(b.dt)
    I3 = np.eye(3)
    A = np.eye(9)
    A[0:3, 3:6] = dt2 * I3
    A[0:3, 6:9] = -a.dR @ skew(dpb)
    A[3:6, 6:9] = -a.dR @ skew(dvb)
    A[6:9, 6:9] = dRb.T
    B = np.zeros((9, 9))
    B[0:3, 0:3] = a.dR
    B[3:6, 3:6] = a.dR
    B[6:9, 6:9] = I3
    return Preintegrated(a.dR @ dRb, a.dv + a.dR @ dvb, a.dp + a.dv * dt2 + a.dR @ dpb, np.asarray(float(a.dt) + dt2),
                         A @ a.cov @ A.T + B @ b.cov @ B.T, A @ a.bias_jacobian + B @ b.bias_jacobian,
                         a.bg.copy(), a.ba.copy(), a.noise, a.sample_period,
                         np.asarray(max(float(a.max_sample_gap), float(b.max_sample_gap))), None)


@dataclass
class ImuStream:
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    removed_t: np.ndarray       # times of removed samples (out of order, not finite)
    saturated_t: np.ndarray     # times of removed saturated samples
    period: float
    max_gap: float
    noise: ImuNoise
    options: VioOptions

    @classmethod
    def from_log(cls, log, options: VioOptions) -> "ImuStream":
        imu = log.imu
        t = np.asarray(imu.t, dtype=float)
        gyro = np.asarray(imu.gyro, dtype=float)
        accel = np.asarray(imu.accel, dtype=float)
        model = log.imu_model
        # samples whose stamp does not increase over every earlier one (the last kept)
        before = np.concatenate([[-np.inf], np.maximum.accumulate(t)[:-1]]) if len(t) else t
        order_ok = t > before
        sat = np.asarray(imu.saturated, bool) if imu.saturated is not None else np.zeros(len(t), bool)
        sat = sat | (np.abs(gyro) >= model.gyro_range).any(axis=1) | (np.abs(accel) >= model.accel_range).any(axis=1)
        finite = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1) & np.isfinite(t)
        keep = order_ok & ~sat & finite
        period = 1.0 / model.rate_hz
        if options.imu_delay_s is not None:
            delay = float(options.imu_delay_s)
        else:  # the log states its IMU's lag (data sheet: averaging IMUs lag by half a period), or none
            extras = getattr(log, "imu_extras", None) or {}
            delay = float(extras.get("sample_delay_s", 0.0))
        t = t - delay
        noise = ImuNoise(model.gyro_noise_density, model.accel_noise_density, model.gyro_random_walk,
                         model.accel_random_walk, sample_period=period)
        max_gap = options.max_imu_gap_s if options.max_imu_gap_s is not None else 2.5 * period
        return cls(t[keep], gyro[keep], accel[keep], t[~order_ok | ~finite], t[sat & order_ok], period, max_gap, noise,
                   options)

    def covers(self, t: float) -> bool:
        return len(self.t) >= 2 and self.t[0] <= t <= self.t[-1]

    def factors(self, times: np.ndarray, bg, ba) -> list[ImuFactor]:
        """IMU factors of the consecutive intervals of ``times`` (one batched preintegration)."""
        times = np.asarray(times, dtype=float)
        lo = max(int(np.searchsorted(self.t, times[0], side="right")) - 1, 0)
        hi = int(np.searchsorted(self.t, times[-1], side="left")) + 1
        pre = preintegrate_intervals(self.t[lo:hi], self.gyro[lo:hi], self.accel[lo:hi], times, bg, ba, self.noise)
        cov = pre.cov.copy()
        flags, infl = self._quality(times[:-1], times[1:], pre.max_sample_gap, pre.dt)
        for k, x in enumerate(infl):
            if x is not None:
                cov[k] = cov[k] + x
        L = imu_sqrt_information(replace(pre, cov=cov))
        return [ImuFactor(pre[k], L[k], infl[k], int(flags[k])) for k in range(len(pre))]

    def factor(self, t_i: float, t_j: float, bg, ba) -> ImuFactor:
        return self.factors(np.array([t_i, t_j]), bg, ba)[0]

    def _quality(self, t_i, t_j, gap, dt) -> tuple[np.ndarray, list]:
        """Flags (m,) and covariance inflations (9 x 9 or None each) of the intervals [t_i, t_j] (m,)
        with their longest sample spacing gap (m,) and lengths dt (m,)."""
        t_i, t_j, gap, dt = (np.atleast_1d(np.asarray(a, float)) for a in (t_i, t_j, gap, dt))
        flags = np.zeros(len(t_i), np.int64)
        missing = np.zeros(len(t_i))
        wide = gap > self.max_gap
        flags[wide] |= FLAG_BITS["imu_gap"]
        missing[wide] += gap[wide] - self.period
        lo, hi = t_i - self.period, t_j + self.period

        def within(ts):
            return ((ts[None, :] > lo[:, None]) & (ts[None, :] < hi[:, None])).sum(axis=1)
        n_sat = within(self.saturated_t)
        flags[n_sat > 0] |= FLAG_BITS["imu_saturated"]
        missing += n_sat * self.period
        n_rem = within(self.removed_t)
        flags[n_rem > 0] |= FLAG_BITS["imu_gap"]
        missing += n_rem * self.period
        infl = []
        sa, sg = self.options.imu_gap_accel_sigma, self.options.imu_gap_gyro_sigma
        for miss, d in zip(missing, dt):
            if miss <= 0:
                infl.append(None)
                continue
            T = min(float(miss), float(d))
            inflation = np.zeros((9, 9))
            inflation[0:3, 0:3] = np.eye(3) * (sa * T * d) ** 2
            inflation[3:6, 3:6] = np.eye(3) * (sa * T) ** 2
            inflation[6:9, 6:9] = np.eye(3) * (sg * T) ** 2
            infl.append(inflation)
        return flags, infl
