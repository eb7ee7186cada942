"""`compensate export`: a trajectory directory as a KUKA KRL, ABB RAPID or CSV robot program."""
from __future__ import annotations

from pathlib import Path

import click


@click.command(name="export")
@click.option("--trajectory", "traj_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="A directory written by compensate plan or correct --job (trajectory.csv, robot.yaml).")
@click.option("--format", "fmt", required=True, type=click.Choice(["krl", "rapid", "csv"]), help="Program format.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="OUT",
              help="Program file: NAME.src (with NAME.dat beside it), NAME.mod or NAME.csv; NAME is the program name.")
@click.option("--targets", type=click.Choice(["joint", "cartesian"]), default=None,
              help="Joint targets (E6AXIS / jointtarget) or Cartesian ones (E6POS with Status and Turn / robtarget "
                   "with confdata). Default: joint for KRL, cartesian for RAPID.")
def command(traj_dir, fmt, out_path, targets):
    """Write a robot program of a planned or corrected trajectory: transits as joint moves,
    approach and machining moves as LIN moves at their programmed speed.

    \b
    Examples:
      compensate export --trajectory drilling_corrected --format krl --out drilling.src
      compensate export --trajectory drilling_corrected --format rapid --targets cartesian --out drilling.mod
    """
    from robots.io import atomic_write_text  # noqa: PLC0415

    from compensation.correction.export import export_program  # noqa: PLC0415

    out = Path(out_path)
    files = export_program(traj_dir, fmt, name=out.stem, targets=targets)
    written = []
    for name, text in files.items():
        path = out.with_name(name)
        atomic_write_text(path, text)
        written.append(str(path))
    click.echo(f"wrote {', '.join(written)}")
