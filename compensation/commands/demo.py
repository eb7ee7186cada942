"""`compensate demo`: the whole chain in the reference cell, with no input."""
from __future__ import annotations

from pathlib import Path

import click


@click.command(name="demo")
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(file_okay=False),
              help="Where the runs, models, corrected job, figures and report go.")
@click.option("--quick", is_flag=True, help="A quarter of the calibration poses and 40 validation poses "
                                             "(about 8 minutes here instead of about 27: most of it is rendering).")
def command(out_dir, quick):
    """Run the whole chain in the simulated reference cell: a camera + IMU calibration
    run of the KR 210 (rendered images, real tag detection, IMU, encoders; the laser
    tracker as ground truth), the tracker calibration and the camera-IMU fusion, the
    held-out comparison, a drilling job planned, corrected and run on the true robot,
    the attribution, and an HTML report. Prints the comparison and writes
    DIR/summary.json (keys uncompensated, tracker_calibrated, vio_calibrated, floor,
    each with mean_mm, rms_mm, p95_mm, max_mm; and seconds) and DIR/report.html.

    \b
    Example:
      compensate demo --quick --out demo_quick
    """
    from compensation.studies.demo import run_demo, summary_lines  # noqa: PLC0415

    summary = run_demo(Path(out_dir), quick=quick, progress=click.echo)
    click.echo("")
    for line in summary_lines(summary):
        click.echo(line)
    click.echo(f"wrote {Path(out_dir) / 'summary.json'} and {Path(out_dir) / 'report.html'}")
