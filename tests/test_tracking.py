"""Tag tracking between full searches (vision.tracking.TagTracker): the followed tags'
corners against the full search's and the rendered truth, recovery when tracking is lost,
the windowed quad search of the other refiners, and detect_log with tracking."""
from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from compensation.cell.corner_truth import corner_errors, truth_corners
from compensation.cell.renderer import render_image
from compensation.vision.boards import TagBoard
from compensation.vision.camera import CameraModel, CornerBias, detect_tags, look_at
from compensation.vision.tracking import TagTracker, TrackingOptions
from robots.transforms import make_transform

CAM = CameraModel()
BOARD = TagBoard(T_world_board=make_transform(np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), [-0.14, 1.0, 1.1]))


def _sliding(n: int, dist: float = 0.55, step_m: float = 0.002, turn_deg: float = 0.1):
    """Camera poses looking at the board from ``dist``, sliding ``step_m`` sideways and turning
    ``turn_deg`` about the optical axis a frame: the tags move a few pixels a frame."""
    centre = BOARD.T_world_board[:3, :3] @ np.array([0.145, 0.095, 0.0]) + BOARD.T_world_board[:3, 3]
    out = []
    for k in range(n):
        T = look_at(centre + np.array([0.03 + step_m * k, -dist, 0.02]), centre)
        c, s = np.cos(np.deg2rad(turn_deg * k)), np.sin(np.deg2rad(turn_deg * k))
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        out.append(T)
    return out


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(5)
    return [(T, render_image(CAM, T, [BOARD], rng)) for T in _sliding(12)]


def _rms(errs):
    e = np.concatenate([np.linalg.norm(x, axis=-1).ravel() for x in errs])
    return float(np.sqrt(np.mean(e ** 2)))


def test_followed_tags_keep_the_full_searchs_ids_and_corner_accuracy(frames):
    tracker = TagTracker(CAM, options=TrackingOptions(full_every=6))
    e_full, e_trk, diff = [], [], []
    for k, (T, img) in enumerate(frames):
        full = detect_tags(CAM, img)
        trk = tracker.detect(img)
        assert sorted(trk) == sorted(full) == list(range(24))
        truth = truth_corners(CAM, T, [BOARD])
        e_full.append(corner_errors(full, truth)[1])
        e_trk.append(corner_errors(trk, truth)[1])
        d = max(np.abs(trk[i] - full[i]).max() for i in full)
        if k in (0, 6):   # the full searches: detect_tags itself
            assert d == 0.0
        else:             # followed from the prediction: the refiner from other seeds, within its noise
            diff.append(d)
    assert tracker.stats == {"full": 2, "windowed": 10, "lost": 0, "area": 0.0}
    assert 1e-6 < max(diff) < 0.08
    assert max(np.abs(e).max() for e in e_trk) < 0.3
    assert _rms(e_trk) < 1.1 * _rms(e_full) and _rms(e_full) < 0.05


def test_a_lost_tag_or_a_jump_triggers_a_full_search_and_tracking_recovers(frames):
    tracker = TagTracker(CAM, options=TrackingOptions(full_every=50))
    for _, img in frames[:5]:
        tracker.detect(img)
    assert tracker.stats["full"] == 1 and tracker.stats["lost"] == 0
    # a tag the prediction says is there but the image lacks (painted over): the frame is searched in full
    img = frames[5][1].copy()
    c = tracker.predict()[7]
    cv2.fillConvexPoly(img, np.round(c + 4 * (c - c.mean(axis=0)) / 10).astype(np.int32), 255)
    det = tracker.detect(img)
    assert 7 not in det and len(det) == 23 and tracker.stats["lost"] == 1 and tracker.stats["full"] == 2
    # the next frame is searched in full too (velocities afresh): tag 7, back, is found again
    assert len(tracker.detect(frames[6][1])) == 24 and tracker.stats["full"] == 3
    assert len(tracker.detect(frames[7][1])) == 24 and tracker.stats["full"] == 3 and tracker.stats["lost"] == 1
    # the camera jumps 2 cm (~40 px): no prediction holds, the frame is searched in full, all tags back
    jump = frames[8][0].copy()
    jump[:3, 3] += jump[:3, 0] * 0.02
    img = render_image(CAM, jump, [BOARD], np.random.default_rng(8))
    det = tracker.detect(img)
    full = detect_tags(CAM, img)
    assert tracker.stats["lost"] == 2 and tracker.stats["full"] == 4
    assert sorted(det) == sorted(full) == list(range(24))
    assert max(np.abs(det[i] - full[i]).max() for i in full) == 0.0
    # the next frame in full too (the velocity from two searches), and it follows from there
    for k in (1, 2, 3):
        nxt = jump.copy()
        nxt[:3, 3] += nxt[:3, 0] * 0.002 * k
        det = tracker.detect(render_image(CAM, nxt, [BOARD], np.random.default_rng(9 + k)))
        assert len(det) == 24 and tracker.stats["lost"] == 2 and tracker.stats["full"] == 5


