"""compensate fuse (issue 6): the camera + IMU calibration program.

Synthetic pose-level cases (exact and noisy camera poses of a known robot) check recovery,
the covariance and the nuisances over seeds; a short rendered log of the reference cell
(real detection) checks the fused trajectory against the log's ground truth, the faults and
the command end to end. The acceptance study is the slow test at the bottom.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from compensation.fusion.board_poses import BoardPoseOptions, board_facing, view_poses
from compensation.fusion.calibration import FusionOptions, calibrate_from_camera
from compensation.fusion.frontend import inputs_from_log
from compensation.fusion.model import FusionState, apply_fusion_step, camera_poses, model_state, tool_point_errors
from compensation.fusion.observations import JointTrajectory, PoseObservations
from compensation.fusion.parameters import camera_parameters
from compensation.fusion.pipeline import fuse
from robots.description import load_robot
from robots.error_model import last_move_directions
from robots.transforms import invert_transform, rotvec_to_matrix, xyz_rpy_to_transform

MOUNT = xyz_rpy_to_transform(np.array([0.0, 0.08, 0.05]), np.zeros(3))
BOARDS_BASE = [  # a small layout in the KR 210 cell (robot base frame)
    ("table_left", [1.30, 0.72, -0.2468], [0, 0, 1], [1, 0, 0]),
    ("table_right", [2.25, -0.72, -0.2468], [0, 0, 1], [1, 0, 0]),
    ("stand_left", [0.90, 1.55, 0.60], [0, -1, 0], [0, 0, 1]),
    ("stand_back", [2.65, 0.0, 1.00], [-1, 0, 0], [0, 0, 1]),
]


def _boards():
    return [board_facing(c, n, u, 24 * k, name) for k, (name, c, n, u) in enumerate(BOARDS_BASE)]


@pytest.fixture(scope="module")
def views():
    """60 board views of the KR 210 (joint angles, the board each looks at), no repeatability."""
    from compensation.vision.camera import CameraModel
    robot = load_robot("kuka_kr210_r2700").replace(repeatability_mm=0.0)
    boards = _boards()
    q, board, _, _, _ = view_poses(robot, MOUNT, CameraModel(), boards, 150, BoardPoseOptions(collision=False),
                                   np.random.default_rng(3))
    return robot, boards, q[:60], board[:60]


def _truth(robot, Z, params, start, rng, scale=1.0):
    """A true state: the start with a random step on the kept parameters (data-sheet sizes)."""
    from compensation.fusion.model import prior_sigma
    sig = np.array([prior_sigma(p) if np.isfinite(prior_sigma(p)) else (1e-3 if p.kind == "length" else 1e-3)
                    for p in params])
    step = rng.normal(size=len(params)) * sig * scale
    for k, p in enumerate(params):  # physical signs
        if p.group in ("compliance", "backlash"):
            step[k] = abs(step[k])
    return apply_fusion_step(start, params, step), step


def _synthetic(views, layers=("geometry",), seed=0, sigma=(0.0, 0.0), scale=1.0):
    robot, boards, q, board = views
    rng = np.random.default_rng(seed)
    Z = xyz_rpy_to_transform(np.array([0.4, -2.5, 3.8]), np.array([2.6, -1.0, 0.6]))
    B = np.stack([Z @ b.T_world_board for b in boards])
    start = FusionState(model_state(robot.replace(base=Z)), MOUNT.copy(), 0.0, B)
    direction = last_move_directions(q)
    probe = PoseObservations(np.zeros(len(q)), board, np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy(),
                             np.broadcast_to(np.eye(6) * 1e-10, (len(q), 6, 6)).copy(), np.arange(len(q)), q, direction)
    params, _, _ = camera_parameters(start, probe, layers, estimate_time=False)
    truth, step = _truth(robot, Z, params, start, rng, scale)
    T = camera_poses(truth, q, direction)
    T_board_cam = invert_transform(B[board]) @ T
    s = np.array([sigma[0]] * 3 + [sigma[1]] * 3)
    cov = np.broadcast_to(np.diag(np.maximum(s, 1e-7) ** 2), (len(q), 6, 6)).copy()
    noise = rng.normal(size=(len(q), 6)) * s
    R_b = T_board_cam[:, :3, :3]
    T_noisy = T_board_cam.copy()
    T_noisy[:, :3, 3] += noise[:, :3]
    T_noisy[:, :3, :3] = rotvec_to_matrix(noise[:, 3:]) @ R_b
    obs = PoseObservations(np.arange(len(q), dtype=float), board, T_noisy, cov, np.arange(len(q)), q, direction)
    return robot, obs, B, truth, params, step


def _deviations(result, truth, params):
    from compensation.fusion.solve import FusionProblem
    pr = FusionProblem(result.obs, None, params, result.start)
    return pr.prior(result.state), pr.prior(truth)


def _pose_error_mm(res, truth, cases):
    """Largest tool-point error (mm) of a result's camera poses against the truth's, at configurations
    near the views."""
    q = cases[2][::3] + 0.02
    d = np.ones_like(q)
    return 1e3 * float(np.max(tool_point_errors(truth, camera_poses(res.state, q, d), camera_poses(truth, q, d))))


def test_exact_poses_recover_the_parameters(views):
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry", "compliance"), seed=1)
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry", "compliance"), folds=0,
                                                                   camera_floor=(0.0, 0.0)))
    names = [p.name for p in res.params]
    assert [p.name for p in params] == names
    est, tru = _deviations(res, truth, params)
    lengths = np.array([p.kind == "length" for p in params])
    angles = np.array([p.kind == "angle" for p in params])
    assert np.max(np.abs(est - tru)[lengths]) < 2e-8  # m
    assert np.max(np.abs(est - tru)[angles]) < 2e-8  # rad
    comp = np.array([p.group == "compliance" for p in params])
    assert np.max(np.abs(est - tru)[comp]) < 1e-10  # rad / (N m) (truth ~1e-6)
    # and the poses: new configurations predicted to the micrometre
    q_new = views[2][::7] + 0.05
    d = np.ones_like(q_new)
    err = np.linalg.norm(camera_poses(res.state, q_new, d)[:, :3, 3] - camera_poses(truth, q_new, d)[:, :3, 3], axis=1)
    assert err.max() < 1e-7


def test_noisy_poses_within_three_sigma(views):
    z_all = []
    for seed in (2, 3):
        robot, obs, B, truth, params, _ = _synthetic(views, ("geometry",), seed=seed, sigma=(20e-6, 2.5e-5))
        res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry",), folds=0,
                                                                       camera_floor=(0.0, 0.0)))
        est, tru = _deviations(res, truth, params)
        z = (est - tru) / res.solve.std
        z_all.append(z)
        assert res.solve.outliers.sum() == 0
    z = np.concatenate(z_all)
    # 2 x 39 parameters: a consistent estimator has ~0.3 % beyond 3 sigma
    assert np.mean(np.abs(z) < 3.0) >= 0.95, np.round(z, 2)
    assert np.max(np.abs(z)) < 4.5


def test_layer_selection_over_the_stops_keeps_the_true_layers(views):
    """k-fold selection over 60 stops (compensation.estimation.selection): the truth has geometry and
    compliance errors, the request adds gear; gear is dropped (its removal lowers the held-out score,
    the normalised RMS: 2.69 against 2.78) and compliance kept (without it the held-out tool-point
    error is 2 mm instead of 0.04 mm)."""
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry", "compliance"), seed=2, sigma=(20e-6, 2e-5))
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry", "compliance", "gear"), folds=3))
    assert res.layers == ("geometry", "compliance")
    rms = {tuple(r["layers"]): r["heldout_stops"]["rms_mm"] for r in res.layer_report}
    # the combinations the elimination tried, in order, and their held-out RMS (mm)
    assert list(rms) == [("geometry", "compliance", "gear"), ("geometry", "gear"), ("geometry", "compliance"),
                         ("geometry",)]
    expected = [0.0391894, 0.998267, 0.0367469, 2.10587]
    assert np.allclose(list(rms.values()), expected, rtol=1e-5)
    score = [r["heldout_normalised_rms"] for r in res.layer_report]  # what the elimination compares
    assert np.allclose(score, [2.77920, 75.8348, 2.68718, 158.624], rtol=1e-5)
    assert [r["kept"] for r in res.layer_report] == [False, False, True, False]
    assert [d["name"] for d in res.dropped if d.get("kind") == "layer"] == ["gear"]


def test_layer_selection_judges_the_stops_in_the_programs_metric(views):
    """The selection scores the held-out stops by their residuals' Mahalanobis norms, not by the tool
    point's mm. Here the camera's positions are noisy (0.2 mm) and its rotations precise (3 urad), as a
    PnP pose's roll about the optical axis is against its depth; the truth has gear errors at 0.2 of
    their data-sheet size, which the rotations see: the held-out tool-point RMS cannot tell the layers
    apart (0.3547 mm with gear, 0.3546 without: that rule dropped the layer) and the normalised RMS
    can (2.08 with, 10.7 without). The kept gear layer predicts the true camera poses better than the
    geometry alone (0.128 against 0.153 mm); and with the same noise and a truth without gear errors,
    the gear layer is dropped (2.11 without it, 2.16 with)."""
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry", "gear"), seed=2, sigma=(2e-4, 3e-6), scale=0.2)
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry", "gear"), folds=3))
    assert res.layers == ("geometry", "gear")
    rep = {tuple(r["layers"]): r for r in res.layer_report}
    tool = {k: r["heldout_stops"]["rms_mm"] for k, r in rep.items()}
    norm = {k: r["heldout_normalised_rms"] for k, r in rep.items()}
    assert tool[("geometry",)] < tool[("geometry", "gear")] < 1.001 * tool[("geometry",)]
    assert norm[("geometry",)] > 4 * norm[("geometry", "gear")]
    geometry_only = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry",), folds=0))
    assert _pose_error_mm(res, truth, views) < 0.9 * _pose_error_mm(geometry_only, truth, views)
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry",), seed=2, sigma=(2e-4, 3e-6))
    res = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry", "gear"), folds=3))
    assert res.layers == ("geometry",)


def test_folds_are_dealt_by_whole_groups():
    from compensation.estimation.selection import backward_elimination, group_folds
    groups = np.array([3, 3, -1, 0, 7, 0, 3, 5, -1, 7])
    fold = group_folds(groups, 2, seed=0)
    assert np.all(fold[groups < 0] == -1)
    for g in (0, 3, 5, 7):
        assert len(set(fold[groups == g])) == 1
    assert sorted(np.bincount([fold[groups == g][0] for g in (0, 3, 5, 7)])) == [2, 2]  # 4 groups, 2 folds
    # elimination on a table of scores where a removal must gain more than 0.1: c goes (1.0 -> 0.9);
    # removing b next would cost (0.9 -> 0.95), so the elimination stops
    table = {("a", "b", "c"): 1.0, ("b", "c"): 3.0, ("a", "c"): 2.0, ("a", "b"): 0.9, ("a",): 0.95, ("b",): 5.0}
    kept = backward_elimination(("a", "b", "c"), table.__getitem__, lambda cur, small, _: table[small] > table[cur] - 0.1,
                                admissible=lambda combo: len(combo) >= 1)
    assert kept == ("a", "b")


def _run_with_motion(views, seed, offset_s):
    """Stops plus single frames while moving (the true camera pose at the true time, stamped with
    the offset), the encoder stream quantised: a pose-level run that observes the time offset."""
    from compensation.cell.encoders import EncoderModel
    from trajectories.motion import plan_program
    robot, boards, q, board = views
    rng = np.random.default_rng(seed)
    q, board = q[:36], board[:36]
    Z = xyz_rpy_to_transform(np.array([0.4, -2.5, 3.8]), np.array([2.6, -1.0, 0.6]))
    B = np.stack([Z @ b.T_world_board for b in boards])
    start = FusionState(model_state(robot.replace(base=Z)), MOUNT.copy(), 0.0, B)
    direction = last_move_directions(q)
    probe = PoseObservations(np.zeros(len(q)), board, np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy(),
                             np.broadcast_to(np.eye(6) * 1e-10, (len(q), 6, 6)).copy(), np.arange(len(q)), q, direction)
    params, _, _ = camera_parameters(start, probe, ("geometry",), estimate_time=False)
    truth, _ = _truth(robot, Z, params, start, rng)
    motion = plan_program(robot, q, 0.5, 0.3, speed=0.5, lead_in_s=0.5, tail_s=0.5)
    enc = EncoderModel()
    t_enc = enc.sample_times(motion.duration)
    q_enc = enc.quantise(motion.sample(t_enc)[0])
    traj = JointTrajectory(t_enc, q_enc)
    sigma = np.array([20e-6] * 3 + [2.5e-5] * 3)
    rows = []
    t_stop = 0.5 * (motion.dwell_start + motion.dwell_end)
    for k in range(len(q)):  # stops
        rows.append((t_stop[k] + offset_s, board[k], q_enc[np.searchsorted(t_enc, t_stop[k])], direction[k], k))
    t_cam = np.arange(0.0, motion.duration, 0.1)
    moving = t_cam[~motion.is_dwelling(t_cam) & (t_cam > 0.6)]
    k_of = np.clip(motion.stop_at(moving) + 1, 0, len(q) - 1)  # the board of the stop being approached
    for t, k in zip(moving, k_of):
        rows.append((t + offset_s, board[k], None, None, -1))
    t_obs = np.array([r[0] for r in rows])
    t_true = t_obs - offset_s
    q_true = motion.sample(t_true)[0]
    b_obs = np.array([r[1] for r in rows])
    stop = np.array([r[4] for r in rows])
    d_obs = np.stack([r[3] if r[3] is not None else traj.direction_at(tt) for r, tt in zip(rows, t_true)])
    T = camera_poses(truth, q_true, d_obs)
    T_bc = invert_transform(B[b_obs]) @ T
    noise = rng.normal(size=(len(rows), 6)) * sigma
    T_bc[:, :3, 3] += noise[:, :3]
    T_bc[:, :3, :3] = rotvec_to_matrix(noise[:, 3:]) @ T_bc[:, :3, :3]
    q_obs = np.stack([r[2] if r[2] is not None else q_true[i] for i, r in enumerate(rows)])
    cov = np.broadcast_to(np.diag(sigma ** 2), (len(rows), 6, 6)).copy()
    obs = PoseObservations(t_obs, b_obs, T_bc, cov, stop, q_obs, d_obs)
    return robot, obs, traj, B, truth


def test_nuisances_within_three_sigma_over_seeds(views):
    """Hand-eye, board -> base and time offset against the truth in units of their std, 4 seeds."""
    rows = []
    for seed, offset in ((11, 0.0031), (12, -0.0042), (13, 0.0008), (14, -0.0017)):
        robot, obs, traj, B, truth = _run_with_motion(views, seed, offset)
        res = calibrate_from_camera(robot, obs, traj, B, FusionOptions(layers=("geometry",), folds=0,
                                                                       camera_floor=(0.0, 0.0),
                                                                       motion_floor=(0.0, 0.0)))
        std = dict(zip([p.name for p in res.params], res.solve.std))
        X, Xt = res.state.T_flange_cam, truth.T_flange_cam
        dX = np.r_[X[:3, 3] - Xt[:3, 3], np.array(
            __import__("robots.transforms", fromlist=["matrix_to_rotvec"]).matrix_to_rotvec(Xt[:3, :3].T @ X[:3, :3]))]
        zX = dX / np.array([std[f"handeye_{a}"] for a in ("tx", "ty", "tz", "rx", "ry", "rz")])
        Zb, Zt = res.state.model.robot.base, truth.model.robot.base
        from robots.transforms import matrix_to_rotvec
        dZ = np.r_[Zb[:3, 3] - Zt[:3, 3], matrix_to_rotvec(Zb[:3, :3] @ Zt[:3, :3].T)]
        zZ = dZ / np.array([std[f"base_{a}"] for a in ("tx", "ty", "tz", "rx", "ry", "rz")])
        zt = (res.state.time_offset - offset) / std["time_offset"]
        rows.append(np.r_[zX, zZ, zt])
        assert std["time_offset"] < 1e-4  # the moves observe the offset to better than 0.1 ms
    z = np.array(rows)
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)


# ------------------------------------------------------------------------------------ a rendered log


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A short rendered log of the reference cell: the first 40 stops of the fusion calibration
    run's poses, 0.12 s dwells, frames captured at the dwells only (real rendering and
    detection; about 500 frames)."""
    from compensation.cell.scenario import load_scenario, scenarios_dir
    from compensation.cell.run import simulate_run
    from compensation.cell.realism import CellRealism
    sc = load_scenario(scenarios_dir() / "fusion_calibration_kr210.yaml")
    # the ideal cell: these tests check the program's mechanics against the truth (the realistic
    # cell's figures are docs/realistic_cell.md's)
    sc.realism = CellRealism()
    sc.sources = sc.sources.replace(gear_high=False, bending=False, thermal=False)
    sc.poses.n = 40
    sc.camera = dict(sc.camera, capture="dwell")
    sc.program.dwell_s = 0.12
    out = tmp_path_factory.mktemp("fusion_log")
    result = simulate_run(sc, out)
    return out, result


