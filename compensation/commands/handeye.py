"""`compensate handeye`: eye-in-hand camera-to-body (flange) transform from images of a target and body poses."""
from __future__ import annotations

from pathlib import Path

import click

from compensation.commands._parsing import camera_input_options


@click.command(name="handeye")
@camera_input_options
@click.option("--poses", "poses_path", required=True, type=click.Path(exists=True, dir_okay=False), metavar="P",
              help="The body's poses: a tracked body 'timestamp [ns], x, y, z, qx, qy, qz, qw' (m, scalar-last), or "
                   "a joint stream '#timestamp [ns], q1_rad...' (or _deg) with --model.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="F",
              help="Output hand-eye YAML.")
@click.option("--model", "model_arg", default=None, metavar="M",
              help="Robot description (bundled name or YAML) for a joint stream: flange poses by its nominal FK.")
@click.option("--lens", type=click.Choice(["radtan4", "radtan5", "rational", "auto"]), default="radtan4",
              show_default=True, help="Lens model of the joint fit; auto: the one with the least error on images held "
                                      "out of the fit (4 folds; 12 more fits).")
@click.option("--estimate-time-offset", is_flag=True,
              help="Estimate the image-to-pose time offset in the fit (on the yac-mocap images it raised the held-out "
                   "error: off by default).")
@click.option("--jackknife/--no-jackknife", default=True, show_default=True,
              help="Leave-one-image-out spread of every parameter (the honest uncertainty; one refit per image).")
