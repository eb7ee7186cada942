"""Visual-inertial estimator benchmark: back-end speed as a multiple of real time, and tag
detection time per frame.

    python benchmarks/vio.py [--log DIR] [--also-log DIR ...] [--repeat 5] [--out FILE]

On one core (OPENBLAS_NUM_THREADS=1 set below before numpy is imported: the window's dense
solves are ~100 x 100, threaded BLAS only adds overhead and makes timings swing on a shared
machine; OpenCV pinned to one thread), for a 100 Hz camera and a 200 Hz IMU:
- detection (compensation.vision.frontend / camera.detect_tags with the edge refiner, no
  bias correction): ms per frame on one core, excluded from the real-time target; the
  pooled front end with every frame searched in full and with its default tracking;
- the back end (compensation.vio.estimator.run_vio with the detections given: corner
  observations, preintegration, the sliding-window solves, marginalisation, covariances,
  flags): ms per frame (process time, best of --repeat warm runs: the compiled kernels'
  compile time excluded, see benchmarks/camera_path.py for it) and the real-time factor
  log seconds / back-end seconds (target: at least 5);
- the baseline, in the same run: the same estimator with every factor re-linearised at
  every iteration and one solve per frame (plain Gauss-Newton as VINS-Mono runs it);
  the ratio is the speed-up of the fluid re-linearisation and the batched solves, and
  both estimates are compared (they must agree well inside their uncertainty).
The log: --log DIR (any EuRoC log with boards), or by default the short reference-cell log
of tests/test_vio.py rendered into a temporary directory (~20 s). Results go to
benchmarks/results/vio.txt.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from benchmarks._bench import Report  # noqa: E402

from compensation.vision.camera import detect_tags  # noqa: E402
from compensation.io.euroc import read_euroc  # noqa: E402
from compensation.vio.estimator import run_vio  # noqa: E402
from compensation.vio.options import VioOptions  # noqa: E402
from compensation.vision.frontend import FrontendOptions, detect_log  # noqa: E402
from robots.transforms import matrix_to_rotvec  # noqa: E402

# the short log of tests/test_vio.py: 3.2 s, three stops with rotations about every axis
SCENARIO = {
    "name": "vio_bench", "robot": "kuka_kr6_r900", "seed": 7, "errors": {"seed": 6},
    "tool": {"xyz_mm": [60, 40, 100], "rpy_deg": [0, 0, 0]},
    "poses": {"kind": "file", "path": "poses.csv"},
    "program": {"dwell_s": 0.3, "settle_s": 0.1, "speed": 0.3, "lead_in_s": 0.8, "tail_s": 0.3, "repetitions": 1},
    "camera": {"model": {}, "mount": {"xyz_mm": [0, 80, 50], "rpy_deg": [0, 0, 0]}, "capture": "all"},
    "imu": {"model": {}, "mount": {"xyz_mm": [0, 60, 20], "rpy_deg": [0, 0, 0]}},
    "boards": "default",
}
POSES = "q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n10,-90,100,0,70,0\n14,-87,97,8,62,10\n6,-92,103,-8,76,-10\n"


def _make_log(tmp: Path) -> Path:
    from compensation.cell.scenario import load_scenario  # noqa: PLC0415
    from compensation.cell.run import simulate_run  # noqa: PLC0415
    (tmp / "poses.csv").write_text(POSES)
    (tmp / "scenario.yaml").write_text(yaml.safe_dump(SCENARIO))
    simulate_run(load_scenario(tmp / "scenario.yaml"), tmp / "log")
    return tmp / "log"


def _backend(log, detections, options, repeat: int):
    """(best process time of ``repeat`` warm runs, the result): one run first, untimed, compiles
    (or loads from the numba cache) the kernels of compensation/vio/kernels.py, window_kernels.py
    and robots/so3_kernels.py."""
    res = run_vio(log, options, detections=detections)
    best = np.inf
    for _ in range(repeat):
        c0 = time.process_time()
        res = run_vio(log, options, detections=detections)
        best = min(best, time.process_time() - c0)
    return best, res


def _errors(log, res) -> dict:
    out = {"time_offset_ms": res.time_offset_s * 1e3, "time_offset_std_ms": res.time_offset_std_s * 1e3,
           "extrinsic_mm": (res.T_imu_cam[:3, 3] * 1e3).tolist(), "extrinsic_std_mm": (res.extrinsic_std[0] * 1e3).tolist()}
    out["extrinsic_error_mm"] = ((res.T_imu_cam[:3, 3] - log.T_imu_cam[:3, 3]) * 1e3).tolist()
    out["extrinsic_rotation_error_deg"] = np.rad2deg(matrix_to_rotvec(log.T_imu_cam[:3, :3].T @ res.T_imu_cam[:3, :3])).tolist()
    tt = log.cam_extras.get("time_offset_truth") if isinstance(log.cam_extras, dict) else None
    if isinstance(tt, dict):
        out["time_offset_error_ms"] = (res.time_offset_s - float(tt["timeshift_cam_imu_s"])) * 1e3
    from compensation.vio.report import ground_truth_metrics  # noqa: PLC0415
    gt = ground_truth_metrics(log, res)
    if gt is not None:
        out["ate_mm"] = gt["ate"]["rmse"] * 1e3
        out["rpe_mm"] = gt["rpe_translation"]["rmse"] * 1e3
    return out


def _time_detection(log, n: int, frames: int, say) -> list:
    """Detection on one core (median over ``frames`` frames), then the pooled pass the
    estimator uses; returns its detections."""
    # detection: one core, then the pooled pass the estimator uses
    k = np.linspace(0, n - 1, min(frames, n)).astype(int)
    per, tags = [], []
    for i in k:
        img = log.image(int(i))
        t0 = time.perf_counter()
        d = detect_tags(log.camera, img)
        per.append(time.perf_counter() - t0)
        tags.append(len(d))
    say("detection (camera.detect_tags, edge refiner; excluded from the real-time target)")
    say(f"  one core        {np.median(per) * 1e3:7.2f} ms a frame (median of {len(k)}), "
        f"{np.mean(tags):.1f} tags a frame")
    detections, stats = detect_log(log, FrontendOptions(workers=2, tracking=False))
    say(f"  2 workers       {stats['seconds'] / n * 1e3:7.2f} ms a frame wall ({n / stats['seconds']:.0f} frames/s, "
        f"image reading included; every frame searched in full: the back end below runs on these)")
    _, stats = detect_log(log, FrontendOptions(workers=2))
    say(f"  2 workers       {stats['seconds'] / n * 1e3:7.2f} ms a frame wall ({n / stats['seconds']:.0f} frames/s, "
        f"tags tracked between full searches: the front end's default)")
    say()
    try:  # the detection pool's idle workers out of the way of the timings
        from joblib.externals.loky import get_reusable_executor  # noqa: PLC0415
        get_reusable_executor().shutdown(wait=True)
    except Exception:  # noqa: BLE001
        pass
    return detections


def _say_estimates(say, log, res, res_b):
    """The estimates of ours and of the baseline side by side (they must agree well inside their
    uncertainty), and the tilt choice."""
    say("estimates (ours | baseline)")
    e, eb = _errors(log, res), _errors(log, res_b)
    for key in ("ate_mm", "rpe_mm", "time_offset_error_ms", "time_offset_std_ms"):
        if key in e:
            say(f"  {key:22s} {e[key]:10.5f} | {eb[key]:10.5f}")
    say(f"  {'extrinsic_error_mm':22s} {np.round(e['extrinsic_error_mm'], 3).tolist()} | "
        f"{np.round(eb['extrinsic_error_mm'], 3).tolist()}")
    say(f"  {'extrinsic_std_mm':22s} {np.round(e['extrinsic_std_mm'], 3).tolist()} | "
        f"{np.round(eb['extrinsic_std_mm'], 3).tolist()}")
    say(f"  {'extrinsic_rot_err_deg':22s} {np.round(e['extrinsic_rotation_error_deg'], 4).tolist()} | "
        f"{np.round(eb['extrinsic_rotation_error_deg'], 4).tolist()}")
    s = res.summary
    say(f"  tracking: {s['tags_per_frame']['mean']:.1f} tags a frame, reprojection rms {s['reprojection_rms_px']:.4f} px, "
        f"{s['frames_supported']}/{s['frames']} frames supported, {s['iterations']['mean']:.2f} LM iterations a solve")
    tc = s.get("tilt_choice", {})
    if "statistic" in tc:
        say(f"  boards' tilt tested at {tc['decided_at_s']:.2f} s: {tc['tilt_deg']:.3f} +- {tc['tilt_std_deg']:.3f} deg, "
            f"chi-square {tc['statistic']:.2f} against {tc['limit']:.2f}: {'estimated' if tc['estimated'] else 'held level'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", help="EuRoC log directory (default: render the short reference-cell log)")
    ap.add_argument("--repeat", type=int, default=5, help="best of this many back-end runs (the machine is shared)")
    ap.add_argument("--detect-frames", type=int, default=60, help="frames timed for detection on one core")
    ap.add_argument("--also-log", action="append", default=[], metavar="DIR",
                    help="another log timed with the default options (back end only), e.g. a paper_table1 run")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "vio.txt"))
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    report = Report()
    say = report.say

    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(args.log) if args.log else _make_log(Path(tmp))
        log = read_euroc(log_dir)
        n = len(log.cam_stamps_ns)
        span = float(log.cam_times_s[-1] - log.cam_times_s[0])
        load = os.getloadavg()
        say(f"# VIO benchmark (x86_64, python {platform.python_version()}, OpenCV {cv2.__version__}, one thread, "
            f"OPENBLAS_NUM_THREADS=1)")
        say(f"# log: {'given: ' + str(log_dir) if args.log else 'short reference-cell log (tests/test_vio.py)'}: "
            f"{n} frames at {log.camera.rate_hz:g} Hz over {span:.2f} s, IMU {log.imu_model.rate_hz:g} Hz; "
            f"machine load average at start {load[0]:.1f} (2 cores, shared)")
        say()
        detections = _time_detection(log, n, args.detect_frames, say)
        options = VioOptions()
        baseline = VioOptions(relinearize_m=0.0, relinearize_rad=0.0, frames_per_solve=1)
        t_ours, res = _backend(log, detections, options, args.repeat)
        t_base, res_b = _backend(log, detections, baseline, max(1, args.repeat // 2))
        load_end = os.getloadavg()
        say("back end (run_vio with the detections given), process time, best of warm runs (kernel compile time "
            "excluded)")
        say(f"  ours            {t_ours / n * 1e3:7.3f} ms a frame   {span / t_ours:6.1f}x real time   "
            f"(window {options.window}, {options.frames_per_solve} frames a solve, fluid re-linearisation)")
        say(f"  baseline        {t_base / n * 1e3:7.3f} ms a frame   {span / t_base:6.1f}x real time   "
            f"(every factor re-linearised every iteration, a solve per frame)")
        say(f"  ratio ours / baseline: {t_base / t_ours:.1f}x faster; target >= 5x real time: "
            f"{'met' if span / t_ours >= 5 else 'NOT met'} (load average at the end {load_end[0]:.1f}; "
            "other jobs on the 2 cores slow both alike)")
        say()
        _say_estimates(say, log, res, res_b)
    for extra in args.also_log:
        log = read_euroc(extra)
        n = len(log.cam_stamps_ns)
        span = float(log.cam_times_s[-1] - log.cam_times_s[0])
        detections, stats = detect_log(log, FrontendOptions(workers=2), cache_dir=extra)
        t_ours, res = _backend(log, detections, VioOptions(), max(1, args.repeat // 2))
        e = _errors(log, res)
        say()
        what = extra
        sc = Path(extra) / "scenario.yaml"
        if sc.exists():   # a reference-cell run: name the scenario, not the temporary path
            d = yaml.safe_load(sc.read_text())
            what = f"scenario {d.get('name')} ({d.get('program', {}).get('repetitions', 1)} repetitions)"
        say(f"# also: {what}: {n} frames over {span:.1f} s (load average {os.getloadavg()[0]:.1f})")
        say(f"  back end        {t_ours / n * 1e3:7.3f} ms a frame   {span / t_ours:6.1f}x real time")
        say(f"  ATE {e.get('ate_mm', float('nan')):.4f} mm, RPE {e.get('rpe_mm', float('nan')):.4f} mm a frame, "
            f"td error {e.get('time_offset_error_ms', float('nan')):.4f} ms (std {e['time_offset_std_ms']:.4f}), "
            f"extrinsic error {np.round(e['extrinsic_error_mm'], 3).tolist()} mm "
            f"(std {np.round(e['extrinsic_std_mm'], 3).tolist()})")
    report.write(Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