@pytest.fixture(scope="module")
def short_inputs(short_log):
    from compensation.fusion.frontend import FrontendSettings
    out, _ = short_log
    return inputs_from_log(out, FrontendSettings(frames_per_stop=12, workers=2), cache_dir=out)


def _fuse(inputs, robot):
    return fuse(robot, inputs, FusionOptions(folds=0))


def _gt_camera(log_dir, t):
    """True camera poses of the log at times t (s from the log's t0, the true clock)."""
    from scipy.spatial.transform import Rotation, Slerp
    from compensation.io.euroc import read_euroc
    log = read_euroc(log_dir, check_images=False)
    gt = log.groundtruth
    tg = log.time_s(gt.stamps_ns)
    p = np.stack([np.interp(t, tg, gt.T_world_imu[:, :3, 3][:, i]) for i in range(3)], axis=1)
    R = Slerp(tg, Rotation.from_matrix(gt.T_world_imu[:, :3, :3]))(np.clip(t, tg[0], tg[-1])).as_matrix()
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
    return T @ log.T_imu_cam


def test_fused_poses_beat_both_inputs_on_the_log(short_log, short_inputs):
    out, run = short_log
    robot = load_robot(out / "nominal.yaml")
    res = _fuse(short_inputs, robot)
    tr = res.trajectory
    assert res.summary["nuisances"]["time_offset"]["estimated"] is False  # frames only at the dwells
    assert any("unobservable from stop data" in n for n in res.summary["notes"])
    has = tr.has_camera
    assert has.sum() > 50
    T_true = _gt_camera(out, tr.t[has])

    def err(T):
        return np.linalg.norm(T[has][:, :3, 3] - T_true[:, :3, 3], axis=1) * 1e3  # mm

    e_fused, e_model, e_cam = err(tr.T_cam_fused), err(tr.T_cam_model), err(tr.T_cam_camera)
    rms = {k: float(np.sqrt(np.mean(v ** 2))) for k, v in (("fused", e_fused), ("model", e_model), ("camera", e_cam))}
    # measured (40 stops, every layer): camera position RMS against the log's ground truth
    # fused 0.006, model alone 0.028, camera alone (board PnP, the dwell's average) 0.014 mm
    assert rms["fused"] < 0.8 * rms["model"] and rms["fused"] < 0.8 * rms["camera"], rms
    assert rms["fused"] < 0.012, rms


