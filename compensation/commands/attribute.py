"""`compensate attribute`: which joint, mechanism and joint angles cause a model's position error."""
from __future__ import annotations

from pathlib import Path

import click

from robots.description import DescriptionError, embedded_nominal, load_robot
from robots.io import check_writable

from compensation.attribution import REGISTER_ABOVE_MM, AttributionError, AttributionOptions, attribute_errors, \
    nominal_of, write_attribution
from compensation.cli import UserInputError
from compensation.io.measurements import read_measurements


@click.command(name="attribute")
@click.option("--model", "model_path", required=True, metavar="MODEL",
              help="Bundled robot name or a description / calibrated model YAML.")
@click.option("--measurements", "measurements_path", required=True, type=click.Path(dir_okay=False),
              metavar="M.csv", help="Measurements: q1_deg ... qN_deg and x_mm, y_mm, z_mm (optional target, id, t_s).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Output directory for the tables (CSV), plots (PNG) and summary.txt.")
@click.option("--nominal", "nominal_path", default=None, metavar="R",
              help="Reference robot for the attribution of a calibrated model (default: the one the model's "
                   "calibration: extras name, if any).")
@click.option("--orders", type=click.IntRange(1, 4), default=4, show_default=True,
              help="Highest gear harmonic order to look for (fewer when there are few poses).")
@click.option("--backlash/--no-backlash", default=True, show_default=True,
              help="Look for backlash (and apply the model's own), with each axis' last-move direction "
                   "taken from the row order (rows in visiting order; + before the first row).")
@click.option("--register", type=click.Choice(["auto", "yes", "no"]), default="auto", show_default=True,
              help=f"Fit a rigid transform of the model's frame to the measurements first "
                   f"(auto: when the raw RMS error is above {REGISTER_ABOVE_MM:g} mm).")
@click.option("--alpha", type=click.FloatRange(1e-12, 0.5), default=1e-3, show_default=True,
              help="Significance level of the per-source tests.")
@click.option("--bins", type=click.IntRange(2, 100), default=12, show_default=True,
              help="Bins per joint of the error-versus-angle tables.")
def command(model_path, measurements_path, out_dir, nominal_path, orders, backlash, register, alpha, bins):
    """Find which joints, mechanisms and joint angles cause a model's position error.

    Computes residuals (measured - predicted positions) of the model, fits what is left
    of the geometry together with joint compliance, gear harmonics (1 to --orders times
    per revolution) and backlash, ranks the sources by their share of the mean-square
    error, finds the joint-space regions with the largest errors, and, for a calibrated
    model, splits its difference from the nominal robot over the parameter groups.
    Writes CSV tables, PNG plots and summary.txt to DIR, and prints the summary.

    \b
    Example:
      compensate attribute --model calib/model.yaml --measurements check.csv --out calib/attribution
      compensate attribute --model kuka_kr210_r2700 --measurements run/measurements.csv --out attr
    """
    robot = load_robot(model_path)
    data = read_measurements(measurements_path, robot.n_joints)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out}: exists and is not a directory")
    check_writable(out, directory=True, command="compensate attribute")
    notes: list[str] = []
    nominal = None if nominal_path else embedded_nominal(robot)
    nominal_ref = nominal_path or (None if nominal is not None else nominal_of(robot))
    if nominal_ref:
        try:
            nominal = load_robot(nominal_ref)
        except DescriptionError as exc:
            if nominal_path:
                raise
            notes.append(f"No attribution against the nominal robot: {exc}")
    options = AttributionOptions(orders=orders, backlash=backlash, register=register, alpha=alpha, bins=bins)
    try:
        result = attribute_errors(robot, data, nominal, options, model_name=Path(str(model_path)).name, notes=notes)
    except AttributionError as exc:
        raise UserInputError(f"{measurements_path}: {exc}") from None
    write_attribution(result, out)
    click.echo(result.text, nl=False)
    click.echo(f"wrote {len(result.tables)} tables, {len(result.figures)} plots and summary.txt to {out}")
