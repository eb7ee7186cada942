"""`compensate report`: a self-contained page with every statistic and figure of a run."""
import json

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from click.testing import CliRunner  # noqa: E402

from compensation.cli import cli  # noqa: E402


def test_report_embeds_statistics_texts_and_figures(tmp_path):
    run = tmp_path / "run"
    (run / "calibration").mkdir(parents=True)
    (run / "calibration" / "calibration.json").write_text(json.dumps(
        {"layers": {"geometry": {"heldout": {"n": 40, "mean_mm": 0.1234, "rms_mm": 0.2, "p95_mm": 0.3, "max_mm": 0.4}}},
         "condition_number": 123.0}))
    (run / "summary.txt").write_text("joint 2 gear explains 41 % of the error")
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.savefig(run / "calibration" / "errors.png")
    result = CliRunner().invoke(cli, ["report", "--run", str(run)])
    assert result.exit_code == 0, result.output
    page = (run / "report.html").read_text()
    assert "0.1234" in page and "calibration.json: layers.geometry.heldout" in page
    assert "joint 2 gear explains 41 %" in page
    assert "data:image/png;base64," in page and "<img src='http" not in page


def test_report_of_an_empty_directory_is_refused(tmp_path):
    from compensation.cli import main
    import pytest
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exc:
        main(["report", "--run", str(tmp_path / "empty")])
    assert exc.value.code == 2


# --------------------------------------------------------------------------- the engineer's page

import shutil  # noqa: E402
import subprocess  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from compensation.report import build_report  # noqa: E402


def stats(mean, p95, mx, n=50):
    return {"n": n, "mean_mm": mean, "rms_mm": mean * 1.1, "p95_mm": p95, "max_mm": mx}


@pytest.fixture(scope="module")
def demo_like_run(tmp_path_factory):
    """A run folder as `compensate demo` writes it (small): summary, held-out errors, fusion
    parameters, the attribution of the calibrated model, the model."""
    from robots.description import load_robot, save_robot
    from robots.kinematics import tool_position
    run = tmp_path_factory.mktemp("demo")
    robot = load_robot("kuka_kr210_r2700")
    save_robot(robot, run / "nominal.yaml")
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.6, 0.6, (50, 6)) + np.deg2rad([0, -90, 90, 0, 45, 0])
    p = tool_position(robot, q) * 1e3
    df = pd.DataFrame({"x_mm": p[:, 0], "y_mm": p[:, 1], "z_mm": p[:, 2]})
    for name, size in (("uncompensated", 0.9), ("vio_calibrated", 0.05), ("floor", 0.03)):
        d = rng.normal(0, size, (50, 3))
        for k, a in enumerate("xyz"):
            df[f"{name}_d{a}_mm"] = d[:, k]
        df[f"{name}_mm"] = np.linalg.norm(d, axis=1)
    df.to_csv(run / "heldout_errors.csv", index=False)
    (run / "summary.json").write_text(json.dumps({
        "uncompensated": stats(0.854, 1.71, 2.542), "tracker_calibrated": stats(0.037, 0.063, 0.073),
        "vio_calibrated": stats(0.049, 0.083, 0.100), "floor": stats(0.032, 0.057, 0.069),
        "protocol": "50 held-out poses measured by the tracker against the true tool point",
        "warnings": ["drilling job: 4 of 120 poses outside the joint ranges of the calibration run (by joint: J5 (4))"],
        "drilling": {"job": "plate_drilling", "points": 24, "before": stats(0.555, 0.8, 0.9),
                     "after": stats(0.040, 0.07, 0.080)}}))
    (run / "fusion").mkdir()
    (run / "fusion" / "fusion.json").write_text(json.dumps({
        "statistics": {"training": stats(0.02, 0.04, 0.05)},
        "parameters": [{"name": "a2", "layer": "geometry", "unit": "mm", "value": 1150.21, "nominal": 1150.0,
                        "delta": 0.21, "std": 0.0123, "delta_unit": "mm", "poorly_determined": False},
                       {"name": "c2", "layer": "compliance", "unit": "deg/kNm", "value": 0.0101, "nominal": 0.0,
                        "delta": 0.0101, "std": 0.0456, "delta_unit": "deg/kNm", "poorly_determined": True}],
        "dropped": [{"name": "d6", "reason": "absorbed by the tool offset (tool_tz)"}],
        "identifiability": {"condition_number": 321.0},
        "faults": [{"kind": "stop without a board in view", "stop": 7}],
        "notes": ["layer backlash not kept"]}))
    (run / "attribute").mkdir()
    (run / "attribute" / "summary.txt").write_text("Of the camera + IMU model's remaining error, joint 2 gear: 31 %")
    fig, ax = plt.subplots()
    ax.bar([0, 1], [31, 12])
    fig.savefig(run / "attribute" / "contributions.png")
    plt.close(fig)
    page = build_report(run, "compensate demo")
    (run / "report.html").write_text(page)
    return run, page


def test_report_sections_in_the_order_an_engineer_reads_them(demo_like_run):
    _, page = demo_like_run
    order = [page.index(f"id='{s}'") for s in ("headline", "distributions", "maps", "view3d", "attribution",
                                                  "parameters", "warnings", "appendix")]
    assert order == sorted(order)
    head = page[page.index("id='headline'"):page.index("id='distributions'")]
    assert "0.854 mm" in head and "0.049 mm" in head and "0.032 mm" in head  # before, after, floor
    assert "50 held-out poses measured by the tracker" in head and "0.040 mm</b> after" in head
    params = page[page.index("id='parameters'"):page.index("id='warnings'")]
    assert "0.21 &plusmn; 0.0123 mm" in params and "class='weak'" in params and "absorbed by the tool offset" in params
    warn = page[page.index("id='warnings'"):page.index("id='appendix'")]
    assert "outside the joint ranges" in warn and "stop without a board in view (stop 7)" in warn
    assert "joint 2 gear: 31 %" in page[page.index("id='attribution'"):]
    assert page.count("data:image/png;base64,") >= 4  # distributions, two maps, the attribution's figure
    assert "<iframe title='3-D view' srcdoc=" in page and "http://" not in page.split("srcdoc=")[0]


def test_report_renders_in_headless_chromium(demo_like_run, tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium is not installed (.ci/run installs Debian's chromium)")
    run, _ = demo_like_run
    shot = tmp_path / "report.png"
    proc = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                           "--enable-logging=stderr", "--v=0", "--window-size=1200,2400", "--hide-scrollbars",
                           "--virtual-time-budget=15000", f"--screenshot={shot}", (run / "report.html").as_uri()],
                          capture_output=True, text=True, timeout=240)
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line]
    # the browser's own notices about software WebGL are not the page's; anything else is
    page_messages = [c for c in console if "GL Driver Message" not in c and "software WebGL" not in c]
    assert page_messages == [], page_messages
    assert shot.is_file(), proc.stderr[-2000:]
    img = plt.imread(shot)[..., :3]
    assert img.shape[0] == 2400 and img.shape[1] == 1200
    ink = np.mean(np.any(img < 0.9, axis=2))  # share of pixels that are not (near) white
    assert ink > 0.05, ink
    assert img.std() > 0.1
