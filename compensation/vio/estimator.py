"""The sliding-window visual-inertial estimator of the seed paper (equations 1-4, after VINS-Mono):
``run_vio``, one pass over a log.

State (the paper's equation 1): per window frame k, x_k = (p, v, R, b_a, b_g) of the IMU
(body) in the world frame; the camera-IMU extrinsic T_imu_cam = (p_bc, R_bc); the time
offset td (t_imu = t_cam + td, Kalibr's timeshift_cam_imu); the direction of gravity in
the world (the boards') frame (the boards' tilt, 2 DoF: a board need not be levelled;
``estimate_gravity``); the 3-D corners of tags that are not on a known board (landmarks,
world frame). Cost (equation 2):

    || prior ||^2 + sum_k || r_B(x_k, x_k+1) ||^2_P + sum_obs rho( || r_C(x_j, T_imu_cam, td, P) ||^2 )

- prior: marginalisation of the states that left the window (``marginalization``), and
  the initial priors (extrinsic from sensor.yaml's T_BS, time offset from its
  timeshift_cam_imu or the options, the tilt about its accelerometer start, first state);
- r_B: IMU preintegration between consecutive window frames (``preintegration``,
  ``imu_residual.whitened``), re-integrated when a bias moves far from its linearisation;
- r_C: reprojection of every tag corner (``camera_residual``), Huber-robust, whitened by
  the corner noise through the distortion Jacobian.

The package, by concept: ``options`` (options, flags, layout, result), ``frames`` (frames,
IMU factors), ``window`` (states, membership, prior), ``factors`` (the cached quadratics,
fluid re-linearisation, first-estimate Jacobians), ``solve`` (LM, covariances),
``marginalization`` (the Schur prior and the states that leave the window),
``initialisation`` (first state, gravity), ``landmarks``, ``report`` (covariances, their
inflation, summary); this module drives them.

Frames: every camera frame is a window state. The window holds ``window`` frames; after
a new frame is optimised the oldest is marginalised into the prior (``keyframes="all"``)
or, with ``keyframes="motion"``, a second-newest frame that barely moved is dropped
VINS-Mono style (its corners discarded, its two IMU intervals composed into one). A
frame's state time is t_j = stamp_j + td_j, td_j a recent time-offset estimate; the
visual residual moves the observation by (td - td_j) x its image velocity.

Bad input: a camera stamp that does not increase is skipped (``out_of_order``); a stamp
gap of more than 1.5 frame periods flags the next frame ``dropped_frame``; IMU trouble is
flagged by ``frames.ImuStream``; a frame without tags is propagated on the IMU alone
(``no_tags``, ``imu_only``), its covariance grows, and after ``max_imu_only_s`` or above
``max_position_std_m`` it is ``not_supported``. When vision comes back far from the IMU
prediction, the pose is re-seeded by PnP (``reseeded``). Frames without any estimate
(before the initialisation, after the IMU ends, skipped) have NaN poses and are flagged.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from compensation.vio.camera_residual import camera_residual, predicted_image_velocity
from compensation.vio.frames import Frame, ImuFactor, ImuStream, frame_pnp, inflated, stack_preintegrated
from compensation.vio.imu_residual import imu_sqrt_information
from compensation.vio.initialisation import Init, choose_tilt, initialise
from compensation.vio.landmarks import LandmarkTracks
from compensation.vio.marginalization import (MarginalPrior, drop_second_newest, marginalize_oldest,
                                              second_newest_if_not_keyframe)
from compensation.vio.preintegration import Preintegrated
from compensation.vio.options import FLAG_BITS, FRAME_DIM, GLOBAL_DIM, GRAV, VioOptions, VioResult
from compensation.vio import kernels, window_kernels
from compensation.vio.report import covariance_inflation, reanchor, run_summary
from compensation.vio.solve import covariance, factorize, solve_window
from compensation.vio.window import Window
from compensation.vision.corner_noise import reprojection_scale
from compensation.vision.frontend import FrameObservations, board_corners, detect_log, observations_of_frames
from robots.transforms import invert_transform, make_transform

_OBS_BATCH = 32   # frames whose observations are built in one batch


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
        self.imu = ImuStream.from_log(log, o)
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
        self.lm = LandmarkTracks()
        self.tracks: list = []      # (frame, corner keys, whitened residuals) of the emitted frames
        self.imu_res: list = []     # (frames, whitened IMU residuals (m, 15)) of the factors from them
        self.win = Window(o, self.gravity)
        self.win.p_bc, self.win.R_bc = self.T_ic0[:3, 3].copy(), self.T_ic0[:3, :3].copy()
        self.win.td = float(o.time_offset_s)
        self._chunk: dict[int, ImuFactor] = {}
        self._obs_batch: dict[int, FrameObservations] = {}
        self._chunk_td = None
        self.tilt_choice = None      # estimate_gravity auto: the test's figures once made
        self.result = self._pass()

    # --- frames in ------------------------------------------------------------------
    def _accept(self) -> list[Frame]:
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
            self.stats["known_tags"][i] = len(det.keys() & self.known.keys())
            self.stats["corners"][i] = 4 * len(det)
            accepted.append(Frame(i, int(self.stamps[i]), float(self.t_cam[i] + o.time_offset_s), o.time_offset_s,
                                   None, o.corner_sigma_px, fl, loader=self._observations))
            last = self.stamps[i]
        return accepted

    def detections_of(self, i):
        return self._detections[i] or {}

    def _observations(self, i) -> FrameObservations:
        """Frame i's observations, built with those of the next frames in one batch (the frames
        are asked for in order; a batch is held until its frames are asked for: bounded memory)."""
        got = self._obs_batch.pop(i, None)
        if got is None:
            batch = range(i, min(i + _OBS_BATCH, self.n))
            built = observations_of_frames(self.log.camera, [self.detections_of(k) for k in batch], self.known)
            self._obs_batch = dict(zip(batch, built))
            got = self._obs_batch.pop(i)
        return got

    # --- frames out -----------------------------------------------------------------
    def emit(self, slots, factor):
        """Record window frames' estimates (one slot or several: their covariances come from
        one solve with the window's Cholesky factor)."""
        win = self.win
        x = win.x
        slots = np.atleast_1d(np.asarray(slots, int))
        idx = np.concatenate([(FRAME_DIM * slots[:, None] + np.arange(6)[None]).ravel(), win.g0 + np.arange(6)])
        Call = covariance(factor, win.dim, idx)
        T_bc = make_transform(win.R_bc, win.p_bc)
        r = []
        for sl, rs in zip(slots, win.visual_residuals(slots)):   # at the emitted estimate; kept per corner
            f = win.frames[sl]                                    # for the time correlation
            if f.n_known:
                r.append(rs)
                self.tracks.append((f.index, f.obs.keys()[f.obs.known], rs.astype(np.float32)))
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
        ii = np.array([f.index for f in fs], dtype=np.int64)
        R, p = x.R[slots], x.p[slots]
        self.out_T[ii] = make_transform(R, p)
        self.out_Tc[ii] = self.out_T[ii] @ T_bc
        self.out_td[ii] = win.td
        self.out_v[ii], self.out_bg[ii], self.out_ba[ii] = x.v[slots], x.bg[slots], x.ba[slots]
        self.out_t[ii] = [f.t for f in fs]
        window_kernels.pose_covariances(Call, win.fixed[:6].copy(), R, win.R_bc, win.p_bc_fej, win.R_bc_fej, ii,
                                        self.out_cov, self.out_cov_cam)
        self.bits[ii] |= np.array([f.flags for f in fs], dtype=self.bits.dtype)

    def new_landmarks(self):
        win = self.win
        if self.lm.triangulate_ready(win, self.o):   # the window frames' corners of the new landmarks
            for s_, f in enumerate(win.frames):      # get their image velocity
                if len(f.ukeys):
                    self.set_velocity(f, win.x.p[s_], win.x.R[s_], win.x.v[s_], win.x.bg[s_], unknown_only=True)
            win._lm_cache = None

    # --- IMU factors, batched ---------------------------------------------------------
    def factor_for(self, accepted: list[Frame], a: int) -> ImuFactor | None:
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
    def _start(self, accepted: list[Frame], init: Init):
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

    def _step(self, accepted: list[Frame], a: int, state: dict):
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
        pn, vn, Rn = kernels.predict_state(x.p[s], x.v[s], x.R[s], pre.dR, pre.dv, pre.dp, float(pre.dt), win.gravity)
        # observations, with the image velocity predicted from the body's motion
        self.set_velocity(f, pn, Rn, vn, x.bg[s])
        f.prepare()
        n_known = int(stats["known_tags"][f.index])      # f.obs.n_known_tags, counted on arrival
        has_lm = bool(win.lm_keys) and bool(set(int(k) for k in f.ukeys) & set(win.lm_keys))
        f.vision = n_known > 0 or has_lm
        if stats["tags"][f.index] == 0:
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
                    T_wc = frame_pnp(f.obs)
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
        its, _, factor = solve_window(win)
        self.stats["iterations"].append(its)
        if self.tilt_choice is None and o.estimate_gravity == "auto":
            factor = self._choose_tilt(factor)
        if o.output == "newest":
            self.emit(np.arange(win.W - state["pending"], win.W), factor)
        state["pending"] = 0
        if o.keyframes == "motion":
            while win.W > o.window:
                drop = second_newest_if_not_keyframe(win, o) if win.W >= 3 else None
                if drop is None:
                    break
                if o.output == "smoothed":
                    self.emit(drop, factor)
                self.lm.leave(win, self.imu, drop)
                gone = win.frames[drop]
                drop_second_newest(win)
                gone.release()
                if win.W > o.window:    # the window's layout changed: factorise again for the next one
                    H, g, _ = win.linearize()
                    factor = factorize(win.fix(H, g)[0])
        n = win.W - o.window
        if n > 0:
            if o.output == "smoothed":
                self.emit(np.arange(n), factor)
            for sl in range(n):
                self.lm.leave(win, self.imu, sl)
            gone = win.frames[:n]
            self.lm.close(win, marginalize_oldest(win, n))
            for f in gone:
                f.release()
        self.new_landmarks()

    def _choose_tilt(self, factor):
        """estimate_gravity auto: the tilt tested once the data can tell it
        (initialisation.choose_tilt); held level, the window is solved again on a level
        board. Returns the Cholesky factor of the window's information now."""
        win = self.win
        choice = choose_tilt(win, factor, self.o, self.model.accel_bias_sigma)
        if choice is None:
            return factor
        self.tilt_choice = dict(choice, decided_at_s=float(win.frames[-1].t))
        self.say(f"vio: the boards' tilt {choice['tilt_deg']:.3f} +- {choice['tilt_std_deg']:.3f} deg, chi-square "
                 f"{choice['statistic']:.2f} against {choice['limit']:.2f}: "
                 f"{'estimated' if choice['estimated'] else 'held level from here on'}")
        if choice["estimated"]:
            return factor
        win.R_g = np.eye(3)
        win.fixed[GRAV] = True
        win._epoch += 1
        its, _, factor = solve_window(win)
        self.stats["iterations"].append(its)
        return factor

    def set_velocity(self, f: Frame, p, R, v, bg, unknown_only: bool = False):
        """The image velocity of f's corners from the body's velocity and gyro rate at f.t
        (unknown_only: of its landmark corners only, into the prepared arrays)."""
        o = f.obs
        if o.n == 0:
            return
        imu = self.imu
        omega = kernels.gyro_at(float(f.t), int(np.searchsorted(imu.t, f.t)), imu.t, imu.gyro, bg)
        if o.known.all():     # every corner on a known board (the usual case): no landmark to look up
            if not unknown_only:
                o.vel = predicted_image_velocity(p, R, v, omega, self.win.p_bc, self.win.R_bc, o.P_w)
            return
        P = o.P_w.copy()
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
        ba0, bg0 = win.imu.ba, win.imu.bg       # the factors' linearisation biases (their rows)
        far = ((np.abs(win.x.ba[:-1] - ba0).max(axis=1) > o.repropagate_ba)
               | (np.abs(win.x.bg[:-1] - bg0).max(axis=1) > o.repropagate_bg))
        far = np.nonzero(far)[0]
        batch = [k for k in far if win.factors[k].pre._steps is not None]
        if batch:   # re-integrated in one batch
            pres = Preintegrated.reintegrate_all([win.factors[k].pre for k in batch], win.x.bg[batch], win.x.ba[batch])
            infl = [win.factors[k].inflation for k in batch]
            L = imu_sqrt_information(stack_preintegrated([inflated(p, x) for p, x in zip(pres, infl)]))
            for k, pre, x, Lk in zip(batch, pres, infl, L):
                win.set_factor(k, ImuFactor(pre, Lk, x, win.factors[k].flags))
        for k in far:
            fac = win.factors[k]
            if fac.pre._steps is None:   # a composed interval: integrate its samples again
                fr_i, fr_j = win.frames[k], win.frames[k + 1]
                f2 = self.imu.factor(fr_i.t, fr_j.t, win.x.bg[k], win.x.ba[k])
                new = ImuFactor(f2.pre, imu_sqrt_information(inflated(f2.pre, fac.inflation)), fac.inflation,
                                fac.flags | f2.flags)
                win.set_factor(k, new)

    def _pass(self) -> VioResult:
        o, bits = self.o, self.bits
        wall0 = time.perf_counter()
        accepted = self._accept()
        obs_seconds = time.perf_counter() - wall0
        init = None
        for a, f in enumerate(accepted):
            init = initialise(accepted, a, self.imu, self.T_ic0, o, self.model, self.gravity)
            if init is not None:
                break
            bits[f.index] |= FLAG_BITS["not_initialised"] | FLAG_BITS["not_supported"]
        backend, C_glob = 0.0, np.zeros((GLOBAL_DIM, GLOBAL_DIM))
        if init is None:
            self.say("vio: no frame to initialise from (no known board with enough tags in view)")
        else:
            backend, C_glob = self._run_window(accepted, init)
        return self._finish(accepted, init, backend, obs_seconds, C_glob)

    def _run_window(self, accepted: list[Frame], init: Init) -> tuple[float, np.ndarray]:
        """The window over the frames from the initialisation on. Returns (back-end seconds,
        the globals' covariance at the end)."""
        o, win, stats = self.o, self.win, self.stats
        backend = 0.0
        tic = time.perf_counter()
        self._start(accepted, init)
        f0 = win.frames[0]
        its, _, factor = solve_window(win)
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
        factor = factorize(H)
        if o.output == "smoothed":
            self.emit(np.arange(win.W), factor)
        C_glob = covariance(factor, win.dim, win.g0, GLOBAL_DIM)
        self.lm.close(win, list(win.lm_keys), factor)
        backend += time.perf_counter() - tic
        return backend, C_glob

    def _finish(self, accepted: list[Frame], init: Init | None, backend: float, obs_seconds: float,
                C_glob: np.ndarray) -> VioResult:
        """Flags, covariance scaling, re-anchoring and the summary: the result of the pass."""
        o, win, bits = self.o, self.win, self.bits
        # frames never estimated
        none = ~np.all(np.isfinite(self.out_T[:, :3, 3]), axis=1)
        bits[none & ((bits & (FLAG_BITS["out_of_order"] | FLAG_BITS["not_initialised"])) == 0)] |= \
            FLAG_BITS["not_supported"]
        C_glob = np.where(win.fixed[:, None] | win.fixed[None, :], 0.0, C_glob)
        self.inflation = covariance_inflation(self.tracks, self.imu_res, o.huber_threshold, o.window)
        if o.inflate_covariance:
            C_glob = C_glob * self.inflation["factor"]
            self.out_cov_cam *= self.inflation["frame_factor"]
            self.out_cov *= self.inflation["frame_factor"]
        T_imu_cam = make_transform(win.R_bc, win.p_bc)
        if o.reanchor and o.output == "smoothed" and init is not None:
            ok, T_b, C_b = reanchor(self.out_Tc, self.out_cov_cam, T_imu_cam, C_glob[:6, :6])
            self.out_T[ok], self.out_cov[ok] = T_b, C_b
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
        summary = run_summary(self, accepted, backend, obs_seconds, T_imu_cam, C_glob)
        summary["covariance_inflation"] = dict(self.inflation, applied=bool(o.inflate_covariance))
        tilt_std = float(np.sqrt(max(np.linalg.eigvalsh(C_glob[GRAV, GRAV]).max(), 0.0)))
        choice = self.tilt_choice or {"estimated": bool(o.estimate_gravity)}
        if o.estimate_gravity == "auto" and self.tilt_choice is None:
            choice = {"estimated": True, "note": "never tested: the motion did not tell the tilt from the "
                                                 "accelerometer bias (kept estimated)"}
        summary.update(gravity_estimated=bool(not win.fixed[GRAV.start]), gravity_board=g_dir.tolist(),
                       tilt_choice=dict(choice, mode=str(o.estimate_gravity)),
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
                         landmarks=self.lm.landmarks, summary=summary, options=o, gravity_world=g_dir, gravity_cov=g_cov)
