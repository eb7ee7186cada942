"""Tracker calibration (compensation.calibration.pipeline, compensate calibrate / poses).

Truths come from the reference cell's true robot (compensation.cell.true_robot) with the sources each
test names, measured with the AT960 noise model (compensation.cell.tracker); held-out
errors are against the true tool point of each visit.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from compensation.calibration.identification import error_statistics, structural_identifiability
from compensation.calibration.model import (CalibrationError, Param, apply_step, candidate_parameters, initial_frames,
                                            initial_state, predict)
from compensation.calibration.options import CalibrationOptions
from compensation.calibration.pipeline import calibrate
from compensation.io.measurements import Measurements
from compensation.cli import cli
from compensation.calibration.pose_planning import PosePlanOptions, plan_poses
from compensation.io.measurements import write_measurements
from compensation.cell.tracker import TrackerModel
from robots.description import load_robot, parse_robot
from robots.error_model import ARCSEC
from compensation.cell.true_robot import ErrorSources, draw_true_robot, with_tool
from robots.error_model import backlash_sequence
from robots.transforms import xyz_rpy_to_transform

GEOMETRY_SOURCES = ("dh_lengths", "dh_angles", "hayati_beta", "base", "tool")
REFLECTOR = (0.06, 0.04, 0.10)  # the scenario's default reflector, 72 mm off the flange axis


def kr210():
    robot = load_robot("kuka_kr210_r2700")
    return with_tool(robot, xyz_rpy_to_transform(np.array(REFLECTOR), np.zeros(3)))


def random_poses(robot, n, seed, margin_deg=5.0):
    rng = np.random.default_rng(seed)
    m = np.deg2rad(margin_deg)
    lo = np.maximum(robot.q_min + m, -np.pi)
    hi = np.minimum(robot.q_max - m, np.pi)
    return rng.uniform(lo, hi, size=(n, robot.n_joints))


def visit(true, q, seed, tracker=TrackerModel()):
    """Visit the poses in order as the cell does: backlash play operator, repeatability, tracker.

    Returns (measured positions, true positions), m."""
    rng = np.random.default_rng(seed)
    states = backlash_sequence(q, true.backlash)
    displacement = true.draw_displacements(len(q), rng) if true.repeatability_sigma > 0 else None
    p_true = true.tool_position(q, states, displacement=displacement)
    return tracker.measure(p_true, rng), p_true


def heldout_error(result, true, n=200, seed=99):
    q = random_poses(true.nominal, n, seed)
    p_meas, p_true = visit(true, q, seed + 1)
    return error_statistics(np.linalg.norm(predict(result.state, Measurements(q, p_meas)) - p_true, axis=1))


@pytest.fixture(scope="module")
def full_cell():
    """KR 210 in the full cell: 120 poses from the planner, measured; the true robot."""
    nominal = kr210()
    true = draw_true_robot(nominal, 210)
    tracker_in_base = np.linalg.inv(true.robot.base)[:3, 3]
    plan = plan_poses(nominal, PosePlanOptions(n=120, seed=1, tracker_position=np.round(tracker_in_base, 1)))
    p_meas, p_true = visit(true, plan.q, 5)
    return nominal, true, plan, p_meas, p_true


# ------------------------------------------------------------------------------ identifiability


def test_structural_rank_27_with_beta2_and_26_without():
    robot = kr210()
    data = Measurements(random_poses(robot, 5, 0), np.zeros((5, 3)))
    state = initial_state(robot, data)
    params = candidate_parameters(robot, ("tool",), ("geometry",))
    assert "beta2" in [p.name for p in params] and not any(p.name.startswith("beta") and p.name != "beta2" for p in params)
    ident = structural_identifiability(state, params, 1, 1e-6)
    assert ident.rank == 27
    dropped = {d["name"]: d["reason"] for d in ident.dropped}
    assert set(dropped) == {"d1", "theta_offset1", "d2", "a6", "alpha6", "d6", "theta_offset6"}
    assert "absorbed by base_tz" in dropped["d1"]
    assert "absorbed by base_rz" in dropped["theta_offset1"]
    assert "absorbed by d3" in dropped["d2"] and "beta2" in dropped["d2"]
    assert "tool_tz" in dropped["d6"]
    no_beta = [p for p in params if p.name != "beta2"]
    assert structural_identifiability(state, no_beta, 1, 1e-6).rank == 26


# ------------------------------------------------------------------------------ truths recovered


def _z_scores(result, true, names):
    """(identified - true) / std of the named kept parameters; d3 absorbs d2 (parallel axes)."""
    table = {p["name"]: p for p in result.parameters}
    z = {}
    for name in names:
        p = table[name]
        attr, i = name.rstrip("0123456789"), int(name[len(name.rstrip("0123456789")):]) - 1
        truth = getattr(true.robot, attr)[i]
        if name == "d3":
            truth += true.robot.d[1] - true.nominal.d[1]
        value = p["value"] * (1e-3 if p["unit"] == "mm" else np.pi / 180)
        std = p["std"] * (1e-3 if p["delta_unit"] == "mm" else ARCSEC)
        z[name] = (value - truth) / std
    return z


def test_geometry_truth_identified_within_three_sigma():
    nominal = kr210()
    true = draw_true_robot(nominal, 7, ErrorSources().only(*GEOMETRY_SOURCES))
    q = random_poses(nominal, 150, 1)
    p_meas, _ = visit(true, q, 2)
    result = calibrate(nominal, Measurements(q, p_meas), CalibrationOptions(terms=("geometry",), folds=0))
    assert result.identifiability.rank == 27
    names = [p["name"] for p in result.parameters if p["layer"] == "geometry"]
    assert len(names) == 27 - 9  # 27 minus base (6) and tool point (3)
    z = _z_scores(result, true, names)
    worst = max(z, key=lambda k: abs(z[k]))
    assert abs(z[worst]) < 3.0, f"{worst}: {z[worst]:.2f} sigma"
    assert 0.3 < np.mean(np.square(list(z.values()))) < 2.5  # the std devs are neither too small nor too large
    reasons = " ".join(d["reason"] for d in result.dropped)
    assert "d1 is absorbed by base" in reasons and "beta2" in reasons
    assert result.fit.outliers.sum() == 0
    assert heldout_error(result, true)["max_mm"] < 0.03  # tracker noise only


def _layer_truth_z(result, true, group):
    table = {p["name"]: p for p in result.parameters}
    out = {}
    for name, p in table.items():
        if group == "compliance" and name.startswith("c") and name[1:].isdigit():
            i = int(name[1:]) - 1
            truth = np.rad2deg(true.terms.compliance[i]) * 1e3
        elif group == "gear" and name.startswith("gear"):
            joint, term = name[4:].split("_")
            truth = true.terms.gear[int(joint) - 1, ("cos1", "sin1", "cos2", "sin2").index(term)] / ARCSEC
        else:
            continue
        out[name] = (p["value"] - truth) / p["std"]
    return out


def test_compliance_layer_recovers_its_truth_alone():
    nominal = kr210()
    true = draw_true_robot(nominal, 8, ErrorSources().only("base", "tool", "compliance"))
    q = random_poses(nominal, 120, 3)
    p_meas, _ = visit(true, q, 4)
    result = calibrate(nominal, Measurements(q, p_meas), CalibrationOptions(terms=("geometry", "compliance", "gear")))
    assert "compliance" in result.layers and "gear" not in result.layers
    z = _layer_truth_z(result, true, "compliance")
    assert set(z) >= {"c2", "c3", "c4", "c5"}
    assert max(abs(v) for v in z.values()) < 3.0, z
    table = {p["name"]: p for p in result.parameters}
    c2_true = np.rad2deg(true.terms.compliance[1]) * 1e3
    assert abs(table["c2"]["value"] - c2_true) < 0.05 * c2_true
    assert any(d["name"] == "c6" for d in result.dropped)  # the payload sits on axis 6: no torque
    assert any(d["name"] == "gear" and "not kept" in d["reason"] for d in result.dropped)


def test_gear_layer_recovers_its_truth_alone():
    nominal = kr210()
    true = draw_true_robot(nominal, 9, ErrorSources().only("base", "tool", "gear"))
    q = random_poses(nominal, 150, 5)
    p_meas, _ = visit(true, q, 6)
    result = calibrate(nominal, Measurements(q, p_meas), CalibrationOptions(terms=("geometry", "gear")))
    assert "gear" in result.layers
    z = _layer_truth_z(result, true, "gear")
    assert len(z) == 24
    assert max(abs(v) for v in z.values()) < 3.5, z
    assert np.mean(np.square(list(z.values()))) < 2.5
    assert heldout_error(result, true)["mean_mm"] < 0.02


def test_unseen_dh_robot_calibrates_as_well(unseen_robot_dict):
    robot = parse_robot(unseen_robot_dict, "<unseen>")
    true = draw_true_robot(robot, 3, ErrorSources().only(*GEOMETRY_SOURCES, "gear", "repeatability"))
    q = random_poses(robot, 120, 7)
    p_meas, _ = visit(true, q, 8)
    result = calibrate(robot, Measurements(q, p_meas), CalibrationOptions())
    assert result.identifiability.rank == len(result.fit.params)
    assert any("beta2" in d["reason"] for d in result.dropped)
    assert "compliance" not in result.summary["terms"]["requested"]  # no masses in this description
    stats = heldout_error(result, true)
    floor = 1.6 * true.repeatability_sigma * 1e3
    assert stats["mean_mm"] < 0.05 and stats["mean_mm"] < 1.6 * floor, stats


# ------------------------------------------------------------------------------ the full cell and bad input


def test_full_cell_gross_errors_rejected_and_listed(full_cell):
    nominal, true, plan, p_meas, p_true = full_cell
    p_bad = p_meas.copy()
    rng = np.random.default_rng(0)
    bad = np.sort(rng.choice(len(p_bad), size=6, replace=False))  # 5 % of 120 rows
    direction = rng.normal(size=(len(bad), 3))
    p_bad[bad] += 5e-3 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    result = calibrate(nominal, Measurements(plan.q, p_bad), CalibrationOptions())
    rejected = sorted(o["row"] for o in result.summary["outliers"])
    assert rejected == sorted(int(r) for r in bad + 2)  # file rows (header = row 1)
    stats = heldout_error(result, true)
    assert stats["mean_mm"] <= 0.05 and stats["max_mm"] <= 0.15, stats
    assert set(result.layers) == {"geometry", "compliance", "gear", "backlash"}


def test_metres_labelled_mm_is_refused(full_cell):
    nominal, _, plan, p_meas, _ = full_cell
    with pytest.raises(CalibrationError, match="metres labelled mm"):
        calibrate(nominal, Measurements(plan.q, p_meas * 1e-3))


def test_nan_rows_duplicates_and_too_few_poses_are_refused(full_cell):
    nominal, _, plan, p_meas, _ = full_cell
    p_nan = p_meas.copy()
    p_nan[[4, 9]] = np.nan
    with pytest.raises(CalibrationError, match=r"2 rows have NaN.*rows 6, 11"):
        calibrate(nominal, Measurements(plan.q, p_nan))
    idx = np.tile(np.arange(12), 10)  # 120 rows, 12 distinct poses
    with pytest.raises(CalibrationError, match=r"12 distinct poses .* 27 parameters .*108 of the 120 rows repeat"):
        calibrate(nominal, Measurements(plan.q[idx], p_meas[idx]), CalibrationOptions(terms=("geometry",)))
    with pytest.raises(CalibrationError, match=r"20 distinct poses for the 27 parameters of geometry"):
        calibrate(nominal, Measurements(plan.q[:20], p_meas[:20]), CalibrationOptions(terms=("geometry",)))
    # by default the layers the data supports are used, and the report says which were left out
    result = calibrate(nominal, Measurements(plan.q[:40], p_meas[:40]), CalibrationOptions(folds=0))
    assert "geometry" in result.layers and "gear" not in result.layers  # 40 poses: not for 24 gear terms
    assert any("layer gear not considered" in n for n in result.notes)


def test_similar_poses_are_refused_with_numbers():
    nominal = kr210()
    true = draw_true_robot(nominal, 4, ErrorSources().only(*GEOMETRY_SOURCES))
    q = random_poses(nominal, 60, 3)
    q[:, 3:] = q[0, 3:]  # the wrist never moves
    p_meas, _ = visit(true, q, 1)
    with pytest.raises(CalibrationError, match=r"identify only \d+ of the 27 parameters.*too few or too similar"):
        calibrate(nominal, Measurements(q, p_meas), CalibrationOptions(terms=("geometry",)))


def test_two_reflectors_and_reregistration(full_cell):
    nominal, true, plan, _, _ = full_cell
    from robots.error_model import ErrorTerms, with_error_terms  # noqa: PLC0415
    two = with_error_terms(nominal, ErrorTerms(np.zeros(6), np.zeros((6, 4)),
                                               {"A": nominal.tool[:3, 3], "B": np.array([-0.05, 0.07, 0.12])}))
    true2 = draw_true_robot(two, 31, ErrorSources().only(*GEOMETRY_SOURCES))
    rng = np.random.default_rng(12)
    q = plan.q
    pa = TrackerModel().measure(true2.tool_position(q, target="A"), rng)
    pb = TrackerModel().measure(true2.tool_position(q, target="B"), rng)
    q2 = np.repeat(q, 2, axis=0)
    p2 = np.empty((2 * len(q), 3))
    p2[0::2], p2[1::2] = pa, pb
    names = np.tile(["A", "B"], len(q))
    result = calibrate(two.replace(extras={}), Measurements.from_columns(q2, p2, names),
                       CalibrationOptions(terms=("geometry",)))
    targets = result.robot.extras["targets"]
    assert set(targets) == {"A", "B"}
    # the offsets live in the model's flange frame (whose joint-6 parameters the tool absorbs),
    # so compare what is frame-free: their distance, and the predicted points of new poses
    def gap(offsets):
        return np.linalg.norm(np.asarray(offsets["B"]) - np.asarray(offsets["A"]))
    identified = {k: np.array(v["xyz_mm"]) * 1e-3 for k, v in targets.items()}
    assert abs(gap(identified) - gap(true2.terms.targets)) < 0.02e-3
    qh = random_poses(nominal, 50, 77)
    for name in ("A", "B"):
        ph = predict(result.state, Measurements.from_columns(qh, np.zeros((50, 3)), np.full(50, name)))
        # the model's own target numbering puts A first
        assert np.linalg.norm(ph - true2.tool_position(qh, target=name), axis=1).max() < 0.03e-3
    assert result.summary["identifiability"]["rank"] > 27  # two points see part of the flange orientation

    # the tracker moved: refit base and tool only, from 10 poses, keeping the arm
    full = calibrate(nominal, Measurements(plan.q, visit(true, plan.q, 13)[0]), CalibrationOptions())
    moved = true.robot.base.copy()
    shift = xyz_rpy_to_transform(np.array([0.4, -1.1, 0.05]), np.deg2rad([0.5, -0.3, 40]))
    true.robot = true.robot.replace(base=shift @ moved)
    try:
        q10 = plan.q[::12][:10]
        p10, _ = visit(true, q10, 14)
        refit = calibrate(full.robot, Measurements(q10, p10), CalibrationOptions(only=("base", "tool")))
        assert [p.group for p in refit.fit.params].count("base") == 6 and len(refit.fit.params) == 9
        stats = heldout_error(refit, true)
    finally:
        true.robot = true.robot.replace(base=moved)
    # 9 frame parameters from 30 coordinates: noise-limited, but the arm's calibration is kept
    # (refitting nothing would leave errors of a metre; the full model itself is at 0.04 mm mean)
    assert stats["mean_mm"] < 0.1 and stats["max_mm"] < 0.25, stats
    assert refit.robot.extras["calibration"]["refit"] == ["base", "tool"]


# ------------------------------------------------------------------------------ the commands


def test_poses_command(tmp_path):
    runner = CliRunner()
    out = tmp_path / "poses.csv"
    res = runner.invoke(cli, ["poses", "--robot", "kuka_kr210_r2700", "--n", "30", "--reflector-mm", "60,40,100",
                              "--candidates", "8000", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "estimated robot time" in res.output and "trajectories.motion.estimate_duration" in res.output
    df = pd.read_csv(out)
    assert len(df) == 30 and list(df.columns[:2]) == ["id", "q1_deg"]
    robot = with_tool(load_robot("kuka_kr210_r2700"), xyz_rpy_to_transform(np.array(REFLECTOR), np.zeros(3)))
    q = np.deg2rad(df[[f"q{i}_deg" for i in range(1, 7)]].to_numpy())
    assert robot.within_limits(q).all()
    from robots.plant import build_plant  # noqa: PLC0415
    plant = build_plant(robot)
    assert not any(plant.in_collision(qi) for qi in q)
    res = runner.invoke(cli, ["poses", "--robot", "kuka_kr210_r2700", "--n", "30", "--candidates", "8000",
                              "--out", str(tmp_path / "p2.csv")])
    assert "off the axis" in res.output  # the bundled tool point sits on the flange axis
    assert "off the flange axis" in runner.invoke(cli, ["calibrate", "--help"]).output.replace("\n  ", " ")


def test_calibrate_command_end_to_end(full_cell, tmp_path):
    nominal, true, plan, p_meas, _ = full_cell
    from robots.description import save_robot  # noqa: PLC0415
    save_robot(nominal, tmp_path / "nominal.yaml")
    m = Measurements(plan.q, p_meas, id=np.arange(len(plan.q)), t=np.arange(len(plan.q)) * 3.0)
    write_measurements(tmp_path / "m.csv", m)
    runner = CliRunner()
    res = runner.invoke(cli, ["calibrate", "--robot", str(tmp_path / "nominal.yaml"), "--measurements",
                              str(tmp_path / "m.csv"), "--out", str(tmp_path / "calib")])
    assert res.exit_code == 0, res.output
    assert "calibrate: fixed: d1 is absorbed by base" in res.output
    out = tmp_path / "calib"
    report = json.loads((out / "calibration.json").read_text())
    assert report["identifiability"]["rank"] == report["identifiability"]["n_parameters"]
    assert {r["name"] for r in report["layers"]} >= {"nominal", "geometry", "geometry+compliance+gear+backlash"}
    kept = [r for r in report["layers"] if r["kept"]][0]
    assert kept["heldout"]["rms_mm"] < 0.5 * [r for r in report["layers"] if r["name"] == "geometry"][0]["heldout"]["rms_mm"]
    for key in ("mean_mm", "rms_mm", "p95_mm", "max_mm"):
        assert key in kept["training"] and key in kept["heldout"]
    assert {p["delta_unit"] for p in report["parameters"]} >= {"mm", "arcsec", "deg/kNm"}
    assert report["identifiability"]["condition_number"] > 1 and report["identifiability"]["observability_O1"] > 0
    residuals = pd.read_csv(out / "residuals.csv")
    assert list(residuals.columns[:6]) == ["row", "target", "dx_mm", "dy_mm", "dz_mm", "norm_mm"]
    assert {"weight", "outlier"} <= set(residuals.columns) and len(residuals) == len(plan.q)
    model = load_robot(out / "model.yaml")
    assert model.extras["calibration"]["n_poses"] == 120 and "gear" in model.extras
    # predict uses the model's terms (not backlash, which needs the motion's history)
    joints = tmp_path / "j.csv"
    pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(plan.q[:5, i]) for i in range(6)}).to_csv(joints, index=False)
    res = runner.invoke(cli, ["predict", "--model", str(out / "model.yaml"), "--joints", str(joints),
                              "--out", str(tmp_path / "p.csv")])
    assert res.exit_code == 0, res.output
    predicted = pd.read_csv(tmp_path / "p.csv")[["x_mm", "y_mm", "z_mm"]].to_numpy() * 1e-3
    assert np.abs(predicted - p_meas[:5]).max() < 0.3e-3

    # re-registration from the first 10 rows: frames only, the arm's terms kept
    pd.read_csv(tmp_path / "m.csv").iloc[:10].to_csv(tmp_path / "m10.csv", index=False)
    res = runner.invoke(cli, ["calibrate", "--model", str(out / "model.yaml"), "--measurements",
                              str(tmp_path / "m10.csv"), "--only", "base,tool", "--out", str(tmp_path / "reg")])
    assert res.exit_code == 0, res.output
    reg = load_robot(tmp_path / "reg" / "model.yaml")
    assert reg.extras["gear"] == model.extras["gear"] and np.allclose(reg.a, model.a)
    assert reg.extras["calibration"]["refit"] == ["base", "tool"] and reg.extras["calibration"]["n_poses"] == 10

    # bad files: one-line reasons
    bad = tmp_path / "bad.csv"
    df = pd.read_csv(tmp_path / "m.csv")
    for c in ("x_mm", "y_mm", "z_mm"):
        df[c] = df[c] / 1000.0
    df.to_csv(bad, index=False)
    res = runner.invoke(cli, ["calibrate", "--robot", str(tmp_path / "nominal.yaml"), "--measurements", str(bad),
                              "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "metres labelled mm" in str(res.exception)
    df = pd.read_csv(tmp_path / "m.csv")
    df.loc[3, "y_mm"] = np.nan
    df.to_csv(bad, index=False)
    from compensation.cli import main  # noqa: PLC0415
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--robot", str(tmp_path / "nominal.yaml"), "--measurements", str(bad),
              "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    res = runner.invoke(cli, ["calibrate", "--robot", "kuka_kr210_r2700", "--model", str(out / "model.yaml"),
                              "--measurements", str(bad), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "exactly one of --robot" in res.output


def test_initial_frames_find_any_base_rotation():
    robot = kr210()
    true = draw_true_robot(robot, 21, ErrorSources().only("base", "tool"))
    q = random_poses(robot, 30, 2)
    data = Measurements(q, true.tool_position(q))
    state = initial_frames(initial_state(robot, data), data)
    assert np.abs(predict(state, data) - data.p).max() < 1e-9


@pytest.mark.slow
def test_acceptance_study_kr210_full_cell(tmp_path):
    """Issue 4's target: KR 210, full cell, 120 planned poses; 200 held-out poses."""
    from compensation.studies.tracker_calibration import TARGETS, run_study  # noqa: PLC0415
    result = run_study(tmp_path, progress=lambda _m: None)
    full, geometry, nominal = (result["models"][k]["heldout_vs_truth"] for k in ("full", "geometry", "nominal"))
    assert full["mean_mm"] <= TARGETS["heldout_mean_mm"] and full["max_mm"] <= TARGETS["heldout_max_mm"], full
    assert full["mean_mm"] < geometry["mean_mm"] < nominal["mean_mm"]
    assert result["ratio_to_floor"]["mean"] < 1.5


