"""The `compensate` command line: help, one-line errors, and predict on an unseen robot."""
import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from compensation.cli import COMMANDS, cli, main


def rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def rx(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def ry(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]])


def tr(x, y, z):
    T = np.eye(4)
    T[:3, 3] = x, y, z
    return T


def frame(xyz_mm, rpy_deg):
    r, p, y = np.deg2rad(rpy_deg)
    T = rz(y) @ ry(p) @ rx(r)
    T[:3, 3] = np.asarray(xyz_mm) / 1000
    return T


def design_formula_pose(desc, q_ctrl_deg):
    """DESIGN.md section 3, written out joint by joint in plain numpy."""
    M = np.asarray(desc.get("joint_map", np.eye(len(desc["joints"]))), dtype=float)
    theta = np.deg2rad(M @ np.asarray(q_ctrl_deg, dtype=float))
    T = frame(desc["base"]["xyz"], desc["base"]["rpy"])
    for th, j in zip(theta, desc["joints"]):
        a, d = j["a"] / 1000, j["d"] / 1000
        alpha, off, beta = np.deg2rad([j["alpha"], j["theta_offset"], j.get("beta", 0.0)])
        if desc["convention"] == "dh":
            T = T @ rz(th + off) @ tr(0, 0, d) @ tr(a, 0, 0) @ rx(alpha) @ ry(beta)
        else:
            T = T @ rx(alpha) @ tr(a, 0, 0) @ rz(th + off) @ tr(0, 0, d)
    return T @ frame(desc["tool"]["xyz"], desc["tool"]["rpy"])


@pytest.mark.parametrize("convention", ["dh", "mdh"])
def test_predict_matches_design_formulas_on_an_unseen_robot(tmp_path, unseen_robot_dict, convention, rng):
    desc = unseen_robot_dict
    desc["convention"] = convention
    if convention == "mdh":
        desc["joints"][1].pop("beta")
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(desc))
    q = rng.uniform([j["min"] for j in desc["joints"]], [j["max"] for j in desc["joints"]], size=(25, 6))
    df = pd.DataFrame({f"q{i + 1}_deg": q[:, i] for i in range(6)})
    df.insert(0, "id", np.arange(25))
    df.to_csv(tmp_path / "j.csv", index=False)
    result = CliRunner().invoke(cli, ["predict", "--model", str(tmp_path / "r.yaml"), "--joints",
                                      str(tmp_path / "j.csv"), "--out", str(tmp_path / "p.csv")])
    assert result.exit_code == 0, result.output
    out = pd.read_csv(tmp_path / "p.csv")
    assert list(out.columns) == ["id", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"]
    for k in range(25):
        T = design_formula_pose(desc, q[k])
        np.testing.assert_allclose(out.loc[k, ["x_mm", "y_mm", "z_mm"]].to_numpy() / 1000, T[:3, 3], atol=1e-9)
        w, x, y, z = out.loc[k, ["qw", "qx", "qy", "qz"]].to_numpy()
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-8)


def test_every_command_has_help_with_an_example():
    runner = CliRunner()
    for name in COMMANDS:
        result = runner.invoke(cli, [name, "--help"])
        assert result.exit_code == 0, (name, result.output)
        assert "Example" in result.output, name


def test_bad_input_exits_with_one_line(tmp_path, capsys, unseen_robot_dict):
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(unseen_robot_dict))
    (tmp_path / "j.csv").write_text("q1,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,0,0,0,0,0\n")
    with pytest.raises(SystemExit) as exc:
        main(["predict", "--model", str(tmp_path / "r.yaml"), "--joints", str(tmp_path / "j.csv"),
              "--out", str(tmp_path / "p.csv")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "j.csv: column q1: no unit" in err
    assert not (tmp_path / "p.csv").exists()


def test_wrong_joint_count_is_refused(tmp_path, capsys, unseen_robot_dict):
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(unseen_robot_dict))
    (tmp_path / "j.csv").write_text("q1_deg,q2_deg\n0,0\n")
    with pytest.raises(SystemExit):
        main(["predict", "--model", str(tmp_path / "r.yaml"), "--joints", str(tmp_path / "j.csv"),
              "--out", str(tmp_path / "p.csv")])
    assert "2 joint columns but the robot has 6 joints" in capsys.readouterr().err


def test_the_cli_says_once_when_numba_compiles_a_kernel(capsys):
    """After an install the first correction compiles the kernels for about a minute: the CLI
    says so on stderr, once a process, and only for a real compile (not a cache load)."""
    import numba

    import compensation.cli as cli_module
    cli_module._say_when_kernels_compile()
    listener = cli_module._KERNEL_LISTENER
    cli_module._say_when_kernels_compile()   # a second main() in the same process registers nothing more
    assert cli_module._KERNEL_LISTENER is listener
    listener.said = False   # an earlier test of this process may have compiled a kernel already

    @numba.njit
    def twice(x):
        return 2.0 * x

    @numba.njit
    def thrice(x):
        return 3.0 * x

    capsys.readouterr()
    assert twice(1.5) == 3.0 and thrice(1.0) == 3.0
    assert capsys.readouterr().err.count("compensate: compiling the numba kernels") == 1
    assert twice(2.0) == 4.0   # compiled already: nothing more said
    assert capsys.readouterr().err == ""
