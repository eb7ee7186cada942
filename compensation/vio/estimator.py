"""The sliding-window visual-inertial estimator of the seed paper (equations 1-4, after VINS-Mono).

State (the paper's equation 1): per window frame k, x_k = (p, v, R, b_a, b_g) of the IMU
(body) in the world frame; the camera-IMU extrinsic T_imu_cam = (p_bc, R_bc); the time
offset td (t_imu = t_cam + td, Kalibr's timeshift_cam_imu); the direction of gravity in
the world (the boards') frame, g = R_g (0, 0, -g) with R_g <- R_g Exp([a, b, 0]) (the
boards' tilt, 2 DoF: a board need not be levelled; ``estimate_gravity``); the 3-D corners
of tags that are not on a known board (landmarks, world frame). Cost (equation 2):

    || prior ||^2 + sum_k || r_B(x_k, x_k+1) ||^2_P + sum_obs rho( || r_C(x_j, T_imu_cam, td, P) ||^2 )

- prior: marginalisation of the states that left the window (``marginalization``), and
  the initial priors (extrinsic from sensor.yaml's T_BS, time offset from its
  timeshift_cam_imu or the options, the tilt about its accelerometer start, first state);
- r_B: IMU preintegration between consecutive window frames (``preintegration``,
  ``imu_residual.whitened``), re-integrated when a bias moves far from its linearisation;
- r_C: reprojection of every tag corner (``camera_residual``), Huber-robust, whitened by
  the corner noise through the distortion Jacobian.

Frames: every camera frame is a window state. The window holds ``window`` frames; after
a new frame is optimised the oldest is marginalised into the prior (``keyframes="all"``)
or, with ``keyframes="motion"``, a second-newest frame that barely moved is dropped
VINS-Mono style (its corners discarded, its two IMU intervals composed into one). A
frame's state time is t_j = stamp_j + td_j, td_j a recent time-offset estimate; the
visual residual moves the observation by (td - td_j) x its image velocity.

Solve: Levenberg-Marquardt on the dense normal equations of the window (dimension
15 W + 7, + 3 per landmark), assembled block by block with batched numpy (each corner
touches one pose, the extrinsic and td; each IMU factor two consecutive states; a
landmark corner also its point), Cholesky (scipy.linalg.cho_factor), once per
``frames_per_solve`` new frames (their factors linearised in one batch). Each factor
keeps its Gauss-Newton quadratic (H, g, cost) at its own linearisation point and is
re-linearised when its states move past ``relinearize_m`` / ``relinearize_rad`` (iSAM2's
fluid relinearisation; thresholds set from the second-order error bounds, far below the
noise). A frame's corners are a quadratic in its camera pose and td (what they depend
on), mapped to body pose and extrinsic by the chain rule at the first-estimate extrinsic
(``_Window.camera_map``, ``set_fej``): every factor sees the same null space along the
body-extrinsic split that the data cannot tell at rest, which keeps the window
consistent with the batch problem (measured: without it the prior gains extrinsic
information the data does not hold and the estimate wanders by mm). Marginalisation:
``marginalization.schur_complement`` (block Cholesky) on the blocks the leaving frames'
factors touch. Perturbation of a frame block, in this module's order: [d_p, d_theta,
d_v, d_ba, d_bg] (imu_residual's is [p, v, theta, ba, bg]; columns permuted once).

Image velocity for td: predicted from the body's velocity and gyro rate
(``camera_residual.predicted_image_velocity``) instead of VINS-Mono's difference of a
corner in consecutive frames, which is correlated with the corner's own noise and pulls
td towards half a frame period (measured: td drifting by 5 ms a frame at rest).

Gravity: the IMU factors' residual is linear in g (r_p: -1/2 R_i^T g dt^2, r_v: -R_i^T g dt),
so each IMU quadratic spans its two frames and the 2 tilt coordinates. At a static start
the tilt comes from the mean specific force (g = -R f) and the accelerometer bias starts at
zero with its turn-on sigma (the two are told apart as the body turns); a moving start
takes g = a - mean(R f) from the PnP positions' quadratic fit.

Initialisation (no hand-given pose): the first frame that sees enough tags of a known
board gives the camera pose by PnP (vision.pnp.solve_pnp, SQPnP then iterative refinement, on the
known world corners) and, through the extrinsic prior, the body pose in the board (world)
frame. Static start (gyro and accelerometer quiet over ``init_static_s``): gyro bias = mean
gyro, accelerometer bias = mean specific force minus gravity in the body frame, v = 0.
Moving start: visual-inertial alignment over the next frames: gyro bias by least squares
between the PnP rotations and the preintegrated ones, velocity from a quadratic fit of
the PnP positions, accelerometer bias zero with its turn-on sigma.

Covariance: the window's inverse information assumes white errors of the stated sizes.
With ``inflate_covariance`` (default) it is scaled by what the residuals show
(``_Run._inflation``, ``estimation.correlation``): the globals (extrinsic, td, tilt) by the
larger of the corner and IMU products variance factor x integrated autocorrelation time
(consecutive frames per corner, consecutive IMU intervals), a frame's pose by the corner
variance factor x min(tau, window). Measured on seeded cell logs
(benchmarks/vio_consistency.py): the corners of a still camera repeat their errors, tau 3-8
frames; the extrinsic translation's NEES is 0.55-2.5 with the scaling, 1.5-9.2 without
(0.9-24 before the tilt was estimated), all 6 logs under the 3-dof 99 % bound, mean 1.0: on
the safe side, the IMU's part of the information is scaled as if it were the corners'.
The summary's ``covariance_inflation`` holds the figures.

Output: one entry per camera frame (in the log's order): the smoothed estimate (the state
as it leaves the window, ``output="smoothed"``) or the newest-state estimate
(``output="newest"``, causal), with the marginal covariance of the pose from the window's
information matrix, converted to [x, y, z, rx, ry, rz] (world position, rotation about
the world axes), for the camera (``cov_cam``) and the IMU (``cov_pose``). With
``reanchor`` (smoothed output) the IMU poses are the camera poses times the final
extrinsic. Flags per frame (``FLAGS``) say where the estimate is weak or missing.

IMU timing: an IMU that averages its internal samples over each output period and stamps
the end of it (the ADIS16448 class, EuRoC's) gives the mean over [t - T, t], which lags its
stamp by T / 2. ``imu_delay_s`` moves the samples back by that lag (default: the
``sample_delay_s`` the log's imu0/sensor.yaml states, from the IMU's data sheet; 0, samples
at their stamps, when it states none); td is then the clock offset alone (an unstated lag
ends up in td, which is estimated).

Bad input: a camera stamp that does not increase is skipped (``out_of_order``); a stamp
gap of more than 1.5 frame periods flags the next frame ``dropped_frame``; IMU samples
that do not increase or saturate are removed, the intervals they were in are flagged
(``imu_gap``, ``imu_saturated``) and their preintegration covariance inflated by the
missing time (``imu_gap_accel_sigma``, ``imu_gap_gyro_sigma``); a frame without tags is
propagated on the IMU alone (``no_tags``, ``imu_only``), its covariance grows, and after
``max_imu_only_s`` or above ``max_position_std_m`` it is ``not_supported``. When vision
comes back far from the IMU prediction, the pose is re-seeded by PnP (``reseeded``).
Frames without any estimate (before the initialisation, after the IMU ends, skipped)
have NaN poses and are flagged.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from collections.abc import Callable

import numpy as np
import scipy.linalg

from compensation.estimation.robust import huber_cost, huber_sqrt_weights
from compensation.vio.camera_residual import camera_jacobians, camera_residual, predicted_image_velocity
from compensation.vision.corner_noise import reprojection_scale
from compensation.vision.frontend import FrameObservations, FrontendOptions, board_corners, detect_log, observations
from compensation.vision.pnp import solve_pnp
from compensation.vio.imu_residual import ImuState, imu_sqrt_information, whitened
from compensation.vio.marginalization import MarginalPrior, schur_complement
from compensation.vio.preintegration import ImuNoise, Preintegrated, preintegrate_intervals
from robots.transforms import invert_transform, make_transform, skew, so3_exp, so3_log, so3_log_small, vee

FLAGS = ("no_tags", "few_tags", "imu_gap", "imu_saturated", "dropped_frame", "out_of_order", "not_supported",
         "imu_only", "not_initialised", "reseeded")
FLAG_BITS = {name: 1 << k for k, name in enumerate(FLAGS)}
UNSUPPORTED = FLAG_BITS["not_supported"] | FLAG_BITS["out_of_order"] | FLAG_BITS["not_initialised"]

FRAME_DIM = 15
GLOBAL_DIM = 9            # [d_pbc (3), d_phi (3), d_td, d_gravity (2: the board's tilt)]
GRAV = slice(7, 9)        # the gravity direction's block among the globals
# column permutation: this module's frame order [p, theta, v, ba, bg] from imu_residual's [p, v, theta, ba, bg]
PERM = np.array([0, 1, 2, 6, 7, 8, 3, 4, 5, 9, 10, 11, 12, 13, 14])


@dataclass
class VioOptions:
    """Options of ``run_vio``. Nothing here is a figure of our simulator: the corner noise is
    estimated from the log unless given; the IMU's noise comes from its sensor.yaml (data
    sheet); the priors are data-sheet-style sizes a user can change."""

    window: int = 8                          # frames in the sliding window
    max_iterations: int = 4                  # LM iterations per frame
    stop_decrease: float = 1e-2              # stop when the predicted cost decrease is below this (chi^2 units)
    huber_threshold: float = 3.0             # Huber threshold, in corner sigmas
    corner_sigma_px: float | None = None     # corner noise per axis, px (None: estimated from the log, the
                                             # robust scale of per-board PnP residuals; vision.corner_noise)
    estimate_extrinsic: bool = True
    estimate_time_offset: bool = True
    estimate_gravity: bool = True            # the gravity direction in the boards' frame (their tilt, 2 DoF),
                                             # initialised from the accelerometer (False: the boards are level)
    gravity_sigma_deg: float = 5.0           # prior on the tilt about that initial direction
    keyframes: str = "all"                   # all | motion
    keyframe_translation_m: float = 0.002    # motion policy: a keyframe moved this far ...
    keyframe_rotation_deg: float = 0.5       # ... or turned this much from the previous one
    keyframe_interval_s: float = 0.2         # ... or is this much later
    T_imu_cam: np.ndarray | None = None      # extrinsic prior mean (None: the log's sensor.yaml T_BS)
    extrinsic_sigma_m: float = 0.005         # extrinsic prior, per axis
    extrinsic_sigma_deg: float = 1.0
    time_offset_s: float | None = None       # time offset prior mean (t_imu = t_cam + td; None: cam0/sensor.yaml's
                                             # timeshift_cam_imu, Kalibr's field, else 0)
    time_offset_sigma_s: float = 0.005       # prior: unsynchronised camera and IMU clocks are a few ms apart
    min_tags: int = 2                        # fewer known tags: few_tags
    min_init_tags: int = 4                   # known tags for PnP initialisation / re-seeding
    init_static_s: float = 0.3               # IMU span judged for a static start
    static_gyro_rad_s: float = 0.02          # static: |gyro - mean| rms below this
    static_accel_m_s2: float = 0.15          # static: |accel - mean| rms below this
    init_frames: int = 30                    # frames of the moving-start alignment (gyro bias, td, velocity)
    imu_delay_s: float | None = None         # IMU samples lag their stamps by this (None: imu0/sensor.yaml's
                                             # sample_delay_s, else 0)
    max_imu_gap_s: float | None = None       # IMU sample spacing beyond this is a gap (None: 2.5 periods)
    imu_gap_accel_sigma: float = 10.0        # m/s^2 of unknown acceleration over missing IMU time
    imu_gap_gyro_sigma: float = 2.0          # rad/s of unknown rate over missing IMU time
    max_imu_only_s: float = 1.0              # IMU-only propagation longer than this: not_supported
    max_position_std_m: float = 0.005        # a camera position less certain than this: not_supported
    reseed_px: float = 20.0                  # re-seed by PnP when the prediction is this far off (median px)
    repropagate_ba: float = 0.05             # re-integrate an IMU interval when b_a moved this far (m/s^2)
    repropagate_bg: float = 0.005            # ... or b_g (rad/s)
    relinearize_m: float = 1e-4              # re-linearise a factor when its pose moved this far ...
    relinearize_rad: float = 2e-4            # ... or turned this much since its linearisation
    preintegration_chunk: int = 50           # frames preintegrated in one batch
    frames_per_solve: int = 5                # solve the window once per this many new frames (batched factors)
    td_rechunk_s: float = 2e-4               # re-time the coming frames when td moved this much
    landmark_min_views: int = 5              # unknown tags: views before triangulation
    landmark_min_parallax_deg: float = 3.0   # ... and the ray angle they must span
    inflate_covariance: bool = True          # scale the reported covariances by the residuals' variance factor
                                             # and time correlation (estimation.correlation); False: the plain
                                             # inverse information (white noise of the stated sizes)
    output: str = "smoothed"                 # smoothed (state as it leaves the window) | newest
    reanchor: bool = True                    # smoothed: body poses = camera poses x the final extrinsic
    frontend: FrontendOptions = field(default_factory=FrontendOptions)

    def __post_init__(self):
        if self.window < 2:
            raise ValueError("VioOptions.window must be at least 2")
        if self.keyframes not in ("all", "motion"):
            raise ValueError(f"VioOptions.keyframes must be all or motion, got {self.keyframes!r}")
        if self.output not in ("smoothed", "newest"):
            raise ValueError(f"VioOptions.output must be smoothed or newest, got {self.output!r}")
        if self.frames_per_solve < 1 or self.frames_per_solve >= self.window:
            raise ValueError("VioOptions.frames_per_solve must be between 1 and window - 1")
        if not self.gravity_sigma_deg > 0:
            raise ValueError("VioOptions.gravity_sigma_deg must be positive")
        if (self.corner_sigma_px is not None and not self.corner_sigma_px > 0) or self.max_iterations < 1:
            raise ValueError("VioOptions: corner_sigma_px must be positive and max_iterations >= 1")


@dataclass
class VioResult:
    """Estimates at the camera frames of a log (N frames, in the log's order).

    t_s: the frames' state times on the IMU clock, s from the log's t0_ns (camera stamp +
    the time offset the frame was placed with); NaN where there is no estimate.
    T_world_cam: the camera pose of each frame as it left the window (body pose times the
    extrinsic estimate of that moment: the tags pin the camera pose). T_world_imu: the body
    (IMU) pose, T_world_cam times the final extrinsic's inverse (options.reanchor, the
    default for smoothed output: the body-extrinsic split converges over the run), or the
    body state as it left the window.
    cov_pose: 6 x 6 covariance of the IMU pose as [x, y, z, rx, ry, rz] (world position, m;
    rotation about the world axes, rad); cov_cam: the same of the camera pose (much smaller
    while the extrinsic is uncertain: the tags see the camera). T_imu_cam_cov: of [d_pbc (IMU frame, m), d_phi (camera frame,
    rad)] with T_imu_cam <- (p + d_p, R Exp(d_phi)); zeros where not estimated.
    time_offset_s: td with t_imu = t_cam + td. landmarks: {tag * 4 + corner: {"tag",
    "corner", "P_w", "cov"}} of the tags that are not on a known board."""

    t0_ns: int
    stamps_ns: np.ndarray
    t_s: np.ndarray
    T_world_imu: np.ndarray
    T_world_cam: np.ndarray
    cov_pose: np.ndarray
    cov_cam: np.ndarray
    v_world: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    T_imu_cam: np.ndarray
    T_imu_cam_cov: np.ndarray
    time_offset_s: float
    time_offset_std_s: float
    flag_bits: np.ndarray
    landmarks: dict
    summary: dict
    options: VioOptions
    gravity_world: np.ndarray | None = None    # unit gravity direction in the world (boards') frame
    gravity_cov: np.ndarray | None = None      # its 3 x 3 covariance (rank 2; zeros when held level)

    @property
    def board_tilt_deg(self) -> float:
        """The angle between the boards' -z and gravity."""
        return float(np.rad2deg(np.arccos(np.clip(-self.gravity_world[2], -1.0, 1.0))))

    @property
    def flags(self) -> list[str]:
        """Per frame: 'ok', or the names of its flags joined by '|'."""
        return [flag_names(int(b)) for b in self.flag_bits]

    @property
    def supported(self) -> np.ndarray:
        """Frames with an estimate that the data support (no not_supported / out_of_order /
        not_initialised flag, finite pose)."""
        return ((self.flag_bits & UNSUPPORTED) == 0) & np.all(np.isfinite(self.T_world_imu[:, :3, 3]), axis=1)

    @property
    def estimated(self) -> np.ndarray:
        return np.all(np.isfinite(self.T_world_imu[:, :3, 3]), axis=1)

    @property
    def stamps_imu_s(self) -> np.ndarray:
        """State times as seconds since 1970 on the IMU clock (the TUM files' t)."""
        return self.t0_ns * 1e-9 + self.t_s

    @property
    def extrinsic_std(self) -> tuple[np.ndarray, np.ndarray]:
        """(translation std (3,) m, rotation std (3,) rad) of the extrinsic estimate."""
        s = np.sqrt(np.clip(np.diag(self.T_imu_cam_cov), 0, None))
        return s[:3], s[3:]


