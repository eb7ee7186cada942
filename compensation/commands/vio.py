"""`compensate vio`: camera + IMU log -> tool (IMU body) and camera poses with covariance."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import click
import numpy as np


@click.command(name="vio")
@click.option("--log", "log_dir", required=True, type=click.Path(exists=True, file_okay=False), metavar="DIR",
              help="Camera + IMU log in the EuRoC layout (the mav0 directory or its parent).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Output directory (created; files are written atomically).")
@click.option("--window", type=click.IntRange(min=3), default=8, show_default=True,
              help="Frames in the sliding window.")
@click.option("--no-extrinsic", is_flag=True, help="Hold the camera-IMU extrinsic at cam0/sensor.yaml's T_BS.")
@click.option("--no-time-offset", is_flag=True,
              help="Hold the camera-IMU time offset at cam0/sensor.yaml's timeshift_cam_imu (0 when not stated).")
@click.option("--level-boards", is_flag=True,
              help="Hold gravity along the boards' -z (boards levelled by hand). Default: the boards' tilt is "
                   "estimated until the motion tells it from the accelerometer bias, then kept only if it is "
                   "significant against its own uncertainty.")
@click.option("--estimate-tilt", is_flag=True, help="Estimate the boards' tilt to the end, significant or not.")
@click.option("--keyframes", type=click.Choice(["all", "motion"]), default="all", show_default=True,
              help="all: every frame stays a window state; motion: frames that barely moved are dropped "
                   "VINS-Mono style.")
@click.option("--output", "output", type=click.Choice(["smoothed", "newest"]), default="smoothed", show_default=True,
              help="smoothed: each pose as it leaves the window; newest: as it is first estimated (causal).")
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True,
              help="Processes for the tag detection (excluded from the back end's real-time figure).")
@click.option("--no-cache", is_flag=True, help="Detect again even when DIR/detections.npz holds this log's tags.")
@click.option("--layout", type=click.Choice(["estimate", "stated"]), default="estimate", show_default=True,
              help="estimate: the boards' layout from the still frames (the robot at rest by joints/data.csv) when "
                   "the log has two boards or more and states a survey (a prior) or no layout; the first board is "
                   "the datum. stated: hold the boards at cam0/sensor.yaml's layout.")
@click.option("--layout-frames", type=click.IntRange(min=1), default=200, show_default=True, metavar="N",
              help="At most N still frames seeing two boards (evenly spread) in the layout estimate.")
@click.option("--corner-sigma-px", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="PX",
              help="Corner noise per axis, px (default: estimated from the log's per-board PnP residuals).")
def command(log_dir, out_dir, window, no_extrinsic, no_time_offset, level_boards, estimate_tilt, keyframes, output,
            workers, no_cache, layout, layout_frames, corner_sigma_px):
    """Visual-inertial estimation of the tool pose (the seed paper's sliding-window estimator,
    after VINS-Mono): AprilTag corners of the log's boards and the IMU, fused with the
    camera-IMU extrinsic and time offset estimated online.

    \b
    Writes to DIR:
      poses.tum            IMU (body) poses in the world (board) frame, TUM: t x y z qx qy qz qw
                           (t: s since 1970 on the IMU clock); supported frames only
      camera_poses.tum     the camera poses of the same frames
      covariance.csv       per row of poses.tum: the 6 x 6 upper triangle of [x y z rx ry rz]
                           (m, rad; rotation about the world axes)
      camera_covariance.csv  the same for camera_poses.tum
      flags.csv            every frame: stamp, state time, flags (ok, no_tags, few_tags, imu_only,
                           imu_gap, imu_saturated, dropped_frame, out_of_order, reseeded,
                           not_supported, not_initialised), in poses.tum or not
      summary.json         tracking quality (tags per frame, reprojection rms, frames without tags),
                           extrinsic, time offset and the boards' tilt with their std (scaled by the
                           residuals' variance factor and time correlation: covariance_inflation),
                           back-end speed, the boards' layout estimate (board_layout: shifts and
                           turns from the stated layout, their sigmas, corner sigma, frames used;
                           or why it was held), and with ground truth in the log: ATE / RPE against it
      detections.npz       the tag detections (a re-run skips detection)

    \b
    Example:
      compensate simulate --scenario paper_table1 --out run
      compensate vio --log run --out run/vio
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small dense solves: threads only cost here
    from compensation.cli import UserInputError  # noqa: PLC0415
    from compensation.io.euroc import read_euroc  # noqa: PLC0415
    from compensation.vio.estimator import run_vio  # noqa: PLC0415
    from compensation.vio.options import VioOptions  # noqa: PLC0415
    from compensation.vision.board_layout import layout_from_images  # noqa: PLC0415
    from compensation.vision.frontend import CACHE_NAME, FrontendOptions, detect_log  # noqa: PLC0415
    from robots.io import check_writable  # noqa: PLC0415

    start = time.perf_counter()
    if level_boards and estimate_tilt:
        raise click.UsageError("--level-boards and --estimate-tilt: give one of them (neither: chosen by the data)")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise click.UsageError(f"--out {out}: exists and is not a directory")
    check_writable(out, directory=True, command="compensate vio")
    out.mkdir(parents=True, exist_ok=True)
    log = read_euroc(log_dir)
    n = len(log.cam_stamps_ns)
    click.echo(f"vio: {log.root}: {n} frames at {log.camera.rate_hz:g} Hz, {len(log.imu.t)} IMU samples, "
               f"{len(log.boards)} boards")
    if not log.boards:
        raise UserInputError(f"{log.root / 'cam0' / 'sensor.yaml'}: no boards (the estimator needs a known board "
                             "in view to start)")
    if no_cache and (out / CACHE_NAME).exists():
        (out / CACHE_NAME).unlink()
    detections, det = detect_log(log, FrontendOptions(workers=workers), cache_dir=out, progress=click.echo)
    if layout == "estimate":
        log, layout_info = layout_from_images(log, detections, progress=lambda m: click.echo(f"vio: {m}"),
                                              max_frames=layout_frames)
    else:
        layout_info = {"estimated": False, "note": "--layout stated: the boards held at cam0/sensor.yaml's layout"}
    options = VioOptions(window=window, estimate_extrinsic=not no_extrinsic, estimate_time_offset=not no_time_offset,
                         estimate_gravity=False if level_boards else True if estimate_tilt else "auto",
                         keyframes=keyframes, output=output, frames_per_solve=min(5, window - 1),
                         corner_sigma_px=corner_sigma_px)
    res = run_vio(log, options, progress=click.echo, detections=detections)

    gtm = _write_outputs(out, log, res, det, layout_info)
    _report(res, det, gtm, len(log.cam_stamps_ns))
    click.echo(f"wrote poses.tum, camera_poses.tum, covariance.csv, flags.csv, summary.json to {out} "
               f"in {time.perf_counter() - start:.1f} s")
    ok = res.supported
    if not ok.any():
        raise UserInputError(f"{log.root}: no frame could be estimated (see {out / 'flags.csv'})")


