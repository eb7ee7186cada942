"""`compensate vio` estimates the boards' layout by default (compensation.vision.board_layout.
layout_from_images): a rendered realistic-cell log whose cam0/sensor.yaml states its two boards
as a survey with errors (1 mm / 0.1 deg per axis), run with the defaults and with
``--layout stated``, each against the log's ground truth; and the cases that keep the stated
layout with a note instead of an error."""
from __future__ import annotations

import copy
import dataclasses
import json
import shutil

import pytest
import yaml

from compensation.cli import main
from compensation.io.euroc import read_euroc
from compensation.vision.board_layout import layout_from_images, still_frames
from compensation.vision.frontend import CACHE_NAME
from test_vio import POSES, SCENARIO as VIO_SCENARIO

# test_vio's short log (3 stops, 319 frames at 100 Hz) in the realistic cell (calibrated
# intrinsics, print scale, bowed boards, lens beyond the model, defocus, vignetting, shot and
# read noise, robot errors beyond the fitted family) with the boards' survey off by 1 mm /
# 0.1 deg per axis. Off, for rendering time only: motion blur, the rolling shutter and the
# camera's warm-up drift (the drift alone renders the log about 8x slower).
SCENARIO = copy.deepcopy(VIO_SCENARIO) | {
    "name": "vio_layout", "description": "test_vio's short log in the realistic cell, the boards surveyed",
    "cell": {"preset": "realistic", "survey": {"mode": "survey", "position_mm": 1.0, "angle_deg": 0.1},
             "optics": {"exposure_s": 0.0, "readout_s": 0.0, "focal_drift_px": 0.0, "principal_drift_px": 0.0}},
}


@pytest.fixture(scope="module")
def surveyed_log(tmp_path_factory):
    from compensation.cell.run import simulate_run
    from compensation.cell.scenario import load_scenario
    d = tmp_path_factory.mktemp("vio_layout")
    (d / "poses.csv").write_text(POSES)
    (d / "scenario.yaml").write_text(yaml.safe_dump(SCENARIO))
    simulate_run(load_scenario(d / "scenario.yaml"), d / "log")
    return d


def _vio(log_dir, out, *options) -> dict:
    assert main(["vio", "--log", str(log_dir), "--out", str(out), *options]) == 0
    return json.loads((out / "summary.json").read_text())


def test_the_default_estimates_the_layout_and_beats_the_survey(surveyed_log, capsys):
    """Measured on this log (seed 7, errors seed 6): the survey puts board 2 about 4 mm off
    relative to board 1; the estimate moves it 3.46 mm, and the ATE (SE(3)-aligned, against
    state_groundtruth_estimate0) is 0.042 mm with the estimate, 2.89 mm held at the survey.
    Without the layout step both runs hold the same boards and give the same ATE, so the
    ratio bound (10) and the absolute bounds (0.2 mm, 1 mm) both fail."""
    log_dir = surveyed_log / "log"
    assert read_euroc(log_dir).cam_extras["boards_layout"]["source"] == "survey"
    est = _vio(log_dir, surveyed_log / "estimate", "--layout-frames", "40")
    printed = capsys.readouterr().out
    assert "vio: board layout estimated from 40 still frames" in printed and "board 2 moved" in printed
    (surveyed_log / "stated").mkdir()
    shutil.copy(surveyed_log / "estimate" / CACHE_NAME, surveyed_log / "stated" / CACHE_NAME)  # same detections
    held = _vio(log_dir, surveyed_log / "stated", "--layout", "stated")
    layout = est["board_layout"]
    assert layout["estimated"] and layout["prior"] == "survey" and layout["frames"] == 40
    assert layout["datum_board"] == 0 and layout["shift_from_stated_mm"][0] == 0.0
    assert 2.0 < layout["shift_from_stated_mm"][1] < 6.0           # the survey's relative error: about 4 mm
    assert 0.005 < layout["sigma_px"] < 0.1 and max(layout["sigma_position_mm"][1]) < 0.2
    assert not held["board_layout"]["estimated"] and "--layout stated" in held["board_layout"]["note"]
    ate_est, ate_held = est["ground_truth"]["ate"]["rmse"], held["ground_truth"]["ate"]["rmse"]
    assert ate_est < 0.2e-3 and ate_held > 1e-3 and ate_held > 10 * ate_est, (ate_est, ate_held)


def test_the_layout_is_held_with_a_note_when_the_images_cannot_tell_it(surveyed_log):
    from compensation.vision.frontend import FrontendOptions, detect_log
    log = read_euroc(surveyed_log / "log")
    detections, _ = detect_log(log, FrontendOptions(workers=2), cache_dir=surveyed_log / "log")
    frames = still_frames(log)
    assert 0 < len(frames) < len(log.cam_stamps_ns)               # the stops, by the log's own encoders
    said = []
    one = dataclasses.replace(log, cam_extras={**log.cam_extras, "boards": log.cam_extras["boards"][:1]})
    same, info = layout_from_images(one, detections, progress=said.append)
    assert same is one and not info["estimated"] and "1 board(s)" in info["note"] and len(said) == 1
    first = {int(i) for i in log.boards[0].corners_by_id(frame="board")}
    only_first = [{i: c for i, c in d.items() if int(i) in first} for d in detections]
    same, info = layout_from_images(log, only_first)
    assert same is log and "no frame sees two boards" in info["note"]
    same, info = layout_from_images(dataclasses.replace(log, joints=None), detections)
    assert not info["estimated"] and "no still frame" in info["note"]
    known = {k: v for k, v in log.cam_extras.items() if k != "boards_layout"}
    _, info = layout_from_images(dataclasses.replace(log, cam_extras=known), detections)
    assert not info["estimated"] and "known" in info["note"]
