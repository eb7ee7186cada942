"""What a VIO run reports besides its states: the pose covariances, their inflation by what
the residuals show, the re-anchored body trajectory, the run's summary, and its errors
against a ground truth.

Output: one entry per camera frame (in the log's order): the smoothed estimate (the state
as it leaves the window, ``output="smoothed"``) or the newest-state estimate
(``output="newest"``, causal), with the marginal covariance of the pose from the window's
information matrix, converted to [x, y, z, rx, ry, rz] (world position, rotation about
the world axes), for the camera (``cov_cam``) and the IMU (``cov_pose``)
(``window_kernels.pose_covariances``). With ``reanchor`` (smoothed output) the IMU poses are the camera
poses times the final extrinsic (``reanchor``).

Covariance: the window's inverse information assumes white errors of the stated sizes.
With ``inflate_covariance`` (default) it is scaled by what the residuals show
(``covariance_inflation``, ``estimation.correlation``): the globals (extrinsic, td, tilt) by the
larger of the corner and IMU products variance factor x integrated autocorrelation time
(consecutive frames per corner, consecutive IMU intervals), a frame's pose by the corner
variance factor x min(tau, window). Measured on seeded cell logs
(benchmarks/vio_consistency.py): the corners of a still camera repeat their errors, tau 3-8
frames; the extrinsic translation's NEES is 0.55-2.5 with the scaling, 1.5-9.2 without
(0.9-24 before the tilt was estimated), all 6 logs under the 3-dof 99 % bound, mean 1.0: on
the safe side, the IMU's part of the information is scaled as if it were the corners'.
The summary's ``covariance_inflation`` holds the figures.
"""
from __future__ import annotations

import numpy as np

from compensation.estimation.correlation import integrated_autocorrelation_time, variance_factor
from compensation.vio.options import FLAG_BITS, FLAGS, UNSUPPORTED, VioResult
from robots.transforms import invert_transform, skew


def covariance_inflation(tracks: list, imu_res: list, huber_threshold: float, window: int) -> dict:
    """How much less the run knows than its information matrix says (estimation.correlation):
    the variance factors of the whitened corner and IMU residuals (1 when the stated noise
    is right) and their integrated autocorrelation times, over consecutive frames per
    corner and over consecutive IMU intervals (1 when the errors are white). The globals
    (extrinsic, time offset, tilt), estimated from the whole run, are scaled by the larger
    of the two sensors' products (a conservative choice: both sensors inform them); a
    frame's pose, from the corners of the window's frames, by the corner variance factor
    times min(tau, window)."""
    out = {"factor": 1.0, "visual_variance_factor": float("nan"), "visual_correlation_frames": 1.0,
           "imu_variance_factor": float("nan"), "imu_correlation_intervals": 1.0,
           "frame_factor": 1.0}
    k = huber_threshold
    if tracks:
        fi, ki, ri = zip(*tracks)
        fi = np.array(fi)
        frames = np.unique(fi)
        counts = [len(x) for x in ki]
        ks = np.concatenate(ki).astype(np.int64)
        keys = np.unique(ks)
        r = np.concatenate(ri)
        n = np.linalg.norm(r, axis=1, keepdims=True)
        X = np.full((len(frames), len(keys), 2), np.nan)
        X[np.repeat(np.searchsorted(frames, fi), counts), np.searchsorted(keys, ks)] = \
            r * np.minimum(1.0, k / np.maximum(n, 1e-12))   # Huber-clipped
        s2 = variance_factor(X[np.isfinite(X)])
        tau = integrated_autocorrelation_time(X)
        # a frame's smoothed pose averages the window's frames (tied by the IMU): min(tau, window)
        # times fewer independent corners than the information counts
        out.update(visual_variance_factor=s2, visual_correlation_frames=tau,
                   frame_factor=max(1.0, s2) * min(tau, float(window)))
        out["factor"] = max(out["factor"], max(1.0, s2) * tau)
    if imu_res:
        fr = np.concatenate([a for a, _ in imu_res])
        R = np.concatenate([b for _, b in imu_res])[np.argsort(np.concatenate([a for a, _ in imu_res]))]
        R = R[:, :9]   # the preintegrated [p, v, theta] (the bias walks are states' differences)
        s2 = variance_factor(R)
        tau = integrated_autocorrelation_time(R[:, None, :])
        out.update(imu_variance_factor=s2, imu_correlation_intervals=tau, imu_factors=int(len(fr)))
        out["factor"] = max(out["factor"], max(1.0, s2) * tau)
    return out


