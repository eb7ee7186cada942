"""The seed paper's Table I in the reference cell: ten stops on a straight line, 20 mm apart,
nine repetitions; the distance between consecutive stops measured by the camera + IMU and
by the laser tracker (the ground truth, exactly as in the paper).

    compensate study table1 --out DIR [--repetitions 9] [--seed S] [--quick] [--estimator vio|pnp|both]
                            [--layout estimate|stated]
    python -m compensation.studies.table1 [same options]   (also writes benchmarks/results/table1.json)

The experiment
- One run of the bundled scenario ``paper_table1`` (KUKA KR 6 R900 class, the full cell:
  every error source on), whose program does the nine repetitions one after another
  (each repetition goes back to stop 1 and runs the line again): one true robot as in a
  lab session, a fresh repeatability displacement, tracker noise and camera/IMU noise at
  every visit. ``--seed`` replaces the run's noise seed (the true robot stays the lab's).
  The camera renders every frame of the run (``capture: all``; the VIO needs the motion
  between the stops) or only the dwells (``--capture dwell``, enough for the camera-only
  baseline). Frames are real renders through real detection (the edge-fit refiner): the
  corner-level fast path is not used.
- Stops: the robot's own encoder stream (joints/data.csv of the log) says when it is at
  rest; the tracker measures once per visit (measurements.csv, stamped on the same
  clock). A stop's camera poses are those of the frames taken while the joints are still,
  50 ms away from either end of the rest and within +-0.25 s of the tracker's measurement
  (the program's 0.5 s dwell; the 0.3 s settle before it is left out).
- Estimators: ``vio`` (compensation.vio.estimator.run_vio: camera + IMU, sliding window)
  gives T_world_imu at camera rate: the stop's poses are averaged (chordal mean rotation,
  mean translation) and taken to the tracker reflector with the nominal lever arm
  (flange -> IMU mount of imu0/sensor.yaml, flange -> reflector of nominal.yaml).
  ``pnp`` is the camera-only baseline: per frame, PnP on every detected tag corner of the
  known boards (compensation.vision.handeye.board_pose), averaged the same way, taken to the
  reflector with the nominal flange -> camera mount (cam0/sensor.yaml).
- The boards' layout: when the log states it as a survey (``boards_layout: {source: survey}``,
  the realistic cell's) or not at all, it is estimated from the still frames at the stops
  (compensation.vision.board_layout: the first board the datum, the survey a prior) and both
  estimators use the estimate (``--layout stated`` holds the boards at the log's layout). Held
  at a 0.5 mm / 0.05 deg survey, every 20 mm move read 0.17 mm off on average: a frame that
  sees both boards mixes the survey's errors into its pose, by a mix that changes along the line.
- The comparison is frame-free (REFERENCE_CELL.md): distances between consecutive stops of
  one repetition (stops 1-2, ..., 9-10: nine 20 mm moves), the tracker's against the
  estimator's. No registration between the two frames is needed.

Outputs in DIR
- ``table1.csv``: the paper's columns, one row per repetition (experiment 1..9) and the
  summary row ``Ave.``: real_distance_mm (the tracker's mean distance of the repetition's
  nine moves), measured_distance_mm (the estimator's mean), absolute_error_mm (the mean
  of the nine moves' |measured - real|, so that errors of opposite sign do not cancel:
  stricter than |mean measured - mean real|), error_percent (absolute error / real).
  With two estimators the file has the primary one (vio) and ``table1_<estimator>.csv``
  has each.
- ``moves.csv``: every move: repetition, from/to stop, tracker and estimator distances,
  error, the true distance (the simulator's noise-free positions) and frames averaged.
- ``table1.json``: options, figures per estimator (mean/RMS/max absolute error, signed
  mean), the tracker's own distance error against the truth (its noise floor), timings,
  the VIO's trajectory error against the log's ground truth (ATE/RPE, analysis.trajectory),
  and the command that reproduces it.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from collections.abc import Callable

import numpy as np
import pandas as pd

from robots.io import atomic_directory, atomic_write_csv, atomic_write_text
from robots.transforms import invert_transform, mean_pose
from trajectories.stops import find_stops, stop_index
from compensation.studies.table1_estimators import (extras_matrix, trajectory_error, detect_windows,
                                                   frames_inside, pnp_estimate, vio_estimate)
from compensation.vision.board_layout import layout_from_images, layout_held_reason

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "table1.json"
SCENARIO = "paper_table1"
ESTIMATORS = ("vio", "pnp")
TARGET_MEAN_ABS_MM = 0.10
PAPER_MEAN_ABS_MM = 0.53
QUICK = {"repetitions": 2, "stops": 4, "cell": "ideal"}  # a check of the chain, not a figure: the ideal cell
TABLE_COLUMNS = ("experiment", "real_distance_mm", "measured_distance_mm", "absolute_error_mm", "error_percent")


@dataclass
class Table1Options:
    repetitions: int = 9
    stops: int = 10
    seed: int | None = None                 # the run's noise seed (default: the scenario's)
    estimators: tuple = ("vio",)            # any of ESTIMATORS; the first is the table's
    capture: str | None = None              # all | dwell (default: all with vio, dwell for pnp only)
    refine: str = "edges"                   # detector of the pnp baseline (camera.detect_tags)
    margin_s: float = 0.05                  # kept away from either end of a rest
    half_window_s: float = 0.25             # around the tracker's measurement time
    keep_images: bool = False               # keep the rendered frames (about 0.6 MB each)
    quick: bool = False
    workers: int = 2
    cell: str = "scenario"                  # scenario (paper_table1's: the realistic cell) | ideal (issue 13)
    layout: str = "estimate"                # estimate (when the log states a survey or no layout) | stated

    @classmethod
    def quick_options(cls, **changes) -> "Table1Options":
        return cls(**{**QUICK, "quick": True, **changes})


# ------------------------------------------------------------------------------------
# the run


def table1_scenario(options: Table1Options):
    """The bundled paper_table1 scenario with the study's repetitions, stops, seed, capture."""
    from compensation.cell.scenario import load_scenario  # noqa: PLC0415
    sc = load_scenario(SCENARIO)
    sc = sc.replace()
    sc.poses.n = int(options.stops)
    sc.program.repetitions = int(options.repetitions)
    if options.seed is not None:
        sc.seed = int(options.seed)
    camera = dict(sc.camera or {})
    camera["capture"] = _capture(options)
    sc.camera = camera
    if options.cell == "ideal":  # every effect of the realistic cell off (docs/realistic_cell.md)
        from compensation.cell.realism import CellRealism  # noqa: PLC0415
        from compensation.cell.true_robot import ErrorSources  # noqa: PLC0415
        sc.realism = CellRealism()
        sc.sources = sc.sources.replace(**{k: False for k in ErrorSources.BEYOND_MODEL})
    return sc


