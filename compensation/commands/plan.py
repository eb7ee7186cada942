"""`compensate plan`: a job planned into a timed joint trajectory, with a picture."""
from __future__ import annotations

from pathlib import Path

import click


def write_plan(plan, out: Path, *, picture: bool = True, extra: dict | None = None) -> list[str]:
    """Write trajectory.csv, targets.csv, robot.yaml, plan.yaml (and plan.png) into out, published together."""
    from robots.io import atomic_directory  # noqa: PLC0415

    with atomic_directory(out, command="compensate plan") as stage:  # the whole set, or the old one
        return _write_plan_files(plan, stage, picture, extra)


def _write_plan_files(plan, out: Path, picture: bool, extra: dict | None) -> list[str]:
    import yaml  # noqa: PLC0415

    from robots.description import save_robot  # noqa: PLC0415
    from robots.io import atomic_write_csv, atomic_write_text  # noqa: PLC0415
    from trajectories.planning import check_limits, targets_frame, write_plan_picture  # noqa: PLC0415

    atomic_write_csv(plan.frame(), out / "trajectory.csv", float_format="%.9f")
    atomic_write_csv(targets_frame(plan.targets), out / "targets.csv", float_format="%.9f")
    save_robot(plan.robot, out / "robot.yaml")
    limits = check_limits(plan)
    summary = {
        "job": plan.job.name, "job_file": plan.job.path, "kind": plan.job.kind,
        "robot": plan.robot.name, "configuration": plan.configuration,
        "rows": int(len(plan.q)), "job_points": int(len(plan.targets)),
        "duration_s": round(float(plan.duration), 4),
        "transits": [{"planner": t.planner, "points": int(len(t.path)), "planning_ms": round(1e3 * t.planning_time_s, 2),
                      "simplify_ms": round(1e3 * t.simplify_time_s, 2), "edges_checked": int(t.edges_checked)}
                     for t in plan.transits],
        "peak_fraction_of_limits": {k: round(v, 4) for k, v in limits.items()},
        "files": {"trajectory.csv": "t_s, q*_deg (controller), segment, kind (approach | machining | transit: the move "
                                    "arriving at the row), label, speed_mm_s (LIN speed, 0 for joint moves), target "
                                    "(row of targets.csv, -1 for transit via points)",
                  "targets.csv": "the job's world tool poses (x_mm..qz) with segment, kind, role, label",
                  "robot.yaml": "the robot the joint angles belong to (with the job's tool)"},
    }
    if extra:
        summary.update(extra)
    files = ["trajectory.csv", "targets.csv", "robot.yaml"]
    if picture:
        summary["picture_backend"] = write_plan_picture(plan, out / "plan.png")
        files.append("plan.png")
    atomic_write_text(out / "plan.yaml", yaml.safe_dump(summary, sort_keys=False))
    files.append("plan.yaml")
    return files


def parse_degrees(text: str | None, n: int, hint: str):
    if not text:
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise click.BadParameter(f"'{text}' is not a list of numbers", param_hint=hint) from None
    if len(values) != n:
        raise click.BadParameter(f"expected {n} joint angles, got {len(values)}", param_hint=hint)
    return values


@click.command(name="plan")
@click.option("--robot", "robot_name", required=True, metavar="R", help="Bundled robot name or YAML path.")
@click.option("--job", "job_path", required=True, metavar="J.yaml",
              help="Job YAML (drilling, milling or line), or a bundled job name (trajectories/jobs/).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Output directory: trajectory.csv, targets.csv, robot.yaml, plan.yaml, plan.png.")
@click.option("--speed", type=click.FloatRange(0.01, 1.0), default=1.0, show_default=True,
              help="Fraction of the joints' velocity and acceleration limits.")
@click.option("--start", "start_text", default=None, metavar="DEG,...",
              help="Start (and end) at this rest configuration, controller angles in deg.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="OMPL's random seed.")
@click.option("--clearance", type=click.FloatRange(min=0), default=0.0, show_default=True, metavar="MM",
              help="Extra clearance of transit moves from the cell (collision padding).")
@click.option("--no-picture", is_flag=True, help="Skip plan.png.")
def command(robot_name, job_path, out_dir, speed, start_text, seed, clearance, no_picture):
    """Plan a machining job with the robot's nominal model: the joint path of every LIN move
    (one arm configuration for the whole job), collision-free transits between segments
    (OMPL RRTConnect with Drake's collision checker), and a time law within the joint
    velocity and acceleration limits and the programmed feed (Drake's Toppra).

    \b
    Example:
      compensate plan --robot kuka_kr210_r2700 --job plate_drilling --out plan_kr210
      compensate plan --robot kuka_kr6_r900 --job trajectories/jobs/pocket_contour.yaml --out plan_kr6
    """
    from robots.description import load_robot  # noqa: PLC0415
    from trajectories.jobs import load_job  # noqa: PLC0415
    from robots.io import check_writable  # noqa: PLC0415
    from trajectories.planning import PlanOptions, plan_job  # noqa: PLC0415

    check_writable(out_dir, directory=True, command="compensate plan")
    robot = load_robot(robot_name)
    job = load_job(job_path)
    options = PlanOptions(speed=speed, seed=seed, clearance_mm=clearance,
                          start_deg=parse_degrees(start_text, robot.n_joints, "--start"))
    plan = plan_job(robot, job, options, progress=lambda m: click.echo(f"  {m}", err=True))
    files = write_plan(plan, Path(out_dir), picture=not no_picture)
    click.echo(f"planned {job.name} on {plan.robot.name}: {len(plan.q)} rows, {plan.duration:.1f} s; "
               f"wrote {', '.join(files)} to {out_dir}")
