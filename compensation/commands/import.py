"""`compensate import`: a real export (`;`, decimal commas, rad, Euler angles...) as our measurements table."""
from __future__ import annotations

import click


@click.command(name="import")
@click.option("--mapping", "mapping_path", required=True, type=click.Path(dir_okay=False), metavar="M.yaml",
              help="The mapping YAML: format (separator, decimal mark), which of the file's columns is which of "
                   "ours (q1_rad: shoulder_pan_joint, x_mm: measurement_x, ...), orientation, station.")
@click.option("--input", "input_path", required=True, type=click.Path(dir_okay=False), metavar="F.csv",
              help="The export as it came from the tracker or the controller.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="measurements.csv",
              help="Our measurements table: q1_deg ..., x_mm, y_mm, z_mm, and qw..qz, x_std_mm ..., "
                   "rx_std_deg ..., temperature_c, station where mapped.")
def command(mapping_path, input_path, out_path):
    """Turn a real measurement export into the measurements table that `calibrate` reads.

    The mapping is written once per kind of export (see compensation/io/real_exports.py);
    units are converted (rad -> deg, m -> mm), Euler angles become quaternions (scipy's
    sequences: XYZ intrinsic, xyz extrinsic), and the rows stay in the file's order, so
    row numbers in later messages are the file's.

    \b
    Example mapping (the IPA UR10 export, Leica T-Mac):
      format: {separator: ";", decimal: ","}
      columns: {q1_rad: shoulder_pan_joint, ..., q6_rad: wrist_3_joint,
                x_mm: measurement_x, y_mm: measurement_y, z_mm: measurement_z,
                x_std_mm: measurement_std_x, y_std_mm: measurement_std_y, z_std_mm: measurement_std_z,
                temperature_c: measurement_temperature}
      orientation:
        euler: {sequence: XYZ, unit: deg, columns: [measurement_rx, measurement_ry, measurement_rz]}
        std: {unit: deg, columns: [measurement_std_rx, measurement_std_ry, measurement_std_rz]}
      station: C

    \b
    Example:
      compensate import --mapping ipa_ur10.yaml --input measurements_random_poses.csv --out C.csv
      compensate calibrate --robot ur10 --measurements C.csv --out calib
    """
    from compensation.io.real_exports import import_export, load_mapping, write_imported  # noqa: PLC0415

    mapping = load_mapping(mapping_path)
    df = import_export(input_path, mapping)
    write_imported(df, out_path)
    extra = [c for c in ("qw", "x_std_mm", "rx_std_deg", "temperature_c", "station") if c in df.columns]
    click.echo(f"wrote {len(df)} rows to {out_path}" + (f" (with {', '.join(extra)})" if extra else ""))
