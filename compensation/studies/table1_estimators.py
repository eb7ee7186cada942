"""The estimators of the Table I study (compensation.studies.table1): the camera-only PnP
baseline, the camera + IMU VIO, the tag detections at the stops and the VIO's trajectory error
against the log's ground truth (the boards' layout from the stops' frames:
compensation.vision.board_layout.layout_from_images)."""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Callable

import numpy as np

def extras_matrix(extras: dict, key: str, where: str) -> np.ndarray:
    m = extras.get(key)
    if m is None:
        raise ValueError(f"{where}: {key} is missing (the mount of the sensor on the flange)")
    return np.asarray(m["data"] if isinstance(m, dict) else m, dtype=float).reshape(4, 4)


def frames_inside(stamps_ns: np.ndarray, windows_ns: np.ndarray) -> np.ndarray:
    """Indices of the stamps that fall inside any of the windows (M, 2) ns."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    inside = np.zeros(len(stamps), bool)
    for a, b in windows_ns:
        inside |= (stamps >= a) & (stamps <= b)
    return np.nonzero(inside)[0]


def pnp_estimate(log, windows_ns: np.ndarray, refine: str = "edges", workers: int = 2,
                 progress: Callable[[str], None] | None = None, detections: list | None = None) -> dict:
    """The camera-only baseline: board PnP of every frame inside a window (detections: one
    {tag id: corners} per frame of the log, e.g. the VIO front end's; None: detect here).
    Returns {stamps_ns, T_world_cam (N, 4, 4), n_tags (N,), frames (N,), seconds}."""
    from compensation.vision.camera import detect_tags  # noqa: PLC0415
    from compensation.vision.handeye import board_pose  # noqa: PLC0415
    say = progress or (lambda _m: None)
    stamps = np.asarray(log.cam_stamps_ns, dtype=np.int64)
    frames = frames_inside(stamps, windows_ns)
    boards = log.boards
    camera = log.camera

    def one(k):
        det = detections[int(k)] if detections is not None else detect_tags(camera, log.image(int(k)), refine=refine)
        return board_pose(camera, det, boards, min_tags=2)

    start = time.perf_counter()
    results = []
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for n, bp in enumerate(pool.map(one, frames), 1):
            results.append(bp)
            if n % max(1, len(frames) // 10) == 0 or n == len(frames):
                say(f"  pnp: {n}/{len(frames)} frames ({n / max(time.perf_counter() - start, 1e-9):.0f} frames/s)")
    good = [i for i, bp in enumerate(results) if bp is not None]
    return {"stamps_ns": stamps[frames[good]], "T_world_cam": np.stack([results[i].T_world_cam for i in good])
            if good else np.zeros((0, 4, 4)), "n_tags": np.array([results[i].n_tags for i in good], int),
            "rms_px": np.array([results[i].rms_px for i in good]), "frames": frames[good],
            "frames_tried": int(len(frames)), "seconds": time.perf_counter() - start}


def detect_windows(log, windows_ns: np.ndarray, refine: str = "edges", workers: int = 2,
                   progress: Callable[[str], None] | None = None) -> list[dict]:
    """Tag detections (compensation.vision.camera.detect_tags) of the frames inside the
    windows; one {tag id: corners} per frame of the log, empty outside the windows."""
    from compensation.vision.camera import detect_tags  # noqa: PLC0415
    say = progress or (lambda _m: None)
    frames = frames_inside(log.cam_stamps_ns, windows_ns)
    out: list[dict] = [{} for _ in log.cam_stamps_ns]
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for n, (k, det) in enumerate(zip(frames, pool.map(lambda k: detect_tags(log.camera, log.image(int(k)),
                                                                                    refine=refine), frames)), 1):
            out[int(k)] = det
            if n % max(1, len(frames) // 10) == 0 or n == len(frames):
                say(f"  detection: {n}/{len(frames)} frames at the stops")
    return out


def vio_estimate(log, progress: Callable[[str], None] | None = None, options=None, detections=None) -> dict:
    """The camera + IMU estimate (compensation.vio.estimator.run_vio) of the whole log."""
    try:
        from compensation.vio.estimator import run_vio  # noqa: PLC0415
    except ImportError as exc:
        raise ValueError(f"the VIO estimator (compensation.vio.estimator.run_vio) is not available ({exc}); "
                         "use --estimator pnp for the camera-only baseline") from None
    start = time.perf_counter()
    result = run_vio(log, options, progress=progress, detections=detections)
    t = np.asarray(result.t_s, dtype=float)
    stamps = log.t0_ns + np.round(t * 1e9).astype(np.int64)
    return {"result": result, "stamps_ns": stamps, "T_world_imu": np.asarray(result.T_world_imu, dtype=float),
            "valid": vio_valid(result), "seconds": time.perf_counter() - start}


def vio_valid(result) -> np.ndarray:
    """Poses the estimator supports (VioResult.supported: finite, not flagged not_supported,
    out_of_order or not_initialised)."""
    T = np.asarray(result.T_world_imu, dtype=float)
    ok = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    supported = getattr(result, "supported", None)
    if supported is not None:
        ok &= np.asarray(supported, dtype=bool)
    return ok


def trajectory_error(log, est) -> dict:
    """ATE / RPE of the VIO's IMU poses against the log's ground truth (when it has one)."""
    from analysis.trajectory import evaluate  # noqa: PLC0415
    gt = log.groundtruth
    ok = est["valid"]
    if gt is None or ok.sum() < 3:
        return {}
    from analysis.trajectory import ate, interpolate_poses, rpe  # noqa: PLC0415
    t_gt, t_est = log.time_s(gt.stamps_ns), log.time_s(est["stamps_ns"][ok])
    T_est = est["T_world_imu"][ok]
    try:
        inside, T_ref = interpolate_poses(t_gt, gt.T_world_imu, t_est)
        T_est = T_est[inside]
        out = {"against": "state_groundtruth_estimate0 (true IMU pose, 200 Hz) interpolated at the estimate's "
                          "times (linear / slerp)", "n": int(inside.sum()),
               "ate_se3_aligned_m": ate(T_ref, T_est, "se3").as_dict(),
               "ate_unaligned_m": ate(T_ref, T_est, "none").as_dict(),
               "rpe_translation_m": rpe(T_ref, T_est, "translation").as_dict(),
               "rpe_rotation_deg": rpe(T_ref, T_est, "rotation_deg").as_dict()}
        at_rest = evaluate(t_gt, gt.T_world_imu, t_est, est["T_world_imu"][ok], max_diff=0.003, align_mode="se3")
        out["evo_style_nearest_stamp"] = {"ate_se3_aligned_m": at_rest["ate"], "n_matched": at_rest["n_matched"]}
    except ValueError as exc:
        return {"trajectory_error": f"not computed: {exc}"}
    return {"trajectory_error": out}
