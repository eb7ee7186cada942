"""compensate export-model: each format read back by its consumer's convention and compared
with our forward kinematics (URDF: Drake's parser; UR: a plain YAML reader and the URDF's
origin-then-rotate-about-z rule; DH: the table's values, stds and nominal)."""
import json

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.spatial.transform import Rotation

from robots.description import load_robot, parse_robot, save_robot, with_nominal
from robots.error_model import ErrorTerms, with_error_terms
from robots.kinematics import apply_parameter_update, tool_pose

from compensation.cli import main
from compensation.correction.model_export import (
    ExportError, export_model, random_configurations, ur_chain, ur_kinematics_text, urdf_text)

TOL_M = 1e-9  # 1e-6 mm


def calibrated(robot, seed=1, beta_joints=(), a_last=0.0):
    """A calibrated-looking model: every DH value, the base and the tool moved by up to a
    millimetre / a few hundredths of a degree, Hayati beta on the parallel joints, and
    compliance and gear terms that no geometric file can hold."""
    rng = np.random.default_rng(seed)
    n = robot.n_joints
    delta = np.zeros(5 * n + 12)
    for i in range(n):
        delta[5 * i: 5 * i + 5] = [rng.normal(0, 1e-3), rng.normal(0, 5e-4), rng.normal(0, 1e-3),
                                   rng.normal(0, 5e-4), 0.0]
        if i in beta_joints:
            delta[5 * i + 4] = rng.normal(0, 5e-4)
    delta[5 * (n - 1)] += a_last
    delta[5 * n:] = rng.normal(0, 1e-3, 12)
    model = apply_parameter_update(robot, delta)
    tool = model.tool.copy()
    tool[:3, 3] += [0.06, 0.04, 0.10]
    model = model.replace(tool=tool)
    terms = ErrorTerms(np.full(n, 2e-7), np.tile([1e-5, -2e-5, 0.0, 4e-6], (n, 1)))
    return with_nominal(with_error_terms(model, terms), robot)


def drake_tool0_poses(urdf, u):
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    Parser(plant).AddModelsFromString(urdf, "urdf")
    plant.Finalize()
    ctx = plant.CreateDefaultContext()
    for name in ["base_link"] + [f"link_{i}" for i in range(1, u.shape[1] + 1)] + ["flange", "tool0"]:
        assert plant.HasBodyNamed(name), name
    joints = [plant.GetJointByName(f"joint_{i}") for i in range(1, u.shape[1] + 1)]
    out = []
    for row in u:
        for j, v in zip(joints, row):
            j.set_angle(ctx, float(v))
        out.append(plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("tool0")).GetAsMatrix4())
    return np.array(out)


def test_urdf_round_trip_through_drake_with_controller_angles():
    nominal = load_robot("kuka_kr210_r2700")  # KUKA counts J1, J4, J6 (and more) against the DH z axes
    assert np.any(np.diag(nominal.joint_map) < 0)
    model = calibrated(nominal, beta_joints=(1,))
    q = random_configurations(model, 100, seed=3)
    urdf = urdf_text(model).text
    T = drake_tool0_poses(urdf, q)  # the controller's angles go straight into the URDF's joints
    err = np.linalg.norm(T[:, :3, 3] - tool_pose(model, q)[:, :3, 3], axis=1)
    assert err.max() < TOL_M, err.max() * 1e3
    # the model angles would be wrong: the reversed axes are carried by the URDF
    wrong = drake_tool0_poses(urdf, model.model_angles(q))
    assert np.linalg.norm(wrong[:, :3, 3] - tool_pose(model, q)[:, :3, 3], axis=1).max() > 0.1
    # the calibration moved tool0 by millimetres from the nominal: the URDF is the calibrated one
    assert np.linalg.norm(T[:, :3, 3] - tool_pose(nominal, q)[:, :3, 3], axis=1).min() > 1e-4
    # what a URDF cannot carry is said in the file
    comment = urdf.split("-->")[0]
    assert "joint compliance" in comment and "gear transmission errors" in comment
    assert "capsule" not in urdf  # ROS's urdfdom knows no capsules