def flag_names(bits: int) -> str:
    names = [n for n in FLAGS if bits & FLAG_BITS[n]]
    return "|".join(names) if names else "ok"


# ------------------------------------------------------------------------------------
# SO(3) shorthands of this module (the maps themselves: robots.transforms)


def _log_any(R: np.ndarray) -> np.ndarray:
    """Log of one rotation: the series below 10 degrees, the general form above."""
    return so3_log_small(R) if R[0, 0] + R[1, 1] + R[2, 2] > 2.97 else so3_log(R)


def _rot_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """sin |Log(R_a^T R_b)| (the angle, for the small angles it is used on)."""
    return np.linalg.norm(vee(np.swapaxes(R_a, -1, -2) @ R_b), axis=-1)


# ------------------------------------------------------------------------------------
# frames and IMU factors


def _pnp(obs: FrameObservations) -> np.ndarray | None:
    """T_world_cam of a frame from its known corners (normalised coordinates), or None."""
    m = obs.known
    if m.sum() < 8:
        return None
    return solve_pnp(obs.P_w[m], obs.z[m], np.eye(3), None, refine="iterative")


@dataclass
class _Frame:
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
        self.kP, self.kz, self.kvel, self.kS = o.P_w[m], o.z[m], o.vel[m], o.D[m] / self.sigma
        u = ~m
        self.ukeys, self.uz, self.uvel, self.uD = o.keys()[u], o.z[u], o.vel[u], o.D[u]
        self.uS = self.uD / self.sigma

    @property
    def n_known(self) -> int:
        return 0 if self.kP is None else len(self.kP)


@dataclass
class _ImuFactor:
    pre: Preintegrated
    sqrt_info: np.ndarray
    inflation: np.ndarray | None   # 9 x 9 added to the preintegration covariance
    flags: int = 0


def _inflate(pre: Preintegrated, inflation: np.ndarray | None) -> Preintegrated:
    return pre if inflation is None else replace(pre, cov=pre.cov + inflation)


def _stack_pre(pres: list[Preintegrated]) -> Preintegrated:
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
class _ImuStream:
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
    def from_log(cls, log, options: VioOptions) -> "_ImuStream":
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

    def factors(self, times: np.ndarray, bg, ba) -> list[_ImuFactor]:
        """IMU factors of the consecutive intervals of ``times`` (one batched preintegration)."""
        times = np.asarray(times, dtype=float)
        lo = max(int(np.searchsorted(self.t, times[0], side="right")) - 1, 0)
        hi = int(np.searchsorted(self.t, times[-1], side="left")) + 1
        pre = preintegrate_intervals(self.t[lo:hi], self.gyro[lo:hi], self.accel[lo:hi], times, bg, ba, self.noise)
        out = []
        cov = pre.cov.copy()
        infl = []
        flags = []
        for k in range(len(pre)):
            f, x = self._quality(times[k], times[k + 1], float(pre.max_sample_gap[k]), float(pre.dt[k]))
            flags.append(f)
            infl.append(x)
            if x is not None:
                cov[k] = cov[k] + x
        L = imu_sqrt_information(replace(pre, cov=cov))
        for k in range(len(pre)):
            out.append(_ImuFactor(pre[k], L[k], infl[k], flags[k]))
        return out

    def factor(self, t_i: float, t_j: float, bg, ba) -> _ImuFactor:
        return self.factors(np.array([t_i, t_j]), bg, ba)[0]

    def _quality(self, t_i, t_j, gap, dt):
        flags = 0
        missing = 0.0
        if gap > self.max_gap:
            flags |= FLAG_BITS["imu_gap"]
            missing += gap - self.period
        lo, hi = t_i - self.period, t_j + self.period
        n_sat = int(np.count_nonzero((self.saturated_t > lo) & (self.saturated_t < hi)))
        if n_sat:
            flags |= FLAG_BITS["imu_saturated"]
            missing += n_sat * self.period
        n_rem = int(np.count_nonzero((self.removed_t > lo) & (self.removed_t < hi)))
        if n_rem:
            flags |= FLAG_BITS["imu_gap"]
            missing += n_rem * self.period
        if missing <= 0:
            return flags, None
        T = min(missing, dt)
        sa, sg = self.options.imu_gap_accel_sigma, self.options.imu_gap_gyro_sigma
        inflation = np.zeros((9, 9))
        inflation[0:3, 0:3] = np.eye(3) * (sa * T * dt) ** 2
        inflation[3:6, 3:6] = np.eye(3) * (sa * T) ** 2
        inflation[6:9, 6:9] = np.eye(3) * (sg * T) ** 2
        return flags, inflation


# ------------------------------------------------------------------------------------
# the window


class _Rows:
    """Named arrays with one row per window frame (or per IMU factor), in preallocated
    buffers: attribute access gives the view of the rows in use."""

    def __init__(self, capacity: int, **shapes):
        object.__setattr__(self, "_shapes", shapes)
        object.__setattr__(self, "_n", 0)
        object.__setattr__(self, "_buf", {k: np.zeros((capacity,) + s, dtype=bool if k == "valid" else float)
                                          for k, s in shapes.items()})

    def __getattr__(self, k):
        try:
            return self._buf[k][:self._n]
        except KeyError:
            raise AttributeError(k) from None

    def __setattr__(self, k, value):
        self._buf[k][:self._n] = value

    def __len__(self):
        return self._n

    def append(self, **values):
        n = self._n
        if n == len(next(iter(self._buf.values()))):
            for k in self._buf:
                b = self._buf[k]
                self._buf[k] = np.concatenate([b, np.zeros_like(b)])
        for k, b in self._buf.items():
            b[n] = values[k] if k in values else 0
        object.__setattr__(self, "_n", n + 1)

    def delete(self, i: int):
        n = self._n
        for b in self._buf.values():
            b[i:n - 1] = b[i + 1:n]
        object.__setattr__(self, "_n", n - 1)


