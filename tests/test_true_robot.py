"""The true robot of the reference cell: each error source moves the tool by the size
REFERENCE_CELL.md gives, each can be switched off, and truth.yaml reproduces the truth."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from robots.description import load_robot, parse_robot
from robots.error_model import ARCSEC, gear_basis, predict_poses
from robots.kinematics import geometric_jacobian, link_frames, tool_pose
from robots.transforms import invert_transform, matrix_to_rotvec, xyz_rpy_to_transform
from compensation.cell.true_robot import (ErrorSources, ErrorSourcesError, draw_true_robot,
                                          parallel_axis_joints, with_tool)
from robots.error_model import backlash_state

ARCMIN = 60 * ARCSEC
REFLECTOR = xyz_rpy_to_transform([0.060, 0.040, 0.100], [0, 0, 0])


@pytest.fixture(scope="module")
def kr210():
    return with_tool(load_robot("kuka_kr210_r2700"), REFLECTOR)


@pytest.fixture(scope="module")
def workspace(kr210):
    """Random in-limit poses with the tool point above 0.3 m (the calibration workspace)."""
    rng = np.random.default_rng(20)
    q = rng.uniform(kr210.q_min, kr210.q_max, size=(8000, 6))
    return q[tool_pose(kr210, q)[:, 2, 3] > 0.3][:2000]


def deviation_mm(true, nominal, q):
    return np.linalg.norm(true.deterministic_tool_pose(q)[:, :3, 3] - tool_pose(nominal, q)[:, :3, 3], axis=1) * 1e3


def test_all_sources_off_is_the_nominal_robot(kr210, workspace):
    true = draw_true_robot(kr210, 3, ErrorSources.none())
    rng = np.random.default_rng(0)
    T = true.tool_pose(workspace, last_direction=np.sign(rng.normal(size=workspace.shape)), rng=rng)
    assert np.abs(T - tool_pose(kr210, workspace)).max() < 1e-12
    assert not np.any(true.backlash) and true.repeatability_sigma == 0


def test_dh_errors_give_millimetres(kr210, workspace):
    true = draw_true_robot(kr210, 3, ErrorSources().only("dh_lengths", "dh_angles", "hayati_beta"))
    d = deviation_mm(true, kr210, workspace)
    print(f"DH: median {np.median(d):.2f} mm, 95 % {np.percentile(d, 95):.2f} mm, max {d.max():.2f} mm")
    assert 0.5 < np.median(d) < 5.0 and d.max() < 10.0
    # sizes of the draw: 0.3 mm and 0.03 deg per parameter
    da = np.concatenate([true.robot.a - kr210.a, true.robot.d - kr210.d])
    assert np.abs(da).max() < 5 * 0.3e-3 and np.abs(da).max() > 0.03e-3
    dt = np.concatenate([true.robot.alpha - kr210.alpha, true.robot.theta_offset - kr210.theta_offset])
    assert np.abs(dt).max() < np.deg2rad(5 * 0.03)


def test_hayati_beta_sits_on_the_parallel_axis_joint(kr210):
    assert parallel_axis_joints(kr210) == [1]  # joint 2: axes 2 and 3 parallel (standard DH alpha2 = 0)
    true = draw_true_robot(kr210, 5, ErrorSources().only("hayati_beta"))
    beta = true.robot.beta - kr210.beta
    assert beta[1] != 0 and np.count_nonzero(beta) == 1
    assert abs(beta[1]) < np.deg2rad(5 * 0.02)
    puma = load_robot("puma560")
    if puma.convention == "mdh":  # modified DH: the parameters of axes 2-3 sit on joint 3
        assert parallel_axis_joints(puma) == [2]


def test_compliance_gives_0p2_to_1p5_mm_on_the_kr210(kr210, workspace):
    """Floor-mounted (base not drawn), the machining robot with its 120 kg spindle payload."""
    for seed in (1, 2, 3):
        true = draw_true_robot(kr210, seed, ErrorSources().only("compliance"))
        d = deviation_mm(true, kr210, workspace)
        p10, p50, p95 = np.percentile(d, [10, 50, 95])
        print(f"compliance seed {seed}: 10 % {p10:.2f}  median {p50:.2f}  95 % {p95:.2f}  max {d.max():.2f} mm")
        assert p10 > 0.12 and 0.3 < p50 < 1.0 and p95 < 1.5
    # the mechanism: joint deflection = compliance x gravity torque, and zero without masses
    massless = kr210.replace(link_mass=np.zeros(6), payload_mass=0.0)
    true = draw_true_robot(massless, 1, ErrorSources().only("compliance"))
    assert deviation_mm(true, massless, workspace[:50]).max() < 1e-9


def test_gear_error_is_at_most_one_arcmin_times_the_lever_arm(kr210, workspace):
    true = draw_true_robot(kr210, 4, ErrorSources().only("gear"))
    theta = np.linspace(-np.pi, np.pi, 2001)[:, None] * np.ones((1, 6))
    delta = np.einsum("nik,ik->ni", gear_basis(theta), true.terms.gear)
    amplitude = np.abs(delta).max(axis=0) / ARCMIN
    print("gear amplitude per joint (arcmin):", np.round(amplitude, 2))
    assert np.all(amplitude <= 1.0 + 1e-9) and np.all(amplitude > 0.2)
    d = deviation_mm(true, kr210, workspace)
    print(f"gear: median {np.median(d):.3f} mm, max {d.max():.3f} mm")
    # first order: the tool moves by J(q) delta(q); each joint's share <= 1 arcmin x its lever arm
    q = workspace[:200]
    dq = true.robot.controller_angles(np.einsum("nik,ik->ni", gear_basis(kr210.model_angles(q)), true.terms.gear))
    J = geometric_jacobian(kr210, q)[:, :3]
    predicted = np.linalg.norm(np.einsum("nij,nj->ni", J, dq), axis=1) * 1e3
    assert np.allclose(deviation_mm(true, kr210, q), predicted, atol=0.01)
    lever = np.linalg.norm(J, axis=1)  # |z_i x (p - o_i)| = distance of the tool from axis i
    assert np.all(predicted <= (lever * ARCMIN).sum(axis=1) * 1e3 + 1e-9)
    assert 0.05 < np.median(d) < 1.5


def test_backlash_shifts_by_the_dead_band_times_the_lever_arm(kr210, workspace):
    true = draw_true_robot(kr210, 4, ErrorSources().only("backlash"))
    assert np.allclose(np.rad2deg(true.backlash), [0.005, 0.005, 0.005, 0, 0, 0])
    q = workspace[:200]
    J = geometric_jacobian(kr210, q)[:, :3]
    for j in range(6):
        plus, minus = np.ones_like(q), np.ones_like(q)
        minus[:, j] = -1.0
        shift = np.linalg.norm(true.tool_position(q, plus) - true.tool_position(q, minus), axis=1)
        expected = np.linalg.norm(J[:, :, j], axis=1) * np.deg2rad(0.005 if j < 3 else 0.0)
        # first order (the Jacobian at the command; the other joints sit half a band off)
        assert np.allclose(shift, expected, rtol=1e-2, atol=2e-8)
        if j < 3:
            print(f"backlash joint {j + 1}: median shift {np.median(shift) * 1e3:.3f} mm between approach directions")
    # at rest after a move in +, the joint lags half a band behind the command
    eff = true.actual_angles(q[:1], np.ones((1, 6)))
    assert np.allclose(eff - q[:1], -0.5 * true.backlash)
    # no direction given: no backlash offset (the deterministic part)
    assert np.allclose(true.tool_pose(q), tool_pose(kr210, q), atol=1e-12)


def test_backlash_take_up_is_smooth():
    w = np.array([2.0, 2.0, 0.0])
    s = backlash_state(np.zeros(3), np.array([10.0, 0.5, 5.0]), np.array([-1.0, -1.0, 1.0]), w)
    # joint 1 reversed by more than the take-up (3 x the band's travel): +1; joint 2 by a
    # little: still near -1; joint 3 has no backlash: 0
    assert s[0] == 1.0 and -1.0 < s[1] < -0.5 and s[2] == 0.0
    assert np.all(backlash_state(np.zeros(3), np.zeros(3), np.array([0.3, -1, 1]), w) == [0.3, -1, 0])
    # along a reversal the output (cmd - state w/2) moves forward, with a continuous velocity
    cmd = np.linspace(0.0, 8.0, 80001)
    state = backlash_state(np.zeros_like(cmd), cmd, -np.ones_like(cmd), np.full_like(cmd, 2.0))
    out = cmd - state * 1.0
    gain = np.diff(out) / np.diff(cmd)
    assert gain.min() > 0.37 and np.isclose(gain[0], 1.0, atol=1e-6) and np.isclose(gain[-1], 1.0)
    assert np.abs(np.diff(gain)).max() < 1e-3


def test_repeatability_matches_the_data_sheet_three_sigma(kr210):
    true = draw_true_robot(kr210, 4, ErrorSources().only("repeatability"))
    q = np.tile(np.deg2rad([[20, -60, 80, 10, 40, 0]]), (20000, 1))
    p = true.tool_position(q, rng=np.random.default_rng(9))
    std_mm = p.std(axis=0) * 1e3
    print(f"repeatability: per-axis std {np.round(std_mm, 4)} mm, spec {0.06 / 3:.4f} mm (3 sigma = 0.06)")
    assert np.allclose(std_mm, kr210.repeatability_mm / 3, rtol=0.05)
    assert np.allclose(p.mean(axis=0), tool_pose(kr210, q[:1])[0, :3, 3], atol=2e-6)
    # without an rng the pose is the deterministic one; a given displacement is applied as is
    assert np.allclose(true.tool_position(q[:1]), tool_pose(kr210, q[:1])[:, :3, 3])
    assert np.allclose(true.tool_position(q[:1], displacement=np.array([[1e-3, 0, 0]]))
                       - tool_pose(kr210, q[:1])[:, :3, 3], [[1e-3, 0, 0]])


def test_base_anywhere_any_rotation_facing_the_tracker(kr210):
    yaws, tilts = [], []
    for seed in range(40):
        true = draw_true_robot(kr210, seed, ErrorSources().only("base"))
        B = true.robot.base
        assert np.allclose(B[:3, :3].T @ B[:3, :3], np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(B[:3, :3]), 1)
        tracker = (invert_transform(B) @ np.array([0, 0, 0, 1.0]))[:3]  # the tracker in the base frame
        r = np.linalg.norm(tracker)
        assert kr210.reach() + 1 - 1e-9 <= r <= kr210.reach() + 3 + 1e-9
        assert 0 <= np.degrees(np.arcsin(tracker[2] / r)) <= 30 + 1e-9  # above the mounting plane
        tilts.append(np.degrees(np.arccos(np.clip(B[2, 2], -1, 1))))
    assert max(tilts) > 120 and min(tilts) < 60  # full rotations: upside down and upright both occur
    for seed in range(20):
        B = draw_true_robot(kr210, seed, ErrorSources(base_rotation="upright").only("base")).robot.base
        assert np.degrees(np.arccos(B[2, 2])) <= 1.0 + 1e-9
        yaws.append(np.arctan2(B[1, 0], B[0, 0]))
    assert np.ptp(yaws) > np.pi


def test_tool_offset_up_to_5_mm_payload_stays_on_the_flange(kr210):
    for seed in range(20):
        true = draw_true_robot(kr210, seed, ErrorSources().only("tool"))
        dp = true.robot.tool[:3, 3] - kr210.tool[:3, 3]
        assert 0 < np.linalg.norm(dp) <= 5e-3 + 1e-12
        angle = np.linalg.norm(matrix_to_rotvec(kr210.tool[:3, :3].T @ true.robot.tool[:3, :3]))
        assert angle <= np.deg2rad(0.5) + 1e-12
        com = lambda r: r.tool[:3, :3] @ r.payload_com + r.tool[:3, 3]  # noqa: E731
        assert np.allclose(com(true.robot), com(kr210), atol=1e-12)
    # the reflector sits off the flange axis, as calibration needs
    assert np.hypot(*kr210.tool[:2, 3]) > 0.05


def test_truth_yaml_reproduces_the_deterministic_truth(kr210, workspace, tmp_path):
    true = draw_true_robot(kr210, 8)
    path = tmp_path / "truth.yaml"
    path.write_text(yaml.safe_dump(true.to_truth_dict(), sort_keys=False))
    loaded = load_robot(path)
    q = workspace[:500]
    err = np.linalg.norm(predict_poses(loaded, q)[:, :3, 3] - true.deterministic_tool_pose(q)[:, :3, 3], axis=1)
    assert err.max() < 1e-9
    rot = np.linalg.norm(matrix_to_rotvec(predict_poses(loaded, q)[:, :3, :3]
                                          @ np.swapaxes(true.deterministic_tool_pose(q)[:, :3, :3], 1, 2)), axis=1)
    assert rot.max() < 1e-9
    info = loaded.extras["calibration"]["truth"]
    assert info["seed"] == 8 and np.allclose(info["backlash"]["width"], [0.005] * 3 + [0] * 3)
    assert np.isclose(info["repeatability"]["three_sigma_mm"], 0.06)


def test_targets_get_their_own_offsets(kr210):
    data = yaml.safe_load(yaml.safe_dump(__import__("robots.description", fromlist=["x"]).robot_to_dict(kr210)))
    data["targets"] = {"B": {"xyz_mm": [-80.0, 0.0, 50.0]}}
    nominal = parse_robot(data, "with target")
    true = draw_true_robot(nominal, 2, ErrorSources().only("tool"))
    assert 0 < np.linalg.norm(true.terms.targets["B"] - np.array([-0.08, 0, 0.05])) <= 5e-3
    q = np.zeros((1, 6)) + np.deg2rad([0, -90, 90, 0, 30, 0])
    p = true.tool_position(q, target="B")
    flange = link_frames(true.robot, q)[0, -1]
    assert np.allclose(p[0], (flange @ np.append(true.terms.targets["B"], 1))[:3])
    with pytest.raises(KeyError):
        true.tool_pose(q, target="nope")


def test_sources_are_independent_streams(kr210):
    a = draw_true_robot(kr210, 5)
    b = draw_true_robot(kr210, 5, ErrorSources(gear=False, compliance=False))
    assert np.array_equal(a.robot.a, b.robot.a) and np.array_equal(a.robot.base, b.robot.base)
    assert not np.array_equal(draw_true_robot(kr210, 6).robot.a, a.robot.a)


def test_error_sources_from_dict():
    s = ErrorSources.from_dict({"gear": False, "backlash_deg": 0.01, "base_rotation": "upright"})
    assert not s.gear and s.backlash_deg == 0.01 and s.base_rotation == "upright"
    for bad, field in (({"gears": True}, "gears"), ({"gear": 1}, "gear"), ({"dh_length_sigma_mm": -1}, "dh_length_sigma_mm"),
                       ({"base_rotation": "sideways"}, "base_rotation"), ({"base_distance_m": [3, 2]}, "base_distance_m")):
        with pytest.raises(ErrorSourcesError, match=f"errors.sources.{field}"):
            ErrorSources.from_dict(bad, "errors.sources")
    assert ErrorSources.from_dict(ErrorSources().to_dict()) == ErrorSources()
