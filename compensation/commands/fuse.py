"""`compensate fuse`: calibrate the robot from the tool camera + IMU + encoders, no tracker."""
from __future__ import annotations

from pathlib import Path

import click

from robots.description import load_robot
from robots.io import check_writable

from compensation.commands._parsing import split_list
from compensation.io.results import write_fusion_outputs


@click.command(name="fuse")
@click.option("--robot", "robot_name", required=True, metavar="R",
              help="Nominal robot: a bundled name or a description YAML (its tool point is kept: no camera sees it).")
@click.option("--log", "log_dir", required=True, type=click.Path(exists=True, file_okay=False), metavar="DIR",
              help="Camera + IMU log in the EuRoC layout with joints/data.csv and the boards in cam0/sensor.yaml.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Output directory: model.yaml, fusion.json, residuals.csv, corrected_poses.tum.")
@click.option("--terms", default=None, metavar="LAYERS",
              help="Error layers to consider (geometry, compliance, gear, gear_high, backlash; and the boards' "
                   "print scale, board_scale). Default: all; k-fold validation over the stops drops a layer that "
                   "does not lower the held-out error.")
@click.option("--folds", default=5, show_default=True, type=click.IntRange(min=0),
              help="k of the k-fold validation over the stops (0: keep every requested layer).")
@click.option("--free-boards/--fixed-boards", default=None,
              help="Estimate every board's pose but the first (the layout in the log is then a survey prior, "
                   "1 mm / 0.1 deg), or hold the log's layout. Default: free when cam0/sensor.yaml says the layout "
                   "is a survey (boards_layout: {source: survey}), else fixed.")
@click.option("--refine-focal", is_flag=True,
              help="Refine the camera's focal length (relative, prior 0.1 %%): a calibration's focal-length error "
                   "puts every board too far or too near. Off by default: with an unbiased calibration it costs "
                   "more than it gains (docs/realistic_cell.md).")
@click.option("--no-time-offset", is_flag=True, help="Keep the encoder-camera time offset at 0.")
@click.option("--frames-per-stop", default=20, show_default=True, type=click.IntRange(min=1),
              help="Frames averaged at each stop.")
@click.option("--motion-rate-hz", default=10.0, show_default=True, type=click.FloatRange(min=0.0),
              help="Frames per second used while the robot moves (they observe the time offset; 0: none).")
@click.option("--camera", "camera", default="boards", show_default=True, type=click.Choice(["boards", "vio"]),
              help="The program's camera poses: the boards' tags (PnP per board, averaged over each dwell) or the "
                   "VIO's poses (compensate vio's estimator, run on the log).")
@click.option("--vio", "use_vio", is_flag=True,
              help="Run the VIO on the log and fuse the trajectory with its poses (implied by --camera vio).")