def _write_outputs(out: Path, log, res, det: dict, layout_info: dict):
    """poses.tum, camera_poses.tum, covariance.csv, camera_covariance.csv, flags.csv and
    summary.json of a run, written together into out. Returns the ground-truth metrics (or None)."""
    import pandas as pd  # noqa: PLC0415
    from compensation.io.tum import write_covariance, write_tum  # noqa: PLC0415
    from compensation.vio.options import FLAG_BITS  # noqa: PLC0415
    from compensation.vio.report import ground_truth_metrics  # noqa: PLC0415
    from robots.io import atomic_directory, atomic_write_csv, atomic_write_text, json_ready  # noqa: PLC0415
    n = len(log.cam_stamps_ns)
    ok = res.supported
    t = res.stamps_imu_s
    comment = (f"compensate vio of {log.root}; world = the boards' frame; t: s since 1970, IMU clock; "
               f"{int(ok.sum())} of {n} frames (the rest: flags.csv)")
    std = np.sqrt(np.clip(np.einsum("nii->n", res.cov_pose[:, :3, :3]), 0, None))
    flags = pd.DataFrame({"frame": np.arange(n), "stamp_ns": res.stamps_ns, "t_s": res.t_s,
                          "flags": res.flags, "flag_bits": res.flag_bits, "in_poses_tum": ok,
                          "position_std_mm": std * 1e3})
    summary = dict(res.summary)
    summary["log"] = str(log.root)
    summary["detection"] = {k: v for k, v in det.items() if k != "unreadable_frames"}
    summary["detection"]["unreadable_frames"] = len(det.get("unreadable_frames", []))
    summary["board_layout"] = layout_info
    gtm = ground_truth_metrics(log, res)
    if gtm is not None:
        summary["ground_truth"] = gtm
    tt = log.cam_extras.get("time_offset_truth") if isinstance(log.cam_extras, dict) else None
    if isinstance(tt, dict) and "timeshift_cam_imu_s" in tt:
        summary["time_offset_error_s"] = res.time_offset_s - float(tt["timeshift_cam_imu_s"])
    summary["flag_bits"] = FLAG_BITS
    summary["files"] = ["poses.tum", "camera_poses.tum", "covariance.csv", "camera_covariance.csv", "flags.csv",
                        "summary.json", "detections.npz"]
    with atomic_directory(out, command="compensate vio") as stage:  # the whole set, or the old one
        write_tum(stage / "poses.tum", t[ok], res.T_world_imu[ok], comments=["IMU (body) poses: " + comment])
        write_tum(stage / "camera_poses.tum", t[ok], res.T_world_cam[ok], comments=["camera poses: " + comment])
        write_covariance(stage / "covariance.csv", t[ok], res.cov_pose[ok])
        write_covariance(stage / "camera_covariance.csv", t[ok], res.cov_cam[ok])
        atomic_write_csv(flags, stage / "flags.csv", float_format="%.9g")
        atomic_write_text(stage / "summary.json", json.dumps(json_ready(summary), indent=2) + "\n")
    return gtm