def _capture(options: Table1Options) -> str:
    if options.capture is not None:
        return options.capture
    return "all" if "vio" in options.estimators else "dwell"


# ------------------------------------------------------------------------------------
# stops


def stop_windows(joint_stamps_ns: np.ndarray, q: np.ndarray, measurement_ns: np.ndarray, margin_s: float = 0.05,
                 half_window_s: float = 0.25) -> np.ndarray:
    """(M, 2) int64 stamps [start, end] of each measurement's averaging window: the rest
    (trajectories.stops.find_stops: still encoders) that contains the measurement, less
    margin_s at both ends, within +-half_window_s of the measurement. A measurement outside
    any rest is an error."""
    rests = find_stops(np.asarray(joint_stamps_ns, dtype=np.int64), q)  # the encoder counts do not change
    m = np.asarray(measurement_ns, dtype=np.int64)
    k = stop_index(m, rests)
    ok = k >= 0
    if not np.all(ok):
        i = int(np.nonzero(~ok)[0][0])
        raise ValueError(f"tracker measurement {i + 1} (stamp {m[i]}) is not taken while the robot is at rest")
    r = rests[k]
    margin, half = int(round(margin_s * 1e9)), int(round(half_window_s * 1e9))
    out = np.stack([np.maximum(r[:, 0] + margin, m - half), np.minimum(r[:, 1] - margin, m + half)], axis=1)
    if np.any(out[:, 1] <= out[:, 0]):
        i = int(np.nonzero(out[:, 1] <= out[:, 0])[0][0])
        raise ValueError(f"the rest around tracker measurement {i + 1} is shorter than twice the margin")
    return out


