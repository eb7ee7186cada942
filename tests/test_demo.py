"""`compensate demo --quick`: the whole chain in the full reference cell, end to end."""
import json

import pandas as pd
from click.testing import CliRunner

from compensation.cli import cli


def test_quick_demo_runs_the_chain_and_writes_summary_and_report(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(cli, ["demo", "--quick", "--out", str(out)])
    assert result.exit_code == 0, result.output[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for key in ("uncompensated", "tracker_calibrated", "vio_calibrated", "floor"):
        assert set(summary[key]) >= {"mean_mm", "rms_mm", "p95_mm", "max_mm"}
    assert summary["seconds"] > 0
    # the camera-IMU model is several times better than the nominal and than a tracker calibration
    # of the same 30 stops (0.24 mm: positions alone identify less than camera poses), and near issue
    # 13's goal for the realistic cell (0.10 mm mean, met by the full demo's 120 views: 0.078); this
    # quarter of the views gives 0.103 with the print-scale layer the full run needs (0.0997 without)
    assert summary["uncompensated"]["mean_mm"] > 0.5
    assert summary["vio_calibrated"]["mean_mm"] < 0.12
    assert summary["vio_calibrated"]["mean_mm"] < 0.6 * summary["tracker_calibrated"]["mean_mm"]
    assert summary["vio_calibrated"]["mean_mm"] < 0.2 * summary["uncompensated"]["mean_mm"]
    assert summary["drilling"]["after"]["mean_mm"] < 0.5 * summary["drilling"]["before"]["mean_mm"]
    page = (out / "report.html").read_text()
    assert "vio_calibrated" in page and "data:image/png;base64," in page
    # the engineer's page: headline first, the attribution of the CALIBRATED model, the 3-D view
    assert page.index("id='headline'") < page.index("id='attribution'") < page.index("id='appendix'")
    assert f"{summary['vio_calibrated']['mean_mm']:.3f} mm" in page[:page.index("id='distributions'")]
    attribution = (out / "attribute" / "summary.txt").read_text()
    assert "camera + IMU model" in attribution
    assert "<iframe title='3-D view' srcdoc=" in page
    errors = pd.read_csv(out / "heldout_errors.csv")
    assert len(errors) == summary["heldout_poses"]
    assert abs(errors["vio_calibrated_mm"].mean() - summary["vio_calibrated"]["mean_mm"]) < 1e-5