@click.option("--solver", default="clarabel", show_default=True,
              type=click.Choice(["clarabel", "osqp", "ipopt", "snopt"]),
              help="Drake solver of each linearised step of the program.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1), help="Processes for detection.")
def command(robot_name, log_dir, out_dir, terms, folds, free_boards, refine_focal, no_time_offset, frames_per_stop,
            motion_rate_hz, camera, use_vio, solver, workers):
    """Calibrate a robot from its tool camera, IMU and encoders, in one Drake MathematicalProgram.

    The tags of the boards give the camera's pose at every stop (the dwell's frames averaged)
    and while moving; the program estimates, together, the robot's error parameters (DH with
    Hayati beta, compliance, gear, backlash: the layers of `compensate calibrate`), the
    camera-to-flange transform, the boards-to-base transform, the encoder-camera time offset
    and (--free-boards) the boards' layout, under data-sheet priors and physical bounds. The
    IMU finds the vertical (gravity loads the compliance model). Parameters the camera cannot
    separate are fixed and the report says what absorbs them. The solve time is printed.

    The model's base is in the boards' frame: to use it with a tracker, register it on 10
    poses with `compensate calibrate --model DIR/model.yaml --measurements M.csv --only base,tool`
    (the reflector's offset on the flange is not seen by the camera). Plan the run's poses so
    the boards stay in view (compensation.fusion.board_poses).

    \b
    Outputs in DIR:
      model.yaml           the calibrated model (loads wherever --robot or --model is taken)
      fusion.json          parameters and nuisances with std devs, residuals, faults, timings
      residuals.csv        one row per camera observation
      corrected_poses.tum  the fused tool pose along the run (model + camera by covariance)

    \b
    Example:
      compensate simulate --scenario fusion_calibration_kr210 --out run
      compensate fuse --robot run/nominal.yaml --log run --out fused
    """
    from compensation.fusion.calibration import FusionOptions  # noqa: PLC0415
    from compensation.fusion.frontend import FrontendSettings, inputs_from_log  # noqa: PLC0415
    from compensation.fusion.pipeline import fuse  # noqa: PLC0415

    say = lambda text: click.echo(f"fuse: {text}")  # noqa: E731
    robot = load_robot(robot_name)
    layers = split_list(terms)
    settings = FrontendSettings(frames_per_stop=frames_per_stop, motion_rate_hz=motion_rate_hz, workers=workers)
    out = Path(out_dir)
    check_writable(out, directory=True, command="compensate fuse")
    out.mkdir(parents=True, exist_ok=True)  # the detection cache lives here
    from compensation.io.euroc import boards_layout_source, read_euroc  # noqa: PLC0415
    if free_boards is None:
        free_boards = boards_layout_source(read_euroc(log_dir, check_images=False).cam_extras) == "survey"
        say(f"boards: {'free (the log states a survey of the layout)' if free_boards else 'fixed at the log layout'}")
    inputs = inputs_from_log(log_dir, settings, cache_dir=out, progress=say, detect=camera == "boards")
    if inputs.q_joints.shape[1] != robot.n_joints:
        raise click.UsageError(f"the log's joints stream has {inputs.q_joints.shape[1]} joints, {robot.name} has "
                               f"{robot.n_joints}")
    vio = None
    if use_vio or camera == "vio":
        from compensation.io.euroc import read_euroc  # noqa: PLC0415
        from compensation.vio.estimator import run_vio  # noqa: PLC0415
        vio = run_vio(read_euroc(log_dir), progress=say, cache_dir=out)
    options = FusionOptions(layers=layers, folds=folds, free_boards=free_boards, estimate_focal=refine_focal,
                            estimate_time=False if no_time_offset else None, solver=solver, progress=say)
    result = fuse(robot, inputs, options, settings, vio=vio, camera=camera)
    files = write_fusion_outputs(result, out, inputs.t0_ns)
    s = result.summary
    n = s["nuisances"]
    say(f"kept layers: {', '.join(s['terms']['kept'])}; {s['identifiability']['n_parameters']} decision variables, "
        f"condition number {s['identifiability']['condition_number']:.3g}")
    for d in s["dropped"]:
        say(f"fixed: {d['reason']}")
    he = n["T_flange_cam"]
    say("hand-eye T_flange_cam: xyz " + ", ".join(f"{v:.3f}" for v in he["xyz_mm"]) + " mm (std "
        + ", ".join(f"{v:.4f}" for v in he["std_mm"]) + "), rpy "
        + ", ".join(f"{v:.4f}" for v in he["rpy_deg"]) + " deg")
    to = n["time_offset"]
    say(f"time offset: {to['value_ms']:.4f} ms" + (f" (std {to['std_ms']:.4f} ms)" if to["estimated"] else
                                                    " (not estimated: unobservable from stop data)"))
    r = s["residuals"]["stops_position"]
    say(f"stop residuals: camera position mean {r['mean_mm']:.4f} / max {r['max_mm']:.4f} mm, rotation RMS "
        f"{s['residuals']['stops_rotation_arcsec_rms']:.2f} arcsec")
    for f in s["faults"]:
        say("fault: " + ", ".join(f"{k} {v}" for k, v in f.items()))
    click.echo(f"solve time: {s['solver']['solve_seconds']:.1f} s ({s['solver']['qp_solver']} steps); run length "
               f"{s['run']['duration_min']:.2f} min of robot time, {s['run']['stops_used']} stops used")
    click.echo(f"wrote {', '.join(files)} to {out_dir}")
