"""`compensate intrinsics`: camera intrinsics from images (or detections) of a calibration target."""
from __future__ import annotations

from pathlib import Path

import click

from compensation.commands._parsing import camera_input_options


@click.command(name="intrinsics")
@camera_input_options
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="F",
              help="Output intrinsics YAML.")
@click.option("--lens", type=click.Choice(["radtan4", "radtan5"]), default="radtan4", show_default=True,
              help="Radial-tangential distortion with k3 held at 0 (radtan4) or estimated (radtan5).")
@click.option("--write-corners", "corners_out", default=None, type=click.Path(dir_okay=False), metavar="CSV",
              help="Also write the detections used as corners.csv (the target's corner order).")
def command(images_dir, target_path, out_path, corners_path, lens, corners_out, size):
    """Calibrate a camera's intrinsics (pinhole, radial-tangential) from views of a
    printed target. Tags are found by OpenCV's aruco (a Kalibr AprilGrid's 2-bit border
    included) and refined by cornerSubPix; the fit is OpenCV's calibrateCamera, then
    corners beyond the robust loss (a marker over a corner, a mis-detection) are dropped by
    their residual and the camera calibrated again.

    \b
    Writes F (YAML): intrinsics [fu, fv, cu, cv], distortion_coefficients, resolution (the
    fields of a EuRoC cam0/sensor.yaml), their 1-sigma std, reprojection RMS, views, corners.

    \b
    Example:
      compensate intrinsics --images ../shared/data/yac-mocap/cam0 \\
          --target ../shared/data/yac-mocap/calib_mocap-intel_d435i.yaml --out intrinsics.yaml
    """
    import numpy as np  # noqa: PLC0415
    import yaml  # noqa: PLC0415

    from compensation.cli import UserInputError  # noqa: PLC0415
    from compensation.commands._parsing import camera_detections, image_size  # noqa: PLC0415
    from compensation.io.camera_inputs import corners_from_frames, read_target, write_corners_csv  # noqa: PLC0415
    from compensation.vision.eye_in_hand import target_views  # noqa: PLC0415
    from compensation.vision.intrinsics import calibrate_robust  # noqa: PLC0415
    from robots.io import atomic_write_text, check_writable  # noqa: PLC0415

    check_writable(Path(out_path), command="compensate intrinsics")
    target = read_target(target_path)
    folder, dets, source = camera_detections(images_dir, target, corners_path, progress=click.echo)
    views, _ = target_views(dets, folder.stamps_ns, target)
    click.echo(f"intrinsics: {len(views)} of {len(dets)} images with 8 or more points of the target ({source})")
    if len(views) < 3:
        raise UserInputError(f"{images_dir}: only {len(views)} images show the target with 8 or more points "
                             "(3 are needed)")
    wh = image_size(folder, size)
    result, kept, dropped = calibrate_robust(views, wh, estimate_k3=lens == "radtan5")
    v, s = result.values, result.std
    n_dist = 5 if lens == "radtan5" else 4
    names = ("k1", "k2", "p1", "p2", "k3")[:n_dist]
    doc = {"camera_model": "pinhole", "distortion_model": "radial-tangential", "lens": lens,
           "resolution": [int(wh[0]), int(wh[1])],
           "intrinsics": [v["fx"], v["fy"], v["cx"], v["cy"]],
           "distortion_coefficients": [v[n] for n in names],
           "std": {"intrinsics": [s["fx"], s["fy"], s["cx"], s["cy"]], "distortion_coefficients": [s[n] for n in names],
                   "note": "1 sigma, OpenCV's from the residual variance (corners taken as independent)"},
           "rms_px": result.rms_px, "n_views": result.n_views, "n_points": result.n_points,
           "corners_dropped": dropped, "target": str(target_path), "source": source}
    atomic_write_text(Path(out_path), "# compensate intrinsics\n" + yaml.safe_dump(
        {k: (np.asarray(val).tolist() if isinstance(val, np.ndarray) else val) for k, val in doc.items()},
        sort_keys=False))
    if corners_out:
        write_corners_csv(corners_out, corners_from_frames(folder.stamps_ns, dets, target))
        click.echo(f"wrote {corners_out}")
    click.echo(f"intrinsics: fx {v['fx']:.2f} +- {s['fx']:.2f}, fy {v['fy']:.2f} +- {s['fy']:.2f}, "
               f"cx {v['cx']:.2f}, cy {v['cy']:.2f} px; k1 {v['k1']:.4f}, k2 {v['k2']:.4f}; "
               f"RMS {result.rms_px:.3f} px over {result.n_points} corners ({dropped} dropped by residual)")
    click.echo(f"wrote {out_path}")