def average_stops(stamps_ns: np.ndarray, T: np.ndarray, windows_ns: np.ndarray, T_pose_point: np.ndarray,
                  valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per window: the mean pose of the samples inside it (chordal mean rotation, mean
    translation) taken to a point at T_pose_point (4 x 4 or a point (3,)): (M, 3) points
    (NaN where no sample), (M,) sample counts, (M,) RMS scatter of the per-sample points."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    lever = np.asarray(T_pose_point, dtype=float)
    p_lever = lever[:3, 3] if lever.shape == (4, 4) else lever
    ok = np.ones(len(stamps_ns), bool) if valid is None else np.asarray(valid, bool)
    points, counts, scatter = np.full((len(windows_ns), 3), np.nan), np.zeros(len(windows_ns), int), \
        np.full(len(windows_ns), np.nan)
    for k, (a, b) in enumerate(windows_ns):
        sel = ok & (stamps_ns >= a) & (stamps_ns <= b)
        counts[k] = int(sel.sum())
        if counts[k] == 0:
            continue
        Tk = T[sel]
        M = mean_pose(Tk)
        points[k] = M[:3, :3] @ p_lever + M[:3, 3]
        each = Tk[:, :3, :3] @ p_lever + Tk[:, :3, 3]
        scatter[k] = float(np.sqrt(np.mean(np.sum((each - each.mean(axis=0)) ** 2, axis=1))))
    return points, counts, scatter


# ------------------------------------------------------------------------------------
# the table


def moves_frame(repetition: np.ndarray, stop: np.ndarray, tracker_mm: np.ndarray, measured_mm: np.ndarray,
                truth_mm: np.ndarray | None = None, frames: np.ndarray | None = None) -> pd.DataFrame:
    """Consecutive-stop moves within each repetition: distances (mm) and errors."""
    rows = []
    for r in np.unique(repetition):
        idx = np.nonzero(repetition == r)[0]
        idx = idx[np.argsort(stop[idx], kind="stable")]
        for a, b in zip(idx[:-1], idx[1:]):
            if stop[b] != stop[a] + 1:
                continue
            d_trk = float(np.linalg.norm(tracker_mm[b] - tracker_mm[a]))
            d_est = float(np.linalg.norm(measured_mm[b] - measured_mm[a]))
            row = {"experiment": int(r) + 1, "from_stop": int(stop[a]) + 1, "to_stop": int(stop[b]) + 1,
                   "real_distance_mm": d_trk, "measured_distance_mm": d_est, "error_mm": d_est - d_trk,
                   "absolute_error_mm": abs(d_est - d_trk)}
            if truth_mm is not None:
                d_true = float(np.linalg.norm(truth_mm[b] - truth_mm[a]))
                row.update(true_distance_mm=d_true, tracker_error_mm=d_trk - d_true, measured_error_vs_truth_mm=d_est - d_true)
            if frames is not None:
                row.update(frames_from=int(frames[a]), frames_to=int(frames[b]))
            rows.append(row)
    return pd.DataFrame(rows)


def table_frame(moves: pd.DataFrame) -> pd.DataFrame:
    """The paper's Table I: one row per experiment (means of its moves) and ``Ave.``."""
    valid = moves.dropna(subset=["measured_distance_mm"])
    g = valid.groupby("experiment")
    t = pd.DataFrame({"real_distance_mm": g["real_distance_mm"].mean(),
                      "measured_distance_mm": g["measured_distance_mm"].mean(),
                      "absolute_error_mm": g["absolute_error_mm"].mean(),
                      "moves": g.size()}).reset_index()
    t["error_percent"] = 100.0 * t["absolute_error_mm"] / t["real_distance_mm"]
    ave = {"experiment": "Ave.", "real_distance_mm": valid["real_distance_mm"].mean(),
           "measured_distance_mm": valid["measured_distance_mm"].mean(),
           "absolute_error_mm": valid["absolute_error_mm"].mean(), "moves": int(len(valid))}
    ave["error_percent"] = 100.0 * ave["absolute_error_mm"] / ave["real_distance_mm"]
    t["experiment"] = t["experiment"].astype(str)
    t = pd.concat([t, pd.DataFrame([ave])], ignore_index=True)
    return t[["experiment", "real_distance_mm", "measured_distance_mm", "absolute_error_mm", "error_percent", "moves"]]


def format_table(table: pd.DataFrame, title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'No. of experiment':>17}  {'Real distance (mm)':>18}  {'Measured distance (mm)':>22}  "
                 f"{'Absolute error (mm)':>19}  {'Error (%)':>9}")
    for _, r in table.iterrows():
        lines.append(f"{r['experiment']:>17}  {r['real_distance_mm']:18.4f}  {r['measured_distance_mm']:22.4f}  "
                     f"{r['absolute_error_mm']:19.4f}  {r['error_percent']:9.3f}")
    return "\n".join(lines)