def test_urdf_of_coupled_fanuc_uses_the_ros_industrial_linkage():
    robot = calibrated(load_robot("fanuc_m20ia"), beta_joints=(1,))
    q = random_configurations(robot, 60, seed=4)
    out = urdf_text(robot)
    u = q.copy()
    u[:, 2] = q[:, 2] + q[:, 1]  # ROS-I fanuc_driver: J3_urdf = J3 + J2
    T = drake_tool0_poses(out.text, u)
    assert np.linalg.norm(T[:, :3, 3] - tool_pose(robot, q)[:, :3, 3], axis=1).max() < TOL_M
    assert any("u3 = 1 q2 + 1 q3" in n for n in out.notes)


def ur30_nominal():
    """UR30 standard DH (the figures of Universal_Robots_ROS2_Description config/ur30/default_kinematics.yaml)."""
    rows = [(0, 90, 236.3), (-637, 0, 0), (-503.7, 0, 0), (0, 90, 201), (0, -90, 159.3), (0, 0, 154.3)]
    return parse_robot({"name": "ur30", "vendor": "Universal Robots", "convention": "dh",
                        "units": {"length": "mm", "angle": "deg"},
                        "joints": [{"a": a, "alpha": al, "d": d, "theta_offset": 0, "min": -360, "max": 360}
                                   for a, al, d in rows]})


def ur10_nominal():
    """UR10 (CB3) standard DH of ../shared/data/ipa-robot-accuracy/README.md."""
    rows = [(0, 90, 127.3), (-612, 0, 0), (-572.3, 0, 0), (0, 90, 163.941), (0, -90, 115.7), (0, 0, 92.2)]
    return parse_robot({"name": "ur10", "vendor": "Universal Robots", "convention": "dh",
                        "units": {"length": "mm", "angle": "deg"},
                        "joints": [{"a": a, "alpha": al, "d": d, "theta_offset": 0, "min": -360, "max": 360}
                                   for a, al, d in rows]})


def plain_ur_reader(text):
    """The UR description's reading: per joint origin xyz + URDF rpy (fixed axes x, y, z), then Rz(q)."""
    kin = yaml.safe_load(text)["kinematics"]
    E = []
    for name in ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3"):
        e = kin[name]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [e["roll"], e["pitch"], e["yaw"]]).as_matrix()
        T[:3, 3] = e["x"], e["y"], e["z"]
        E.append(T)
    return kin, E


def chain_from(E, q):
    T = np.eye(4)
    for Ei, qi in zip(E, q):
        c, s = np.cos(qi), np.sin(qi)
        T = T @ Ei @ np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    return T


def test_ur_kinematics_layout_matches_the_ur_description():
    kin, E = plain_ur_reader(ur_kinematics_text(ur30_nominal()).text)
    assert list(kin) == ["shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3", "hash"]
    assert kin["hash"].startswith("calib_") and kin["hash"][6:].isdigit()
    # Universal_Robots_ROS2_Description config/ur30/default_kinematics.yaml
    ref = {"shoulder": (0, 0, 0.2363, 0, 0, 0), "upper_arm": (0, 0, 0, 1.570796327, 0, 0),
           "forearm": (-0.637, 0, 0, 0, 0, 0), "wrist_1": (-0.5037, 0, 0.201, 0, 0, 0),
           "wrist_2": (0, -0.1593, 0, 1.570796327, 0, 0),
           "wrist_3": (0, 0.1543, -3.1647459019915597e-11, 1.5707963265897931, np.pi, np.pi)}
    for k, (name, (x, y, z, r, p, w)) in enumerate(ref.items()):
        R = Rotation.from_euler("xyz", [r, p, w]).as_matrix()
        assert np.abs(E[k][:3, 3] - [x, y, z]).max() < 1e-9, name
        assert np.abs(E[k][:3, :3] - R).max() < 1e-8, name


