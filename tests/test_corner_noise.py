"""The corner-noise estimate (compensation.vision.corner_noise.reprojection_scale) and the
batched correspondence lookup it runs on (handeye.tag_correspondences_of_frames): the same
numbers as board_pose's per-frame route, tag for tag and pose for pose, on seeded views of
the hand-eye tests' two boards (distorted camera, unknown tags, empty frames)."""
from __future__ import annotations

import cv2
import numpy as np
from test_handeye import BOARDS, CAMERA, ROBOT, X_TRUE, Z_TRUE, _detections, _stops

from compensation.vision.corner_noise import reprojection_scale, robust_scale
from compensation.vision.handeye import _project, board_pose, flange_poses, tag_correspondences_of_frames
from compensation.vision.pnp import pnp_rvec_tvec, solve_pnp
from robots.transforms import invert_transform


def _frames(n: int, sigma_px: float, seed: int) -> list[dict]:
    """n seeded views of the boards, with an empty frame, a frame of unknown tags only and
    one unknown tag (id 999) in every other frame, and float32 corners in some."""
    rng = np.random.default_rng(seed)
    A = flange_poses(ROBOT, _stops(n, rng))
    out = []
    for k, Af in enumerate(A):
        det = _detections(Z_TRUE @ Af @ X_TRUE, rng, sigma_px)
        if k % 2:
            det[999] = rng.uniform(100, 600, (4, 2))
        if k % 3 == 0:
            det = {i: c.astype(np.float32) for i, c in det.items()}
        out.append(det)
    return out[:2] + [{}, {998: np.ones((4, 2))}] + out[2:]


def _loop_correspondences(det: dict, world: dict) -> tuple[np.ndarray, np.ndarray, int]:
    """The per-tag loop over one frame's dict (the lookup's definition)."""
    P = [world[int(i)] for i in det if int(i) in world]
    px = [np.asarray(c, dtype=float).reshape(4, 2) for i, c in det.items() if int(i) in world]
    if not P:
        return np.zeros((0, 3)), np.zeros((0, 2)), 0
    return np.concatenate(P), np.concatenate(px), len(P)


def test_the_batched_lookup_gives_each_frame_and_board_its_own_tags_in_order():
    frames = _frames(8, 0.2, seed=3)
    worlds = [b.corners_by_id() for b in BOARDS] + [{}]
    got = tag_correspondences_of_frames(frames, worlds)
    assert len(got) == len(frames) and all(len(row) == len(worlds) for row in got)
    n_seen = 0
    for det, row in zip(frames, got):
        for world, (P, px, n) in zip(worlds, row):
            P0, px0, n0 = _loop_correspondences(det, world)
            assert n == n0 and P.shape == P0.shape and px.shape == px0.shape
            assert np.array_equal(P, P0) and np.array_equal(px, px0)    # the same values, the same order
            n_seen += n
    assert n_seen > 50                                # the views do see both boards
    empty = tag_correspondences_of_frames([{}, {}], worlds[:1])
    assert [[r[0][2]] for r in empty] == [[0], [0]] and empty[0][0][0].shape == (0, 3)


def test_pnp_rvec_tvec_is_solve_pnps_pose():
    det = _frames(2, 0.1, seed=5)[0]
    P, px, _ = _loop_correspondences(det, BOARDS[0].corners_by_id() | BOARDS[1].corners_by_id())
    rvec, tvec = pnp_rvec_tvec(P, px, CAMERA.K, CAMERA.dist)
    T = solve_pnp(P, px, CAMERA.K, CAMERA.dist)
    T_cw = invert_transform(T)
    assert np.allclose(cv2.Rodrigues(rvec)[0], T_cw[:3, :3], atol=1e-14, rtol=0)
    assert np.allclose(tvec.ravel(), T_cw[:3, 3], atol=1e-14, rtol=0)


def test_reprojection_scale_is_the_robust_scale_of_board_poses_residuals():
    """The estimate against its definition: each frame and board through board_pose (its own
    lookup, PnP and projection), residuals dof-corrected, pooled, 1.4826 MAD and RMS."""
    sigma = 0.25
    frames = _frames(12, sigma, seed=7)
    est = reprojection_scale(CAMERA, frames, BOARDS, min_tags=4, max_frames=60)
    res = []
    for det in frames:
        for b in BOARDS:
            bp = board_pose(CAMERA, det, [b], min_tags=4)
            if bp is None:
                continue
            P, px, _ = _loop_correspondences(det, b.corners_by_id())
            r = (px - _project(CAMERA, bp.T_world_cam, P)).ravel()
            res.append(r * np.sqrt(len(r) / (len(r) - 6)))
    r = np.concatenate(res)
    assert est.views == len(res) >= 12 and est.residuals == r.size
    assert abs(est.sigma_px - robust_scale(r)) < 1e-9 * est.sigma_px
    assert abs(est.rms_px - np.sqrt(np.mean(r * r))) < 1e-9 * est.rms_px
    assert abs(est.sigma_px - sigma) < 0.03                        # and it is the seeded noise