def test_corner_floor_is_estimated_from_the_stops(short_inputs):
    """The static corner floor is what averaging a stop's frames does not remove. Estimated
    from the data (no renderer figure): random per-frame noise added to every corner (0.3 px,
    real AprilTag scatter) raises the scatter but hardly the floor; a fixed per-corner error
    (0.1 px per axis, the same in every frame of the run) raises the floor to ~0.1 px."""
    import copy
    from compensation.fusion.frontend import FrontendSettings, observations_from_inputs
    settings = FrontendSettings(frames_per_stop=12)
    _, _, base = observations_from_inputs(short_inputs, settings)
    assert base.corner_floor_source.startswith("estimated")
    assert 0.0 <= base.corner_floor_px < 0.03, base.corner_floor_px   # renderer: ~0.01 px
    rng = np.random.default_rng(21)

    def altered(f):
        inp = copy.copy(short_inputs)
        inp.detections = {k: {i: f(i, c) for i, c in d.items()} for k, d in short_inputs.detections.items()}
        return observations_from_inputs(inp, settings)

    _, _, noisy = altered(lambda i, c: c + rng.normal(0.0, 0.3, c.shape))
    assert noisy.corner_scatter_px > 0.25
    assert noisy.corner_floor_px < 0.05, noisy.corner_floor_px       # 0.3 / sqrt(12) = 0.087 averaged away
    _, _, static = altered(lambda i, c: c + np.random.default_rng(1000 + int(i)).normal(0.0, 0.1, (4, 2)))
    assert abs(static.corner_floor_px - 0.1) < 0.03, static.corner_floor_px
    # the option wins over the estimate
    _, _, given = observations_from_inputs(short_inputs, FrontendSettings(frames_per_stop=12, corner_floor_px=0.2))
    assert given.corner_floor_px == 0.2 and given.corner_floor_source == "option"


