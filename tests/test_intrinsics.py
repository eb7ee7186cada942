"""Camera intrinsic calibration (compensation.vision.intrinsics) on rendered views of the
reference cell's camera: the truth is recovered within 3 sigma of OpenCV's standard
deviations, and within tight absolute bounds."""
from __future__ import annotations

import numpy as np
import pytest

from compensation.vision.boards import CharucoTarget, TagBoard, boards_to_dict
from compensation.vision.camera import CameraModel, look_at, project
from compensation.cell.renderer import render_image
from compensation.io.euroc import write_euroc
from compensation.vio.imu_model import ImuData, ImuModel
from compensation.vision.intrinsics import (CalibrationViews, calibrate_from_images, calibrate_from_log,
                                            calibrate_intrinsics, collect_views, detect_charuco,
                                            reprojection_errors)
from robots.transforms import rotvec_to_matrix

CAMERA = CameraModel()  # the reference cell's: 1280 x 1024, fx = fy = 1100, k1 -0.28, k2 0.07, p 1e-4
CHECKED = ("fx", "fy", "cx", "cy", "k1", "k2")
# tight bounds (absolute): what 20 views at 0.3-0.55 m and 0.03 px corners support
BOUNDS = {"fx": 0.5, "fy": 0.5, "cx": 0.5, "cy": 0.5, "k1": 1e-3, "k2": 4e-3, "p1": 1e-4, "p2": 1e-4}


def view_poses(board, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Camera poses of a calibration session: 0.3-0.55 m from the board, 10-40 degrees
    oblique from every side, any roll, the board put in different parts of the image."""
    x0, y0, x1, y1 = board.extent_board()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    size = max(x1 - x0, y1 - y0)
    out = []
    for _ in range(n):
        d = rng.uniform(0.3, 0.55)
        tilt, az = np.deg2rad(rng.uniform(10, 40)), rng.uniform(0, 2 * np.pi)
        eye = centre + d * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        aim = centre + np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25), 0.0]) * size * d / 0.45
        up = rotvec_to_matrix(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])) @ np.array([0.0, -1.0, 0.0])
        out.append(look_at(eye, aim, up=up))
    return out


def _check(result, label):
    for k in CHECKED:
        err = result.values[k] - getattr(CAMERA, k)
        assert abs(err) <= 3.0 * result.std[k], f"{label} {k}: error {err:.3g} > 3 sigma ({result.std[k]:.3g})"
    for k, bound in BOUNDS.items():
        err = result.values[k] - getattr(CAMERA, k)
        assert abs(err) <= bound, f"{label} {k}: error {err:.3g} beyond {bound}"


@pytest.fixture(scope="module")
def charuco_images():
    board = CharucoTarget()
    rng = np.random.default_rng(3)
    poses = view_poses(board, 20, rng)
    return board, poses, [render_image(CAMERA, T, [board], rng) for T in poses]


def test_charuco_calibration_recovers_the_truth(charuco_images):
    board, poses, images = charuco_images
    views = collect_views(images, board)
    assert len(views) >= 18
    result = calibrate_intrinsics(views, CAMERA.resolution)
    assert result.rms_px < 0.05 and result.n_views == len(views)
    _check(result, "charuco")
    assert result.std["fx"] < 0.2 and result.values["k3"] == 0.0 and "k3" in result.fixed
    # board poses of the views: the truth within a fraction of a millimetre
    for k, T_cb in zip(views.frames, result.T_cam_board):
        T_true = np.linalg.inv(poses[k]) @ board.T_world_board
        assert np.linalg.norm(T_cb[:3, 3] - T_true[:3, 3]) < 5e-4
    res = np.concatenate(reprojection_errors(result, views))
    assert abs(np.sqrt((res ** 2).sum(1).mean()) - result.rms_px) < 1e-3
    cam = result.camera(CAMERA)
    assert cam.rate_hz == CAMERA.rate_hz and abs(cam.fx - result.values["fx"]) < 1e-12


def test_charuco_corner_refinement_is_sub_tenth_pixel(charuco_images):
    board, poses, images = charuco_images
    errors = []
    for T, img in zip(poses[:6], images[:6]):
        ids, px = detect_charuco(img, board)
        truth, _ = project(CAMERA, T, board.corners_world())
        errors.append(px - truth[ids])
    e = np.linalg.norm(np.concatenate(errors), axis=1)
    assert np.sqrt((e ** 2).mean()) < 0.05 and e.max() < 0.15
    assert detect_charuco(np.full((64, 64), 128, np.uint8), board)[0].size == 0


def test_tag_grid_calibration_with_the_edge_refiner():
    board = TagBoard(cols=8, rows=6, tag_size=0.030, spacing=0.0075, margin=0.0075)
    rng = np.random.default_rng(5)
    images = [render_image(CAMERA, T, [board], rng) for T in view_poses(board, 16, rng)]
    result = calibrate_from_images(images, board)   # subpix first, then edges through that model
    assert result.rms_px < 0.04
    _check(result, "grid")
    first = calibrate_from_images(images, board, refine_with_edges=False)
    assert first.rms_px > result.rms_px  # the edge fit is the better detector


def test_calibration_from_a_euroc_log(tmp_path, charuco_images):
    board, _, images = charuco_images
    t = np.arange(0.0, 1.0, 0.005)
    imu = ImuData(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.81], (len(t), 1)))
    epoch = 1_700_000_000_000_000_000
    stamps = epoch + np.arange(len(images), dtype=np.int64) * 10_000_000
    root = write_euroc(tmp_path / "calib", CAMERA, stamps, iter(images), imu, ImuModel(),
                       epoch + np.round(t * 1e9).astype(np.int64), extras={"boards": boards_to_dict([board])})
    result = calibrate_from_log(root, max_views=20)
    _check(result, "log")


def test_too_few_views_is_an_error():
    views = CalibrationViews()
    P = CharucoTarget().corners_board()
    assert not views.add(P[:5], np.zeros((5, 2)))           # too few points
    assert not views.add(P[:8] * [1, 0, 0], np.zeros((8, 2)))  # collinear
    assert views.add(P, np.zeros((len(P), 2)))
    with pytest.raises(ValueError, match="at least 3 views"):
        calibrate_intrinsics(views, CAMERA.resolution)
    with pytest.raises(ValueError):
        views.add(P, np.zeros((3, 2)))