class _Window:
    """States, factors and prior of the sliding window, and the normal equations over them."""

    def __init__(self, options: VioOptions, gravity: np.ndarray):
        self.o = options
        # gravity in the boards' (world) frame: R_g (0, 0, -g); R_g <- R_g Exp([a, b, 0]) tilts it
        # (a rotation about the level z leaves it as it is: 2 degrees of freedom)
        self.g_level = np.array([0.0, 0.0, -float(np.linalg.norm(gravity))])
        self.R_g = np.eye(3)
        self.frames: list[_Frame] = []
        cap = options.window + 3
        self.x = _Rows(cap, p=(3,), R=(3, 3), v=(3,), ba=(3,), bg=(3,))
        # visual quadratic of each frame's known corners at its linearisation point
        # visual quadratic of each frame's known corners, in camera-pose coordinates
        # [d_p_wc (world), d_psi (camera, right), d_td] at its linearisation point
        self.vis = _Rows(cap, valid=(), pc0=(3,), Rc0=(3, 3), td0=(), H=(7, 7), g=(7,), c=())
        # IMU quadratic of each factor (k, k + 1) at its linearisation point
        self.factors: list[_ImuFactor] = []
        self.imu = _Rows(cap, valid=(), pi0=(3,), Ri0=(3, 3), vi0=(3,), bai0=(3,), bgi0=(3,), pj0=(3,), Rj0=(3, 3),
                         vj0=(3,), baj0=(3,), bgj0=(3,), Rg0=(3, 3), H=(32, 32), g=(32,), c=())
        self.p_bc = np.zeros(3)
        self.R_bc = np.eye(3)
        self.td = 0.0
        # the extrinsic's first estimate: every visual Jacobian is evaluated there (set_fej)
        self.p_bc_fej = np.zeros(3)
        self.R_bc_fej = np.eye(3)
        self.lm_keys: list[int] = []
        self.L = np.zeros((0, 3))
        self.prior = MarginalPrior()
        self._lm_cache = None
        # state epoch: bumped by every move; the staleness of the cached quadratics was last
        # checked for the whole window at these epochs (only new entries can be stale since)
        self._epoch = 0
        self._vis_epoch = -1
        self._imu_epoch = -1
        self.fixed = np.zeros(GLOBAL_DIM, bool)
        self.fixed[:6] = not options.estimate_extrinsic
        self.fixed[6] = not options.estimate_time_offset
        self.fixed[GRAV] = not options.estimate_gravity

    @property
    def gravity(self) -> np.ndarray:
        return self.R_g @ self.g_level

    def set_gravity(self, g_world: np.ndarray):
        """R_g from a gravity direction in the boards' frame (the smallest rotation from level)."""
        u = np.asarray(g_world, float) / np.linalg.norm(g_world)
        axis = np.cross([0.0, 0.0, -1.0], u)
        s_, c = np.linalg.norm(axis), -u[2]
        self.R_g = np.eye(3) if s_ < 1e-12 else so3_exp(axis / s_ * np.arctan2(s_, c))

    def gravity_jacobian(self) -> np.ndarray:
        """d gravity / d [a, b] (3, 2) at the current tilt."""
        return -(self.R_g @ skew(self.g_level))[:, :2]

    # --- layout ---------------------------------------------------------------------
    @property
    def W(self) -> int:
        return len(self.frames)

    @property
    def g0(self) -> int:
        return FRAME_DIM * self.W

    @property
    def dim(self) -> int:
        return FRAME_DIM * self.W + GLOBAL_DIM + 3 * len(self.lm_keys)

    def set_fej(self):
        """Fix the extrinsic's linearisation point at its current value (its first estimate).

        First-estimate Jacobians (Huang, Mourikis, Roumeliotis): at rest the extrinsic is not
        observable (it trades with the body pose: only the camera pose is seen), so every
        factor that the prior absorbs must be linearised at the same extrinsic, or the
        marginalised prior gains information the problem does not have (measured on the
        reference cell: 1.2-2.4 mm of extrinsic std after one static second instead of the
        prior's 4.9 mm, and the estimate wandering by mm). Residuals use the current value."""
        self.p_bc_fej = self.p_bc.copy()
        self.R_bc_fej = self.R_bc.copy()

    def slot_of(self, index: int) -> int:
        for s, f in enumerate(self.frames):
            if f.index == index:
                return s
        raise KeyError(index)

    def block(self, key) -> tuple[int, int]:
        if key == "ext":
            return self.g0, 6
        if key == "td":
            return self.g0 + 6, 1
        if key == "grav":
            return self.g0 + GRAV.start, 2
        kind, ident = key
        if kind == "f":
            return FRAME_DIM * self.slot_of(ident), FRAME_DIM
        return self.g0 + GLOBAL_DIM + 3 * self.lm_keys.index(ident), 3

    def value(self, key):
        if key == "ext":
            return (self.p_bc.copy(), self.R_bc.copy())
        if key == "td":
            return self.td
        if key == "grav":
            return self.R_g.copy()
        kind, ident = key
        if kind == "f":
            s = self.slot_of(ident)
            x = self.x
            return (x.p[s].copy(), x.R[s].copy(), x.v[s].copy(), x.ba[s].copy(), x.bg[s].copy())
        return self.L[self.lm_keys.index(ident)].copy()

    def boxminus(self, key, x0) -> np.ndarray:
        x = self.value(key)
        if key == "ext":
            return np.concatenate([x[0] - x0[0], _log_any(x0[1].T @ x[1])])
        if key == "td":
            return np.array([x - x0])
        if key == "grav":
            return _log_any(x0.T @ x)[:2]
        if key[0] == "f":
            return np.concatenate([x[0] - x0[0], _log_any(x0[1].T @ x[1]), x[2] - x0[2], x[3] - x0[3], x[4] - x0[4]])
        return x - x0

    # --- membership -----------------------------------------------------------------
    def append(self, frame: _Frame, p, v, R, ba, bg, factor: _ImuFactor | None):
        if self.frames:
            self.factors.append(factor)
            self.imu.append()
        self.frames.append(frame)
        self.x.append(p=p, R=R, v=v, ba=ba, bg=bg)
        self.vis.append()
        self._lm_cache = None

    def remove(self, s: int):
        """Remove frame s (its IMU factors are the caller's business)."""
        del self.frames[s]
        self.x.delete(s)
        self.vis.delete(s)
        self._lm_cache = None

    def set_factor(self, k: int, factor: _ImuFactor):
        self.factors[k] = factor
        self.imu.valid[k] = False

    def delete_factor(self, k: int):
        del self.factors[k]
        self.imu.delete(k)

    def add_landmark(self, key: int, P: np.ndarray, H_block: np.ndarray):
        self.lm_keys.append(key)
        self.L = np.vstack([self.L, P[None]])
        self.prior.add_block(("l", key), 3, P.copy(), H_block)
        self._lm_cache = None

    def remove_landmarks(self, keys: list[int]):
        if not keys:
            return
        keep = [i for i, k in enumerate(self.lm_keys) if k not in keys]
        self.lm_keys = [self.lm_keys[i] for i in keep]
        self.L = self.L[keep]
        self._lm_cache = None

    def _landmark_obs(self):
        """Landmark corners of the window frames, stacked."""
        if self._lm_cache is not None:
            return self._lm_cache
        index = {k: i for i, k in enumerate(self.lm_keys)}
        ls, li, lz, lv, lS, lt = [], [], [], [], [], []
        if index:
            for s, f in enumerate(self.frames):
                hit = np.array([int(k) in index for k in f.ukeys], bool)
                if hit.any():
                    ls.append(np.full(int(hit.sum()), s))
                    li.append(np.array([index[int(k)] for k in f.ukeys[hit]], int))
                    lz.append(f.uz[hit])
                    lv.append(f.uvel[hit])
                    lS.append(f.uS[hit])
                    lt.append(np.full(int(hit.sum()), f.td_ref))
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros((0,) + shape)  # noqa: E731
        self._lm_cache = dict(slot=cat(ls, ()).astype(int), idx=cat(li, ()).astype(int), z=cat(lz, (2,)),
                              vel=cat(lv, (2,)), S=cat(lS, (2, 2)), td_ref=cat(lt, ()))
        return self._lm_cache

    def landmarks_seen(self, slots) -> list[int]:
        if not self.lm_keys:
            return []
        seen = set()
        for s in slots:
            seen.update(int(k) for k in self.frames[s].ukeys)
        return [k for k in self.lm_keys if k in seen]

    # --- residuals (exact) ------------------------------------------------------------
    def visual_residuals(self, s: int) -> np.ndarray:
        """Whitened residuals (n, 2) of frame s's known-board corners at the current state."""
        f = self.frames[s]
        n = f.n_known
        if n == 0:
            return np.zeros((0, 2))
        x = self.x
        return camera_residual(np.broadcast_to(x.p[s], (n, 3)), np.broadcast_to(x.R[s], (n, 3, 3)), self.p_bc,
                               self.R_bc, self.td, f.kP, f.kz, f.kvel, np.full(n, f.td_ref), f.kS)

    def imu_residuals(self, fi: np.ndarray) -> np.ndarray:
        """Whitened residuals (m, 15) of the IMU factors fi (frame fi to fi + 1) at the current state."""
        x = self.x
        pre = _stack_pre([self.factors[k].pre for k in fi])
        L = np.stack([self.factors[k].sqrt_info for k in fi])
        i, j = fi, fi + 1
        r, _, _ = whitened(pre, ImuState(x.p[i], x.v[i], x.R[i], x.ba[i], x.bg[i]),
                           ImuState(x.p[j], x.v[j], x.R[j], x.ba[j], x.bg[j]), self.gravity, L)
        return r

    # --- linearisation --------------------------------------------------------------
    def camera_poses(self, slots) -> tuple[np.ndarray, np.ndarray]:
        """(p_wc (m, 3), R_wc (m, 3, 3)) of window frames under the current extrinsic."""
        x = self.x
        return x.p[slots] + x.R[slots] @ self.p_bc, x.R[slots] @ self.R_bc

    def _stale_visual(self, slots: np.ndarray) -> np.ndarray:
        """The slots whose visual quadratic must be (re)computed: new, or the camera moved
        (the residual depends on the camera pose and td only, and is linear in td)."""
        o, vis = self.o, self.vis
        nk = np.array([self.frames[s].n_known for s in slots])
        slots = slots[nk > 0]
        if not len(slots):
            return slots
        valid = vis.valid[slots]
        stale = ~valid
        if valid.any() and self._vis_epoch != self._epoch:
            p_wc, R_wc = self.camera_poses(slots)
            stale |= ((np.linalg.norm(p_wc - vis.pc0[slots], axis=1) > o.relinearize_m)
                      | (_rot_angle(vis.Rc0[slots], R_wc) > o.relinearize_rad))
        return slots[stale]

    def camera_map(self, R_wc: np.ndarray) -> np.ndarray:
        """M (m, 7, 13): the camera-pose-and-td perturbation [d_p_wc, d_psi, d_td] of a frame
        as a linear map of [d_p, d_theta (body), d_pbc, d_phi (extrinsic), d_td]:

            d_p_wc = d_p - R [p_bc]x d_theta + R d_pbc,   d_psi = R_bc^T d_theta + d_phi

        evaluated at the first-estimate extrinsic and the body rotation R = R_wc R_bc^T it
        implies (first-estimate Jacobians, see set_fej): every factor of every frame sees
        the same null space (body and extrinsic moving together, the camera still), at every
        time, whatever the estimate does along it meanwhile."""
        m = len(R_wc)
        R_lin = R_wc @ self.R_bc_fej.T
        M = np.zeros((m, 7, 13))
        M[:, 0:3, 0:3] = np.eye(3)
        M[:, 0:3, 3:6] = -R_lin @ skew(self.p_bc_fej)
        M[:, 0:3, 6:9] = R_lin
        M[:, 3:6, 3:6] = self.R_bc_fej.T
        M[:, 3:6, 9:12] = np.eye(3)
        M[:, 6, 12] = 1.0
        return M

    def _stale_imu(self, fi: np.ndarray) -> np.ndarray:
        """The IMU factors to re-linearise. The residual is linear in p, v, b_a, b_g given the
        rotations; what is nonlinear is its dependence on the relative rotation R_i^T R_j and
        (through the rotation Jacobians) on the relative displacement, both of which the IMU
        pins to micro-units, while the absolute attitude enters only through gravity and
        the commutator with the interval's rotation (second order: ~g dt theta^2, theta^2 w dt).
        So: tight thresholds on the relative motion, a loose one on the common rotation (the
        whole window turns when the extrinsic estimate does, the camera held by the tags)."""
        if not len(fi):
            return fi
        o, x, q = self.o, self.x, self.imu
        valid = q.valid[fi]
        stale = ~valid
        if valid.any() and self._imu_epoch != self._epoch:
            i, j = fi, fi + 1
            m, r = o.relinearize_m, o.relinearize_rad
            rel0 = np.swapaxes(q.Ri0[fi], 1, 2) @ q.Rj0[fi]
            rel = np.swapaxes(x.R[i], 1, 2) @ x.R[j]
            stale |= ((_rot_angle(rel0, rel) > r)                                       # relative rotation
                      | (_rot_angle(q.Ri0[fi], x.R[i]) > 5 * r)                          # common rotation
                      | (np.linalg.norm((x.p[j] - x.p[i]) - (q.pj0[fi] - q.pi0[fi]), axis=1) > m)
                      | (np.linalg.norm(x.v[i] - q.vi0[fi], axis=1) > 100 * m)
                      | (np.linalg.norm(x.bg[i] - q.bgi0[fi], axis=1) > 5 * r)
                      | (_rot_angle(q.Rg0[fi], np.broadcast_to(self.R_g, (len(fi), 3, 3))) > 5 * r))  # tilt
        return fi[stale]

    def exact_quadratic(self) -> bool:
        """True when every factor's quadratic is current (no state moved past the
        re-linearisation thresholds, no landmark term): the Gauss-Newton model is then the
        cost itself to second order, and a step on it needs no new linearisation."""
        W = self.W
        if len(self._landmark_obs()["slot"]) or len(self._stale_visual(np.arange(W))):
            return False
        if len(self._stale_imu(np.arange(len(self.factors)))):
            return False
        self._vis_epoch = self._imu_epoch = self._epoch
        return True

    def _refresh_visual(self, slots: np.ndarray):
        o, vis = self.o, self.vis
        todo = self._stale_visual(slots)
        if not len(todo):
            return
        fr = [self.frames[s] for s in todo]
        counts = np.array([f.n_known for f in fr])
        rep = np.repeat(np.arange(len(todo)), counts)
        p_wc, R_wc = self.camera_poses(todo)
        # the camera pose as the "body" with an identity extrinsic: Jacobians w.r.t. the camera pose
        J = camera_jacobians(p_wc[rep], R_wc[rep], np.zeros(3), np.eye(3), self.td,
                             np.concatenate([f.kP for f in fr]), np.concatenate([f.kz for f in fr]),
                             np.concatenate([f.kvel for f in fr]), np.repeat([f.td_ref for f in fr], counts),
                             np.concatenate([f.kS for f in fr]))
        k = o.huber_threshold
        w = huber_sqrt_weights(J.r, k)
        cost = huber_cost(J.r, k)
        A = np.concatenate([J.pose, J.td[:, :, None]], axis=2) * w[:, None, None]
        r = J.r * w[:, None]
        ends = np.cumsum(counts)
        for s, a, b in zip(todo, ends - counts, ends):
            Af = A[a:b].reshape(-1, 7)
            vis.H[s] = Af.T @ Af
            vis.g[s] = Af.T @ r[a:b].ravel()
            vis.c[s] = float(cost[a:b].sum())
        vis.pc0[todo] = p_wc
        vis.Rc0[todo] = R_wc
        vis.td0[todo] = self.td
        vis.valid[todo] = True

    def _refresh_imu(self, fi: np.ndarray):
        x, q = self.x, self.imu
        todo = self._stale_imu(fi)
        if not len(todo):
            return
        pre = _stack_pre([self.factors[k].pre for k in todo])
        L = np.stack([self.factors[k].sqrt_info for k in todo])
        i, j = todo, todo + 1
        xi = ImuState(x.p[i], x.v[i], x.R[i], x.ba[i], x.bg[i])
        xj = ImuState(x.p[j], x.v[j], x.R[j], x.ba[j], x.bg[j])
        r, Ji, Jj = whitened(pre, xi, xj, self.gravity, L)
        # gravity enters r_p as -1/2 R_i^T g dt^2 and r_v as -R_i^T g dt (imu_residual)
        dt = np.asarray(pre.dt, float)[:, None, None]
        RiT_G = np.swapaxes(x.R[i], 1, 2) @ self.gravity_jacobian()
        Jg = L[:, :, 0:3] @ (-0.5 * dt ** 2 * RiT_G) + L[:, :, 3:6] @ (-dt * RiT_G)       # (m, 15, 2)
        J = np.concatenate([Ji[..., PERM], Jj[..., PERM], Jg], axis=2)        # (m, 15, 32)
        JT = np.swapaxes(J, 1, 2)
        q.H[todo] = JT @ J
        q.g[todo] = np.einsum("nij,nj->ni", JT, r)
        q.c[todo] = np.sum(r * r, axis=1)
        q.pi0[todo], q.Ri0[todo], q.vi0[todo], q.bai0[todo], q.bgi0[todo] = x.p[i], x.R[i], x.v[i], x.ba[i], x.bg[i]
        q.pj0[todo], q.Rj0[todo], q.vj0[todo], q.baj0[todo], q.bgj0[todo] = x.p[j], x.R[j], x.v[j], x.ba[j], x.bg[j]
        q.Rg0[todo] = self.R_g
        q.valid[todo] = True

    def _visual_terms(self, sv: np.ndarray):
        """(Hv (m, 13, 13), gv (m, 13), cost) of the visual quadratics of slots sv (valid
        caches) at the current state, over [d_p, d_theta of the frame, the 7 globals]."""
        vis = self.vis
        p_wc, R_wc = self.camera_poses(sv)
        d = np.concatenate([p_wc - vis.pc0[sv], so3_log_small(np.swapaxes(vis.Rc0[sv], 1, 2) @ R_wc),
                            (self.td - vis.td0[sv])[:, None]], axis=1)
        Hc = vis.H[sv]
        Hd = np.einsum("nij,nj->ni", Hc, d)
        cost = float(np.sum(vis.c[sv]) + np.sum(d * (2.0 * vis.g[sv] + Hd)))
        M = self.camera_map(R_wc)       # current camera rotations: one null space for all frames
        MT = np.swapaxes(M, 1, 2)
        return MT @ Hc @ M, np.einsum("nij,nj->ni", MT, vis.g[sv] + Hd), cost

    def _imu_terms(self, fi: np.ndarray):
        """(Hq (m, 32, 32), gq (m, 32), cost) of the IMU quadratics fi at the current state, over
        [frame i (15), frame i + 1 (15), the gravity tilt (2)]."""
        x, q = self.x, self.imu
        i, j = fi, fi + 1
        d = np.concatenate([x.p[i] - q.pi0[fi], so3_log_small(np.swapaxes(q.Ri0[fi], 1, 2) @ x.R[i]), x.v[i] - q.vi0[fi],
                            x.ba[i] - q.bai0[fi], x.bg[i] - q.bgi0[fi],
                            x.p[j] - q.pj0[fi], so3_log_small(np.swapaxes(q.Rj0[fi], 1, 2) @ x.R[j]), x.v[j] - q.vj0[fi],
                            x.ba[j] - q.baj0[fi], x.bg[j] - q.bgj0[fi],
                            so3_log_small(np.swapaxes(q.Rg0[fi], 1, 2) @ self.R_g)[:, :2]], axis=1)
        Hq = q.H[fi]
        Hd = np.einsum("nij,nj->ni", Hq, d)
        cost = float(np.sum(q.c[fi]) + np.sum(d * (2.0 * q.g[fi] + Hd)))
        return Hq, q.g[fi] + Hd, cost

    def _landmark_terms(self, slots: np.ndarray):
        """(A (n, 2, 16) weighted Jacobians, r (n, 2) weighted residuals, window indices
        (n, 16), cost) of the landmark corners seen from ``slots`` (exact, every time)."""
        lm = self._landmark_obs()
        sel = np.isin(lm["slot"], slots)
        if not sel.any():
            return None
        s = lm["slot"][sel]
        li = lm["idx"][sel]
        args = (self.L[li], lm["z"][sel], lm["vel"][sel], lm["td_ref"][sel], lm["S"][sel])
        p_wc, R_wc = self.camera_poses(s)
        J = camera_jacobians(p_wc, R_wc, np.zeros(3), np.eye(3), self.td, *args)
        k = self.o.huber_threshold
        w = huber_sqrt_weights(J.r, k)
        Jc = np.concatenate([J.pose, J.td[:, :, None]], axis=2) @ self.camera_map(R_wc)   # (n, 2, 13)
        A = np.concatenate([Jc, J.point], axis=2) * w[:, None, None]
        g0 = self.g0
        idx = np.concatenate([FRAME_DIM * s[:, None] + np.arange(6)[None], np.broadcast_to(g0 + np.arange(7), (len(s), 7)),
                              g0 + GLOBAL_DIM + 3 * li[:, None] + np.arange(3)[None]], axis=1)
        return A, J.r * w[:, None], idx, float(huber_cost(J.r, k).sum())

    def linearize(self, slots=None, factors=None, prior: bool = True):
        """(H, g, cost) of the window's cost at the current state (cost = ||r||^2, H = J^T J,
        g = J^T r): all terms, or the visual terms of ``slots``, the IMU factors ``factors``
        and the prior."""
        W = self.W
        slots = np.arange(W) if slots is None else np.asarray(slots, int)
        fi = np.arange(len(self.factors)) if factors is None else np.asarray(factors, int)
        self._refresh_visual(slots)
        self._refresh_imu(fi)
        if len(slots) == W:
            self._vis_epoch = self._epoch
        if len(fi) == len(self.factors):
            self._imu_epoch = self._epoch
        N, F, g0 = self.dim, FRAME_DIM * W, self.g0
        H = np.zeros((N, N))
        g = np.zeros(N)
        cost = 0.0
        Hb = H[:F, :F].reshape(W, FRAME_DIM, W, FRAME_DIM)
        gb = g[:F].reshape(W, FRAME_DIM)
        # visual quadratics (known-board corners)
        sv = slots[self.vis.valid[slots]]
        if len(sv):
            Hv, gv, c = self._visual_terms(sv)
            cost += c
            Hb[sv, 0:6, sv, 0:6] += Hv[:, :6, :6]
            H[:F, g0:g0 + 7].reshape(W, FRAME_DIM, 7)[sv, 0:6, :] += Hv[:, :6, 6:]
            H[g0:g0 + 7, :F].reshape(7, W, FRAME_DIM)[:, sv, 0:6] += np.swapaxes(Hv[:, 6:, :6], 0, 1)
            H[g0:g0 + 7, g0:g0 + 7] += Hv[:, 6:, 6:].sum(axis=0)
            gb[sv, 0:6] += gv[:, :6]
            g[g0:g0 + 7] += gv[:, 6:].sum(axis=0)
        # landmark corners (exact every time: few)
        if len(self._landmark_obs()["slot"]):
            t = self._landmark_terms(slots)
            if t is not None:
                A, r, idx, c = t
                cost += c
                vals = np.einsum("nki,nkj->nij", A, A)
                flat = (idx[:, :, None] * N + idx[:, None, :]).ravel()
                H += np.bincount(flat, vals.ravel(), minlength=N * N).reshape(N, N)
                g += np.bincount(idx.ravel(), np.einsum("nki,nk->ni", A, r).ravel(), minlength=N)
        # IMU quadratics
        if len(fi):
            Hq, gq, c = self._imu_terms(fi)
            cost += c
            i, j = fi, fi + 1
            Hb[i, :, i, :] += Hq[:, :15, :15]
            Hb[i, :, j, :] += Hq[:, :15, 15:30]
            Hb[j, :, i, :] += Hq[:, 15:30, :15]
            Hb[j, :, j, :] += Hq[:, 15:30, 15:30]
            np.add.at(gb, i, gq[:, :15])
            np.add.at(gb, j, gq[:, 15:30])
            # the gravity tilt: its cross terms with the frames, its own block
            gg = g0 + np.arange(GRAV.start, GRAV.stop)
            cross = np.zeros((W, FRAME_DIM, 2))
            np.add.at(cross, i, Hq[:, :15, 30:])
            np.add.at(cross, j, Hq[:, 15:30, 30:])
            H[:F, gg] += cross.reshape(F, 2)
            H[gg, :F] += cross.reshape(F, 2).T
            H[np.ix_(gg, gg)] += Hq[:, 30:, 30:].sum(axis=0)
            g[gg] += gq[:, 30:].sum(axis=0)
        # prior
        if prior and self.prior.keys:
            idx, d = self.prior_offsets()
            Hp, gp, cp = self.prior.evaluate(d)
            H[np.ix_(idx, idx)] += Hp
            g[idx] += gp
            cost += cp
        return H, g, cost

    def prior_offsets(self):
        idx, d = [], []
        for key in self.prior.keys:
            o, n = self.block(key)
            idx.append(np.arange(o, o + n))
            d.append(self.boxminus(key, self.prior.x0[key]))
        return np.concatenate(idx), np.concatenate(d)

    # --- update ---------------------------------------------------------------------
    def snapshot(self):
        x = self.x
        return (x.p.copy(), x.v.copy(), x.R.copy(), x.ba.copy(), x.bg.copy(), self.p_bc.copy(), self.R_bc.copy(),
                self.td, self.L.copy(), self.R_g.copy())

    def restore(self, snap):
        x = self.x
        x.p, x.v, x.R, x.ba, x.bg, self.p_bc, self.R_bc, self.td, self.L, self.R_g = snap
        self._epoch += 1

    def retract(self, dx: np.ndarray):
        W, x = self.W, self.x
        F = dx[:FRAME_DIM * W].reshape(W, FRAME_DIM)
        x.p = x.p + F[:, 0:3]
        x.R = x.R @ so3_exp(F[:, 3:6])
        x.v = x.v + F[:, 6:9]
        x.ba = x.ba + F[:, 9:12]
        x.bg = x.bg + F[:, 12:15]
        gx = dx[self.g0:self.g0 + GLOBAL_DIM]
        self.p_bc = self.p_bc + gx[:3]
        self.R_bc = self.R_bc @ so3_exp(gx[3:6])
        self.td = self.td + float(gx[6])
        self.R_g = self.R_g @ so3_exp(np.array([gx[7], gx[8], 0.0]))
        if self.lm_keys:
            self.L = self.L + dx[self.g0 + GLOBAL_DIM:].reshape(-1, 3)
        self._epoch += 1

    def fix(self, H, g):
        """Hold the globals that are not estimated: identity rows, zero gradient."""
        fixed = np.nonzero(self.fixed)[0] + self.g0
        if len(fixed):
            H[fixed, :] = 0.0
            H[:, fixed] = 0.0
            H[fixed, fixed] = 1.0
            g[fixed] = 0.0
        return H, g

    @staticmethod
    def factorize(H):
        try:
            return scipy.linalg.cho_factor(H + np.diag(1e-12 * np.diag(H) + 1e-15), check_finite=False)
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            return None

    def solve(self):
        """LM on the window. Returns (iterations, final cost, Cholesky factor of H at the
        final state: for the covariances)."""
        H, g, cost = self.linearize()
        H, g = self.fix(H, g)
        lam = 1e-10
        its = 0
        factor = None
        fresh = False          # factor is of the current H (up to the tiny damping)
        for _ in range(self.o.max_iterations):
            try:
                factor = scipy.linalg.cho_factor(H + np.diag(lam * np.diag(H) + 1e-15), check_finite=False)
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                lam = max(lam * 100.0, 1e-6)
                factor = None
                continue
            fresh = lam <= 1e-8
            dx = -scipy.linalg.cho_solve(factor, g, check_finite=False)
            pred = -float(g @ dx)
            if not np.isfinite(pred) or pred < self.o.stop_decrease:
                break
            snap = self.snapshot()
            self.retract(dx)
            its += 1
            if fresh and self.exact_quadratic():
                break          # a Gauss-Newton step on the exact quadratic: converged, H unchanged
            H2, g2, cost2 = self.linearize()
            if cost2 <= cost:
                H, g = self.fix(H2, g2)
                cost = cost2
                lam = max(lam / 10.0, 1e-10)
                fresh = False
            else:
                self.restore(snap)
                lam = max(lam * 10.0, 1e-6)
                fresh = False
        if not fresh or factor is None:
            factor = self.factorize(H)
        return its, cost, factor

    def covariance(self, factor, index, length: int | None = None) -> np.ndarray:
        """Marginal covariance of the window indices ``index`` (an array, or a start with
        ``length``) from the Cholesky factor of the window's information matrix."""
        idx = np.arange(index, index + length) if length is not None else np.asarray(index, int)
        if factor is None:
            return np.full((len(idx), len(idx)), np.nan)
        E = np.zeros((self.dim, len(idx)))
        E[idx, np.arange(len(idx))] = 1.0
        C = scipy.linalg.cho_solve(factor, E, check_finite=False)[idx]
        return 0.5 * (C + C.T)

    # --- marginalisation ------------------------------------------------------------
    def marginalize_oldest(self, n: int = 1) -> list[int]:
        """Schur the n oldest frames out of their factors (their corners, the IMU factors
        from them, the prior) into the new prior, linearised at the current values. The
        system is built over the blocks those factors touch only. Returns the landmarks no
        window frame sees any more."""
        n = min(n, self.W - 1)
        marg_keys = [("f", f.index) for f in self.frames[:n]]
        keep_keys = [k for k in self.prior.keys if k not in marg_keys]
        for k in ("ext", "td", "grav"):
            if k not in keep_keys:
                keep_keys.append(k)
        if ("f", self.frames[n].index) not in keep_keys:
            keep_keys.append(("f", self.frames[n].index))
        for k in self.landmarks_seen(range(n)):
            if ("l", k) not in keep_keys:
                keep_keys.append(("l", k))
        keys = marg_keys + keep_keys
        blocks = [self.block(k) for k in keys]                 # window (offset, size)
        local, o = {}, 0
        for k, (_, size) in zip(keys, blocks):
            local[k] = o
            o += size
        n_loc = o
        # window index -> local index, for the blocks involved
        to_local = np.full(self.dim, -1)
        for k, (wo, size) in zip(keys, blocks):
            to_local[wo:wo + size] = local[k] + np.arange(size)
        H = np.zeros((n_loc, n_loc))
        g = np.zeros(n_loc)
        slots0 = np.arange(n)
        self._refresh_visual(slots0)
        fi = np.arange(n)
        self._refresh_imu(fi)
        cost = 0.0
        sv = slots0[self.vis.valid[slots0]]
        if len(sv):
            Hv, gv, c = self._visual_terms(sv)
            cost += c
            for k, sl in enumerate(sv):
                idx = to_local[np.concatenate([FRAME_DIM * sl + np.arange(6), self.g0 + np.arange(7)])]
                H[np.ix_(idx, idx)] += Hv[k]
                g[idx] += gv[k]
        Hq, gq, c = self._imu_terms(fi)
        cost += c
        gg = self.g0 + np.arange(GRAV.start, GRAV.stop)
        for k in fi:
            idx = to_local[np.concatenate([FRAME_DIM * k + np.arange(2 * FRAME_DIM), gg])]
            H[np.ix_(idx, idx)] += Hq[k]
            g[idx] += gq[k]
        if len(self._landmark_obs()["slot"]):
            t = self._landmark_terms(slots0)
            if t is not None:
                A, r, widx, c = t
                idx = to_local[widx]
                vals = np.einsum("nki,nkj->nij", A, A)
                flat = (idx[:, :, None] * n_loc + idx[:, None, :]).ravel()
                H += np.bincount(flat, vals.ravel(), minlength=n_loc * n_loc).reshape(n_loc, n_loc)
                g += np.bincount(idx.ravel(), np.einsum("nki,nk->ni", A, r).ravel(), minlength=n_loc)
                cost += c
        if self.prior.keys:
            widx, d = self.prior_offsets()
            Hp, gp, cp = self.prior.evaluate(d)
            idx = to_local[widx]
            H[np.ix_(idx, idx)] += Hp
            g[idx] += gp
            cost += cp
        m = FRAME_DIM * n
        Hn, gn, cn = schur_complement(H, g, np.arange(m), np.arange(m, n_loc), cost)
        x0 = {k: self.value(k) for k in keep_keys}
        self.prior = MarginalPrior(keep_keys, [size for _, size in blocks[n:]], Hn, gn, cn, x0)
        for _ in range(n):
            self.delete_factor(0)
            self.remove(0)
        return [k for k in self.lm_keys if k not in self.landmarks_seen(range(self.W))]


