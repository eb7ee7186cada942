"""Correction in the reference cell: the TRUE robot (all error sources on) reaches targets
after correction with a tracker-calibrated model; a drilling job hole by hole; ISO 9283
path accuracy along a milling contour; refusals and unreachable targets."""
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.iso9283 import normal_plane_points, path_characteristics
from compensation.calibration.options import CalibrationOptions
from compensation.io.measurements import Measurements
from compensation.calibration.pipeline import calibrate
from compensation.cli import cli
from compensation.correction.models import CalibratedModel, controller_model
from compensation.correction.jobs import correct_job
from compensation.correction.targets import correct_targets
from compensation.correction.lin import lin_interpolation_errors
from compensation.correction.solve import solve_nominal
from compensation.cell.scenario import parse_scenario
from compensation.cell.true_robot import stream_rng
from compensation.cell.run import build_run, generate_poses
from robots.description import load_robot, save_robot
from robots.io import poses_frame
from robots.kinematics import tool_pose
from robots.transforms import make_transform, rotation_error, rotvec_to_matrix
from trajectories.jobs import load_job, parse_job

# the machining cell: KR 210 R2700, the realistic cell (every error source of REFERENCE_CELL.md on,
# and the robot beyond the fitted family: gear harmonics 3-5, link bending, thermal growth); the tool
# point (the tracker reflector, then the drill) 250 mm out and 36 mm off the flange axis
CELL = {"robot": "kuka_kr210_r2700", "seed": 11, "errors": {"seed": 210, "sources": {}},
        "tool": {"xyz_mm": [30, 20, 250], "rpy_deg": [0, 0, 0]}, "cell": {"preset": "realistic"}}


@pytest.fixture(scope="module")
def cell():
    """Simulated tracker calibration (120 poses) of the true robot: model, controller, truth."""
    sc = parse_scenario({**CELL, "name": "calibration", "poses": {"kind": "random", "n": 120, "seed": 1001,
                                                                   "joint_margin_deg": 5}})
    run = build_run(sc)
    measured = sc.tracker.measure(run.visit_positions(), stream_rng(sc.seed, "run/tracker"))
    result = calibrate(run.nominal, Measurements(q=run.q_visits, p=measured), CalibrationOptions())
    model = result.robot
    return {"model": model, "controller": controller_model(model, run.nominal), "true": run.true,
            "nominal": run.nominal, "layers": result.layers}


def true_states(true, q):
    """The true robot's backlash states along the commands run in order (its own play model)."""
    from robots.error_model import backlash_sequence
    return backlash_sequence(q, true.backlash)


def true_errors(true, q, desired, seed):
    """Position errors (mm) of the true robot run through q in order (backlash: the play
    operator along the sequence; a fresh repeatability draw at every visit)."""
    T = true.tool_pose(q, true_states(true, q), np.random.default_rng(seed))
    return np.linalg.norm(T[:, :3, 3] - desired[:, :3, 3], axis=1) * 1e3


def test_workspace_targets_reached_by_the_true_robot(cell):
    model, controller, true = cell["model"], cell["controller"], cell["true"]
    assert "backlash" in cell["layers"] and "compliance" in cell["layers"]
    sc = parse_scenario({**CELL, "name": "validation", "seed": 12,
                         "poses": {"kind": "random", "n": 60, "seed": 2002, "joint_margin_deg": 5}})
    q_true = generate_poses(sc, cell["nominal"], true)
    targets = true.deterministic_tool_pose(q_true)  # reachable poses spread over the workspace
    corr = correct_targets(model, controller, targets, q_true, approach_direction="sequence")
    ok = corr.ok
    assert ok.sum() >= 50  # the rest: near the wrist or elbow singularity, and refused as such
    for k in np.nonzero(~ok)[0]:
        assert any(w in r for r in corr.problems[k] for w in ("singular", "implausibly", "unreachable", "converge"))
    before = true_errors(true, corr.q_nominal[ok], targets[ok], 1)
    after = true_errors(true, corr.q_corrected[ok], targets[ok], 1)
    print(f"\nworkspace, {ok.sum()} targets: before mean {before.mean():.3f} mm, max {before.max():.3f}; "
          f"after mean {after.mean():.4f} mm, p95 {np.percentile(after, 95):.4f}, max {after.max():.4f}")
    assert before.mean() > 0.5
    assert after.mean() <= 0.06
    assert np.percentile(after, 95) <= 0.12


