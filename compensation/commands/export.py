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
@click.option("--force", is_flag=True,
              help="Write the program even with rows outside the joint limits, too fast between rows or changing "
                   "the arm configuration within a LIN move (they are listed; a comment in the program says so).")
def command(traj_dir, fmt, out_path, targets, force):
    """Write a robot program of a planned or corrected trajectory: transits as joint moves,
    approach and machining moves as LIN moves at their programmed speed.

    Every row is checked against the trajectory's robot.yaml first: joint limits, joint
    velocity between consecutive rows (with t_s) and the arm configuration within LIN moves.
    Offending rows are listed and nothing is written unless --force. NAME must be an ASCII
    identifier of at most 24 characters (KRL) or 32 (RAPID); another name is changed to one,
    and the command says so.

    \b
    Examples:
      compensate export --trajectory drilling_corrected --format krl --out drilling.src
      compensate export --trajectory drilling_corrected --format rapid --targets cartesian --out drilling.mod
    """
    from robots.io import atomic_directory, check_writable  # noqa: PLC0415

    from compensation.correction.export import export_program, program_name  # noqa: PLC0415
    from compensation.commands._parsing import refuse  # noqa: PLC0415

    out = Path(out_path)
    check_writable(out)
    problems: list[str] = []
    files = export_program(traj_dir, fmt, name=out.stem, targets=targets, problems=problems)
    refuse(problems, _rows(traj_dir), "rows", force)
    name = program_name(out.stem, fmt)
    if name != out.stem:
        limit = {"krl": "a KRL name: ASCII, at most 24 characters",
                 "rapid": "a RAPID name: ASCII, at most 32 characters"}.get(fmt, "an ASCII identifier")
        click.echo(f"export: '{out.stem}' is not {limit}; the program is named {name}", err=True)
    written = []
    with atomic_directory(out.parent, manifest=None) as stage:  # .src and .dat together
        for fname, text in files.items():
            if problems:
                text = _forced_comment(text, fname, len(problems))
            (stage / fname).write_text(text)
            written.append(str(out.with_name(fname)))
    click.echo(f"wrote {', '.join(written)}")


def _rows(traj_dir) -> int:
    from robots.io import read_table  # noqa: PLC0415
    return len(read_table(Path(traj_dir) / "trajectory.csv"))


def _forced_comment(text: str, fname: str, n: int) -> str:
    """A warning comment after the program's DEF / DEFDAT / MODULE line (CSV: unchanged)."""
    mark = {".src": ";", ".dat": ";", ".mod": "  !"}.get(Path(fname).suffix)
    if mark is None:
        return text
    lines = text.split("\n")
    k = next((i for i, line in enumerate(lines) if line.startswith(("DEF", "MODULE"))), 0)
    lines.insert(k + 1, f"{mark} WARNING: written with --force: {n} rows fail the export checks "
                        "(joint limits, velocity, configuration)")
    return "\n".join(lines)
