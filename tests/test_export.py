"""Robot programs: golden files pin KRL (E6AXIS and E6POS with Status/Turn), RAPID
(jointtarget and robtarget with confdata) and CSV; the configuration bits are checked."""
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from compensation.cli import cli
from compensation.correction.export import abb_confdata, export_program, kuka_status_turn, zyx_euler_deg
from robots.description import load_robot, save_robot
from robots.transforms import make_transform, rpy_to_matrix

GOLDEN = Path(__file__).parent / "golden"
UPDATE = os.environ.get("UPDATE_GOLDEN") == "1"  # regenerate the golden files after a deliberate change


def trajectory_dir(tmp_path: Path, robot_name: str, q_deg) -> Path:
    """A small trajectory directory: a transit to an approach point, two LIN moves, a transit."""
    d = tmp_path / f"{robot_name}_traj"
    d.mkdir()
    robot = load_robot(robot_name).replace(tool=make_transform(np.eye(3), [0.0, 0.0, 0.15]))
    save_robot(robot, d / "robot.yaml")
    q = np.asarray(q_deg, dtype=float)
    df = pd.DataFrame({"t_s": [0.0, 1.2, 2.6, 4.0]})
    for i in range(6):
        df[f"q{i + 1}_deg"] = q[:, i]
    df["segment"] = ["hole_01", "hole_01", "hole_01", "hole_02"]
    df["kind"] = ["transit", "approach", "machining", "transit"]
    df["label"] = ["hole 1 approach", "hole 1 entry", "hole 1 bottom", "hole 2 approach"]
    df["speed_mm_s"] = [0.0, 100.0, 5.0, 0.0]
    df["target"] = [0, 1, 2, 3]
    df.to_csv(d / "trajectory.csv", index=False)
    return d


KUKA_Q = [[5.0, -49.7, 98.0, 0.0, 41.7, 20.0], [5.0, -44.2, 98.5, 0.0, 35.7, 20.0],
          [5.0, -44.0, 98.5, 0.0, 35.5, 20.0], [-12.5, -47.0, 95.0, -3.0, -40.0, -20.0]]
ABB_Q = [[10.0, 20.0, 10.0, 0.0, 60.0, 10.0], [10.0, 25.0, 8.0, 0.0, 57.0, 10.0],
         [10.0, 26.0, 8.0, 0.0, 56.0, 10.0], [-100.0, 15.0, 12.0, -95.0, -50.0, 185.0]]


@pytest.mark.parametrize("robot, q, fmt, targets, files", [
    ("kuka_kr6_r900", KUKA_Q, "krl", "joint", ["kr6_joint.src", "kr6_joint.dat"]),
    ("kuka_kr6_r900", KUKA_Q, "krl", "cartesian", ["kr6_cart.src", "kr6_cart.dat"]),
    ("abb_irb120", ABB_Q, "rapid", "cartesian", ["irb120_cart.mod"]),
    ("abb_irb120", ABB_Q, "rapid", "joint", ["irb120_joint.mod"]),
    ("kuka_kr6_r900", KUKA_Q, "csv", None, ["kr6.csv"]),
])
def test_golden_programs(tmp_path, robot, q, fmt, targets, files):
    d = trajectory_dir(tmp_path, robot, q)
    name = Path(files[0]).stem
    out = export_program(d, fmt, name=name, targets=targets)
    assert sorted(out) == sorted(files)
    for fname, text in out.items():
        golden = GOLDEN / fname
        if UPDATE:
            golden.write_text(text)
        assert golden.exists(), f"{golden} missing: run with UPDATE_GOLDEN=1 once"
        assert text == golden.read_text(), f"{fname} differs from its golden file"


def test_kuka_status_turn_and_abb_confdata():
    kr6 = load_robot("kuka_kr6_r900")
    q = np.deg2rad([[0, -90, 90, 0, 0.001, 0],  # home: elbow up, front; A5 > 0
                    [0, -90, 90, 0, -30, 0],   # A5 < 0: bit 2
                    [10, -20, -60, 0, 30, 0],  # A3 below the stretched-arm angle: elbow down
                    [0, -150, 100, 0, 30, 0]])  # leaning back over the base: wrist point behind axis 1
    status, turn = kuka_status_turn(kr6, q)
    assert list(status) == [2, 6, 0, 3]
    assert list(turn) == [2, 2 | 16, 2 | 4, 2]
    irb = load_robot("abb_irb120")
    conf = abb_confdata(irb, np.deg2rad([[10, 20, 10, 0, 60, 10], [-100, 15, 12, -95, -50, 185]]))
    assert list(conf[0]) == [0, 0, 0, 0]
    assert list(conf[1][:3]) == [-2, -2, 2] and conf[1][3] % 2 == 1


def test_kuka_abc_are_zyx_euler():
    R = rpy_to_matrix(np.deg2rad([[10.0, -20.0, 30.0]]))  # R = Rz(30) Ry(-20) Rx(10)
    assert np.allclose(zyx_euler_deg(R), [[30.0, -20.0, 10.0]])


def test_export_command(tmp_path):
    d = trajectory_dir(tmp_path, "kuka_kr6_r900", KUKA_Q)
    out = tmp_path / "prog" / "drill.src"
    result = CliRunner().invoke(cli, ["export", "--trajectory", str(d), "--format", "krl", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.exists() and out.with_suffix(".dat").exists()
    assert "DEF drill( )" in out.read_text()
    bad = CliRunner().invoke(cli, ["export", "--trajectory", str(tmp_path / "none"), "--format", "krl", "--out", str(out)])
    assert bad.exit_code != 0