def figures(moves: pd.DataFrame) -> dict:
    v = moves.dropna(subset=["measured_distance_mm"])
    e = v["error_mm"].to_numpy()
    out = {"moves": int(len(v)), "moves_without_estimate": int(len(moves) - len(v)),
           "mean_abs_error_mm": float(np.mean(np.abs(e))) if len(e) else None,
           "rms_error_mm": float(np.sqrt(np.mean(e ** 2))) if len(e) else None,
           "max_abs_error_mm": float(np.max(np.abs(e))) if len(e) else None,
           "mean_error_mm": float(np.mean(e)) if len(e) else None,
           "abs_of_mean_difference_mm": float(abs(v["measured_distance_mm"].mean() - v["real_distance_mm"].mean()))
           if len(e) else None}
    if len(e):
        out["error_percent"] = 100.0 * out["mean_abs_error_mm"] / float(v["real_distance_mm"].mean())
        out["target_mean_abs_error_mm"] = TARGET_MEAN_ABS_MM
        out["meets_target"] = bool(out["mean_abs_error_mm"] <= TARGET_MEAN_ABS_MM)
    if "measured_error_vs_truth_mm" in v:
        t = v["measured_error_vs_truth_mm"].to_numpy()
        out["mean_abs_error_vs_truth_mm"] = float(np.mean(np.abs(t))) if len(t) else None
    return out


# ------------------------------------------------------------------------------------
# analysis of a run


@dataclass
class Table1Result:
    tables: dict                      # estimator -> table DataFrame
    moves: dict                       # estimator -> moves DataFrame
    figures: dict                     # estimator -> figures dict
    info: dict = field(default_factory=dict)
    trajectories: dict = field(default_factory=dict)  # estimator -> (stamps_ns, T (N, 4, 4), what)


@dataclass
class _Visits:
    """The run's tracker visits: which stop and repetition, the averaging windows, positions."""

    log: object                       # the EuRoC log (compensation.io.euroc.EurocLog)
    stop: np.ndarray                  # (M,) stop index of each visit
    repetition: np.ndarray            # (M,)
    windows: np.ndarray               # (M, 2) ns
    tracker_mm: np.ndarray            # (M, 3)
    truth_mm: np.ndarray | None       # (M, 3) noise-free, when the run has them
    p_reflector: np.ndarray           # flange -> reflector, nominal


def read_visits(run_dir: Path, options: Table1Options) -> _Visits:
    """The log, the tracker's measurements (the tool reflector's), the stops' windows."""
    from compensation.io.euroc import read_euroc  # noqa: PLC0415
    from compensation.io.measurements import read_measurements  # noqa: PLC0415
    from robots.description import load_robot  # noqa: PLC0415
    log = read_euroc(run_dir)
    if log.joints is None:
        raise ValueError(f"{run_dir}: the log has no joints stream: the stops cannot be found")
    meas = read_measurements(run_dir / "measurements.csv")
    if meas.t is None or meas.id is None:
        raise ValueError(f"{run_dir}/measurements.csv: needs the id and t_s columns (which stop, when)")
    if meas.named_targets:
        meas = meas.subset(meas.target_labels() == "tool")
    stop = np.asarray(meas.id, dtype=int)
    # the tracker and the encoders share the controller clock, which starts with the run
    t_meas_ns = log.joints.stamp_ns[0] + np.round(np.asarray(meas.t) * 1e9).astype(np.int64)
    windows = stop_windows(log.joints.stamp_ns, log.joints.q, t_meas_ns, options.margin_s, options.half_window_s)
    truth_mm = None
    if (run_dir / "truth_positions.csv").exists():
        tr = read_measurements(run_dir / "truth_positions.csv")
        if tr.named_targets:
            tr = tr.subset(tr.target_labels() == "tool")
        if len(tr) == len(meas):
            truth_mm = tr.p * 1e3
    return _Visits(log=log, stop=stop, repetition=np.cumsum(stop == stop[0]) - 1, windows=windows,
                   tracker_mm=meas.p * 1e3, truth_mm=truth_mm,
                   p_reflector=load_robot(run_dir / "nominal.yaml").tool[:3, 3])