def test_apply_step_refuses_a_parameter_of_no_model_group():
    robot = kr210()
    data = Measurements(np.zeros((1, 6)), np.zeros((1, 3)))
    state = initial_state(robot, data)
    stray = Param("handeye_x", "handeye", "frames", 0, "length")
    with pytest.raises(ValueError, match="handeye"):
        apply_step(state, [stray], np.array([1e-3]))


def test_the_remembered_gear_basis_follows_the_rows_values_and_the_joint_map():
    # the fit remembers the gear basis of the rows it predicts (calibration.model._gear_basis_of, by their bytes):
    # rows changed in place, or a robot whose joint_map couples the joints, must get their own basis
    from compensation.calibration.model import _gear_basis_of  # noqa: PLC0415
    from robots.error_model import GEAR_ORDERS, gear_basis  # noqa: PLC0415

    robot = kr210()
    q = np.random.default_rng(3).uniform(-2.0, 2.0, (20, 6))
    first = _gear_basis_of(robot, q, GEAR_ORDERS)
    np.testing.assert_array_equal(first, gear_basis(robot.model_angles(q)))
    q[3, 2] += 0.5  # the same array, another value
    again = _gear_basis_of(robot, q, GEAR_ORDERS)
    np.testing.assert_array_equal(again, gear_basis(robot.model_angles(q)))
    assert abs(again[3, 2, 0] - first[3, 2, 0]) > 0.1  # cos q3 moved with it
    coupled = robot.replace(joint_map=np.eye(6) + np.diag([0.0, 1.0, 0.0, 0.0, 0.0], -1))  # FANUC-like: J3 + J2
    np.testing.assert_array_equal(_gear_basis_of(coupled, q, GEAR_ORDERS), gear_basis(coupled.model_angles(q)))
    assert not np.array_equal(_gear_basis_of(coupled, q, GEAR_ORDERS)[:, 2], again[:, 2])