def command(poses_path, images_dir, target_path, out_path, model_arg, corners_path, lens, estimate_time_offset,
            jackknife, size):
    """Eye-in-hand calibration: the camera's pose on the body (a robot flange or any tracked
    body), the target's pose in the body's world, the intrinsics and, if asked, the time
    offset, in one least squares on the corner reprojection. The body's pose is interpolated
    at each image's stamp (positions linearly, rotations by SLERP): body and camera need not
    be synchronised. Corners hidden or disturbed (mocap markers) are down-weighted by a
    robust loss; the body's own error at each image is estimated as a random effect.

    \b
    Writes F (YAML): T_body_cam and T_world_target (4 x 4, with 1-sigma rotation in deg
    and translation in mm), intrinsics and distortion with std, the time offset, corner
    noise, RMS, and the pose source's estimated error. std is the larger of the formal
    and the jackknife one.

    \b
    Example:
      compensate handeye --poses ../shared/data/yac-mocap/body0/data.csv \\
          --images ../shared/data/yac-mocap/cam0 \\
          --target ../shared/data/yac-mocap/calib_mocap-intel_d435i.yaml --out handeye.yaml
    """
    import numpy as np  # noqa: PLC0415
    import yaml  # noqa: PLC0415

    from compensation.cli import UserInputError  # noqa: PLC0415
    from compensation.commands._parsing import camera_detections, image_size  # noqa: PLC0415
    from compensation.io.camera_inputs import read_target  # noqa: PLC0415
    from compensation.vision.eye_in_hand import (detect_images, fit_eye_in_hand, initial_guess,  # noqa: PLC0415
                                                 jackknife as jack, select_lens_model, target_views)
    from robots.io import atomic_write_text, check_writable, json_ready  # noqa: PLC0415

    check_writable(Path(out_path), command="compensate handeye")
    target = read_target(target_path)
    track, kind = _pose_source(poses_path, model_arg)
    folder, dets, source = camera_detections(images_dir, target, corners_path, progress=click.echo)
    inside = track.covers(folder.stamps_ns, 0.1)
    if not inside.all():
        click.echo(f"handeye: {int((~inside).sum())} images outside the poses' time span (+- 0.1 s) left out")
    idx = np.nonzero(inside)[0]
    views, stamps = target_views([dets[i] for i in idx], folder.stamps_ns[idx], target, frames=idx)
    click.echo(f"handeye: {len(views)} images with 8 or more target points, poses from {kind} ({source})")
    if len(views) < 3:
        raise UserInputError(f"{images_dir}: only {len(views)} images show the target with poses around them "
                             "(3 are needed)")
    wh = image_size(folder, size)
    intr, X0, Z0 = initial_guess(views, stamps, track, wh)
    click.echo(f"handeye: first guess: calibrateCamera {intr.rms_px:.3f} px, hand-eye t "
               f"{np.round(X0[:3, 3] * 1e3, 1).tolist()} mm")
    if source == "images" and hasattr(target, "n_tags"):  # detect again with the first camera model
        dets2 = detect_images([folder.image(int(i)) for i in views.frames], target, intr.camera())
        views, stamps = target_views(dets2, stamps, target, frames=views.frames)
    if lens == "auto":
        lens, scores = select_lens_model(views, stamps, track, wh, intr.K, intr.dist, X0, Z0,
                                         estimate_time_offset=estimate_time_offset, progress=click.echo)
        click.echo(f"handeye: lens {lens} (held-out folds: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()) + " px)")
    res = fit_eye_in_hand(views, stamps, track, wh, intr.K, intr.dist, X0, Z0, lens=lens,
                          estimate_time_offset=estimate_time_offset)
    click.echo(f"handeye: joint fit: {res.rms_px:.3f} px RMS over the inliers ({res.n_outliers} of {res.n_points} "
               f"corners down-weighted), corner sigma {res.sigma_px:.3f} px")
    if jackknife:
        click.echo(f"handeye: jackknife over {len(views)} images ...")
        res.jackknife_std = jack(views, stamps, track, res)
    doc = res.as_dict()
    doc.update({"body": "the robot flange (nominal FK of the joints)" if kind == "joints" else "the tracked body",
                "poses": str(poses_path), "target": str(target_path), "source": source,
                "images_used": [int(folder.stamps_ns[i]) for i in views.frames]})
    atomic_write_text(Path(out_path), "# compensate handeye\n" + yaml.safe_dump(json_ready(doc), sort_keys=False))
    d = doc["T_body_cam"]
    click.echo(f"handeye: t_body_cam {np.round(res.T_body_cam[:3, 3] * 1e3, 2).tolist()} mm "
               f"(std {np.round(d['std_translation_mm'], 2).tolist()} mm, rotation std "
               f"{np.round(d['std_rotation_deg'], 3).tolist()} deg); time offset {res.time_offset_s * 1e3:.2f} ms")
    click.echo(f"wrote {out_path}")


def _pose_source(path: str, model_arg: str | None):
    """(PoseTrack, 'tracked body' | 'joints') of --poses."""
    from compensation.cli import UserInputError  # noqa: PLC0415
    from compensation.io.camera_inputs import read_body_poses  # noqa: PLC0415
    from compensation.vision.eye_in_hand import PoseTrack  # noqa: PLC0415
    with open(path, encoding="utf-8", errors="replace") as f:
        header = f.readline()
    cols = {c.strip().lstrip("#").split("[")[0].strip() for c in header.split(",")}
    if {"x", "y", "z", "qx", "qy", "qz", "qw"} <= cols:
        t, T = read_body_poses(path)
        return PoseTrack(t, T, str(path)), "tracked body"
    if model_arg is None:
        raise UserInputError(f"{path}: not a tracked body (timestamp [ns], x, y, z, qx, qy, qz, qw): a joint stream "
                             "needs --model")
    from compensation.io.joint_stream import read_joint_stream  # noqa: PLC0415
    from compensation.vision.handeye import flange_poses  # noqa: PLC0415
    from robots.description import load_robot  # noqa: PLC0415
    robot = load_robot(model_arg)
    stream = read_joint_stream(path, robot.n_joints)
    return PoseTrack(stream.stamp_ns, flange_poses(robot, stream.q), str(path)), "joints"