def _report(res, det: dict, gtm: dict | None, n: int):
    """The run's one-line reports: tracking, extrinsic, tilt, covariance scaling, speed, errors."""
    s = res.summary
    click.echo(f"vio: {s['frames_supported']}/{n} frames supported; {s['tags_per_frame']['mean']:.1f} tags a frame, "
               f"{s['frames_without_tags']} frames without tags; reprojection rms {s['reprojection_rms_px']:.3f} px")
    p_std, r_std = res.extrinsic_std
    click.echo(f"vio: extrinsic t = {np.round(res.T_imu_cam[:3, 3] * 1e3, 3).tolist()} mm "
               f"(std {np.round(p_std * 1e3, 3).tolist()} mm, rotation std {np.round(np.rad2deg(r_std), 4).tolist()} "
               f"deg); time offset {res.time_offset_s * 1e3:.3f} +- {res.time_offset_std_s * 1e3:.3f} ms")
    tc = s["tilt_choice"]
    if "statistic" in tc:
        click.echo(f"vio: the boards' tilt tested at t = {tc['decided_at_s']:.2f} s: {tc['tilt_deg']:.3f} +- "
                   f"{tc['tilt_std_deg']:.3f} deg, chi-square {tc['statistic']:.2f} against {tc['limit']:.2f}: "
                   f"{'estimated' if tc['estimated'] else 'held level'}")
    if s["gravity_estimated"]:
        click.echo(f"vio: boards tilted {s['board_tilt_deg']:.3f} +- {s['board_tilt_std_deg']:.3f} deg from level "
                   f"(gravity in their frame {np.round(s['gravity_board'], 5).tolist()})")
    ci = s["covariance_inflation"]
    if ci["applied"]:
        click.echo(f"vio: covariances scaled by what the residuals show: x{ci['factor']:.2f} for the extrinsic, time "
                   f"offset and tilt, x{ci['frame_factor']:.2f} for the poses (corner variance factor "
                   f"{ci['visual_variance_factor']:.2f}, correlated over {ci['visual_correlation_frames']:.1f} frames)")
    click.echo(f"vio: back end {s['backend_ms_per_frame']:.2f} ms a frame ({s['backend_real_time_factor']:.1f}x real "
               f"time); detection {det.get('seconds', 0.0):.1f} s")
    if gtm is not None:
        click.echo(f"vio: against the ground truth: ATE rmse {gtm['ate']['rmse'] * 1e3:.4f} mm (SE(3)-aligned), "
                   f"RPE rmse {gtm.get('rpe_translation', {}).get('rmse', float('nan')) * 1e3:.4f} mm per frame")