def test_the_bias_is_removed_from_the_output_and_not_fed_back_into_the_prediction(frames):
    bias = CornerBias((0.05, -0.03), -0.2)
    plain, biased = TagTracker(CAM), TagTracker(CAM, bias=bias)
    for _, img in frames[:6]:
        a, b = plain.detect(img), biased.detect(img)
        assert sorted(a) == sorted(b)
        for i in a:
            np.testing.assert_allclose(b[i], bias.correct(a[i]), atol=1e-12)
    assert biased.stats == plain.stats and biased.stats["windowed"] == 5
    np.testing.assert_allclose(detect_tags(CAM, frames[0][1], bias=bias)[3], bias.correct(
        detect_tags(CAM, frames[0][1])[3]), atol=1e-12)


def test_other_refiners_search_windows_and_give_the_full_searchs_corners(frames):
    tracker = TagTracker(CAM, refine="cornersubpix", options=TrackingOptions(full_every=5))
    for _, img in frames[:8]:
        full = detect_tags(CAM, img, "cornersubpix")
        win = tracker.detect(img)
        assert sorted(win) == sorted(full) == list(range(24))
        for i in full:   # the same quads, the same refiner: the same corners
            np.testing.assert_allclose(win[i], full[i], atol=1e-9)
    assert tracker.stats["full"] == 2 and tracker.stats["windowed"] == 6 and tracker.stats["lost"] == 0
    assert 0.05 < tracker.stats["area"] / 6 < 0.8       # a part of the image searched


def test_tracking_options_are_checked():
    with pytest.raises(ValueError, match="gate_px"):
        TrackingOptions(gate_px=0.0)
    with pytest.raises(ValueError, match="full_every"):
        TrackingOptions(full_every=0)
    with pytest.raises(ValueError, match="single-channel"):
        TagTracker(CAM).detect(np.zeros((8, 8, 3), np.uint8))


def test_detect_log_with_tracking_follows_the_tags_of_the_full_search(frames, tmp_path):
    from compensation.vision.frontend import FrontendOptions, detect_log
    (tmp_path / "cam0").mkdir()
    paths = []
    for k, (_, img) in enumerate(frames[:6]):
        paths.append(tmp_path / "cam0" / f"{k}.png")
        cv2.imwrite(str(paths[-1]), img)
    log = SimpleNamespace(root=tmp_path, camera=CAM, image_paths=paths, boards=[BOARD],
                          cam_stamps_ns=np.arange(6, dtype=np.int64) * 10_000_000)
    full, _ = detect_log(log, FrontendOptions(workers=1, tracking=False))
    tracked, _ = detect_log(log, FrontendOptions(workers=1, tracking=True, full_every=4))
    assert [sorted(d) for d in tracked] == [sorted(d) for d in full] == [list(range(24))] * 6
    d = [max(np.abs(tracked[k][i] - full[k][i]).max() for i in full[k]) for k in range(6)]
    assert d[0] == d[4] == 0.0 and 0.0 < max(d) < 0.08     # frames 0 and 4 searched in full


def test_a_tag_leaving_the_view_is_dropped_not_fitted_on_what_is_left(frames):
    """The image slides left 0.8 px a frame until the board's first column of tags leaves it: a
    followed tag's corners stay as far inside the image as the full search requires (OpenCV's
    minDistanceToBorder, 3 px), and every tag well inside is still followed."""
    img = frames[0][1]
    x0 = min(c[:, 0].min() for c in detect_tags(CAM, img).values())
    tracker = TagTracker(CAM, options=TrackingOptions(full_every=100))
    lo, hi = 3, np.array([CAM.width - 4, CAM.height - 4])
    for k in range(14):
        M = np.float32([[1, 0, 8 - x0 - 0.8 * k], [0, 1, 0]])
        im = cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        trk = tracker.detect(im)
        full = detect_tags(CAM, im)
        assert all(c.min() >= lo and np.all(c.max(axis=0) <= hi) for c in trk.values()), k
        inside = {i for i, c in full.items() if c[:, 0].min() > 20}
        assert inside <= set(trk), k
    assert tracker.stats["windowed"] >= 10 and len(trk) == 20    # followed; the first column has left
