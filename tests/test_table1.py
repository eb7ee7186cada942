"""The paper's Table I study (compensation.studies.table1, `compensate study table1`): stop
windows from the encoders, the moves and the table, a quick end-to-end run, and the full
nine-repetition study (slow)."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from compensation.cli import main
from compensation.studies.table1 import (TABLE_COLUMNS, Table1Options, average_stops, moves_frame,
                                         run_study, stop_windows, table1_scenario, table_frame)
from robots.transforms import make_transform, rotvec_to_matrix
from trajectories.stops import find_stops



def _stream():
    """A 250 Hz joint stream: still 0-1 s, moving 1-1.2 s, still 1.2-2.2 s, moving, still 2.4-3.0 s."""
    t = np.arange(0.0, 3.0, 0.004)
    q = np.zeros((len(t), 6))
    for a, b, step in ((1.0, 1.2, 0.1), (2.2, 2.4, 0.1)):
        s = np.clip((t - a) / (b - a), 0.0, 1.0)
        q[:, 0] += step * s
    return 10_000_000_000 + np.round(t * 1e9).astype(np.int64), q


def test_stops_and_stop_windows():
    stamps, q = _stream()
    rests = (find_stops(stamps, q) - stamps[0]) * 1e-9
    assert len(rests) == 3
    assert np.allclose(rests[:, 0], [0.0, 1.2, 2.4], atol=0.005) and np.allclose(rests[:, 1], [1.0, 2.2, 2.996], atol=0.005)
    meas = stamps[0] + np.round(np.array([0.5, 1.95, 2.7]) * 1e9).astype(np.int64)
    w = (stop_windows(stamps, q, meas, margin_s=0.05, half_window_s=0.25) - stamps[0]) * 1e-9
    assert np.allclose(w, [[0.25, 0.75], [1.7, 2.15], [2.45, 2.946]], atol=0.005)
    with pytest.raises(ValueError, match="not taken while the robot is at rest"):
        stop_windows(stamps, q, stamps[0] + np.array([int(1.1e9)]))


def test_average_stops_takes_the_lever_arm_and_skips_invalid_samples():
    rng = np.random.default_rng(0)
    R = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    stamps = np.arange(100, dtype=np.int64) * 10
    T = make_transform(np.broadcast_to(R, (100, 3, 3)), rng.normal(0, 1e-5, (100, 3)) + [1.0, 2.0, 3.0])
    valid = np.ones(100, bool)
    valid[50:] = False
    T[50:, :3, 3] += 1.0  # invalid samples are far off
    pts, n, scatter = average_stops(stamps, T, np.array([[0, 990], [2000, 3000]]), np.array([0.1, 0.0, 0.0]), valid)
    assert n.tolist() == [50, 0] and np.isnan(pts[1]).all()
    assert np.allclose(pts[0], [1.0, 2.1, 3.0], atol=1e-5) and scatter[0] < 1e-4


def test_moves_and_table():
    rep = np.repeat([0, 1], 4)
    stop = np.tile(np.arange(4), 2)
    tracker = np.zeros((8, 3))
    tracker[:, 1] = 20.0 * stop
    measured = tracker.copy()
    measured[:, 1] += np.array([0, 0.01, 0.0, 0.03, 0, -0.02, 0.0, 0.0])
    moves = moves_frame(rep, stop, tracker, measured)
    assert len(moves) == 6 and moves["real_distance_mm"].eq(20.0).all()
    assert np.allclose(moves["error_mm"], [0.01, -0.01, 0.03, -0.02, 0.02, 0.0])
    t = table_frame(moves)
    assert list(t["experiment"]) == ["1", "2", "Ave."]
    assert t.loc[0, "absolute_error_mm"] == pytest.approx(0.05 / 3)  # mean |error|: no cancelling
    assert t.loc[2, "absolute_error_mm"] == pytest.approx(0.09 / 6)
    assert t.loc[2, "error_percent"] == pytest.approx(100 * 0.015 / 20.0)


def test_scenario_of_the_study():
    sc = table1_scenario(Table1Options.quick_options(seed=11, estimators=("pnp",)))
    assert sc.poses.n == 4 and sc.program.repetitions == 2 and sc.seed == 11 and sc.errors_seed == 6
    assert sc.camera["capture"] == "dwell"
    assert table1_scenario(Table1Options()).camera["capture"] == "all"


def _check_outputs(out, estimator):
    table = pd.read_csv(out / "table1.csv")
    assert list(table.columns) == list(TABLE_COLUMNS)
    assert list(table["experiment"].astype(str)) == ["1", "2", "Ave."]
    moves = pd.read_csv(out / "moves.csv")
    assert len(moves) == 6 and set(moves["experiment"]) == {1, 2}
    assert np.allclose(moves["real_distance_mm"], 20.0, atol=0.2)   # the true robot's line is not exactly 20 mm
    report = json.loads((out / "table1.json").read_text())
    f = report["estimators"][estimator]["figures"]
    assert f["moves"] == 6 and f["frames_per_stop"]["min"] >= 30
    assert f["mean_abs_error_mm"] < 0.2 and f["max_abs_error_mm"] < 0.3
    assert report["command"].startswith("compensate study table1")
    return table, moves, report


def test_quick_study_camera_only_baseline(tmp_path, capsys):
    """The whole chain on 2 x 4 stops: simulate (rendered dwell frames), detect, PnP, average,
    compare with the tracker, write the files. The error is small (< 0.2 mm)."""
    out = tmp_path / "t1"
    assert main(["study", "table1", "--out", str(out), "--quick", "--estimator", "pnp"]) == 0
    printed = capsys.readouterr().out
    assert "Table I (pnp" in printed and "Ave." in printed
    table, moves, report = _check_outputs(out, "pnp")
    assert report["info"]["capture"] == "dwell" and "real detection" in report["info"]["camera_path"]
    assert "tracker_vs_truth" in report["info"] and not (out / "run" / "cam0" / "data").exists()
    assert abs(table.iloc[-1]["absolute_error_mm"] - report["estimators"]["pnp"]["figures"]["mean_abs_error_mm"]) < 1e-6
    from compensation.io.tum import read_tum
    t, T = read_tum(out / "trajectory_pnp.tum")
    assert len(t) == report["estimators"]["pnp"]["figures"]["frames_solved"] and T.shape[1:] == (4, 4)


@pytest.mark.slow
def test_quick_study_vio(tmp_path):
    """The quick run with the VIO: every frame rendered (about 1000) and detected, then the
    estimator: 2-4 minutes here, so with the slow studies."""
    report = run_study(tmp_path / "t1", Table1Options.quick_options(estimators=("vio", "pnp")))
    _check_outputs(tmp_path / "t1", "vio")
    assert report["estimators"]["pnp"]["figures"]["mean_abs_error_mm"] < 0.2
    assert (tmp_path / "t1" / "trajectory_vio.tum").exists()


def test_bad_input(tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["study", "table1", "--out", str(tmp_path / "x"), "--estimator", "kalman"])
    assert e.value.code != 0
    with pytest.raises(SystemExit) as e:   # not a run directory
        main(["study", "table1", "--out", str(tmp_path / "y"), "--estimator", "pnp", "--run", str(tmp_path)])
    assert e.value.code != 0


@pytest.mark.slow
def test_full_table1_study(tmp_path):
    """The paper's experiment: 10 stops x 9 repetitions; target mean absolute error <= 0.10 mm."""
    est = ("vio", "pnp")
    report = run_study(tmp_path / "t1", Table1Options(estimators=est))
    table = pd.read_csv(tmp_path / "t1" / "table1.csv")
    assert len(table) == 10 and table.iloc[-1]["experiment"] == "Ave."
    for name in est:
        f = report["estimators"][name]["figures"]
        assert f["moves"] == 81
        assert f["mean_abs_error_mm"] <= 0.10, (name, f["mean_abs_error_mm"])