# ------------------------------------------------------------------------------------
# initialisation


@dataclass
class _Init:
    index: int          # first frame of the window (position in the accepted list)
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    ba: np.ndarray
    bg: np.ndarray
    sigma_v: float
    sigma_ba: float
    sigma_bg: float
    static: bool
    td: float | None = None   # a moving start's aligned time offset
    gravity: np.ndarray | None = None   # the gravity vector in the world (boards') frame from the accelerometer


def _initialise(frames: list[_Frame], start: int, imu: _ImuStream, T_imu_cam: np.ndarray, options: VioOptions,
                model, gravity: np.ndarray) -> _Init | None:
    f0 = frames[start]
    if f0.obs.n_known_tags < options.min_init_tags or not imu.covers(f0.t):
        return None
    T_wc = _pnp(f0.obs)
    if T_wc is None:
        return None
    T_wb = T_wc @ invert_transform(T_imu_cam)
    R0, p0 = T_wb[:3, :3], T_wb[:3, 3]
    span = (imu.t >= f0.t) & (imu.t <= f0.t + options.init_static_s)
    if span.sum() < 5:
        return None
    gy, ac = imu.gyro[span], imu.accel[span]
    T_span = float(imu.t[span][-1] - imu.t[span][0]) + imu.period
    gyro_rms = float(np.sqrt(np.mean(np.sum((gy - gy.mean(0)) ** 2, axis=1))))
    accel_rms = float(np.sqrt(np.mean(np.sum((ac - ac.mean(0)) ** 2, axis=1))))
    static = gyro_rms < options.static_gyro_rad_s and accel_rms < options.static_accel_m_s2
    ext_rot_sigma = np.deg2rad(options.extrinsic_sigma_deg)
    g = float(np.linalg.norm(gravity))
    if static:
        bg = gy.mean(0)
        sigma_bg = float(max(3 * model.gyro_noise_density / np.sqrt(T_span), 1e-4))
        if options.estimate_gravity:   # at rest the specific force is -R^T g (+ the bias, told apart later)
            g_w = -R0 @ ac.mean(0)
            return _Init(start, p0, np.zeros(3), R0, np.zeros(3), bg, sigma_v=0.005, sigma_ba=model.accel_bias_sigma,
                         sigma_bg=sigma_bg, static=True, gravity=g_w / np.linalg.norm(g_w) * g)
        ba = ac.mean(0) - R0.T @ (-gravity)
        return _Init(start, p0, np.zeros(3), R0, ba, bg, sigma_v=0.005,
                     sigma_ba=float(np.hypot(g * ext_rot_sigma, 3 * model.accel_noise_density / np.sqrt(T_span))),
                     sigma_bg=sigma_bg, static=True)
    # moving: align PnP with the IMU over the next frames
    stamps, Rs, ps = [], [], []
    for f in frames[start:start + 4 * options.init_frames]:
        if len(stamps) >= options.init_frames:
            break
        if f.obs.n_known_tags < options.min_init_tags or not imu.covers(f.t):
            continue
        Tc = _pnp(f.obs)
        if Tc is None:
            continue
        Tb = Tc @ invert_transform(T_imu_cam)
        stamps.append(f.t - f.td_ref)          # camera stamp (IMU-clock seconds, no offset)
        Rs.append(Tb[:3, :3])
        ps.append(Tb[:3, 3])
    bg, v, td = np.zeros(3), np.zeros(3), float(options.time_offset_s)
    g_w = None
    if len(stamps) >= 3:
        bg, td = _align_rotations(np.asarray(stamps), Rs, imu, td, options)
        tt = np.asarray(stamps) + td
        V = np.stack([np.ones_like(tt), tt - tt[0], 0.5 * (tt - tt[0]) ** 2], axis=1)
        coef = np.linalg.lstsq(V, np.asarray(ps), rcond=None)[0]
        v = coef[1]
        if options.estimate_gravity:   # a_world = R f + g over the span: g = a - mean(R f)
            f = np.stack([np.interp(tt, imu.t, imu.accel[:, i]) for i in range(3)], axis=1)
            g_w = coef[2] - np.mean(np.einsum("nij,nj->ni", np.asarray(Rs), f), axis=0)
            g_w = g_w / np.linalg.norm(g_w) * g
    return _Init(start, p0, v, R0, np.zeros(3), bg, sigma_v=0.05 if len(stamps) >= 3 else 0.5,
                 sigma_ba=model.accel_bias_sigma * 2 + g * ext_rot_sigma,
                 sigma_bg=max(model.gyro_bias_sigma * 2, 1e-3), static=False, td=td, gravity=g_w)