def test_faults_are_listed_and_the_result_holds(short_log, short_inputs):
    import copy
    out, run = short_log
    robot = load_robot(out / "nominal.yaml")
    clean = _fuse(short_inputs, robot)
    rng = np.random.default_rng(5)
    faulty = copy.deepcopy(short_inputs)
    frames = sorted(faulty.detections)
    # 5 % of the frames: a tag reported with a wrong id (that of another tag of its board in view,
    # which then carries the first one's id: a pair of misread tags)
    ids_by_board = [set(int(i) for i in b.ids) for b in faulty.boards]
    wrong = rng.choice(frames, size=max(1, len(frames) // 20), replace=False)
    injected = 0
    for k in wrong:
        d = faulty.detections[int(k)]
        if len(d) < 2:
            continue
        tag = int(rng.choice(sorted(d)))
        same = sorted(i for i in d if int(i) in next(s for s in ids_by_board if tag in s) and int(i) != tag)
        if same:
            other = int(rng.choice(same))
            d[tag], d[other] = d[other], d[tag]
            injected += 1
    assert injected >= len(frames) // 25
    # a 2 s stretch without any tag, over a stop
    stops = np.array(run.run.motion.stop_intervals)
    t_gap = float(stops[4].mean()) - 1.0
    for k in frames:
        if t_gap <= faulty.t_frames[k] <= t_gap + 2.0:
            faulty.detections[int(k)] = {}
    # an accelerometer bias jump of 0.3 m/s^2 half way through
    half = faulty.imu_t > 0.5 * faulty.imu_t[-1]
    faulty.imu_accel = faulty.imu_accel.copy()
    faulty.imu_accel[half] += np.array([0.3, -0.2, 0.1])
    res = _fuse(faulty, robot)
    kinds = " | ".join(f["kind"] for f in res.faults)
    assert "stop without a board in view" in kinds
    assert "tag" in kinds and "rejected" in kinds
    assert "accelerometer" in kinds
    # the calibrated model moves far less than the 0.1 mm target at the run's own stops (in the
    # log's board frame: each result is levelled by its own IMU estimate)
    q = clean.calibration.obs.q
    d = clean.calibration.obs.direction

    def in_log(r):
        L = np.eye(4)
        L[:3, :3] = r.R_level
        return invert_transform(L) @ camera_poses(r.calibration.state, q, d)

    shift = np.linalg.norm(in_log(clean)[:, :3, 3] - in_log(res)[:, :3, 3], axis=1) * 1e3
    assert shift.max() < 0.03, shift
    assert res.levelling is not None and res.levelling.tilt_deg < 0.1


def test_compensate_fuse_end_to_end(short_log):
    from click.testing import CliRunner
    from compensation.commands.fuse import command
    from robots.error_model import predict_poses
    import shutil
    out, _ = short_log
    dest = out / "fused"
    dest.mkdir()
    if (out / "fusion_detections.npz").exists():  # the detections short_inputs made (same frames): a cache hit
        shutil.copy(out / "fusion_detections.npz", dest / "fusion_detections.npz")
    r = CliRunner().invoke(command, ["--robot", str(out / "nominal.yaml"), "--log", str(out), "--out", str(dest),
                                     "--folds", "0", "--frames-per-stop", "12"])
    assert r.exit_code == 0, r.output
    assert "solve time:" in r.output and "run length" in r.output
    for name in ("model.yaml", "fusion.json", "residuals.csv", "corrected_poses.tum"):
        assert (dest / name).exists(), name
    model = load_robot(dest / "model.yaml")
    he_mm = json.loads((dest / "fusion.json").read_text())["nuisances"]["T_flange_cam"]["xyz_mm"]
    assert model.hand_eye is not None and np.abs(model.hand_eye[:3, 3] * 1e3 - np.asarray(he_mm)).max() < 1e-6
    p = predict_poses(model, np.deg2rad([[10, -80, 90, 0, 40, 0]]))
    assert np.all(np.isfinite(p))
    report = json.loads((dest / "fusion.json").read_text())
    assert report["nuisances"]["time_offset"]["estimated"] is False
    assert report["run"]["stops_used"] >= 38
    from compensation.io.tum import read_tum
    t, T = read_tum(dest / "corrected_poses.tum")
    assert len(t) > 50 and np.all(np.isfinite(T))
    # registered in the command group
    from compensation.cli import cli
    assert CliRunner().invoke(cli, ["fuse", "--help"]).exit_code == 0
    # bad input: a log without joints
    bad = CliRunner().invoke(command, ["--robot", "kuka_kr210_r2700", "--log", str(out / "cam0"), "--out",
                                       str(out / "bad")])
    assert bad.exit_code != 0


@pytest.mark.slow
def test_acceptance_study(tmp_path):
    """The KR 210 acceptance study: fusion held-out mean <= 0.10 mm, max <= 0.30 mm (about 40 min)."""
    from compensation.studies.fusion_kr210 import TARGETS, run_study
    result = run_study(tmp_path)
    f = result["models"]["fusion"]["heldout"]
    assert f["mean_mm"] <= TARGETS["heldout_mean_mm"] and f["max_mm"] <= TARGETS["heldout_max_mm"], f


def test_bad_stop_poses_are_rejected_and_listed(views):
    """5 % of the stop poses grossly wrong (a misidentified board, a bumped camera: 2 mm, 0.05 deg):
    the program rejects exactly those and the model stays within a few micrometres of the clean fit."""
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry",), seed=7, sigma=(20e-6, 2.5e-5))
    clean = calibrate_from_camera(robot, obs, None, B, FusionOptions(layers=("geometry",), folds=0,
                                                                     camera_floor=(0.0, 0.0)))
    bad = obs.subset(np.arange(len(obs)))
    rng = np.random.default_rng(8)
    hit = rng.choice(len(obs), size=3, replace=False)
    for k in hit:
        bad.T_board_cam[k, :3, 3] += rng.normal(size=3) / np.sqrt(3) * 2e-3
        R = rotvec_to_matrix(rng.normal(size=3) * np.deg2rad(0.05))
        bad.T_board_cam[k, :3, :3] = R @ bad.T_board_cam[k, :3, :3]
    res = calibrate_from_camera(robot, bad, None, B, FusionOptions(layers=("geometry",), folds=0,
                                                                   camera_floor=(0.0, 0.0)))
    assert set(np.nonzero(res.solve.outliers)[0]) == set(hit.tolist())
    q_new, d = views[2][::5] + 0.03, np.ones_like(views[2][::5])
    shift = np.linalg.norm(camera_poses(res.state, q_new, d)[:, :3, 3] - camera_poses(clean.state, q_new, d)[:, :3, 3],
                           axis=1)
    assert shift.max() < 20e-6, shift


def test_free_boards_absorb_a_layout_error(views):
    """The boards' layout known to a survey's 1 mm / 0.1 deg only: with the boards fixed the error
    goes into the robot model; with --free-boards the program estimates them and the poses come back."""
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry",), seed=9, sigma=(5e-6, 5e-6))
    rng = np.random.default_rng(10)
    B_survey = B.copy()
    for j in range(1, len(B)):
        B_survey[j, :3, 3] += rng.normal(size=3) * 1e-3
        B_survey[j, :3, :3] = rotvec_to_matrix(rng.normal(size=3) * np.deg2rad(0.1)) @ B_survey[j, :3, :3]
    q_new, d = views[2][::5] + 0.03, np.ones_like(views[2][::5])
    errors = {}
    for free in (False, True):
        res = calibrate_from_camera(robot, obs, None, B_survey, FusionOptions(layers=("geometry",), folds=0,
                                                                              camera_floor=(0.0, 0.0),
                                                                              free_boards=free))
        e = np.linalg.norm(camera_poses(res.state, q_new, d)[:, :3, 3] - camera_poses(truth, q_new, d)[:, :3, 3],
                           axis=1)
        errors[free] = float(e.max())
        if free:
            assert sum(p.group == "board" for p in res.params) == 6 * (len(B) - 1)
            shift = np.linalg.norm(res.state.boards[1:, :3, 3] - B[1:, :3, 3], axis=1)
            assert shift.max() < 0.1e-3  # m: back from the survey's 1 mm
    assert errors[True] < 0.02e-3 < errors[False], errors


def test_refined_focal_length_takes_a_depth_scale_out_of_the_robot(views):
    """A calibration's focal length 0.07 % off puts every board 0.07 % too far (issue 13: the
    realistic cell's ChArUco calibration errs by about that): FusionOptions.estimate_focal finds
    the depth scale and the camera poses come back; without it the error stays in the model."""
    robot, obs, B, truth, params, _ = _synthetic(views, ("geometry",), seed=9, sigma=(5e-6, 5e-6))
    e = 7e-4
    T = obs.T_board_cam.copy()
    z_axis = T[:, :3, 2]
    t_z = -np.einsum("ni,ni->n", z_axis, T[:, :3, 3])
    T[:, :3, 3] -= (e * t_z)[:, None] * z_axis  # every board e farther along the optical axis
    assert np.allclose(-np.einsum("ni,ni->n", T[:, :3, 2], T[:, :3, 3]), t_z * (1 + e))
    far = PoseObservations(obs.t, obs.board, T, obs.cov, obs.stop, obs.q, obs.direction)
    q_new, d = views[2][::5] + 0.03, np.ones_like(views[2][::5])
    errors = {}
    for focal in (False, True):
        res = calibrate_from_camera(robot, far, None, B, FusionOptions(layers=("geometry",), folds=0,
                                                                       camera_floor=(0.0, 0.0), estimate_focal=focal))
        e_pose = np.linalg.norm(camera_poses(res.state, q_new, d)[:, :3, 3] - camera_poses(truth, q_new, d)[:, :3, 3],
                                axis=1)
        errors[focal] = float(e_pose.max())
        if focal:
            assert res.state.focal == pytest.approx(-e / (1 + e), abs=3e-5)
    assert errors[True] < 0.02e-3 < errors[False], errors