def test_ur_kinematics_round_trip_of_a_calibrated_ur10():
    nominal = ur10_nominal()
    # Hayati beta on the parallel joints 2 and 3; a6 off zero goes into the controller's TCP
    model = calibrated(nominal, seed=7, beta_joints=(1, 2), a_last=4e-4)
    out = ur_kinematics_text(model)
    _, E = plain_ur_reader(out.text)
    q = random_configurations(model, 200, seed=5)
    chain = ur_chain(model)
    T_file = np.array([model.base @ chain_from(E, qi) @ chain.tcp for qi in q])
    T_ours = tool_pose(model, q)
    assert np.linalg.norm(T_file[:, :3, 3] - T_ours[:, :3, 3], axis=1).max() < TOL_M
    # without the TCP the flange is off by the calibrated tool point and a6
    T_flange = np.array([model.base @ chain_from(E, qi) for qi in q])
    assert np.linalg.norm(T_flange[:, :3, 3] - T_ours[:, :3, 3], axis=1).min() > 0.1
    assert abs(np.linalg.norm(chain.tcp[:3, 3]) - np.linalg.norm(model.tool[:3, 3])) < 1e-3
    assert any(n.startswith("not carried: joint compliance") for n in out.notes)
    assert any("TCP to set on the controller" in n for n in out.notes)
    # the same through the product's own check
    assert export_model(model, "ur-kinematics").check["max_position_error_mm"] < 1e-6


def test_ur_kinematics_refuses_a_coupled_or_non_ur_robot():
    with pytest.raises(ExportError, match="joint_map"):
        ur_kinematics_text(load_robot("fanuc_m20ia").replace(vendor="Universal Robots"))
    with pytest.raises(ExportError, match="vendor"):
        ur_kinematics_text(load_robot("fanuc_m20ia"))


def test_export_model_command_dh_table_with_stds_and_nominal(tmp_path, capsys):
    nominal = load_robot("kuka_kr6_r900")
    model = calibrated(nominal, seed=2)
    save_robot(model, tmp_path / "model.yaml")
    (tmp_path / "calibration.json").write_text(json.dumps({"parameters": [
        {"name": "a2", "layer": "geometry", "unit": "mm", "value": 0, "nominal": 0, "delta": 0, "std": 0.012,
         "delta_unit": "mm"},
        {"name": "alpha3", "layer": "geometry", "unit": "deg", "value": 0, "nominal": 0, "delta": 0, "std": 36.0,
         "delta_unit": "arcsec"},
        {"name": "base_ty", "layer": "frames", "unit": "mm", "value": 0, "nominal": 0, "delta": 0, "std": 0.05,
         "delta_unit": "mm"}]}))
    main(["export-model", "--model", str(tmp_path / "model.yaml"), "--format", "dh", "--out", str(tmp_path / "dh.csv")])
    df = pd.read_csv(tmp_path / "dh.csv", dtype={"joint": str})
    j = df.set_index("joint")
    assert list(j.index) == ["1", "2", "3", "4", "5", "6", "base", "tool"]
    assert j.loc["2", "a_mm"] == pytest.approx(model.a[1] * 1e3, abs=1e-7)
    assert j.loc["2", "a_nominal_mm"] == pytest.approx(nominal.a[1] * 1e3, abs=1e-9)
    assert j.loc["2", "a_mm"] != pytest.approx(j.loc["2", "a_nominal_mm"], abs=1e-4)
    assert j.loc["2", "a_std_mm"] == pytest.approx(0.012)
    assert j.loc["3", "alpha_std_deg"] == pytest.approx(0.01)
    assert j.loc["base", "y_std_mm"] == pytest.approx(0.05)
    assert np.isnan(j.loc["1", "a_std_mm"])  # not identified: blank
    assert j.loc["tool", "z_mm"] == pytest.approx(model.tool[2, 3] * 1e3, abs=1e-7)
    out = capsys.readouterr().out
    assert "standard deviations of 3 identified values" in out and "joint compliance" in out


def test_export_model_command_urdf_prints_the_round_trip(tmp_path, capsys):
    model = calibrated(load_robot("abb_irb120"), seed=4)
    save_robot(model, tmp_path / "model.yaml")
    main(["export-model", "--model", str(tmp_path / "model.yaml"), "--format", "urdf", "--out", str(tmp_path / "r.urdf")])
    out = capsys.readouterr().out
    figure = float(out.split("random configurations, max ")[1].split(" mm")[0])
    assert figure < 1e-6
    assert "not carried: joint compliance" in out
    assert (tmp_path / "r.urdf").read_text().startswith('<?xml version="1.0"?>')


def test_export_model_bad_format_for_robot_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["export-model", "--model", "puma560", "--format", "ur-kinematics", "--out", str(tmp_path / "k.yaml")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "puma560" in err