def _run_info(run_dir: Path, v: _Visits, options: Table1Options) -> dict:
    info = {"run_dir": str(run_dir), "visits": int(len(v.stop)), "repetitions": int(v.repetition.max() + 1),
            "stops": int(v.stop.max() + 1), "frames_in_log": int(len(v.log.image_paths)),
            "capture": v.log.cam_extras.get("capture", "unknown"),
            "window_s": {"margin": options.margin_s, "half_window": options.half_window_s},
            "stop_source": "encoder stream at rest (joints/data.csv), around the tracker's measurement time",
            "camera_path": f"rendered frames, real detection (camera.detect_tags, refine={options.refine})",
            "lever_arm": "nominal: flange -> reflector (nominal.yaml tool), flange -> camera / IMU mounts"}
    if v.truth_mm is not None:
        tracker_only = moves_frame(v.repetition, v.stop, v.tracker_mm, v.truth_mm, v.truth_mm)
        e = tracker_only["error_mm"].to_numpy()
        info["tracker_vs_truth"] = {"mean_abs_error_mm": float(np.mean(np.abs(e))),
                                    "rms_error_mm": float(np.sqrt(np.mean(e ** 2)))}
    return info


def _detect(run_dir: Path, v: _Visits, estimators, options: Table1Options, info: dict, progress) -> list | None:
    """Detections of every frame (the VIO's front end, shared with the baseline), or of the
    stops' frames when the layout is estimated for the baseline alone; None: PnP detects."""
    detections = None
    if "vio" in estimators:  # the VIO detects every frame: once, shared with the baseline
        from compensation.vision.frontend import FrontendOptions, detect_log  # noqa: PLC0415
        detections, det_stats = detect_log(v.log, FrontendOptions(refine=options.refine), cache_dir=run_dir,
                                           progress=progress)
        info["detection"] = _jsonable(det_stats)
    if _estimates_layout(v.log, options) and detections is None:
        detections = detect_windows(v.log, v.windows, options.refine, options.workers, progress)
    return detections


def _estimates_layout(log, options: Table1Options) -> bool:
    return options.layout == "estimate" and layout_held_reason(log) is None


def _lever(T_flange_sensor: np.ndarray, p_reflector: np.ndarray) -> np.ndarray:
    """The reflector in the sensor's frame (the nominal lever arm)."""
    Ti = invert_transform(T_flange_sensor)
    return Ti[:3, :3] @ p_reflector + Ti[:3, 3]


def _run_estimator(name: str, log, v: _Visits, detections, options: Table1Options, progress) -> tuple:
    """One estimator's stop points: (points (M, 3) m, counts, scatter, figures extra, trajectory)."""
    if name == "pnp":
        est = pnp_estimate(log, v.windows, options.refine, options.workers, progress, detections)
        lever = _lever(extras_matrix(log.cam_extras, "T_flange_cam", "cam0/sensor.yaml"), v.p_reflector)
        pts, counts, scatter = average_stops(est["stamps_ns"], est["T_world_cam"], v.windows, lever)
        extra = {"frames_tried": est["frames_tried"], "frames_solved": int(len(est["frames"])),
                 "mean_tags_per_frame": float(np.mean(est["n_tags"])) if len(est["n_tags"]) else 0.0,
                 "mean_rms_px": float(np.mean(est["rms_px"])) if len(est["rms_px"]) else None,
                 "seconds": est["seconds"],
                 "label": "camera-only baseline: per-frame board PnP, averaged at the stops"}
        return pts, counts, scatter, extra, (est["stamps_ns"], est["T_world_cam"],
                                             "T_world_cam (camera), per-frame board PnP")
    est = vio_estimate(log, progress, detections=detections)
    ok = est["valid"]
    lever = _lever(extras_matrix(log.imu_extras, "T_flange_imu", "imu0/sensor.yaml"), v.p_reflector)
    pts, counts, scatter = average_stops(est["stamps_ns"], est["T_world_imu"], v.windows, lever, ok)
    res = est["result"]
    extra = {"seconds": est["seconds"], "poses": int(len(est["stamps_ns"])), "poses_valid": int(np.sum(ok)),
             "label": "camera + IMU (compensation.vio.estimator.run_vio), averaged at the stops",
             "time_offset_s": _float(getattr(res, "time_offset_s", None)),
             "summary": _jsonable(getattr(res, "summary", {}))}
    extra.update(trajectory_error(log, est))
    return pts, counts, scatter, extra, (est["stamps_ns"][ok], est["T_world_imu"][ok], "T_world_imu (IMU body), VIO")


