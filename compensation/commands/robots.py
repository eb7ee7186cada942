"""`compensate robots`: the bundled robot library."""
from __future__ import annotations

import click
import numpy as np

from robots.description import bundled_names, load_robot
from robots.kinematics import link_frames


def sampled_reach_mm(robot, samples: int = 20000, seed: int = 0) -> float:
    """Largest distance of the flange from the first joint axis over random in-limit poses."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min, robot.q_max, size=(samples, robot.n_joints))
    frames = link_frames(robot, q)
    axis_origin, axis = frames[:, 0, :3, 3], frames[:, 0, :3, 2]
    rel = frames[:, -1, :3, 3] - axis_origin
    radial = rel - np.sum(rel * axis, axis=1, keepdims=True) * axis
    return float(np.linalg.norm(radial, axis=1).max() * 1e3)


@click.command(name="robots")
def command():
    """List the bundled robots: name, vendor, model, reach and repeatability.

    Reach is the data sheet's (max_reach_mm in the file) or, where a file has none, the
    largest distance of the flange from axis 1 sampled over the joint limits. Any name listed here can be
    given to --robot or --model.

    \b
    Example:
      compensate robots
    """
    rows = []
    for name in bundled_names():
        robot = load_robot(name)
        reach = robot.extras.get("max_reach_mm") or sampled_reach_mm(robot)
        rows.append((name, robot.vendor, robot.model, f"{reach:.0f}",
                     f"{robot.repeatability_mm:.3f}", str(robot.n_joints)))
    header = ("name", "vendor", "model", "reach_mm", "repeat_mm", "axes")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    for row in [header] + rows:
        click.echo("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())
