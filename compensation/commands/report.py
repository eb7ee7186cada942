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
def command(run_dir, out_path, title):
    """Write one self-contained HTML page of a run: accuracy tables from every JSON
    summary, the text summaries, the figures (embedded) and the first rows of each
    table. It reads offline and can be sent as one file.

    \b
    Example:
      compensate report --run demo_out
    """
    out = Path(out_path) if out_path else Path(run_dir) / "report.html"
    check_complete(run_dir)  # a run interrupted while publishing is not reported as if complete
    check_writable(out)
    page = build_report(run_dir, title)
    atomic_write_text(out, page)
    click.echo(f"wrote {out} ({len(page) / 1e6:.1f} MB)")