def analyse_run(run_dir: str | Path, estimators=("vio",), options: Table1Options | None = None,
                progress: Callable[[str], None] | None = None) -> Table1Result:
    """Table I from a run directory (tracker measurements.csv, nominal.yaml and the EuRoC
    log, as ``compensate simulate`` writes them; truth_positions.csv is used when present)."""
    options = options or Table1Options()
    say = progress or (lambda _m: None)
    run_dir = Path(run_dir)
    for name in estimators:
        if name not in ESTIMATORS:
            raise ValueError(f"unknown estimator '{name}' (one of {', '.join(ESTIMATORS)})")
    v = read_visits(run_dir, options)
    info = _run_info(run_dir, v, options)
    detections = _detect(run_dir, v, estimators, options, info, progress)
    log = v.log
    if _estimates_layout(log, options):
        log, info["board_layout"] = layout_from_images(log, detections, frames_inside(log.cam_stamps_ns, v.windows),
                                                       say)
    tables, all_moves, figs, trajectories = {}, {}, {}, {}
    for name in estimators:
        say(f"table1: estimator {name}")
        pts, counts, scatter, extra, trajectories[name] = _run_estimator(name, log, v, detections, options, progress)
        moves = moves_frame(v.repetition, v.stop, v.tracker_mm, pts * 1e3, v.truth_mm, counts)
        all_moves[name] = moves
        tables[name] = table_frame(moves)
        figs[name] = {**figures(moves), **extra,
                      "frames_per_stop": {"min": int(counts.min()), "mean": float(counts.mean()),
                                          "max": int(counts.max())},
                      "stop_scatter_mm": {"mean": float(np.nanmean(scatter) * 1e3) if np.any(np.isfinite(scatter))
                                          else None}}
    return Table1Result(tables=tables, moves=all_moves, figures=figs, info=info, trajectories=trajectories)


def _float(v):
    try:
        return None if v is None else float(v)
    except (TypeError, ValueError):
        return None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist()) if obj.size <= 64 else f"array {obj.shape}"
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, (int, str, bool)) or obj is None:
        return obj
    return str(obj)


# ------------------------------------------------------------------------------------
# the study


def run_study(out_dir: str | Path, options: Table1Options | None = None, run_dir: str | Path | None = None,
              progress: Callable[[str], None] | None = None, command: str | None = None) -> dict:
    """Simulate the experiment (unless run_dir gives an existing run), analyse it with each
    estimator, write DIR/table1.csv, moves.csv, table1.json; returns the JSON dict."""
    from compensation.cell.run import simulate_run  # noqa: PLC0415
    options = options or Table1Options()
    say = progress or (lambda _m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    timings = {}
    if run_dir is None:
        run_dir = out / "run"
        sc = table1_scenario(options)
        say(f"table1: simulating {SCENARIO}: {options.stops} stops x {options.repetitions} repetitions, "
            f"seed {sc.seed}, camera capture '{sc.camera['capture']}'")
        t0 = time.perf_counter()
        simulate_run(sc, run_dir, progress=say)
        timings["simulate_s"] = time.perf_counter() - t0
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    result = analyse_run(run_dir, options.estimators, options, say)
    timings["analyse_s"] = time.perf_counter() - t0
    primary = options.estimators[0]
    timings["total_s"] = time.perf_counter() - start
    if not options.keep_images and (run_dir / "cam0" / "data").exists() and run_dir == out / "run":
        shutil.rmtree(run_dir / "cam0" / "data", ignore_errors=True)
        result.info["images"] = "deleted after the analysis (--keep-images keeps them)"
    report = {
        "study": "table1", "paper": {"mean_abs_error_mm": PAPER_MEAN_ABS_MM, "error_percent": 2.65},
        "target_mean_abs_error_mm": TARGET_MEAN_ABS_MM, "primary_estimator": primary,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(options).items()},
        "command": command or _command(options), "info": result.info, "timings": timings,
        "estimators": {name: {"figures": result.figures[name],
                              "table": _jsonable(result.tables[name].to_dict(orient="records"))}
                       for name in options.estimators},
        "row_definition": "one row per repetition: means of its consecutive-stop moves; absolute error = mean of "
                          "|measured - real| over the moves (not |mean measured - mean real|)",
        "frame_free": "distances between consecutive stops: no registration of the estimator's frame to the tracker's",
    }
    with atomic_directory(out, command="compensate study table1") as stage:  # the whole set, or the old one
        for name in options.estimators:
            atomic_write_csv(result.tables[name][list(TABLE_COLUMNS)], stage / f"table1_{name}.csv",
                             float_format="%.6f")
            atomic_write_csv(result.moves[name], stage / f"moves_{name}.csv", float_format="%.6f")
        for name, (stamps, T, what) in result.trajectories.items():
            from compensation.io.tum import write_tum  # noqa: PLC0415
            write_tum(stage / f"trajectory_{name}.tum", np.asarray(stamps, dtype=np.int64) * 1e-9, T,
                      comments=[f"{what}; t: s since 1970 ({'camera' if name == 'pnp' else 'IMU'} clock)"])
        atomic_write_csv(result.tables[primary][list(TABLE_COLUMNS)], stage / "table1.csv", float_format="%.6f")
        atomic_write_csv(result.moves[primary], stage / "moves.csv", float_format="%.6f")
        atomic_write_text(stage / "table1.json", json.dumps(_jsonable(report), indent=2) + "\n")
    return report


