"""Backlash in the error model: one description key (old keys still read), one direction
convention, and every prediction path (true robot, calibrated model, `compensate predict`)
applying the same -width x direction / 2 offset."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from compensation.cli import cli
from robots.description import load_robot, parse_robot, robot_to_dict, save_robot
from robots.error_model import (ErrorTerms, backlash_offset, effective_angles, error_terms_of,
                                last_move_directions, predict_poses, with_error_terms)
from robots.kinematics import tool_pose
from compensation.cell.true_robot import ErrorSources, draw_true_robot

WIDTH_DEG = [0.01, 0.02, 0.03, 0, 0, 0]


@pytest.fixture(scope="module")
def kr6():
    return load_robot("kuka_kr6_r900")


def _with_extras(robot, **extras):
    data = robot_to_dict(robot)
    data.update(extras)
    return parse_robot(data)


def test_backlash_key_round_trips_and_counts_as_a_term(kr6, tmp_path):
    terms = ErrorTerms.zeros(6)
    assert terms.is_zero and not np.any(terms.backlash)
    terms.backlash = np.deg2rad(WIDTH_DEG)
    assert not terms.is_zero
    robot = with_error_terms(kr6, terms)
    assert robot.extras["backlash"] == {"unit": "deg", "width": pytest.approx(WIDTH_DEG)}
    save_robot(robot, tmp_path / "m.yaml")
    assert yaml.safe_load((tmp_path / "m.yaml").read_text())["backlash"]["unit"] == "deg"
    assert np.allclose(error_terms_of(load_robot(tmp_path / "m.yaml")).backlash, np.deg2rad(WIDTH_DEG))
    # replaced, and removed when the terms have none
    assert "backlash" not in with_error_terms(robot, ErrorTerms.zeros(6)).extras


def test_old_backlash_keys_are_still_read(kr6):
    spec = {"unit": "deg", "width": WIDTH_DEG}
    calibrated = _with_extras(kr6, calibration={"backlash": {**spec, "model": "dead band"}})
    truth = _with_extras(kr6, calibration={"truth": {"backlash": spec}})
    for robot in (calibrated, truth):
        assert np.allclose(error_terms_of(robot).backlash, np.deg2rad(WIDTH_DEG))
    # the top-level key wins; writing the terms moves an old calibration.backlash to it
    both = _with_extras(kr6, backlash={"unit": "deg", "width": [0.5] * 6}, calibration={"backlash": spec})
    assert np.allclose(error_terms_of(both).backlash, np.deg2rad(0.5))
    moved = with_error_terms(calibrated, error_terms_of(calibrated))
    assert "backlash" not in moved.extras["calibration"] and "backlash" in moved.extras
    # a truth record stays, and zero terms say so rather than fall back to it
    assert not np.any(error_terms_of(with_error_terms(truth, ErrorTerms.zeros(6))).backlash)
    with pytest.raises(ValueError, match="backlash"):
        error_terms_of(_with_extras(kr6, backlash={"unit": "arcsec", "width": WIDTH_DEG}))
    with pytest.raises(ValueError, match="backlash"):
        error_terms_of(_with_extras(kr6, backlash={"unit": "deg", "width": [1, 2]}))


def test_last_move_directions_from_row_order():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0], [0.5, -1.0], [0.5 + 1e-12, -1.0], [0.7, -1.0]])
    np.testing.assert_array_equal(last_move_directions(q), [[1, 1], [1, 1], [1, -1], [-1, -1], [-1, -1], [1, -1]])
    np.testing.assert_array_equal(last_move_directions(q, initial=0)[:2], [[0, 0], [1, 0]])
    np.testing.assert_array_equal(last_move_directions(q, initial=[-1, 1])[0], [-1, 1])
    assert last_move_directions(np.zeros((0, 3))).shape == (0, 3)


def test_backlash_offset_in_every_prediction(kr6):
    terms = ErrorTerms.zeros(6)
    terms.backlash = np.deg2rad(WIDTH_DEG)
    robot = with_error_terms(kr6, terms)
    q = np.random.default_rng(1).uniform(kr6.q_min, kr6.q_max, size=(20, 6)) * 0.5
    d = last_move_directions(q)
    lagged = q - 0.5 * terms.backlash * d
    assert np.allclose(effective_angles(robot, terms, q, d), lagged, atol=0)
    assert np.allclose(effective_angles(robot, terms, q), q, atol=0)  # no direction, no backlash
    assert np.allclose(predict_poses(robot, q, direction=d), tool_pose(kr6, lagged), atol=1e-12)
    assert np.allclose(predict_poses(robot, q), tool_pose(kr6, q), atol=1e-12)
    assert np.allclose(backlash_offset(terms.backlash, np.zeros(6)), 0.0)
    with pytest.raises(ValueError, match="direction"):
        backlash_offset(terms.backlash, np.full(6, 2.0))


def test_true_robot_keeps_its_backlash_in_the_terms(kr6):
    true = draw_true_robot(kr6, 3, ErrorSources().only("backlash"))
    assert true.backlash is true.terms.backlash and np.allclose(np.rad2deg(true.backlash), [0.005] * 3 + [0] * 3)
    truth = parse_robot(true.to_truth_dict())
    q = np.random.default_rng(2).uniform(kr6.q_min, kr6.q_max, size=(10, 6)) * 0.5
    d = last_move_directions(q)
    assert np.allclose(predict_poses(truth, q, direction=d), true.tool_pose(q, d), atol=1e-12)
    assert np.allclose(predict_poses(truth, q), true.deterministic_tool_pose(q), atol=1e-12)


def test_predict_command_applies_backlash_from_the_row_order(kr6, tmp_path):
    terms = ErrorTerms.zeros(6)
    terms.backlash = np.deg2rad(WIDTH_DEG)
    save_robot(with_error_terms(kr6, terms), tmp_path / "model.yaml")
    q = np.deg2rad([[0, -90, 90, 0, 30, 0], [10, -80, 95, 5, 35, 5], [5, -85, 90, 5, 35, 5]])
    pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(q[:, i]) for i in range(6)}).to_csv(tmp_path / "j.csv", index=False)
    runner = CliRunner()
    out = {}
    for mode in ("order", "none"):
        res = runner.invoke(cli, ["predict", "--model", str(tmp_path / "model.yaml"), "--joints",
                                  str(tmp_path / "j.csv"), "--out", str(tmp_path / f"{mode}.csv"), "--backlash", mode])
        assert res.exit_code == 0, res.output
        assert ("backlash from the row order" if mode == "order" else "backlash ignored") in res.output
        out[mode] = pd.read_csv(tmp_path / f"{mode}.csv")[["x_mm", "y_mm", "z_mm"]].to_numpy() * 1e-3
    lagged = q - 0.5 * terms.backlash * last_move_directions(q)
    assert np.allclose(out["order"], tool_pose(kr6, lagged)[:, :3, 3], atol=1e-9)
    assert np.allclose(out["none"], tool_pose(kr6, q)[:, :3, 3], atol=1e-9)
    res = runner.invoke(cli, ["predict", "--model", "kuka_kr6_r900", "--joints", str(tmp_path / "j.csv"),
                              "--out", str(tmp_path / "p.csv")])
    assert res.exit_code == 0 and "no backlash" in res.output
    assert "row order" in runner.invoke(cli, ["predict", "--help"]).output


def test_backlash_sequence_is_the_play_operator_row_by_row(rng):
    from robots.error_model import backlash_sequence, backlash_state
    width = np.array([1e-4, 2e-4, 0.0, 1.5e-4, 3e-4, 1e-4])
    for trial in range(40):
        n_rows = int(rng.integers(1, 300))
        if trial % 3 == 0:  # long moves: every row ends at its sign
            q = rng.uniform(-3, 3, (n_rows, 6))
        elif trial % 3 == 1:  # moves about the take-up: short reversals leave fractions
            q = np.cumsum(rng.normal(0, 3e-4, (n_rows, 6)), axis=0)
        else:  # quantised, with joints that often stand still
            q = np.round(np.cumsum(rng.normal(0, 5e-4, (n_rows, 6)) * (rng.random((n_rows, 6)) < 0.5), axis=0) / 1e-4) * 1e-4
        initial = None if trial % 2 else rng.uniform(-1, 1, 6)
        expected = np.empty_like(q)
        state, prev = (np.ones(6) if initial is None else initial), q[0]
        for k in range(n_rows):
            state = backlash_state(prev, q[k], state, width)
            expected[k], prev = state, q[k]
        assert np.array_equal(backlash_sequence(q, width, initial), expected)
