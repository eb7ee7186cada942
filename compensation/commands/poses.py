"""`compensate poses`: calibration poses for a laser tracker, informative and quick to visit."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np
import pandas as pd

from robots.description import load_robot
from robots.io import atomic_write_csv, check_writable

from compensation.commands._parsing import split_list, vector_mm


@click.command(name="poses")
@click.option("--robot", "robot_name", required=True, metavar="R", help="Bundled robot name or description YAML.")
@click.option("--n", "n_poses", default=60, show_default=True, type=click.IntRange(min=1), help="Number of poses.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="poses.csv",
              help="Output joints table: id, q1_deg ... qN_deg, in visiting order.")
@click.option("--terms", default="geometry,compliance,gear", show_default=True, metavar="LAYERS",
              help="The model the poses must identify (geometry, compliance, gear).")
@click.option("--tracker-mm", default=None, metavar="X,Y,Z",
              help="Tracker head position in the robot's world frame, mm. Default: the world origin if the "
                   "description places the robot (base not identity), else 1.2 reaches in front of the robot, "
                   "0.3 reach up.")
@click.option("--reflector-mm", default=None, metavar="X,Y,Z",
              help="Measured point in the flange frame, mm (default: the robot's tool point). It must sit off "
                   "the flange axis.")
@click.option("--acceptance-deg", default=30.0, show_default=True, type=click.FloatRange(1.0, 90.0),
              help="Reflector acceptance half-angle about the tool z axis (1.5\" red-ring reflector: 30).")
@click.option("--candidates", default=20000, show_default=True, type=click.IntRange(min=100),
              help="Random configurations drawn per round.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--no-collision", is_flag=True, help="Skip the Drake collision check against the cell.")
@click.option("--dwell-s", default=1.0, show_default=True, type=click.FloatRange(min=0.0),
              help="Tracker measuring time at each pose.")
@click.option("--settle-s", default=0.5, show_default=True, type=click.FloatRange(min=0.0))
@click.option("--speed", default=1.0, show_default=True, type=click.FloatRange(0.01, 1.0),
              help="Fraction of the joints' velocity and acceleration limits for the time estimate.")
def command(robot_name, n_poses, out_path, terms, tracker_mm, reflector_mm, acceptance_deg, candidates, seed,
            no_collision, dwell_s, settle_s, speed):
    """Plan calibration poses: inside the joint limits, collision-free in the cell, the
    reflector in the tracker's line of sight, chosen to maximise the information for the
    model (greedy D-optimal on the identification Jacobian) and ordered for short travel
    (nearest neighbour + 2-opt on the move time). Prints the estimated robot time.

    Line of sight, a simple model: the measured point above the table top, within the
    tracker's range (1-20 m), the reflector facing the tracker within its acceptance angle,
    and the beam clear of the arm's links. The measured point must sit off the flange axis
    (50 mm or more is good), or two wrist parameters become nearly unobservable.

    \b
    Example:
      compensate poses --robot kuka_kr210_r2700 --n 60 --out poses.csv
      compensate poses --robot kuka_kr210_r2700 --n 120 --reflector-mm 60,40,100 --tracker-mm 3000,0,800 --out poses.csv
    """
    check_writable(out_path)
    from compensation.calibration.pose_planning import PosePlanOptions, plan_poses  # noqa: PLC0415

    robot = load_robot(robot_name)
    say = lambda text: click.echo(f"poses: {text}")  # noqa: E731
    options = PosePlanOptions(n=n_poses, seed=seed, candidates=candidates, layers=split_list(terms) or ("geometry",),
                              tracker_position=vector_mm(tracker_mm, "--tracker-mm"),
                              reflector=vector_mm(reflector_mm, "--reflector-mm"), acceptance_deg=acceptance_deg,
                              collision=not no_collision, dwell_s=dwell_s, settle_s=settle_s, speed=speed,
                              progress=say)
    plan = plan_poses(robot, options)
    for w in plan.warnings:
        say(f"warning: {w}")
    df = pd.DataFrame({"id": np.arange(len(plan.q))})
    for i in range(plan.q.shape[1]):
        df[f"q{i + 1}_deg"] = np.rad2deg(plan.q[:, i])
    atomic_write_csv(df, Path(out_path), float_format="%.6f")
    say(f"tracker at {', '.join(f'{v * 1e3:.0f}' for v in plan.tracker_position)} mm; observability O1 "
        f"{plan.observability:.3f} for {plan.n_parameters} parameters (random feasible poses: "
        f"{plan.random_observability:.3f})")
    click.echo(f"estimated robot time: {plan.duration_s / 60:.1f} min for {len(plan.q)} poses "
               f"({plan.duration_method})")
    click.echo(f"wrote {len(plan.q)} poses to {out_path}")
