"""`compensate report`: one self-contained HTML page of a run."""
from __future__ import annotations

from pathlib import Path

import click

from compensation.report import build_report
from robots.io import atomic_write_text, check_complete, check_writable


@click.command(name="report")
@click.option("--run", "run_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="A run directory (the output of demo, calibrate, fuse, correct, attribute ...).")
@click.option("--out", "out_path", default=None, type=click.Path(dir_okay=False), metavar="FILE.html",
              help="Where to write the page (default: DIR/report.html).")
@click.option("--title", default=None, help="Page title.")
@click.option("--no-3d", "no_3d", is_flag=True, help="Leave out the Meshcat 3-D view (it adds about 2.5 MB).")
def command(run_dir, out_path, title, no_3d):
    """Write one self-contained HTML page of a run, in the order a process engineer reads
    it: the headline (before, after, floor, with the protocol), error distributions and
    workspace maps, a 3-D view of the robot and its error vectors, the attribution of the
    remaining error, the identified parameters with their uncertainty, warnings, and the
    raw results in an appendix. It reads offline and can be sent as one file.

    \b
    Example:
      compensate report --run demo_out
    """
    out = Path(out_path) if out_path else Path(run_dir) / "report.html"
    check_complete(run_dir)  # a run interrupted while publishing is not reported as if complete
    check_writable(out)
    page = build_report(run_dir, title, view3d=not no_3d)
    atomic_write_text(out, page)
    click.echo(f"wrote {out} ({len(page) / 1e6:.1f} MB)")