def _align_rotations(stamps: np.ndarray, Rs: list, imu: _ImuStream, td: float, options: VioOptions):
    """Gyro bias and time offset from PnP rotations and the gyro (a moving start).

    Between frames k, k+1 the preintegrated rotation over [stamp_k + td, stamp_k+1 + td]
    should equal R_k^T R_k+1; to first order its error is J_R_bg d_bg + (w_k+1 - w_k) d_td
    (moving the interval by d_td adds the rate at its end and removes it at its start, w
    the bias-corrected body rate). Linear least squares, iterated; td only when the rate
    changes enough to tell it (a time offset is invisible at a constant rate)."""
    bg = np.zeros(3)
    for _ in range(4):
        times = stamps + td
        if times[0] < imu.t[0] or times[-1] > imu.t[-1]:
            break
        facs = imu.factors(times, bg, np.zeros(3))
        e = np.concatenate([so3_log(f.pre.dR.T @ Rs[k].T @ Rs[k + 1]) for k, f in enumerate(facs)])
        A = np.concatenate([f.pre.J_R_bg for f in facs])
        w = np.stack([np.array([np.interp(t, imu.t, imu.gyro[:, i]) for i in range(3)]) for t in times]) - bg
        dw = (w[1:] - w[:-1]).reshape(-1, 1)
        use_td = options.estimate_time_offset and float(np.sqrt(np.mean(dw ** 2))) > 5e-3
        A = np.concatenate([A, dw], axis=1) if use_td else A
        x = np.linalg.lstsq(A, e, rcond=None)[0]
        bg = bg + x[:3]
        if use_td:
            td = float(np.clip(td + x[3], td - 0.02, td + 0.02))
        if np.max(np.abs(x[:3])) < 1e-6 and (not use_td or abs(x[3]) < 1e-7):
            break
    return bg, td


# ------------------------------------------------------------------------------------
# landmarks (tags not on a known board)


def _triangulate(views: list, sigma: float, min_parallax_deg: float):
    """(point, information 3 x 3) of a corner from views [(R_wc, c_w, z, D)] with the
    camera poses held, or None (too little parallax, behind a camera, or inconsistent)."""
    Rs = np.stack([v[0] for v in views])
    cs = np.stack([v[1] for v in views])
    zs = np.stack([v[2] for v in views])
    Ss = np.stack([v[3] for v in views]) / sigma
    rays = np.einsum("nij,nj->ni", Rs, np.concatenate([zs, np.ones((len(zs), 1))], axis=1))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if np.rad2deg(np.arccos(np.clip((rays @ rays.T).min(), -1, 1))) < min_parallax_deg:
        return None
    M = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
    P = np.linalg.solve(M.sum(0), np.einsum("nij,nj->i", M, cs))
    for _ in range(5):  # Gauss-Newton on the whitened reprojection, poses held
        Pc = np.einsum("nji,nj->ni", Rs, P - cs)
        if np.any(Pc[:, 2] <= 0):
            return None
        iz = 1.0 / Pc[:, 2]
        r = np.einsum("nij,nj->ni", Ss, Pc[:, :2] * iz[:, None] - zs)
        dpi = np.zeros((len(zs), 2, 3))
        dpi[:, 0, 0] = iz
        dpi[:, 1, 1] = iz
        dpi[:, :, 2] = -Pc[:, :2] * (iz ** 2)[:, None]
        J = Ss @ dpi @ np.swapaxes(Rs, 1, 2)
        Hh = np.einsum("nki,nkj->ij", J, J)
        P = P - np.linalg.solve(Hh, np.einsum("nki,nk->i", J, r))
    if float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) * sigma > 2.0:   # px
        return None
    return P, Hh