def reanchor(T_cam: np.ndarray, cov_cam: np.ndarray, T_imu_cam: np.ndarray, C_ext: np.ndarray):
    """Body poses from the camera poses (what the tags pin) and the final extrinsic.

    A frame's body pose leaves the window with the extrinsic estimate of that moment,
    which converges over the run (by mm in the first seconds of motion); the camera pose
    does not depend on that split. So the final body trajectory is T_wc T_bc^-1 with the
    final T_bc: no steps where the extrinsic moved, and early frames as good as late
    ones. Covariance: propagated from the camera pose's and the final extrinsic's (their
    correlation, small, is left out). Returns (rows with a camera pose (n,), their body
    poses, their body pose covariances)."""
    ok = np.all(np.isfinite(T_cam[:, :3, 3]), axis=1)
    if not ok.any():
        return ok, T_cam[ok], cov_cam[ok]
    T_ci = invert_transform(T_imu_cam)
    Tc = T_cam[ok]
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
    C = Jc @ cov_cam[ok] @ np.swapaxes(Jc, 1, 2) + Je @ C_ext @ np.swapaxes(Je, 1, 2)
    return ok, Tb, C


def run_summary(run, accepted, backend, obs_seconds, T_imu_cam, C_glob) -> dict:
    """The summary of a pass (``estimator._Run``: its options, statistics, flags and
    outputs): frames, tags, residuals, the globals and their std, timings."""
    o, stats, bits, log = run.o, run.stats, run.bits, run.log
    est = np.all(np.isfinite(run.out_T[:, :3, 3]), axis=1)
    acc = np.array([f.index for f in accepted], int)
    tags = stats["tags"][acc] if len(acc) else np.zeros(0, int)
    span = float(np.nanmax(run.out_t) - np.nanmin(run.out_t)) if est.any() else 0.0
    rms_white = float(np.sqrt(stats["sq_residual"] / max(stats["n_residual"], 1)))
    std = np.sqrt(np.clip(np.diag(C_glob), 0, None))
    its = np.array(stats["iterations"]) if stats["iterations"] else np.zeros(1)
    out = {
        "frames": int(run.n),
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
        "corner_sigma_source": run.sigma_source,
        "corner_noise_estimate": None if run.corner_noise is None else run.corner_noise.as_dict(),
        "iterations": {"mean": float(its.mean()), "max": int(its.max())},
        "flags": {name: int(np.count_nonzero(bits & FLAG_BITS[name])) for name in FLAGS},
        "log_seconds": span,
        "backend_seconds": float(backend),
        "backend_ms_per_frame": float(backend / max(int(est.sum()), 1) * 1e3),
        "backend_real_time_factor": float(span / backend) if backend > 0 else float("nan"),
        "observation_seconds": float(obs_seconds),
        "detection": {k: v for k, v in run.det_stats.items() if k != "unreadable_frames"},
        "window": o.window,
        "keyframes": o.keyframes,
        "output": o.output,
        "T_imu_cam": T_imu_cam.tolist(),
        "extrinsic_translation_m": T_imu_cam[:3, 3].tolist(),
        "extrinsic_translation_std_m": std[:3].tolist(),
        "extrinsic_rotation_std_deg": np.rad2deg(std[3:6]).tolist(),
        "extrinsic_estimated": bool(o.estimate_extrinsic),
        "time_offset_s": float(run.win.td),
        "time_offset_std_s": float(std[6]),
        "time_offset_estimated": bool(o.estimate_time_offset),
        "time_offset_prior_s": float(o.time_offset_s),
        "time_offset_prior_source": run.time_offset_source,
        "landmarks": int(len(run.lm.landmarks)),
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
