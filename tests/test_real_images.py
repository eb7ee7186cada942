"""Real images (issue 14): a D435i on a Vicon-tracked body looking at a Kalibr AprilGrid.

Needs ../shared/data/yac-mocap beside the repository (CI has it); skipped otherwise. The
held-out comparison is compensation/studies/real_yac_mocap.py's, on the same split: fit on
20 images, predict the corners of every third image from the tracked body's pose alone.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from compensation.studies.real_yac_mocap import (_views, baseline_detect, held_out, load, run_baseline, run_product,
                                                 split)
from compensation.vision.camera import CameraModel, detect_tags

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "yac-mocap"
pytestmark = pytest.mark.skipif(not DATA.exists(), reason=f"real data not found at {DATA}")
TARGET = DATA / "calib_mocap-intel_d435i.yaml"


@pytest.fixture(scope="module")
def data():
    return load(DATA)


def test_kalibr_corner_order_is_the_one_a_homography_confirms(data):
    """Of the 8 ways to map aruco's four corners onto Kalibr's, only the target's fits one
    homography per image (lens distortion leaves about 1 px); every other one is off by tens."""
    folder, grid, _, images = data
    P = grid.target_corners_board()[..., :2]
    cam = CameraModel(width=640, height=480)
    orders = [tuple((s + d * i) % 4 for i in range(4)) for s in range(4) for d in (1, -1)]
    for i in (0, 7, 14, 21, 28):
        det = detect_tags(cam, images[i], refine="cornersubpix", border_bits=2, thresholds="all")
        assert len(det) >= 9
        rms = {}
        for order in orders:           # order[c]: the detector's corner taken as Kalibr's corner c
            obj = np.concatenate([P[t] for t in det])
            img = np.concatenate([det[t][list(order)] for t in det])
            H, _ = cv2.findHomography(obj, img, 0)
            pr = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
            rms[order] = float(np.sqrt(np.mean(np.sum((pr - img) ** 2, axis=1))))
        best = min(rms, key=rms.get)
        assert best == tuple(grid.target_to_detector), rms
        assert rms[best] < 2.0 and sorted(rms.values())[1] > 10.0, rms


@pytest.mark.slow
def test_held_out_reprojection_beats_the_plain_opencv_pipeline(data):
    """The product with the settings it chooses itself on 4 folds of the 20 training images
    (lens, random effects, time offset, rolling-shutter readout, track interpolation) against
    the plain OpenCV pipeline, both computed here, on the 9 held-out images that show tags.
    Slow: the choice is 192 fits (about 30 minutes on a loaded core)."""
    folder, grid, body, images = data
    size = (640, 480)
    train, test = split(len(images))
    bv, bst = _views(images, train, folder.stamps_ns, grid, lambda im: baseline_detect(im, grid))
    bvt, bstt = _views(images, test, folder.stamps_ns, grid, lambda im: baseline_detect(im, grid))
    K, dist, X, Z = run_baseline(bv, bst, body, size)
    base = held_out(K, dist, X, Z, 0.0, bvt, bstt, body)
    out, (_, _, vt, _), _ = run_product(images, folder, grid, body, train, test, size, progress=lambda _m: None)
    ours, sel = out["product"], out["selection"]
    assert len(vt) == len(bvt) == 9            # of the 10 held-out images one shows no tag
    # the choice is the fold scores' least (48 settings), and is what the product row ran
    scores = {sc["name"]: sc["cv_rms_px"] for sc in sel["cv_rms_px"]}
    assert len(scores) == 48 and sel["chosen_name"] == ours["choice_name"]
    assert scores[sel["chosen_name"]] == pytest.approx(min(scores.values()), abs=1e-4)
    assert ours["held_out"]["rms_px"] < base["rms_px"], (ours["held_out"]["rms_px"], base["rms_px"])
    assert ours["held_out"]["camera_position_mm"]["mean"] < 10.0
    fit = ours["fit"]
    # the two pipelines find the same camera on the body (the baseline within the product's std)
    t_ours = np.asarray(fit["T_body_cam"]["matrix"])[:3, 3]
    std = np.asarray(fit["T_body_cam"]["std_translation_mm"]) * 1e-3
    assert np.all(np.abs(t_ours - X[:3, 3]) < 3.0 * std + 1e-3), (t_ours, X[:3, 3], std)
    # the std along the optical axis is not the README's too-small formal 0.3-1.6 mm: without random
    # effects it is the jackknife's
    R = np.asarray(fit["T_body_cam"]["matrix"])[:3, :3]
    axis = np.abs(R[:, 2])                  # the optical axis in the body frame
    assert float(std @ axis) > 2e-3
    if not fit["random_effects"]:
        assert fit["jackknife_std"] is not None and fit["std_source"].startswith("jackknife")
        jack_t = np.array([fit["jackknife_std"][f"X_t{a}"] for a in "xyz"])
        np.testing.assert_allclose(std, jack_t, rtol=1e-9)
        formal_t = np.array([fit["formal_std"][f"X_t{a}"] for a in "xyz"])
        assert float(formal_t @ axis) < 0.5 * float(jack_t @ axis)     # the formal one would claim far too much
    else:
        assert 0.02 < fit["pose_source_sigma"]["rotation_deg"] < 0.5
        assert 0.3 < fit["pose_source_sigma"]["translation_mm"] < 10
    # the robust loss down-weights some corners
    assert 0 < fit["n_outliers"] < 0.2 * fit["n_points"]


def _subset(tmp_path: Path, data, idx) -> Path:
    folder = data[0]
    cam0 = tmp_path / "cam0"
    (cam0 / "data").mkdir(parents=True)
    lines = ["#timestamp [ns],filename"]
    for i in idx:
        p = folder.paths[i]
        shutil.copy(p, cam0 / "data" / p.name)
        lines.append(f"{folder.stamps_ns[i]},{p.stem}.png")        # the listing's .png, as the data's own
    (cam0 / "data.csv").write_text("\n".join(lines) + "\n")
    return cam0


def _compensate(*args):
    return subprocess.run([sys.executable, "-m", "compensation.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_intrinsics_and_handeye_commands_on_real_images(tmp_path, data):
    cam0 = _subset(tmp_path, data, range(0, 30, 2))                # 15 images
    r = _compensate("intrinsics", "--images", str(cam0), "--target", str(TARGET), "--out", str(tmp_path / "i.yaml"),
                    "--write-corners", str(tmp_path / "corners.csv"))
    assert r.returncode == 0, r.stderr
    assert "detection: 10/15 images" in r.stdout
    intr = yaml.safe_load((tmp_path / "i.yaml").read_text())
    fx, fy = intr["intrinsics"][:2]
    # the plain OpenCV calibration of all 30 images (cornerSubPix, calibrateCamera) gives fx 588-604 here
    assert 580 < fx < 620 and 590 < fy < 625 and intr["rms_px"] < 0.4
    assert all(s > 0 for s in intr["std"]["intrinsics"])
    # the detections written, read back instead of detecting: the same calibration
    only = tmp_path / "only"
    only.mkdir()
    shutil.copy(cam0 / "data.csv", only / "data.csv")
    shutil.copy(tmp_path / "corners.csv", only / "corners.csv")
    r2 = _compensate("intrinsics", "--images", str(only), "--target", str(TARGET), "--out", str(tmp_path / "j.yaml"),
                     "--size", "640,480")
    assert r2.returncode == 0, r2.stderr
    assert "from" in r2.stdout and "corners.csv" in r2.stdout
    again = yaml.safe_load((tmp_path / "j.yaml").read_text())
    np.testing.assert_allclose(again["intrinsics"], intr["intrinsics"], atol=0.01)   # corners written to 1e-4 px
    # hand-eye from the tracked body
    # (the random effects chosen on folds; the full automatic choice of 48 settings is the test above's)
    r3 = _compensate("handeye", "--poses", str(DATA / "body0" / "data.csv"), "--images", str(cam0),
                     "--target", str(TARGET), "--out", str(tmp_path / "he.yaml"), "--no-jackknife", "--lens", "radtan4",
                     "--random-effects", "auto", "--time-offset", "off", "--rolling-shutter", "off",
                     "--interpolation", "linear")
    assert r3.returncode == 0, r3.stderr
    he = yaml.safe_load((tmp_path / "he.yaml").read_text())
    how = he["settings"]["how"]
    assert how["random_effects"] == "4 folds of the images, greedy search" and how["lens"] == "given"
    cv = he["settings"]["cv_rms_px"]
    assert len(cv) == 2 and he["random_effects"] == (cv["radtan4, random effects"] < cv["radtan4, corners independent"])
    # without random effects the jackknife runs despite --no-jackknife, and is the std
    assert (he["jackknife_std"] is not None) == (not he["random_effects"])
    assert he["std_source"].startswith("jackknife" if not he["random_effects"] else "formal with random effects")
    t = np.asarray(he["T_body_cam"]["matrix"])[:3, 3]
    # the camera sits about 100 mm, 16 mm, -86 mm from the body's origin (both pipelines on 20 images, the
    # product on 29): 15 images find it within 3 of their own sigmas (weakest along the optical axis)
    std = np.asarray(he["T_body_cam"]["std_translation_mm"]) * 1e-3
    assert np.all(np.abs(t - [0.100, 0.016, -0.086]) < 3.0 * std), (t, std)
    assert np.all(std < 0.03)
    assert he["n_views"] == 14 and he["time_offset_ms"] == 0.0      # image 20 shows no tag
    # bad input: a pose file that is neither a tracked body nor usable without --model
    bad = tmp_path / "bad.csv"
    bad.write_text("#timestamp [ns],q1_rad\n1,0.0\n")
    r4 = _compensate("handeye", "--poses", str(bad), "--images", str(cam0), "--target", str(TARGET),
                     "--out", str(tmp_path / "x.yaml"))
    assert r4.returncode == 2
    assert r4.stderr.strip() == (f"compensate: error: {bad}: not a tracked body (timestamp [ns], x, y, z, qx, qy, qz, "
                                 "qw): a joint stream needs --model")


def test_a_logs_front_end_finds_a_kalibr_grid_in_real_frames(tmp_path, data):
    """vio and fuse detect through frontend.detect_log: a log whose cam0/sensor.yaml lists a
    Kalibr AprilGrid is detected with its 2-bit border (none is found with OpenCV's 1-bit one)."""
    from compensation.io.euroc import read_euroc, write_euroc  # noqa: PLC0415
    from compensation.vio.imu_model import ImuData, ImuModel, imu_times  # noqa: PLC0415
    from compensation.vision.boards import boards_to_dict  # noqa: PLC0415
    from compensation.vision.frontend import FrontendOptions, detect_log  # noqa: PLC0415
    folder, grid, _, images = data
    cam = CameraModel(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0, k1=0.0, k2=0.0, p1=0.0,
                      p2=0.0, rate_hz=20.0)
    t = imu_times(0.0, 0.2)
    imu = ImuData(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.81], (len(t), 1)), None, None, np.zeros(len(t), bool))
    stamps = folder.stamps_ns[0] + np.arange(3, dtype=np.int64) * 50_000_000
    log_dir = write_euroc(tmp_path / "log", cam, stamps, iter(images[:3]), imu, ImuModel(),
                          stamps[0] + np.round(t * 1e9).astype(np.int64), extras={"boards": boards_to_dict([grid])})
    got, _ = detect_log(read_euroc(log_dir), FrontendOptions(workers=1, refine="none"))
    for k in range(3):
        want = detect_tags(cam, images[k], refine="none", border_bits=2)
        assert sorted(got[k]) == sorted(want) and len(want) >= 9
        assert not detect_tags(cam, images[k], refine="none", border_bits=1)
