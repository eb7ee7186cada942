"""`compensate predict`: tool poses of a model for a table of joint angles."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np
import pandas as pd

from robots.description import load_robot
from compensation.calibration.residual_gp import model_positions
from robots.error_model import error_terms_of, last_move_directions
from robots.io import approach_directions, atomic_write_csv, check_angle_units, check_writable, joint_angles, \
    limit_problems, poses_frame, read_table


@click.command(name="predict")
@click.option("--model", "model_path", required=True, metavar="MODEL",
              help="Bundled robot name or a description / calibrated model YAML.")
@click.option("--joints", "joints_path", required=True, type=click.Path(dir_okay=False), metavar="J.csv",
              help="Joint table: q1_deg ... qN_deg (or _rad), controller angles; t_s and id are kept.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="P.csv",
              help="Output poses: x_mm, y_mm, z_mm, qw, qx, qy, qz in the model's world frame.")
@click.option("--target", default=None, metavar="NAME",
              help="For a model calibrated with several reflectors: predict this target's position.")
@click.option("--backlash", "backlash_mode", type=click.Choice(["order", "none"]), default="order",
              show_default=True,
              help="For a model with backlash: 'order' takes the direction each joint last moved from the "
                   "row order of the joints file (the rows are the poses in the order the robot visits them; "
                   "before the first row every joint moved in +), or from columns dir1..dirN (+1/-1, the "
                   "direction each joint last moved before the row) when the file has them; 'none' ignores "
                   "the backlash.")
def command(model_path, joints_path, out_path, target, backlash_mode):
    """Predict tool poses for each row of joint angles, with every term the model has
    (DH geometry, base and tool, calibrated compliance and gear terms, backlash from the
    row order unless --backlash none, and a thermal model's growth from the file's
    temperature_c column when it has one).

    \b
    Example:
      compensate predict --model kuka_kr210_r2700 --joints joints.csv --out poses.csv
      compensate predict --model calib/model.yaml --joints joints.csv --out poses.csv
      compensate predict --model calib/model.yaml --joints joints.csv --out poses.csv --backlash none
    """
    check_writable(out_path)
    robot = load_robot(model_path)
    df = read_table(joints_path)
    q = joint_angles(df, joints_path, robot.n_joints)
    check_angle_units(df, q, robot.q_min, robot.q_max, joints_path)
    outside = limit_problems(q, robot.q_min, robot.q_max)
    has_backlash = bool(np.any(error_terms_of(robot).backlash))
    columns = approach_directions(df, joints_path, robot.n_joints)
    direction = None
    if has_backlash and backlash_mode == "order":
        direction = columns if columns is not None else last_move_directions(q)
    thermal = error_terms_of(robot).cte != 0.0
    temperature = None
    if thermal and "temperature_c" in df.columns:
        temperature = pd.to_numeric(df["temperature_c"], errors="coerce").to_numpy(dtype=float)
        bad = np.nonzero(~np.isfinite(temperature))[0]
        if bad.size:
            raise click.UsageError(f"{joints_path}: row {int(bad[0]) + 2}: temperature_c is not a number")
    T, outside_region = model_positions(robot, q, target, direction, temperature)
    poses = poses_frame(T)
    if outside_region is not None:
        poses["outside_region"] = outside_region.astype(int)
    for keep in ("t_s", "id"):
        if keep in df.columns:
            poses.insert(0, keep, df[keep].to_numpy())
    if outside:  # predicted all the same (a model extrapolates), but flagged in the file and here
        poses["within_limits"] = robot.within_limits(q).astype(int)
        click.echo(f"predict: {len(outside)} of {len(q)} rows outside {robot.name}'s joint limits, flagged "
                   f"within_limits=0 (first: {outside[0]})", err=True)
    atomic_write_csv(poses, Path(out_path), float_format="%.9f")
    if not has_backlash:
        used = "the model has no backlash"
    elif direction is None:
        used = "backlash ignored (--backlash none)"
    elif columns is not None:
        used = "backlash from the dir1..dirN columns"
    else:
        used = "backlash from the row order"
    if "residual_gp" in robot.extras and target is None:
        used += "; GP residual layer applied inside its region"
    if thermal:
        used += ("; thermal growth from the temperature_c column" if temperature is not None else
                 "; no temperature_c column: lengths at the model's reference temperature")
    click.echo(f"wrote {len(poses)} poses to {out_path} ({used})")
    if outside_region is not None and outside_region.any():
        click.echo(f"warning: {int(outside_region.sum())} of {len(q)} rows lie outside the joint ranges the model was "
                   f"calibrated on (column outside_region = 1; first: row {int(np.nonzero(outside_region)[0][0]) + 2})")