# ------------------------------------------------------------------------------------
# the driver


def run_vio(log, options: VioOptions | None = None, progress: Callable[[str], None] | None = None,
            detections: list[dict] | None = None, cache_dir=None) -> VioResult:
    """Estimate the IMU (body) and camera poses at every camera frame of a EuRoC log.

    log: a ``compensation.io.euroc.EurocLog`` (camera, T_imu_cam prior, IMU, boards;
    stamps need not increase: frames that go back are skipped and flagged).
    detections: one {tag id: (4, 2) px} per frame (``frontend.detect_log``); None runs the
    detector (cached in ``cache_dir`` when given). progress: called with one-line messages.
    """
    return _Run(log, options or VioOptions(), progress, detections, cache_dir).result


class _Run:
    """One pass over a log: frames in, the window's estimates out (``result``)."""

    def __init__(self, log, o: VioOptions, progress, detections, cache_dir):
        self.log, self.o = log, o
        self.say = progress or (lambda _m: None)
        n = len(log.cam_stamps_ns)
        self.det_stats = {}
        if detections is None:
            detections, self.det_stats = detect_log(log, o.frontend, cache_dir=cache_dir, progress=self.say)
        if len(detections) != n:
            raise ValueError(f"run_vio: {len(detections)} detections for {n} camera frames")
        self.n = n
        self._detections = detections
        self.time_offset_source = "option"
        if o.time_offset_s is None:   # what the sensor files state (a Kalibr calibration), or nothing known
            stated = (log.cam_extras or {}).get("timeshift_cam_imu")
            try:
                td0 = 0.0 if stated is None else float(stated)
            except (TypeError, ValueError):
                raise ValueError(f"{log.root}/cam0/sensor.yaml: timeshift_cam_imu {stated!r} is not a number "
                                 "(s)") from None
            self.time_offset_source = "cam0/sensor.yaml timeshift_cam_imu" if stated is not None else "none (0)"
            self.o = o = replace(o, time_offset_s=td0)
        self.corner_noise = None
        self.sigma_source = "option"
        if o.corner_sigma_px is None:   # from the data: a real camera is not our renderer
            self.corner_noise = reprojection_scale(log.camera, [d or {} for d in detections], log.boards,
                                                   min_tags=o.min_init_tags)
            if self.corner_noise is not None and self.corner_noise.sigma_px > 0:
                self.o = o = replace(o, corner_sigma_px=self.corner_noise.sigma_px)
                self.sigma_source = "estimated (robust scale of per-board PnP residuals)"
                self.say(f"corner noise estimated from {self.corner_noise.views} board views: "
                         f"{self.corner_noise.sigma_px:.3f} px per axis")
            else:  # no frame can be initialised either (PnP on known tags): the weight is moot
                self.corner_noise = None
                self.o = o = replace(o, corner_sigma_px=1.0)
                self.sigma_source = "none (no known board in view to estimate it from)"
        self.model = log.imu_model
        self.gravity = np.array([0.0, 0.0, -float(self.model.gravity)])
        self.imu = _ImuStream.from_log(log, o)
        self.known = board_corners(log.boards)
        self.T_ic0 = np.asarray(o.T_imu_cam if o.T_imu_cam is not None else log.T_imu_cam, dtype=float)
        self.stamps = np.asarray(log.cam_stamps_ns, dtype=np.int64)
        self.t_cam = log.time_s(self.stamps)
        self.out_T = np.full((n, 4, 4), np.nan)
        self.out_Tc = np.full((n, 4, 4), np.nan)
        self.out_td = np.full(n, np.nan)
        self.out_cov = np.full((n, 6, 6), np.nan)
        self.out_cov_cam = np.full((n, 6, 6), np.nan)
        self.out_v = np.full((n, 3), np.nan)
        self.out_bg = np.full((n, 3), np.nan)
        self.out_ba = np.full((n, 3), np.nan)
        self.out_t = np.full(n, np.nan)
        self.bits = np.zeros(n, np.int64)
        self.stats = dict(iterations=[], tags=np.zeros(n, int), known_tags=np.zeros(n, int),
                          corners=np.zeros(n, int), sq_residual=0.0, n_residual=0, reseeded=0, norms=[])
        self.pending: dict[int, list] = {}
        self.landmarks: dict[int, dict] = {}
        self.tracks: list = []      # (frame, corner keys, whitened residuals) of the emitted frames
        self.imu_res: list = []     # (frames, whitened IMU residuals (m, 15)) of the factors from them
        self.win = _Window(o, self.gravity)
        self.win.p_bc, self.win.R_bc = self.T_ic0[:3, 3].copy(), self.T_ic0[:3, :3].copy()
        self.win.td = float(o.time_offset_s)
        self._chunk: dict[int, _ImuFactor] = {}
        self._chunk_td = None
        self.result = self._pass()

    # --- frames in ------------------------------------------------------------------
    def _accept(self) -> list[_Frame]:
        """Frames in arrival order, out-of-order stamps skipped (observations built when needed)."""
        o, bits = self.o, self.bits
        period = 1.0 / self.log.camera.rate_hz
        accepted, last = [], None
        for i in range(self.n):
            if last is not None and self.stamps[i] <= last:
                bits[i] |= FLAG_BITS["out_of_order"]
                continue
            fl = 0
            if last is not None and (self.stamps[i] - last) * 1e-9 > 1.5 * period:
                fl |= FLAG_BITS["dropped_frame"]
            det = self.detections_of(i)
            self.stats["tags"][i] = len(det)
            self.stats["known_tags"][i] = sum(1 for k in det if k in self.known)
            self.stats["corners"][i] = 4 * len(det)
            accepted.append(_Frame(i, int(self.stamps[i]), float(self.t_cam[i] + o.time_offset_s), o.time_offset_s,
                                   None, o.corner_sigma_px, fl, loader=self._observations))
            last = self.stamps[i]
        return accepted

    def detections_of(self, i):
        return self._detections[i] or {}

    def _observations(self, i) -> FrameObservations:
        return observations(self.log.camera, self.detections_of(i), self.known)

    # --- frames out -----------------------------------------------------------------
    def emit(self, slots, factor):
        """Record window frames' estimates (one slot or several: their covariances come from
        one solve with the window's Cholesky factor)."""
        win = self.win
        x = win.x
        slots = np.atleast_1d(np.asarray(slots, int))
        m = len(slots)
        idx = np.concatenate([(FRAME_DIM * slots[:, None] + np.arange(6)[None]).ravel(), win.g0 + np.arange(6)])
        Call = win.covariance(factor, idx)
        ext = np.arange(6 * m, 6 * m + 6)
        T_bc = make_transform(win.R_bc, win.p_bc)
        r = []
        for sl in slots:   # at the emitted estimate; kept per corner for the time correlation
            f = win.frames[sl]
            if f.n_known:
                r.append(win.visual_residuals(sl))
                self.tracks.append((f.index, f.obs.keys()[f.obs.known], r[-1].astype(np.float32)))
        fi = slots[slots < win.W - 1]
        if len(fi):
            self.imu_res.append((np.array([win.frames[k].index for k in fi]), win.imu_residuals(fi)))
        if r:
            r = np.concatenate(r)
            self.stats["sq_residual"] += float(np.sum(r * r))
            self.stats["n_residual"] += int(r.size)
            self.stats["norms"].append(np.linalg.norm(r, axis=1).astype(np.float32))
        # every slot at once (the same formulas per slot, batched)
        fs = [win.frames[sl] for sl in slots]
        ii = np.array([f.index for f in fs], dtype=int)
        R, p = x.R[slots], x.p[slots]
        self.out_T[ii] = make_transform(R, p)
        self.out_Tc[ii] = self.out_T[ii] @ T_bc
        self.out_td[ii] = win.td
        self.out_v[ii], self.out_bg[ii], self.out_ba[ii] = x.v[slots], x.bg[slots], x.ba[slots]
        self.out_t[ii] = [f.t for f in fs]
        sel = np.concatenate([6 * np.arange(m)[:, None] + np.arange(6)[None], np.broadcast_to(ext, (m, 6))], axis=1)
        C = Call[sel[:, :, None], sel[:, None, :]]                          # (m, 12, 12)
        held = np.concatenate([np.zeros(6, bool), win.fixed[:6]])   # held globals: no uncertainty
        C[:, held, :] = 0.0
        C[:, :, held] = 0.0
        M = np.zeros((m, 6, 6))
        M[:, :3, :3] = np.eye(3)
        M[:, 3:, 3:] = R
        self.out_cov[ii] = M @ C[:, :6, :6] @ np.swapaxes(M, 1, 2)
        # the camera pose's: d_p_wc = d_p - R [p_bc]x d_theta + R d_pbc, world rotation R_wc (R_bc^T d_theta + d_phi),
        # with the map the corners' information was built with (camera_map: first-estimate extrinsic), so that
        # the body-extrinsic trade the data cannot tell (large when gravity is free: the body's roll and pitch
        # are then known through the extrinsic only) cancels here as it does in the information
        R_wc = R @ win.R_bc
        R_lin = R_wc @ win.R_bc_fej.T
        Jc = np.zeros((m, 6, 12))
        Jc[:, :3, :3] = np.eye(3)
        Jc[:, :3, 3:6] = -R_lin @ skew(win.p_bc_fej)
        Jc[:, :3, 6:9] = R_lin
        Jc[:, 3:, 3:6] = R_lin
        Jc[:, 3:, 9:12] = R_wc
        self.out_cov_cam[ii] = Jc @ C @ np.swapaxes(Jc, 1, 2)
        self.bits[ii] |= np.array([f.flags for f in fs], dtype=self.bits.dtype)

    def leave(self, slot: int):
        """A frame leaving the window: its unknown corners feed the landmark tracks."""
        win = self.win
        f = win.frames[slot]
        if not len(f.ukeys):
            return
        x = win.x
        # the camera pose at the observation's time stamp + td (the state is at stamp + td_ref):
        # moved along the body's velocity and gyro rate (no depth needed, unlike the image velocity)
        shift = win.td - f.td_ref
        imu = self.imu
        k = int(np.clip(np.searchsorted(imu.t, f.t), 1, len(imu.t) - 1))
        a = (f.t - imu.t[k - 1]) / (imu.t[k] - imu.t[k - 1])
        w_b = (1 - a) * imu.gyro[k - 1] + a * imu.gyro[k] - x.bg[slot]
        R_wb = x.R[slot] @ so3_exp(w_b * shift)
        p_wb = x.p[slot] + x.v[slot] * shift
        R_wc = R_wb @ win.R_bc
        c_w = p_wb + R_wb @ win.p_bc
        active = set(win.lm_keys)
        for key, z, D in zip(f.ukeys, f.uz, f.uD):
            if int(key) not in active:
                self.pending.setdefault(int(key), []).append((R_wc, c_w, z, D))

    def new_landmarks(self):
        o = self.o
        created = False
        for k in list(self.pending):
            views = self.pending[k]
            if len(views) < o.landmark_min_views:
                continue
            res = _triangulate(views[-50:], o.corner_sigma_px, o.landmark_min_parallax_deg)
            if res is None:
                if len(views) > 400:
                    self.pending[k] = views[-200:]
                continue
            self.win.add_landmark(k, res[0], res[1])
            del self.pending[k]
            created = True
        if created:   # the window frames' corners of the new landmarks get their image velocity
            win = self.win
            for s_, f in enumerate(win.frames):
                if len(f.ukeys):
                    self.set_velocity(f, win.x.p[s_], win.x.R[s_], win.x.v[s_], win.x.bg[s_], unknown_only=True)
            win._lm_cache = None

    def close_landmarks(self, keys, factor=None):
        win = self.win
        offs = win.prior.offsets()
        prior_cov = None
        for k in keys:
            if factor is not None:
                o_, _ = win.block(("l", k))
                cov = win.covariance(factor, o_, 3)
            elif ("l", k) in offs:      # seen by no window frame any more: all it knows is in the prior
                if prior_cov is None:
                    from compensation.vio.marginalization import _pinv_sym  # noqa: PLC0415
                    prior_cov = _pinv_sym(win.prior.H)
                o_, _ = offs[("l", k)]
                cov = prior_cov[o_:o_ + 3, o_:o_ + 3].copy()
            else:
                cov = np.full((3, 3), np.nan)
            self.landmarks[k] = {"tag": k // 4, "corner": k % 4, "P_w": win.L[win.lm_keys.index(k)].copy(), "cov": cov}
        win.prior.marginalize_keys([("l", k) for k in keys if ("l", k) in win.prior.keys])
        win.remove_landmarks(keys)

    # --- IMU factors, batched ---------------------------------------------------------
    def factor_for(self, accepted: list[_Frame], a: int) -> _ImuFactor | None:
        """The IMU factor from the newest window frame to accepted[a] (whose state time is
        set here), from a batch preintegrated for the next frames."""
        win, o = self.win, self.o
        if a in self._chunk and abs(win.td - self._chunk_td) <= o.td_rechunk_s:
            return self._chunk.pop(a)
        # a new batch: the next frames timed with the current td
        self._chunk = {}
        self._chunk_td = win.td
        last = win.frames[-1]
        times, idx = [last.t], []
        for b in range(a, min(a + o.preintegration_chunk, len(accepted))):
            t = float(self.t_cam[accepted[b].index] + win.td)
            if t <= times[-1] + 1e-4 or not self.imu.covers(t):
                break
            times.append(t)
            idx.append(b)
        if not idx:
            return None
        s = win.W - 1
        facs = self.imu.factors(np.array(times), win.x.bg[s], win.x.ba[s])
        for b, fac, t in zip(idx, facs, times[1:]):
            accepted[b].t = t
            accepted[b].td_ref = win.td
            self._chunk[b] = fac
        return self._chunk.pop(a)

    # --- the pass ---------------------------------------------------------------------
    def _start(self, accepted: list[_Frame], init: _Init):
        o, win = self.o, self.win
        f0 = accepted[init.index]
        if init.td is not None:
            win.td = init.td
            f0.t = float(self.t_cam[f0.index] + init.td)
            f0.td_ref = init.td
        f0.prepare()
        f0.vision = f0.n_known > 0
        if init.gravity is not None:
            win.set_gravity(init.gravity)
        win.append(f0, init.p, init.v, init.R, init.ba, init.bg, None)
        sig = np.concatenate([np.full(3, o.extrinsic_sigma_m), np.full(3, np.deg2rad(o.extrinsic_sigma_deg))])
        H0 = np.zeros((GLOBAL_DIM + FRAME_DIM,) * 2)
        H0[np.arange(6), np.arange(6)] = 1.0 / sig ** 2
        H0[6, 6] = 1.0 / o.time_offset_sigma_s ** 2
        H0[GRAV, GRAV] = np.eye(2) / np.deg2rad(o.gravity_sigma_deg) ** 2
        fs = np.concatenate([np.full(3, 1.0), np.full(3, 1.0), np.full(3, init.sigma_v),
                             np.full(3, init.sigma_ba), np.full(3, init.sigma_bg)])
        H0[GLOBAL_DIM + np.arange(15), GLOBAL_DIM + np.arange(15)] = 1.0 / fs ** 2
        keys = ["ext", "td", "grav", ("f", f0.index)]
        win.prior = MarginalPrior(keys, [6, 1, 2, 15], H0, np.zeros(GLOBAL_DIM + FRAME_DIM), 0.0,
                                  {k: win.value(k) for k in keys})
        win.set_fej()
        self.say(f"vio: initialised at frame {f0.index} (t = {f0.t:.3f} s, {'static' if init.static else 'moving'} "
                 f"start, {f0.obs.n_known_tags} tags)")

    def _step(self, accepted: list[_Frame], a: int, state: dict):
        """Add accepted[a] to the window, solve, keep the window at its size."""
        o, win, bits, stats = self.o, self.win, self.bits, self.stats
        f = accepted[a]
        last_f = win.frames[-1]
        fac = self.factor_for(accepted, a)
        if fac is None:
            t = float(self.t_cam[f.index] + win.td)
            bits[f.index] |= FLAG_BITS["out_of_order"] if t <= last_f.t + 1e-4 else FLAG_BITS["not_supported"]
            return
        f.flags |= fac.flags
        # prediction from the newest state
        s = win.W - 1
        x = win.x
        pre = fac.pre
        dt = float(pre.dt)
        Rn = x.R[s] @ pre.dR
        grav = win.gravity
        vn = x.v[s] + grav * dt + x.R[s] @ pre.dv
        pn = x.p[s] + x.v[s] * dt + 0.5 * grav * dt * dt + x.R[s] @ pre.dp
        # observations, with the image velocity predicted from the body's motion
        self.set_velocity(f, pn, Rn, vn, x.bg[s])
        f.prepare()
        n_known = f.obs.n_known_tags
        has_lm = bool(win.lm_keys) and bool(set(int(k) for k in f.ukeys) & set(win.lm_keys))
        f.vision = n_known > 0 or has_lm
        if len(f.obs.tags) == 0:
            f.flags |= FLAG_BITS["no_tags"]
        if 0 < n_known < o.min_tags:
            f.flags |= FLAG_BITS["few_tags"]
        if not f.vision:
            f.flags |= FLAG_BITS["imu_only"]
            if f.t - state["last_vision_t"] > o.max_imu_only_s:
                f.flags |= FLAG_BITS["not_supported"]
        else:
            # after a stretch without vision or trouble with the IMU the prediction may be far
            # from what the camera sees: re-seed by PnP then
            doubt = (f.t - state["last_vision_t"] > 2.5 / self.log.camera.rate_hz
                     or f.flags & (FLAG_BITS["imu_gap"] | FLAG_BITS["imu_saturated"] | FLAG_BITS["dropped_frame"]))
            if doubt and n_known >= o.min_init_tags:
                n = f.n_known
                r = camera_residual(np.broadcast_to(pn, (n, 3)), np.broadcast_to(Rn, (n, 3, 3)), win.p_bc, win.R_bc,
                                    win.td, f.kP, f.kz, f.kvel, np.full(n, f.td_ref), f.kS)
                if np.median(np.linalg.norm(r, axis=1)) * o.corner_sigma_px > o.reseed_px:
                    T_wc = _pnp(f.obs)
                    if T_wc is not None:
                        T_wb = T_wc @ invert_transform(make_transform(win.R_bc, win.p_bc))
                        Rn, pn = T_wb[:3, :3], T_wb[:3, 3]
                        f.flags |= FLAG_BITS["reseeded"]
                        stats["reseeded"] += 1
            state["last_vision_t"] = f.t
        win.append(f, pn, vn, Rn, x.ba[s].copy(), x.bg[s].copy(), fac)
        state["pending"] += 1
        # solve once per frames_per_solve new frames (their factors linearised in one batch),
        # at once after a re-seed or when vision returns, and at the end
        if state["pending"] < o.frames_per_solve and not f.flags & FLAG_BITS["reseeded"] and a < len(accepted) - 1:
            return
        self._solve_and_upkeep(state)

    def _solve_and_upkeep(self, state: dict):
        o, win = self.o, self.win
        self._repropagate()
        its, _, factor = win.solve()
        self.stats["iterations"].append(its)
        if o.output == "newest":
            self.emit(np.arange(win.W - state["pending"], win.W), factor)
        state["pending"] = 0
        if o.keyframes == "motion":
            while win.W > o.window:
                drop = self._second_newest_if_not_keyframe() if win.W >= 3 else None
                if drop is None:
                    break
                if o.output == "smoothed":
                    self.emit(drop, factor)
                self.leave(drop)
                gone = win.frames[drop]
                self._drop_second_newest()
                gone.release()
                if win.W > o.window:    # the window's layout changed: factorise again for the next one
                    H, g, _ = win.linearize()
                    factor = win.factorize(win.fix(H, g)[0])
        n = win.W - o.window
        if n > 0:
            if o.output == "smoothed":
                self.emit(np.arange(n), factor)
            for sl in range(n):
                self.leave(sl)
            gone = win.frames[:n]
            self.close_landmarks(win.marginalize_oldest(n))
            for f in gone:
                f.release()
        self.new_landmarks()

    def set_velocity(self, f: _Frame, p, R, v, bg, unknown_only: bool = False):
        """The image velocity of f's corners from the body's velocity and gyro rate at f.t
        (unknown_only: of its landmark corners only, into the prepared arrays)."""
        o = f.obs
        if o.n == 0:
            return
        imu = self.imu
        k = int(np.clip(np.searchsorted(imu.t, f.t), 1, len(imu.t) - 1))
        w = (f.t - imu.t[k - 1]) / (imu.t[k] - imu.t[k - 1])
        omega = (1 - w) * imu.gyro[k - 1] + w * imu.gyro[k] - bg
        P = o.P_w.copy()
        if (~o.known).any():
            index = {key: i for i, key in enumerate(self.win.lm_keys)}
            for j in np.nonzero(~o.known)[0]:
                i = index.get(int(o.keys()[j]))
                if i is not None:
                    P[j] = self.win.L[i]
        ok = np.all(np.isfinite(P), axis=1)
        if unknown_only:
            ok &= ~o.known
            if ok.any():
                vel = o.vel.copy()
                vel[ok] = predicted_image_velocity(p, R, v, omega, self.win.p_bc, self.win.R_bc, P[ok])
                o.vel = vel
                f.uvel = vel[~o.known]
            return
        vel = np.zeros((o.n, 2))
        if ok.any():
            vel[ok] = predicted_image_velocity(p, R, v, omega, self.win.p_bc, self.win.R_bc, P[ok])
        o.vel = vel

    def _repropagate(self):
        """Re-integrate the IMU intervals whose start-state bias moved far from the linearisation."""
        win, o = self.win, self.o
        if not win.factors:
            return
        ba0 = np.array([f.pre.ba for f in win.factors])
        bg0 = np.array([f.pre.bg for f in win.factors])
        far = ((np.abs(win.x.ba[:-1] - ba0).max(axis=1) > o.repropagate_ba)
               | (np.abs(win.x.bg[:-1] - bg0).max(axis=1) > o.repropagate_bg))
        for k in np.nonzero(far)[0]:
            fac = win.factors[k]
            if fac.pre._steps is not None:
                pre = fac.pre.reintegrate(win.x.bg[k], win.x.ba[k])
                new = _ImuFactor(pre, imu_sqrt_information(_inflate(pre, fac.inflation)), fac.inflation, fac.flags)
            else:   # a composed interval: integrate its samples again
                fr_i, fr_j = win.frames[k], win.frames[k + 1]
                f2 = self.imu.factor(fr_i.t, fr_j.t, win.x.bg[k], win.x.ba[k])
                new = _ImuFactor(f2.pre, imu_sqrt_information(_inflate(f2.pre, fac.inflation)), fac.inflation,
                                 fac.flags | f2.flags)
            win.set_factor(k, new)

    def _second_newest_if_not_keyframe(self):
        win, o = self.win, self.o
        s = win.W - 2
        ref = s - 1
        if ("f", win.frames[s].index) in win.prior.keys:
            return None
        x = win.x
        dp = np.linalg.norm(x.p[s] - x.p[ref])
        dth = np.rad2deg(np.linalg.norm(so3_log(x.R[ref].T @ x.R[s])))
        dt = win.frames[s].t - win.frames[ref].t
        if dp >= o.keyframe_translation_m or dth >= o.keyframe_rotation_deg or dt >= o.keyframe_interval_s:
            return None
        return s

    def _drop_second_newest(self):
        """VINS-Mono's non-keyframe removal: the second-newest frame's corners are discarded
        and its two IMU intervals composed into one."""
        win = self.win
        s = win.W - 2
        f1, f2 = win.factors[s - 1], win.factors[s]
        pre = compose_preintegrated(f1.pre, f2.pre)
        infl = None
        for x in (f1.inflation, f2.inflation):
            if x is not None:
                infl = x if infl is None else infl + x
        win.set_factor(s - 1, _ImuFactor(pre, imu_sqrt_information(_inflate(pre, infl)), infl, f1.flags | f2.flags))
        win.delete_factor(s)
        win.remove(s)

    def _pass(self) -> VioResult:
        o, win, stats, bits = self.o, self.win, self.stats, self.bits
        wall0 = time.perf_counter()
        accepted = self._accept()
        obs_seconds = time.perf_counter() - wall0
        init = None
        for a, f in enumerate(accepted):
            init = _initialise(accepted, a, self.imu, self.T_ic0, o, self.model, self.gravity)
            if init is not None:
                break
            bits[f.index] |= FLAG_BITS["not_initialised"] | FLAG_BITS["not_supported"]
        backend = 0.0
        C_glob = np.zeros((GLOBAL_DIM, GLOBAL_DIM))
        if init is None:
            self.say("vio: no frame to initialise from (no known board with enough tags in view)")
        else:
            tic = time.perf_counter()
            self._start(accepted, init)
            f0 = win.frames[0]
            its, _, factor = win.solve()
            stats["iterations"].append(its)
            if o.output == "newest":
                self.emit(0, factor)
            state = {"last_vision_t": f0.t if f0.vision else -np.inf, "pending": 0}
            backend += time.perf_counter() - tic
            next_report = time.perf_counter() + 2.0
            for a in range(init.index + 1, len(accepted)):
                tic = time.perf_counter()
                self._step(accepted, a, state)
                backend += time.perf_counter() - tic
                if time.perf_counter() > next_report:
                    next_report = time.perf_counter() + 2.0
                    span = win.frames[-1].t - f0.t
                    self.say(f"vio: {a + 1}/{len(accepted)} frames, {span:.1f} s of log, back end "
                             f"{span / max(backend, 1e-9):.1f}x real time")
            # the frames still in the window, the globals' covariance, the landmarks
            tic = time.perf_counter()
            if state["pending"]:
                self._solve_and_upkeep(state)
            H, g, _ = win.linearize()
            H, g = win.fix(H, g)
            factor = win.factorize(H)
            if o.output == "smoothed":
                self.emit(np.arange(win.W), factor)
            C_glob = win.covariance(factor, win.g0, GLOBAL_DIM)
            self.close_landmarks(list(win.lm_keys), factor)
            backend += time.perf_counter() - tic
        # frames never estimated
        none = ~np.all(np.isfinite(self.out_T[:, :3, 3]), axis=1)
        bits[none & ((bits & (FLAG_BITS["out_of_order"] | FLAG_BITS["not_initialised"])) == 0)] |= \
            FLAG_BITS["not_supported"]
        C_glob = np.where(win.fixed[:, None] | win.fixed[None, :], 0.0, C_glob)
        self.inflation = self._inflation()
        if o.inflate_covariance:
            C_glob = C_glob * self.inflation["factor"]
            self.out_cov_cam *= self.inflation["frame_factor"]
            self.out_cov *= self.inflation["frame_factor"]
        T_imu_cam = make_transform(win.R_bc, win.p_bc)
        if o.reanchor and o.output == "smoothed" and init is not None:
            self._reanchor(T_imu_cam, C_glob[:6, :6])
        # a frame whose camera position is less certain than max_position_std_m is not supported
        # (what the frame's data supports; the extrinsic's uncertainty, common to all frames, is
        # reported with the extrinsic)
        est = np.all(np.isfinite(self.out_T[:, :3, 3]), axis=1)
        C = self.out_cov_cam[:, :3, :3]
        finite = np.all(np.isfinite(C.reshape(self.n, -1)), axis=1)
        std = np.sqrt(np.clip(np.linalg.eigvalsh(np.where(finite[:, None, None], C, 0.0))[:, -1], 0, None))
        bits[est & (~finite | (std > o.max_position_std_m))] |= FLAG_BITS["not_supported"]
        G = float(np.linalg.norm(win.g_level))
        g_dir = win.gravity / G
        Jg = win.gravity_jacobian() / G
        g_cov = Jg @ C_glob[GRAV, GRAV] @ Jg.T
        summary = self._summary(accepted, backend, obs_seconds, T_imu_cam, C_glob)
        summary["covariance_inflation"] = dict(self.inflation, applied=bool(o.inflate_covariance))
        tilt_std = float(np.sqrt(max(np.linalg.eigvalsh(C_glob[GRAV, GRAV]).max(), 0.0)))
        summary.update(gravity_estimated=bool(o.estimate_gravity), gravity_board=g_dir.tolist(),
                       gravity_cov=g_cov.tolist(),
                       board_tilt_deg=float(np.rad2deg(np.arccos(np.clip(-g_dir[2], -1.0, 1.0)))),
                       board_tilt_std_deg=float(np.rad2deg(tilt_std)))
        self.say(f"vio: {summary['frames_estimated']}/{self.n} frames estimated, back end "
                 f"{summary['backend_real_time_factor']:.1f}x real time, reprojection rms "
                 f"{summary['reprojection_rms_px']:.3f} px")
        return VioResult(t0_ns=int(self.log.t0_ns), stamps_ns=self.stamps, t_s=self.out_t, T_world_imu=self.out_T,
                         T_world_cam=self.out_Tc, cov_pose=self.out_cov, cov_cam=self.out_cov_cam, v_world=self.out_v,
                         gyro_bias=self.out_bg, accel_bias=self.out_ba, T_imu_cam=T_imu_cam,
                         T_imu_cam_cov=C_glob[:6, :6], time_offset_s=float(win.td),
                         time_offset_std_s=float(np.sqrt(max(C_glob[6, 6], 0.0))), flag_bits=bits.copy(),
                         landmarks=self.landmarks, summary=summary, options=o, gravity_world=g_dir, gravity_cov=g_cov)

    def _inflation(self) -> dict:
        """How much less the run knows than its information matrix says (estimation.correlation):
        the variance factors of the whitened corner and IMU residuals (1 when the stated noise
        is right) and their integrated autocorrelation times, over consecutive frames per
        corner and over consecutive IMU intervals (1 when the errors are white). The globals
        (extrinsic, time offset, tilt), estimated from the whole run, are scaled by the larger
        of the two sensors' products (a conservative choice: both sensors inform them); a
        frame's pose, from the corners of the window's frames, by the corner variance factor
        times min(tau, window)."""
        from compensation.estimation.correlation import integrated_autocorrelation_time, variance_factor  # noqa: PLC0415
        out = {"factor": 1.0, "visual_variance_factor": float("nan"), "visual_correlation_frames": 1.0,
               "imu_variance_factor": float("nan"), "imu_correlation_intervals": 1.0,
               "frame_factor": 1.0}
        k = self.o.huber_threshold
        if self.tracks:
            frames = sorted({t[0] for t in self.tracks})
            row = {f: i for i, f in enumerate(frames)}
            keys = sorted({int(c) for t in self.tracks for c in t[1]})
            col = {c: i for i, c in enumerate(keys)}
            X = np.full((len(frames), len(keys), 2), np.nan)
            for f, ks, r in self.tracks:
                n = np.linalg.norm(r, axis=1, keepdims=True)
                X[row[f], [col[int(c)] for c in ks]] = r * np.minimum(1.0, k / np.maximum(n, 1e-12))  # Huber-clipped
            s2 = variance_factor(X[np.isfinite(X)])
            tau = integrated_autocorrelation_time(X)
            # a frame's smoothed pose averages the window's frames (tied by the IMU): min(tau, window)
            # times fewer independent corners than the information counts
            out.update(visual_variance_factor=s2, visual_correlation_frames=tau,
                       frame_factor=max(1.0, s2) * min(tau, float(self.o.window)))
            out["factor"] = max(out["factor"], max(1.0, s2) * tau)
        if self.imu_res:
            fr = np.concatenate([a for a, _ in self.imu_res])
            R = np.concatenate([b for _, b in self.imu_res])[np.argsort(np.concatenate([a for a, _ in self.imu_res]))]
            R = R[:, :9]   # the preintegrated [p, v, theta] (the bias walks are states' differences)
            s2 = variance_factor(R)
            tau = integrated_autocorrelation_time(R[:, None, :])
            out.update(imu_variance_factor=s2, imu_correlation_intervals=tau, imu_factors=int(len(fr)))
            out["factor"] = max(out["factor"], max(1.0, s2) * tau)
        return out

    def _reanchor(self, T_imu_cam: np.ndarray, C_ext: np.ndarray):
        """Body poses from the camera poses (what the tags pin) and the final extrinsic.

        A frame's body pose leaves the window with the extrinsic estimate of that moment,
        which converges over the run (by mm in the first seconds of motion); the camera pose
        does not depend on that split. So the final body trajectory is T_wc T_bc^-1 with the
        final T_bc: no steps where the extrinsic moved, and early frames as good as late
        ones. Covariance: propagated from the camera pose's and the final extrinsic's (their
        correlation, small, is left out)."""
        ok = np.all(np.isfinite(self.out_Tc[:, :3, 3]), axis=1)
        if not ok.any():
            return
        T_ci = invert_transform(T_imu_cam)
        Tc = self.out_Tc[ok]
        Tb = Tc @ T_ci
        R_wb, R_wc = Tb[:, :3, :3], Tc[:, :3, :3]
        p_bc, R_bc = T_imu_cam[:3, 3], T_imu_cam[:3, :3]
        m = len(Tb)
        # d(body [p, r_world]) / d(camera [p, r_world]) and / d(extrinsic [d_pbc, d_phi])
        Jc = np.zeros((m, 6, 6))
        Jc[:, :3, :3] = np.eye(3)
        Jc[:, :3, 3:] = skew(np.einsum("nij,j->ni", R_wb, p_bc))
        Jc[:, 3:, 3:] = np.eye(3)
        Je = np.zeros((m, 6, 6))
        Je[:, :3, :3] = -R_wb
        Je[:, :3, 3:] = -R_wc @ skew(R_bc.T @ p_bc)
        Je[:, 3:, 3:] = -R_wc
        C = Jc @ self.out_cov_cam[ok] @ np.swapaxes(Jc, 1, 2) + Je @ C_ext @ np.swapaxes(Je, 1, 2)
        self.out_T[ok] = Tb
        self.out_cov[ok] = C

    def _summary(self, accepted, backend, obs_seconds, T_imu_cam, C_glob) -> dict:
        o, stats, bits, log = self.o, self.stats, self.bits, self.log
        est = np.all(np.isfinite(self.out_T[:, :3, 3]), axis=1)
        acc = np.array([f.index for f in accepted], int)
        tags = stats["tags"][acc] if len(acc) else np.zeros(0, int)
        span = float(np.nanmax(self.out_t) - np.nanmin(self.out_t)) if est.any() else 0.0
        rms_white = float(np.sqrt(stats["sq_residual"] / max(stats["n_residual"], 1)))
        std = np.sqrt(np.clip(np.diag(C_glob), 0, None))
        its = np.array(stats["iterations"]) if stats["iterations"] else np.zeros(1)
        out = {
            "frames": int(self.n),
            "frames_estimated": int(est.sum()),
            "frames_supported": int(np.count_nonzero(est & ((bits & UNSUPPORTED) == 0))),
            "frames_without_tags": int(np.count_nonzero(tags == 0)),
            "tags_per_frame": {"mean": float(np.mean(tags)) if len(tags) else 0.0,
                               "min": int(np.min(tags)) if len(tags) else 0,
                               "max": int(np.max(tags)) if len(tags) else 0},
            "known_tags_per_frame_mean": float(np.mean(stats["known_tags"][acc])) if len(acc) else 0.0,
            "corners_per_frame_mean": float(np.mean(stats["corners"][acc])) if len(acc) else 0.0,
            "reprojection_rms_px": rms_white * o.corner_sigma_px,     # per axis, pixel-equivalent
            "reprojection_rms_whitened": rms_white,
            "reprojection_p95_px": (float(np.percentile(np.concatenate(stats["norms"]), 95)) * o.corner_sigma_px
                                    if stats["norms"] else float("nan")),    # of |r| per corner (2-D)
            "corner_sigma_px": o.corner_sigma_px,
            "corner_sigma_source": self.sigma_source,
            "corner_noise_estimate": None if self.corner_noise is None else self.corner_noise.as_dict(),
            "iterations": {"mean": float(its.mean()), "max": int(its.max())},
            "flags": {name: int(np.count_nonzero(bits & FLAG_BITS[name])) for name in FLAGS},
            "log_seconds": span,
            "backend_seconds": float(backend),
            "backend_ms_per_frame": float(backend / max(int(est.sum()), 1) * 1e3),
            "backend_real_time_factor": float(span / backend) if backend > 0 else float("nan"),
            "observation_seconds": float(obs_seconds),
            "detection": {k: v for k, v in self.det_stats.items() if k != "unreadable_frames"},
            "window": o.window,
            "keyframes": o.keyframes,
            "output": o.output,
            "T_imu_cam": T_imu_cam.tolist(),
            "extrinsic_translation_m": T_imu_cam[:3, 3].tolist(),
            "extrinsic_translation_std_m": std[:3].tolist(),
            "extrinsic_rotation_std_deg": np.rad2deg(std[3:6]).tolist(),
            "extrinsic_estimated": bool(o.estimate_extrinsic),
            "time_offset_s": float(self.win.td),
            "time_offset_std_s": float(std[6]),
            "time_offset_estimated": bool(o.estimate_time_offset),
            "time_offset_prior_s": float(o.time_offset_s),
            "time_offset_prior_source": self.time_offset_source,
            "landmarks": int(len(self.landmarks)),
            "reseeded_frames": int(stats["reseeded"]),
        }
        tt = log.cam_extras.get("time_offset_truth") if isinstance(log.cam_extras, dict) else None
        if isinstance(tt, dict) and "timeshift_cam_imu_s" in tt:
            out["time_offset_truth_s"] = float(tt["timeshift_cam_imu_s"])
        return out


def ground_truth_metrics(log, result: VioResult) -> dict | None:
    """ATE (SE(3)-aligned) and RPE of a run's supported IMU poses against the log's ground
    truth (``state_groundtruth_estimate0``), the truth interpolated at the state times (it is
    sampled at the IMU rate, the states are not on its stamps); None without a ground truth."""
    from analysis.trajectory import ground_truth_metrics as metrics  # noqa: PLC0415

    gt = log.groundtruth
    if gt is None:
        return None
    ok = result.supported
    out = metrics(log.time_s(gt.stamps_ns), gt.T_world_imu, result.t_s[ok], result.T_world_imu[ok])
    if out is not None:
        out["reference"] = "state_groundtruth_estimate0 interpolated at the estimate's state times (IMU clock)"
    return out
