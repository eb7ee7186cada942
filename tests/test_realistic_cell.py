"""The realistic cell (issue 13): each effect rendered and measured from the pixels, or from
the true robot, against the size docs/realistic_cell.md states."""
import numpy as np
import pytest

from compensation.cell.realism import CellRealism, calibrate_in_cell, surveyed_boards, true_boards
from compensation.cell.corner_truth import corner_errors, truth_corners
from compensation.cell.optics import Optics, PrintedBoard, TrueCamera, drifting_camera, true_lens
from compensation.cell.renderer import render_clean, render_frames, render_image, render_rolling
from compensation.cell.sensor import expose
from compensation.vision.boards import TagBoard
from compensation.vision.camera import CameraModel, detect_tags, project

PINHOLE = CameraModel(k1=0.0, k2=0.0, p1=0.0, p2=0.0, noise_sigma=0.0)


def _face_on(board: TagBoard, depth: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """A camera with the board's axes, looking at board point (x, y) from ``depth``."""
    T = board.T_world_board.copy()
    T[:3, 3] = T[:3, :3] @ np.array([x, y, -depth]) + T[:3, 3]
    return T


def _edge_sigma(img: np.ndarray, camera, T, board: TagBoard) -> float:
    """Width (sigma, px) of the left edge of the first tag's black border: the second moment of
    the row profile's derivative, averaged over the rows of the tag's middle half."""
    P = board.corners_board()[0]  # tl, tr, br, bl of tag 0
    px, _ = project(camera, T, P)
    u0 = px[0, 0]
    v_lo, v_hi = px[0, 1] + 0.25 * (px[3, 1] - px[0, 1]), px[0, 1] + 0.75 * (px[3, 1] - px[0, 1])
    cols = np.arange(int(u0) - 6, int(u0) + 7)
    rows = np.arange(int(np.ceil(v_lo)), int(v_hi))
    prof = img[np.ix_(rows, cols)].astype(float).mean(axis=0)
    d = -np.diff(prof)  # paper (outside, left) to ink (inside, right): falling
    d = np.clip(d, 0, None)
    c = 0.5 * (cols[1:] + cols[:-1])
    m = (d * c).sum() / d.sum()
    return float(np.sqrt((d * (c - m) ** 2).sum() / d.sum()))


def test_defocus_blurs_a_step_edge_by_the_thin_lens_sigma():
    board = TagBoard()
    optics = Optics(defocus=True)
    widths = {}
    for z in (0.35, optics.focus_m, 0.8):
        T = _face_on(board, z, 0.02, 0.02)
        sharp = _edge_sigma(render_clean(PINHOLE, T, [board]), PINHOLE, T, board)
        blurred = _edge_sigma(render_clean(PINHOLE, T, [board], optics=optics), PINHOLE, T, board)
        widths[z] = np.sqrt(max(blurred ** 2 - sharp ** 2, 0.0))
        expected = float(optics.blur_sigma_px(PINHOLE.fx, z))
        assert widths[z] == pytest.approx(expected, rel=0.12), (z, sharp, blurred, expected)
    # the data: 0.35 px at focus, about 0.7 px at both ends of 0.35-0.8 m
    assert 0.33 < widths[optics.focus_m] < 0.40
    assert 0.6 < widths[0.35] < 0.85 and 0.6 < widths[0.8] < 0.85


def test_motion_blur_integrates_the_exposure():
    """The camera slides 4 px worth sideways during the exposure: the edge spreads by a 4 px
    box (variance + 4^2 / 12)."""
    board = TagBoard()
    z = 0.5
    T = _face_on(board, z, 0.02, 0.02)
    shift = 4.0 * z / PINHOLE.fx  # m of camera travel per 4 px at this depth
    poses = np.repeat(T[None], 16, axis=0)
    poses[:, 0, 3] += shift * ((np.arange(16) + 0.5) / 16 - 0.5)
    still = _edge_sigma(render_clean(PINHOLE, T, [board]), PINHOLE, T, board)
    moving = _edge_sigma(render_clean(PINHOLE, T, [board], exposure_poses=poses), PINHOLE, T, board)
    assert np.sqrt(moving ** 2 - still ** 2) == pytest.approx(4.0 / np.sqrt(12.0), rel=0.12)


def test_a_rolling_shutter_shears_a_moving_board_by_the_readout():
    """The camera slides sideways at 0.24 m/s, 0.5 m from a face-on board (528 px/s); read top
    row first over 15 ms, a corner at row v is seen v / H x 15 ms later than the frame's time:
    the detected corners lag the frame-time truth by 528 px/s x 15 ms x v / H (7.9 px at the
    bottom row), against the row; a still camera gives one render with no shear."""
    board = TagBoard()
    z, speed, readout = 0.5, 0.24, 15e-3
    T0 = _face_on(board, z)
    axis = T0[:3, 0]  # the camera's x axis in the world

    def pose_at(tt):
        T = np.repeat(T0[None], len(np.atleast_1d(tt)), axis=0)
        T[:, :3, 3] += speed * np.atleast_1d(tt)[:, None] * axis
        return T

    optics = Optics(readout_s=readout)
    img = render_rolling(PINHOLE, 0.0, pose_at, [board], optics=optics)
    det = detect_tags(PINHOLE, np.clip(img, 0, 255).astype(np.uint8), "edges")
    _, e, _ = corner_errors(det, truth_corners(PINHOLE, T0, [board]))
    rows = np.stack([truth_corners(PINHOLE, T0, [board])[i] for i in sorted(i for i in det if i in
                                                                            truth_corners(PINHOLE, T0, [board]))])[..., 1]
    slope, _ = np.polyfit(rows.ravel(), e[..., 0].ravel(), 1)
    expected = -speed * PINHOLE.fx / z * readout / PINHOLE.height  # px of u per row
    assert slope == pytest.approx(expected, rel=0.05)
    assert np.abs(e[..., 1]).max() < 0.1  # nothing moves along the columns
    still = render_rolling(PINHOLE, 0.0, lambda tt: np.repeat(T0[None], len(np.atleast_1d(tt)), axis=0), [board],
                           optics=optics)
    np.testing.assert_array_equal(still, render_clean(PINHOLE, T0, [board], optics=optics))


def test_the_focal_length_and_principal_point_drift_over_the_run():
    """Warm-up drift of 0.3 px in fx, fy and in the principal point over a 100 s run: the
    camera at the run's end has them, and its frames are drawn with it (the detected corners
    follow the drifted camera, not the cold one)."""
    optics = Optics(focal_drift_px=0.3, principal_drift_px=0.3)
    cold = CameraModel(noise_sigma=0.0)
    camera_at = drifting_camera(cold, optics, 100.0, np.deg2rad(90.0))
    assert camera_at(0.0) == cold
    mid, end = camera_at(50.0), camera_at(100.0)
    assert (mid.fx - cold.fx, end.fx - cold.fx, end.fy - cold.fy) == pytest.approx((0.15, 0.3, 0.3), abs=1e-9)
    assert (end.cx - cold.cx, end.cy - cold.cy) == pytest.approx((0.0, 0.3), abs=1e-9)
    assert camera_at(250.0) == end  # the ramp ends with the run
    lens = true_lens(cold, 0.3, np.random.default_rng(2))
    assert drifting_camera(lens, optics, 100.0, 0.0)(100.0).dist.tolist() == lens.dist.tolist()  # a TrueCamera drifts too
    board = TagBoard()
    T = _face_on(board, 0.45)
    img = next(render_frames(cold, [T], [board], np.random.default_rng(0), optics=optics, times=[100.0],
                             pose_at=lambda tt: np.repeat(T[None], len(np.atleast_1d(tt)), axis=0),
                             camera_at=camera_at))
    det = detect_tags(cold, img, "edges")
    _, e_end, _ = corner_errors(det, truth_corners(end, T, [board]))
    _, e_cold, _ = corner_errors(det, truth_corners(cold, T, [board]))
    assert np.abs(e_end.reshape(-1, 2).mean(axis=0)).max() < 0.03
    tc, te = truth_corners(cold, T, [board]), truth_corners(end, T, [board])
    moved = np.concatenate([te[i] - tc[i] for i in det if i in tc]).mean(axis=0)  # the drift's own shift
    assert moved[1] > 0.25  # cy moved 0.3 px (and fy grew)
    np.testing.assert_allclose(e_cold.reshape(-1, 2).mean(axis=0), moved, atol=0.03)


def test_vignetting_is_thirty_percent_at_the_corners_and_the_gradient_tilts_the_field():
    cam = CameraModel(noise_sigma=0.0)
    flat = np.full((cam.height, cam.width), 200.0, np.float32)
    img = expose(cam, flat, np.random.default_rng(0), Optics(vignetting_corner=0.30)).astype(float)
    centre = img[cam.height // 2 - 2:cam.height // 2 + 3, cam.width // 2 - 2:cam.width // 2 + 3].mean()
    corners = [img[:3, :3].mean(), img[:3, -3:].mean(), img[-3:, :3].mean(), img[-3:, -3:].mean()]
    assert centre == pytest.approx(200.0, abs=0.6)
    assert max(corners) / centre == pytest.approx(0.70, abs=0.012)
    g = expose(cam, flat, np.random.default_rng(0), Optics(gradient=0.10, gradient_angle_deg=0.0)).astype(float)
    # a 10 % ramp across the diagonal, along the rows: left and right edges differ by 10 % x W / diagonal
    ratio = g[:, -1].mean() / g[:, 0].mean()
    assert ratio - 1.0 == pytest.approx(0.10 * (cam.width - 1) / np.hypot(cam.width - 1, cam.height - 1), abs=0.01)


def test_shot_and_read_noise_variance_follows_the_signal():
    """10-bit sensor, 10,000 e- full well, 3 e- read noise, top 8 bits out: the grey-level
    variance is (signal e- + 9) (255.75 / 10,000)^2 plus the 8-bit quantisation (1/12)."""
    cam = CameraModel(noise_sigma=0.0)
    optics = Optics(sensor=True)
    rng = np.random.default_rng(3)
    for grey in (30.0, 110.0, 215.0):
        img = expose(cam, np.full((cam.height, cam.width), grey, np.float32), rng, optics).astype(float)
        e = grey / 255.0 * 1e4
        gain = 1023.0 / 4.0 / 1e4
        assert img.mean() == pytest.approx(e * gain - 0.5, abs=0.15)  # the top 8 bits truncate
        assert img.var() == pytest.approx((e + 9.0) * gain ** 2 + 1.0 / 12.0, rel=0.06), grey
    # and the noise grows with the signal: paper is noisier than ink by sqrt(215 / 30) ~ 2.7
    ink = expose(cam, np.full((256, 256), 30.0, np.float32), rng, optics).std()
    paper = expose(cam, np.full((256, 256), 215.0, np.float32), rng, optics).std()
    assert 2.2 < paper / ink < 2.9


def _fit_scale(det: dict, camera, T, board: TagBoard) -> float:
    """Scale s about the board origin with detected corners = project(s x drawn corners): least squares."""
    P = board.corners_by_id("board")
    ids = sorted(i for i in det if i in P)
    X = np.concatenate([P[i] for i in ids])
    D = np.concatenate([det[i] for i in ids])
    Tb = board.T_world_board

    def proj(s):
        Pw = (s * X) @ Tb[:3, :3].T + Tb[:3, 3]
        return project(camera, T, Pw)[0]

    s0, h = 1.0, 1e-5
    J = (proj(s0 + h) - proj(s0 - h)).ravel() / (2 * h)
    r = (D - proj(s0)).ravel()
    return float(s0 + J @ r / (J @ J))


def test_the_print_scale_is_seen_in_the_detected_corners():
    drawn = TagBoard()
    printed = PrintedBoard.from_board(drawn, scale=1.002)
    assert printed.tag_size == pytest.approx(0.040 * 1.002)
    cam = CameraModel(noise_sigma=2.0)
    T = _face_on(drawn, 0.45, 0.13, 0.09)
    img = render_image(cam, T, [printed], np.random.default_rng(1))
    det = detect_tags(cam, img)
    assert len(det) == 24
    assert _fit_scale(det, cam, T, drawn) == pytest.approx(1.002, abs=5e-5)
    flat = render_image(cam, T, [drawn], np.random.default_rng(1))
    assert _fit_scale(detect_tags(cam, flat), cam, T, drawn) == pytest.approx(1.0, abs=5e-5)


def test_a_bowed_board_is_drawn_bowed():
    """Seen 40 deg oblique, the corners of a board bowed 0.5 mm at its centre are detected where
    the bowed surface projects, not where the flat sheet would."""
    from robots.transforms import rotvec_to_matrix
    drawn = TagBoard()
    bowed = PrintedBoard.from_board(drawn, bow=0.5e-3)
    cam = CameraModel(noise_sigma=2.0)
    T = _face_on(drawn, 0.5, 0.13, 0.09)
    c = np.array([0.13, 0.09, 0.0])
    R = rotvec_to_matrix(np.array([0.0, np.deg2rad(40.0), 0.0]))  # orbit about the board's centre
    T2 = np.eye(4)
    T2[:3, :3] = R @ T[:3, :3]
    T2[:3, 3] = R @ (T[:3, 3] - c) + c
    det = detect_tags(cam, render_image(cam, T2, [bowed], np.random.default_rng(2)))
    _, e_bowed, _ = corner_errors(det, truth_corners(cam, T2, [bowed]))
    _, e_flat, _ = corner_errors(det, truth_corners(cam, T2, [drawn]))
    rms = lambda e: float(np.sqrt((e ** 2).sum(-1).mean()))  # noqa: E731
    assert rms(e_bowed) < 0.04
    assert rms(e_flat) > 0.15  # the bow moves the centre tags by ~0.5 mm x tan 40 deg / 0.5 m x 1100 px


def test_the_true_lens_moves_the_corners_by_the_stated_amount_and_the_renderer_follows_it():
    cam = CameraModel(noise_sigma=0.0)
    lens = true_lens(cam, 0.3, np.random.default_rng(5))
    W, H = cam.width - 1, cam.height - 1
    move = np.linalg.norm(lens.extra_px(np.array([[0.0, 0.0], [W, 0], [W, H], [0, H]])), axis=1)
    assert move.max() == pytest.approx(0.3, abs=1e-6)
    assert np.linalg.norm(lens.extra_px(np.array([[W / 2, H / 2]])), axis=1)[0] < 1e-6
    # a board towards the image corner (noise-free): detections follow the true lens, not the model
    from compensation.vision.camera import undistort_pixels
    board = TagBoard()
    xy = undistort_pixels(cam, np.array([[90.0, 90.0]]))[0]
    T = np.eye(4)
    board.T_world_board[:3, 3] = np.r_[xy, 1.0] * 0.7 - np.array([0.13, 0.09, 0.0])
    det = detect_tags(cam, render_image(lens, T, [board], np.random.default_rng(0)))
    assert len(det) >= 6
    _, e_true, _ = corner_errors(det, truth_corners(lens, T, [board]))
    _, e_model, _ = corner_errors(det, truth_corners(cam, T, [board]))
    rms = lambda e: float(np.sqrt((e ** 2).sum(-1).mean()))  # noqa: E731
    assert rms(e_true) < 0.01
    assert rms(e_model) > 0.015 and rms(e_model) > 3 * rms(e_true)


def test_the_log_states_a_calibration_and_a_survey_not_the_truth():
    cam = CameraModel()
    lens = true_lens(cam, 0.3, np.random.default_rng(5))
    res = calibrate_in_cell(lens, cam, Optics.realistic(), 12, np.random.default_rng(7))
    err = {k: res.values[k] - getattr(cam, k) for k in ("fx", "fy", "cx", "cy")}
    assert any(abs(v) > 0.01 for v in err.values())           # not the renderer's values
    assert all(abs(v) < 5 * res.std[k] + 0.3 for k, v in err.items())  # but a calibration's
    assert 0.02 < res.rms_px < 0.2
    real = CellRealism.from_dict({"preset": "realistic"})
    boards = [TagBoard(name="a"), TagBoard(name="b", first_id=24)]
    logged, errors = surveyed_boards(boards, real, np.random.default_rng(1))
    dp = np.array([np.linalg.norm(b.T_world_board[:3, 3] - a.T_world_board[:3, 3]) for a, b in zip(boards, logged)])
    assert np.all(dp > 0) and np.all(dp < 5 * 0.5e-3 * np.sqrt(3))
    assert [e["name"] for e in errors] == ["a", "b"]
    printed, truth = true_boards(boards, real, np.random.default_rng(1))
    assert all(isinstance(b, PrintedBoard) and abs(b.bow) == pytest.approx(1e-4) for b in printed)
    assert all(abs(t["print_scale"] - 1.0) < 5 * 5e-4 for t in truth)
    assert logged[0].tag_size == 0.040  # the log: as drawn


def test_true_camera_is_a_drop_in_for_the_renderer():
    cam = CameraModel()
    lens = TrueCamera(cam)
    assert lens.width == cam.width and np.allclose(lens.dist[:5], cam.dist)
    assert lens.dist.shape == (12,)


def test_robot_errors_beyond_the_fitted_family():
    from compensation.cell.scenario import nominal_robot, parse_scenario
    from compensation.cell.true_robot import ARCMIN, ErrorSources, draw_true_robot
    from robots.transforms import invert_transform
    sc = parse_scenario({"robot": "kuka_kr210_r2700"}, "<test>")
    nominal = nominal_robot(sc)
    base = ErrorSources().only()
    plain = draw_true_robot(nominal, 3, base)
    extra = draw_true_robot(nominal, 3, base.replace(gear_high=True, bending=True, thermal=True))
    b = extra.beyond
    amp = np.hypot(b.gear_high[..., 0], b.gear_high[..., 1]).sum(axis=1)  # per joint, over orders 3-5
    assert np.all(amp >= 0.1 * ARCMIN - 1e-12) and np.all(amp <= 0.3 * ARCMIN + 1e-12)
    assert 0.05 <= b.bending_max_mm <= 0.2
    rng = np.random.default_rng(0)
    q = rng.uniform(nominal.q_min, nominal.q_max, size=(256, nominal.n_joints))
    # bending alone: the largest sag over random poses is the drawn size (up to the draw's poses)
    only_bend = draw_true_robot(nominal, 3, base.replace(bending=True))
    d = np.linalg.norm(only_bend.tool_position(q) - plain.tool_position(q), axis=1)
    assert 0.7 * b.bending_max_mm < d.max() * 1e3 <= 1.05 * b.bending_max_mm
    # harmonics of order 3-5 alone: the joint error never exceeds the amplitude, and changes sign
    only_gear = draw_true_robot(nominal, 3, base.replace(gear_high=True))
    dq = only_gear.actual_angles(q) - q
    assert np.all(np.abs(dq).max(axis=0) <= amp * 1.0 + 1e-12)
    assert np.all(dq.max(axis=0) > 0) and np.all(dq.min(axis=0) < 0)
    # thermal growth: 12 um/m/K, 1 K over the run: the flange's distance from the base grows by 12e-6
    hot = draw_true_robot(nominal, 3, base.replace(thermal=True))
    hot.beyond.run_s = 100.0
    Bi = invert_transform(hot.robot.base)
    p0 = (Bi @ hot.tool_pose(q[:5], t=np.zeros(5)) @ invert_transform(hot.robot.tool))[:, :3, 3]
    p1 = (Bi @ hot.tool_pose(q[:5], t=np.full(5, 100.0)) @ invert_transform(hot.robot.tool))[:, :3, 3]
    assert np.allclose(np.linalg.norm(p1, axis=1) / np.linalg.norm(p0, axis=1) - 1.0, 12e-6, rtol=1e-6)
    assert "beyond_model" in extra.to_truth_dict()["calibration"]["truth"]


def test_the_realistic_preset_switches_everything_on_and_each_effect_off():
    from compensation.cell.scenario import parse_scenario
    sc = parse_scenario({"robot": "kuka_kr210_r2700", "cell": {"preset": "realistic"}}, "<test>")
    r = sc.realism
    assert (r.intrinsics, r.survey_mode, r.print_scale_sigma, r.bow_mm, r.lens_extra_px) == (
        "calibrated", "survey", 5e-4, 0.1, 0.3)
    o = r.optics_model()
    assert o.defocus and o.sensor and o.exposure_s == 2e-3 and o.vignetting_corner == 0.30
    assert sc.sources.gear_high and sc.sources.bending and sc.sources.thermal
    off = parse_scenario({"robot": "kuka_kr210_r2700", "errors": {"sources": {"thermal": False}},
                          "cell": {"preset": "realistic", "bow_mm": 0, "optics": {"defocus": False},
                                   "survey": {"mode": "none"}}}, "<test>")
    assert not off.sources.thermal and off.sources.bending and off.realism.bow_mm == 0.0
    assert not off.realism.optics_model().defocus and off.realism.survey_mode == "none"
    ideal = parse_scenario({"robot": "kuka_kr210_r2700"}, "<test>")
    assert ideal.realism.intrinsics == "truth" and not ideal.sources.bending
    again = parse_scenario(sc.to_dict(), "<again>")
    assert again.realism == sc.realism and again.sources == sc.sources


def test_the_realistic_log_states_what_a_user_knows(tmp_path):
    """A short realistic run of the KR 210 fusion scenario (3 stops, frames at the dwells): the
    log's intrinsics are a ChArUco calibration's with its std, its boards are surveyed and as
    drawn, and truth.yaml holds what the log does not say."""
    import yaml

    from compensation.cell.scenario import load_scenario, scenarios_dir
    from compensation.cell.run import simulate_run
    from compensation.io.euroc import read_euroc
    sc = load_scenario(scenarios_dir() / "fusion_calibration_kr210.yaml")
    assert sc.realism.preset == "realistic" and sc.sources.bending  # the benchmark scenario is realistic
    sc.realism.calibration_views = 8
    sc.poses.n = 3
    sc.camera = dict(sc.camera, capture="dwell")
    sc.program.dwell_s = 0.05
    simulate_run(sc, tmp_path)
    log = read_euroc(tmp_path)
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())["calibration"]["truth"]
    cell = truth["cell"]
    calib = log.cam_extras["intrinsics_calibration"]
    assert log.camera.fx == pytest.approx(calib["values"]["fx"]) and log.camera.fx != 1100.0
    assert abs(cell["intrinsics_error"]["fx"]) < 3.0 and calib["std"]["fx"] > 0
    assert log.cam_extras["boards_layout"]["source"] == "survey"
    scen = {b["name"]: b for b in sc.boards}
    for b, err in zip(log.boards, cell["layout"]["errors"]):
        assert b.tag_size == pytest.approx(0.040)  # as drawn
        assert err["name"] == b.name and 0 < np.linalg.norm(err["error_mm"]) < 5 * 0.5 * np.sqrt(3)
        assert b.name in scen
    assert len(cell["boards_as_printed"]) == len(log.boards)
    assert {"gear_high", "bending", "thermal"} <= set(truth["beyond_model"])
    img = log.image(0).astype(float)
    assert img.shape == (1024, 1280)


def test_the_charuco_calibration_is_unbiased_within_its_stated_sigma():
    """40 rendered ChArUco views (ideal lens and optics, noise 2 grey levels), 0.35-0.8 m, up to
    45 deg: the product's calibration lands within 2 of its own sigmas of the truth (with the old
    0.8-margin refinement window fx and fy were +0.7 px off, 4 sigmas)."""
    from compensation.cell.realism import calibration_poses
    from compensation.vision.boards import CharucoTarget
    from compensation.vision.intrinsics import CalibrationViews, board_points, calibrate_intrinsics, detect_charuco
    cam = CameraModel()
    rng = np.random.default_rng(11)
    target = CharucoTarget()
    P = board_points(target)
    views = CalibrationViews()
    for k, T in enumerate(calibration_poses(cam, target, 120, rng)):
        if len(views) >= 40:
            break
        target.T_world_board = T
        ids, px = detect_charuco(render_image(cam, np.eye(4), [target], rng), target)
        views.add(P[ids], px, k, ids)
    r = calibrate_intrinsics(views, (cam.width, cam.height))
    for k in ("fx", "fy", "cx", "cy"):
        assert abs(r.values[k] - getattr(cam, k)) < 2 * r.std[k] + 0.05, (k, r.values[k], r.std[k])


def test_a_written_scenario_states_its_imaging_and_reads_back_the_same():
    """The scenario's cell section as written (and as the demo's run-reuse key holds it) is the resolved
    imaging: the realistic preset's drift (0.3 px) and readout are in it, so a run made under another
    preset is not reused; an override that switches the drift off reads back off."""
    from compensation.cell.scenario import parse_scenario
    real = parse_scenario({"robot": "kuka_kr210_r2700", "cell": {"preset": "realistic"}}, "<test>")
    written = real.to_dict()["cell"]["optics"]
    assert written["focal_drift_px"] == 0.3 and written["principal_drift_px"] == 0.3 and written["readout_s"] == 0.015
    assert parse_scenario(real.to_dict(), "<again>").realism == real.realism
    cold = parse_scenario({"robot": "kuka_kr210_r2700", "cell": {"preset": "realistic", "optics": {
        "focal_drift_px": 0, "principal_drift_px": 0}}}, "<test>")
    again = parse_scenario(cold.to_dict(), "<again>")
    assert not again.realism.optics_model().drifts and again.realism.optics_model().defocus
    assert cold.to_dict()["cell"] != real.to_dict()["cell"]
    assert parse_scenario({"robot": "kuka_kr210_r2700"}, "<test>").to_dict()["cell"]["optics"] == {}
