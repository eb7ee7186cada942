"""`compensate export-model`: a calibrated model as a URDF, the UR driver's kinematics YAML, or a DH table."""
from __future__ import annotations

from pathlib import Path

import click


@click.command(name="export-model")
@click.option("--model", "model_arg", required=True, metavar="M",
              help="Calibrated model.yaml (or any robot description / bundled name).")
@click.option("--format", "fmt", required=True, type=click.Choice(["urdf", "ur-kinematics", "dh"]),
              help="urdf: ROS-Industrial frames (base_link, link_1.., flange, tool0), loaded back by Drake; "
                   "ur-kinematics: the ROS Universal Robots driver's kinematics YAML; dh: the DH / MDH table CSV "
                   "with standard deviations and the nominal.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="F", help="Output file.")
@click.option("--nominal", default=None, metavar="R",
              help="dh: the nominal robot for the _nominal columns (default: the one the model carries).")
@click.option("--parameters", "parameters_path", default=None, type=click.Path(dir_okay=False, exists=True),
              metavar="JSON", help="dh: calibration.json / fusion.json with the standard deviations "
                                   "(default: the one beside the model).")
def command(model_arg, fmt, out_path, nominal, parameters_path):
    """Export a calibrated model for the tools that drive the robot: a URDF, the UR
    driver's kinematics file, or a DH table. The geometric model goes into the file
    exactly; the URDF and the UR file are read back and compared with the model's forward
    kinematics on 200 random configurations (the figure is printed). What a file cannot
    carry (compliance, gear errors, backlash) is listed here and in the file.

    \b
    Examples:
      compensate export-model --model calib/model.yaml --format urdf --out robot.urdf
      compensate export-model --model calib/model.yaml --format ur-kinematics --out my_robot_calibration.yaml
      compensate export-model --model calib/model.yaml --format dh --out dh_table.csv
    """
    from robots.description import load_robot  # noqa: PLC0415
    from robots.io import atomic_write_text  # noqa: PLC0415

    from compensation.correction.model_export import export_model  # noqa: PLC0415
    from compensation.io.results import read_parameter_table  # noqa: PLC0415

    model = load_robot(model_arg)
    parameters, source = None, None
    if fmt == "dh":
        parameters, source = read_parameter_table(parameters_path or model.path)
    result = export_model(model, fmt, nominal=load_robot(nominal) if nominal else None,
                          parameters=parameters, parameters_source=source)
    atomic_write_text(Path(out_path), result.text)
    for note in result.notes:
        click.echo(f"export-model: {note}")
    if result.check:
        c = result.check
        click.echo(f"export-model: read back by {c['loaded_by']}: {c['configurations']} random configurations, "
                   f"max {c['max_position_error_mm']:.2g} mm, {c['max_rotation_error_rad']:.2g} rad from the model")
    click.echo(f"wrote {out_path}")