def execute(controller, true, q_knots, lin, seed, samples=20, runs=1):
    """The controller runs the knots: LIN moves interpolate the nominal poses of the
    commands (IK of the nominal model), joint moves interpolate the joints; returns the true
    tool positions along the path (runs, K * samples, 3) and the commands."""
    q_knots = np.asarray(q_knots)
    pieces = [q_knots[:1]]
    V = tool_pose(controller, q_knots)
    s = np.linspace(0, 1, samples + 1)[1:]
    for k in range(1, len(q_knots)):
        if lin[k]:
            rot = rotation_error(V[k, :3, :3][None], V[k - 1, :3, :3][None])[0]
            poses = make_transform(rotvec_to_matrix(s[:, None] * rot) @ V[k - 1, :3, :3],
                                   V[k - 1, :3, 3] + s[:, None] * (V[k, :3, 3] - V[k - 1, :3, 3]))
            seeds = q_knots[k - 1] + s[:, None] * (q_knots[k] - q_knots[k - 1])
            pieces.append(solve_nominal(controller, poses, seeds, tolerance=1e-10)[0])
        else:
            pieces.append(q_knots[k - 1] + s[:, None] * (q_knots[k] - q_knots[k - 1]))
    q = np.vstack(pieces)
    rng = np.random.default_rng(seed)
    d = true_states(true, q)
    return np.stack([true.tool_pose(q, d, rng)[:, :3, 3] for _ in range(runs)]), q


def test_drilling_job_hole_by_hole(cell):
    model, controller, true = cell["model"], cell["controller"], cell["true"]
    jc = correct_job(model, controller, load_job("plate_drilling"), tolerance_m=1e-5)
    assert not jc.problems, jc.problems[:3]
    plan = jc.plan
    # the nominal program (uncorrected) and the corrected one, run by the true robot in order
    k_plan = np.nonzero(plan.target_row >= 0)[0]
    desired_plan = plan.targets.poses[plan.target_row[k_plan]]
    before = true_errors(true, plan.q[k_plan], desired_plan, 2)
    tr = jc.trajectory
    q_cor = np.deg2rad(tr[[f"q{i}_deg" for i in range(1, 7)]].to_numpy())
    pts = tr["target"].to_numpy()
    rows = pts >= 0
    desired = jc.path.poses[pts[rows]]
    T = true.tool_pose(q_cor, true_states(true, q_cor), np.random.default_rng(2))[rows]
    after = np.linalg.norm(T[:, :3, 3] - desired[:, :3, 3], axis=1) * 1e3
    role_after = plan.targets.role[np.array([plan.target_row[k_plan][jc.path.parent[p]] for p in pts[rows]])]
    holes_before = before[np.isin(plan.targets.role[plan.target_row[k_plan]], ("entry", "machining"))]
    holes_after = after[np.isin(role_after, ("entry", "machining")) & ~jc.path.inserted[pts[rows]]]
    print(f"\ndrilling, 12 holes (entry and bottom): before mean {holes_before.mean():.3f} mm, max "
          f"{holes_before.max():.3f}; after mean {holes_after.mean():.4f} mm, max {holes_after.max():.4f}")
    assert len(holes_after) == 24
    assert holes_before.mean() > 0.5
    assert holes_after.mean() <= 0.06 and holes_after.max() <= 0.15


def test_milling_contour_path_accuracy(cell):
    model, controller, true = cell["model"], cell["controller"], cell["true"]
    jc = correct_job(model, controller, load_job("pocket_contour"), tolerance_m=1e-5)
    assert not jc.problems, jc.problems[:3]
    assert jc.path.lin_error_m.max() <= 1e-5 < jc.path.lin_error_before_m.max()
    plan = jc.plan
    cut = np.nonzero(np.isin(plan.targets.role, ("entry", "machining")))[0]
    commanded = plan.targets.poses[cut, :3, 3]
    # before: the nominal program (the plan's rows, LIN between them)
    k_plan = np.nonzero(plan.target_row >= 0)[0]
    lin_plan = plan.kind[k_plan] != "transit"
    att_before, _ = execute(controller, true, plan.q[k_plan], lin_plan, 3, runs=3)
    tr = jc.trajectory
    q_cor = np.deg2rad(tr[[f"q{i}_deg" for i in range(1, 7)]].to_numpy())
    att_after, _ = execute(controller, true, q_cor, (tr["kind"] != "transit").to_numpy(), 3, runs=3)

    def at(attained):
        C = commanded[1:-1]  # interior points: a normal plane on either side
        P = np.stack([normal_plane_points(C, run) for run in attained])
        assert not np.isnan(P).any()
        return path_characteristics(C * 1e3, P * 1e3)

    b, a = at(att_before), at(att_after)
    print(f"\nmilling contour, {len(commanded)} points, 3 runs: AT before {b.AT_P:.3f} mm, after {a.AT_P:.4f} mm "
          f"(RT {a.RT_P:.4f} mm); LIN error {jc.path.lin_error_before_m.max() * 1e3:.4f} -> "
          f"{jc.path.lin_error_m.max() * 1e3:.4f} mm with {int(jc.path.inserted.sum())} points inserted")
    assert b.AT_P > 0.5
    assert a.AT_P <= 0.1