def _command(options: Table1Options) -> str:
    parts = ["compensate study table1 --out DIR"]
    if options.quick:
        parts.append("--quick")
    else:
        if options.repetitions != 9:
            parts.append(f"--repetitions {options.repetitions}")
        if options.stops != 10:
            parts.append(f"--stops {options.stops}")
    if options.seed is not None:
        parts.append(f"--seed {options.seed}")
    est = options.estimators
    parts.append(f"--estimator {'both' if set(est) == set(ESTIMATORS) else est[0]}")
    if options.capture is not None:
        parts.append(f"--capture {options.capture}")
    if options.layout != "estimate":
        parts.append(f"--layout {options.layout}")
    return " ".join(parts)


def report_text(report: dict, tables: dict | None = None) -> str:
    """The printed summary: each estimator's table and its mean absolute error."""
    lines = []
    for name, est in report["estimators"].items():
        table = pd.DataFrame(est["table"]) if tables is None else tables[name]
        f = est["figures"]
        lines.append(format_table(table, f"Table I ({name}: {f.get('label', '')})"))
        if f.get("mean_abs_error_mm") is not None:
            lines.append(f"  mean absolute error {f['mean_abs_error_mm']:.4f} mm over {f['moves']} moves "
                         f"(RMS {f['rms_error_mm']:.4f}, max {f['max_abs_error_mm']:.4f}; target <= "
                         f"{TARGET_MEAN_ABS_MM} mm: {'met' if f['meets_target'] else 'NOT met'}; paper "
                         f"{PAPER_MEAN_ABS_MM} mm)")
        lines.append("")
    tv = report["info"].get("tracker_vs_truth")
    if tv:
        lines.append(f"tracker against the truth (its own noise): mean absolute {tv['mean_abs_error_mm']:.4f} mm")
    lines.append(f"time: {report['timings']['total_s']:.0f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse  # noqa: PLC0415
    import tempfile  # noqa: PLC0415
    p = argparse.ArgumentParser(description="The paper's Table I in the reference cell")
    p.add_argument("--out", default=None)
    p.add_argument("--repetitions", type=int, default=9)
    p.add_argument("--stops", type=int, default=10)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--estimator", choices=("vio", "pnp", "both"), default="both")
    p.add_argument("--capture", choices=("all", "dwell"), default=None)
    p.add_argument("--run", default=None, help="analyse this existing run directory instead of simulating")
    p.add_argument("--keep-images", action="store_true")
    p.add_argument("--layout", choices=("estimate", "stated"), default="estimate")
    a = p.parse_args(argv)
    est = ESTIMATORS if a.estimator == "both" else (a.estimator,)
    common = dict(seed=a.seed, estimators=est, capture=a.capture, keep_images=a.keep_images, layout=a.layout)
    opts = Table1Options.quick_options(**common) if a.quick else \
        Table1Options(repetitions=a.repetitions, stops=a.stops, **common)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="table1-"))
    command = "python -m compensation.studies.table1 " + " ".join(argv if argv is not None else sys.argv[1:])
    report = run_study(out, opts, run_dir=a.run, progress=print, command=command)
    print(report_text(report))
    if not a.quick:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(RESULTS, json.dumps(_jsonable(report), indent=2) + "\n")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