def test_lin_errors_of_the_nominal_model_are_zero():
    r = load_robot("kuka_kr6_r900")
    q = np.deg2rad([[0, -60, 100, 0, 40, 0], [10, -50, 90, 5, 45, 5]])
    T = tool_pose(r, q)
    e = lin_interpolation_errors(r, r, q[:1], q[1:], T[:1, :3, 3], T[1:, :3, 3])
    assert e[0] < 1e-8


# --------------------------------------------------------------------------- refusals


@pytest.fixture(scope="module")
def kr6():
    return load_robot("kuka_kr6_r900").replace(tool=make_transform(np.eye(3), [0, 0, 0.15]))


def table_contour(z_mm):
    return parse_job({
        "name": "table_contour", "kind": "milling", "tool_allowance": 0,
        "workpiece": {"relative_to": "table", "xyz": [0, 280, 0]},
        "milling": {"start": [-20, 0, z_mm], "axis": [0, 0, -1], "approach": 60,
                    "contour": [{"line": [20, 0, z_mm]}, {"line": [20, 30, z_mm]}]}}, "table_contour.yaml")


def test_job_entering_the_table_is_refused_with_its_rows(kr6):
    # the calibrated model says the robot sits 3 mm higher: the corrected path runs 3 mm
    # lower on the controller's model, 1 mm into the table
    model = kr6.replace(base=kr6.base @ make_transform(np.eye(3), [0, 0, 0.003]))
    controller = controller_model(model, kr6)
    controller.base = kr6.base.copy()
    jc = correct_job(model, controller, table_contour(2.0), tolerance_m=1e-4)
    assert jc.problems and all("collides" in p for p in jc.problems)
    assert any("line 1 end" in p or "contour start" in p for p in jc.problems)
    # the same job 5 mm higher is fine
    assert not correct_job(model, controller, table_contour(7.0), tolerance_m=1e-4).problems


def test_job_leaving_the_joint_limits_is_refused_and_nothing_written(kr6, tmp_path):
    model = kr6.replace(theta_offset=kr6.theta_offset + np.deg2rad([0.25, 0, 0, 0, 0, 0]))
    job = load_job("paper_line")
    free = correct_job(model, controller_model(model, kr6), job, tolerance_m=1e-4, collision=False)
    c = free.path.correction
    j = int(np.argmax(np.abs(c.q_corrected[:, 0] - c.q_nominal[:, 0])))
    q_nom, q_cor = c.q_nominal[j, 0], c.q_corrected[j, 0]
    # a robot whose axis-1 limit lies between the nominal and the corrected command there
    tight = kr6.replace(q_min=kr6.q_min.copy(), q_max=kr6.q_max.copy())
    limit = q_nom + 0.8 * (q_cor - q_nom)
    if q_cor > q_nom:
        tight.q_max[0] = max(limit, c.q_nominal[:, 0].max() + 1e-6)
    else:
        tight.q_min[0] = min(limit, c.q_nominal[:, 0].min() - 1e-6)
    model_t = model.replace(q_min=tight.q_min, q_max=tight.q_max)
    jc = correct_job(model_t, controller_model(model_t, tight), job, tolerance_m=1e-4, collision=False)
    assert any("joint 1 leaves its limits" in p for p in jc.problems), jc.problems
    # the command line refuses it, names the rows and writes nothing
    save_robot(model_t, tmp_path / "model.yaml")
    save_robot(tight, tmp_path / "nominal.yaml")
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["correct", "--model", str(tmp_path / "model.yaml"), "--nominal",
                                      str(tmp_path / "nominal.yaml"), "--job", "paper_line", "--out", str(out),
                                      "--no-collision"])
    assert result.exit_code != 0 and "joint 1 leaves its limits" in result.output and not out.exists()


def test_targets_table_unreachable_and_force(kr6, tmp_path):
    r = kr6
    q = np.deg2rad([[0, -60, 100, 0, 40, 0], [20, -50, 90, 10, 45, 5], [-15, -70, 110, -5, 35, 0]])
    T = tool_pose(r, q)
    T[2, :3, 3] += [3.0, 0, 0]  # 3 m further: outside the workspace
    df = poses_frame(T)
    (tmp_path / "t.csv").write_text(df.to_csv(index=False))
    save_robot(r.replace(a=r.a + [0, 0.0004, 0, 0, 0, 0]), tmp_path / "m.yaml")
    save_robot(r, tmp_path / "n.yaml")
    args = ["correct", "--model", str(tmp_path / "m.yaml"), "--nominal", str(tmp_path / "n.yaml"),
            "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "c.csv"), "--no-collision"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code != 0 and "row 4" in result.output and "unreachable" in result.output
    assert not (tmp_path / "c.csv").exists()
    result = CliRunner().invoke(cli, args + ["--force"])
    assert result.exit_code == 0, result.output
    out = pd.read_csv(tmp_path / "c.csv")
    assert list(out["status"]) == ["ok", "ok", "refused"]
    for col in ["q1_deg", "qnom1_deg", "virt_x_mm", "virt_qw", "limit_margin_deg", "singular_value", "in_collision",
                "correction_mm", "joint_correction_deg", "status", "reason"]:
        assert col in out.columns
    # the virtual target is the nominal pose of the corrected command, the model reaches the target with it
    qc = np.deg2rad(out[[f"q{i}_deg" for i in range(1, 7)]].to_numpy()[:2])
    model = load_robot(tmp_path / "m.yaml")
    assert np.allclose(CalibratedModel(model).pose(qc)[:, :3, 3], T[:2, :3, 3], atol=1e-6)
    assert np.allclose(tool_pose(r, qc)[:, 0, 3] * 1e3, out["virt_x_mm"][:2], atol=1e-5)


def test_correct_a_model_calibrated_from_a_description_file_without_nominal(unseen_robot_dict, tmp_path):
    """A model calibrated (by the CLI) from a robot description that is not bundled carries
    its nominal: `correct --model` needs no --nominal, and the controller's model it builds
    is the nominal geometry (so the corrected commands put the calibrated model on target)."""
    import yaml

    from robots.description import parse_robot

    nominal = parse_robot(unseen_robot_dict, "unseen.yaml")
    (tmp_path / "unseen.yaml").write_text(yaml.safe_dump(unseen_robot_dict))
    truth = nominal.replace(a=nominal.a + [0.0, 0.6e-3, -0.4e-3, 0, 0, 0], d=nominal.d + [0.0, 0, 0, 0.5e-3, 0, 0],
                            theta_offset=nominal.theta_offset + np.deg2rad([0, 0.04, -0.03, 0.02, 0, 0]))
    rng = np.random.default_rng(5)
    q = rng.uniform(nominal.q_min * 0.6, nominal.q_max * 0.6, size=(60, 6))
    p = tool_pose(truth, q)[:, :3, 3] + rng.normal(0, 5e-6, (60, 3))
    df = pd.DataFrame({**{f"q{i + 1}_deg": np.rad2deg(q[:, i]) for i in range(6)},
                       **{f"{a}_mm": p[:, k] * 1e3 for k, a in enumerate("xyz")}})
    df.to_csv(tmp_path / "m.csv", index=False)
    result = CliRunner().invoke(cli, ["calibrate", "--robot", str(tmp_path / "unseen.yaml"), "--measurements",
                                      str(tmp_path / "m.csv"), "--out", str(tmp_path / "cal"), "--terms", "geometry"])
    assert result.exit_code == 0, result.output
    T = tool_pose(truth, q[:3] * 0.9)
    poses_frame(T).to_csv(tmp_path / "t.csv", index=False)
    result = CliRunner().invoke(cli, ["correct", "--model", str(tmp_path / "cal" / "model.yaml"), "--targets",
                                      str(tmp_path / "t.csv"), "--out", str(tmp_path / "c.csv"), "--no-collision"])
    assert result.exit_code == 0, result.output
    out = pd.read_csv(tmp_path / "c.csv")
    assert list(out["status"]) == ["ok"] * 3
    qc = np.deg2rad(out[[f"q{i}_deg" for i in range(1, 7)]].to_numpy())
    model = load_robot(tmp_path / "cal" / "model.yaml")
    assert np.abs(CalibratedModel(model).pose(qc)[:, :3, 3] - T[:, :3, 3]).max() < 1e-6
    # the calibrated model is close to the truth, so the true robot lands within 0.05 mm
    assert np.linalg.norm(tool_pose(truth, qc)[:, :3, 3] - T[:, :3, 3], axis=1).max() < 5e-5
    # the virtual targets are the NOMINAL description's poses of the corrected commands
    assert np.allclose(tool_pose(controller_model(model, nominal), qc)[:, 0, 3] * 1e3, out["virt_x_mm"], atol=1e-5)
