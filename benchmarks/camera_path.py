"""The camera path in real time (issue 17): tag detection and the VIO back end, per frame,
against the code of a baseline commit measured in the same run.

    python benchmarks/camera_path.py [--log DIR] [--baseline main] [--repeat 3] [--path-frames 120] [--out FILE]

On one core (OPENBLAS_NUM_THREADS=1 before numpy, OpenCV one thread), for a 100 Hz camera
and a 200 Hz IMU:
- the baseline: the tree of ``--baseline`` (a commit or branch, default main) exported with
  ``git archive`` into a temporary directory; its back end runs in a child process of this
  run, alternating with ours (the same log, detections and options); its camera.py is
  imported into this process beside ours and timed in turns with ours frame by frame;
- the back end (compensation.vio.estimator.run_vio with the detections given), process
  time, best of --repeat, ours vs the baseline's, and the estimates of both (they must agree
  within float noise); warm runs: the compile time of the compiled kernels (numba:
  compensation/vio/kernels.py, window_kernels.py, robots/so3_kernels.py) is excluded from these figures and printed on its own
  line, measured in a child process on an empty numba cache (NUMBA_CACHE_DIR: the process
  time of the first run_vio less a second one's);
- detection on 1280 x 1024 frames, ms of process time a frame (the CPU this process spent:
  other sessions' load slows it less than the wall clock; mean over consecutive frames, best of two
  passes): ``camera.detect_tags`` (the full search, edge refiner), ``vision.tracking.TagTracker`` (the front end's default)
  (tags followed from their predicted corners; a full search every 10 frames and on loss),
  and the baseline's detect_tags; on the VIO log's frames (the ones the back end runs on) and
  on a rendered path of two 6 x 4 boards at 0.6-0.9 m (benchmarks/cell.py's), where the
  corners of all three are compared with the projected truth, and the tracked corners with
  the full search's;
- the whole path (detection + back end) a frame, and the goal lines of issue 17.
The log: --log DIR, or the short reference-cell log of benchmarks/vio.py rendered into a
temporary directory (~20 s). Results go to benchmarks/results/camera_path.txt.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from benchmarks._bench import Report  # noqa: E402

from compensation.io.euroc import read_euroc  # noqa: E402
from compensation.vio.estimator import run_vio  # noqa: E402
from compensation.vio.options import VioOptions  # noqa: E402
from compensation.vision.camera import detect_tags  # noqa: E402
from compensation.vision.frontend import load_detections, save_detections  # noqa: E402
from compensation.vision.tracking import TagTracker  # noqa: E402

GOAL_BACKEND_MS, GOAL_DETECT_MS, GOAL_PATH_MS = 1.0, 3.5, 5.0

# run in the child with the baseline tree first on sys.path: the same measurements with its code
_CHILD = r"""
import os, sys, json, time
for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[v] = "1"
sys.path.insert(0, sys.argv[1])
import cv2, numpy as np
cv2.setNumThreads(1)
task, args = sys.argv[2], json.loads(sys.argv[3])
from compensation.io.euroc import read_euroc
from compensation.vision.camera import detect_tags
import compensation
assert os.path.realpath(compensation.__file__).startswith(os.path.realpath(sys.argv[1])), compensation.__file__
if task == "backend":   # the only task
    from compensation.vio.estimator import run_vio   # default options: any commit's layout
    from compensation.vision.frontend import load_detections
    log = read_euroc(args["log"])
    det = load_detections(args["detections"])
    best = float("inf")
    for _ in range(args["repeat"]):
        c0 = time.process_time()
        res = run_vio(log, None, detections=det)
        best = min(best, time.process_time() - c0)
    np.save(args["out"], res.T_world_cam)
    from benchmarks.vio import _errors
    print(json.dumps({"seconds": best, "errors": _errors(log, res)}))
"""


_COLD = r"""
import os, sys, json, time
for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[v] = "1"
sys.path.insert(0, sys.argv[1])
from compensation.io.euroc import read_euroc
from compensation.vio.estimator import run_vio
from compensation.vision.frontend import load_detections
log, det = read_euroc(sys.argv[2]), load_detections(sys.argv[3])
out = []
for _ in range(2):
    t0 = time.process_time()
    run_vio(log, None, detections=det)
    out.append(time.process_time() - t0)
print(json.dumps(out))
"""


def _cold_compile(tmp: Path, log_dir: Path) -> float:
    """CPU seconds the compiled kernels take to compile on an empty cache: run_vio's first run
    less its second (process time), in a child process whose numba cache (NUMBA_CACHE_DIR)
    starts empty."""
    cache = tmp / "numba_cache"
    cache.mkdir(exist_ok=True)
    r = subprocess.run([sys.executable, "-c", _COLD, str(ROOT), str(log_dir), str(tmp / "det.npz")],
                       capture_output=True, text=True, env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    if r.returncode != 0:
        raise RuntimeError(f"cold-compile child failed: {r.stderr[-2000:]}")
    first, second = json.loads(r.stdout.strip().splitlines()[-1])
    return first - second


def _child(base: Path, task: str, args: dict) -> dict:
    r = subprocess.run([sys.executable, "-c", _CHILD, str(base), task, json.dumps(args)], capture_output=True,
                       text=True, cwd=str(base), env={**os.environ, "PYTHONPATH": str(base)})
    if r.returncode != 0:
        raise RuntimeError(f"baseline child failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _export(ref: str, dest: Path) -> str:
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", ref], capture_output=True, text=True,
                            check=True).stdout.strip()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], capture_output=True, check=True).stdout
    dest.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return commit


def _base_module(base: Path, name: str):
    """The baseline tree's module ``name`` imported into this process beside ours: our
    compensation / robots packages set aside while it imports (its own imports bind to the
    baseline's modules), then put back. For modules without imports inside functions
    (camera.py: those would resolve to ours when called)."""
    def ours(k):
        return k.split(".")[0] in ("compensation", "robots")
    saved = {k: v for k, v in sys.modules.items() if ours(k)}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(base))
    try:
        mod = importlib.import_module(name)
    finally:
        sys.path.remove(str(base))
        for k in [k for k in sys.modules if ours(k)]:
            del sys.modules[k]
        sys.modules.update(saved)
    assert Path(mod.__file__).resolve().is_relative_to(base.resolve()), mod.__file__
    return mod


def _detect_paired(camera, frames, base_detect, passes: int = 2):
    """Our full search, our tracker and the baseline's detect_tags timed frame by frame in
    turns (the order rotates), so that the machine's load falls on all three alike. Best pass
    of each: ((full, tracked, baseline) s/frame, their detections, the tracker's stats)."""
    best = np.full(3, np.inf)
    for _ in range(passes):
        tr = TagTracker(camera)
        spent = np.zeros(3)
        dets = ([], [], [])
        fns = (lambda im: detect_tags(camera, im), tr.detect, lambda im: base_detect(camera, im))
        for k, im in enumerate(frames):
            for which in np.roll(np.arange(3), k % 3):
                t0 = time.process_time()
                dets[which].append(fns[which](im))
                spent[which] += time.process_time() - t0
        best = np.minimum(best, spent / len(frames))
    return best, dets, tr.stats


def _compare(a: list[dict], b: list[dict]) -> tuple[int, int, float, float]:
    """(tags in a, tags of a missing from b, max and rms |a - b| px over the corners of the tags in both)."""
    n = miss = 0
    d = [np.zeros(0)]
    for da, db in zip(a, b):
        n += len(da)
        miss += len(set(da) - set(db))
        d += [np.linalg.norm(np.asarray(da[i]) - np.asarray(db[i]), axis=-1) for i in set(da) & set(db)]
    d = np.concatenate(d)
    return n, miss, float(d.max()) if d.size else 0.0, float(np.sqrt(np.mean(d ** 2))) if d.size else 0.0


def _truth_errors(camera, dets: list[dict], poses, boards) -> np.ndarray:
    from compensation.cell import corner_truth  # noqa: PLC0415
    e = [corner_truth.corner_errors(d, corner_truth.truth_corners(camera, T, boards))[1] for d, T in zip(dets, poses)]
    return np.linalg.norm(np.concatenate(e).reshape(-1, 2), axis=1)


def _acc(e: np.ndarray) -> str:
    return f"rms {np.sqrt(np.mean(e ** 2)):.4f}, p95 {np.percentile(e, 95):.4f}, max {e.max():.4f} ({e.size})"


def _tracked_line(st: dict, cmp: tuple) -> str:
    n, miss, dmax, drms = cmp
    return (f"{st['full']} full / {st['windowed']} followed frames ({st['lost']} lost); corners vs the full "
            f"search's: rms {drms:.2e}, max {dmax:.2e} px, {miss} of {n} tags not found (came into view "
            "between full searches)")


def _detection_on_log(say, log, base_detect) -> dict:
    n = len(log.cam_stamps_ns)
    frames = [log.image(i) for i in range(n)]
    (t_full, t_trk, t_base), (det_full, det_trk, det_base), st = _detect_paired(log.camera, frames, base_detect)
    nb, mb, db, _ = _compare(det_base, det_full)
    say(f"detection, the log's {n} consecutive frames ({log.camera.width} x {log.camera.height}), ms a frame "
        "(process time, mean, best of 2 passes; the three in turns frame by frame, the baseline's camera.py "
        "imported beside ours)")
    say(f"  baseline detect_tags     {t_base * 1e3:7.2f}")
    say(f"  ours, full search        {t_full * 1e3:7.2f}   ({t_base / t_full:.2f}x); "
        f"corners vs the baseline's: max |d| {db:.2e} px, {mb} of {nb} tags missing")
    say(f"  ours, tracked            {t_trk * 1e3:7.2f}   ({t_base / t_trk:.2f}x); "
        + _tracked_line(st, _compare(det_full, det_trk)))
    say()
    return {"full": t_full, "tracked": t_trk, "base": t_base, "det_full": det_full, "det_trk": det_trk}


def _detection_on_path(say, path_frames: int, n_views: int, base_detect) -> float:
    from benchmarks.cell import CAMERA, _bias_poses, _boards, _path  # noqa: PLC0415
    from compensation.cell import renderer  # noqa: PLC0415
    boards = _boards()
    poses = _path(path_frames)
    rng = np.random.default_rng(2024)
    rendered = [renderer.render_image(CAMERA, T, boards, rng) for T in poses]
    (p_full, p_trk, p_base), (pd_full, pd_trk, pd_base), st = _detect_paired(CAMERA, rendered, base_detect)
    e_base, e_full, e_trk = (_truth_errors(CAMERA, d, poses, boards) for d in (pd_base, pd_full, pd_trk))
    say(f"detection, rendered path of two 6 x 4 boards at 0.6-0.9 m ({len(rendered)} frames at 100 Hz, "
        f"{np.mean([len(d) for d in pd_full]):.1f} tags a frame), ms a frame (process time); corner error against the projected "
        "truth: rms, p95, max px (corners found)")
    say(f"  baseline detect_tags     {p_base * 1e3:7.2f}   {_acc(e_base)}")
    say(f"  ours, full search        {p_full * 1e3:7.2f}   {_acc(e_full)}   ({p_base / p_full:.2f}x)")
    say(f"  ours, tracked            {p_trk * 1e3:7.2f}   {_acc(e_trk)}   ({p_base / p_trk:.2f}x)")
    say("    " + _tracked_line(st, _compare(pd_full, pd_trk)))
    # oblique single-board views over the cell's range (benchmarks/cell.py's corner-bias views)
    items = _bias_poses(n_views, np.random.default_rng(7))
    views = [renderer.render_image(CAMERA, T, [b], rng) for T, b in items]
    vd_base = [base_detect(CAMERA, im) for im in views]
    vd_ours = [detect_tags(CAMERA, im) for im in views]
    ev_base, ev_ours = (np.concatenate([_truth_errors(CAMERA, [d], [T], [b]) for d, (T, b) in zip(dd, items)])
                        for dd in (vd_base, vd_ours))
    _, mv, dv, _ = _compare(vd_base, vd_ours)
    say(f"  corner accuracy on {len(views)} single-board views, 0.3-1.0 m, 0-40 deg oblique: baseline "
        f"{_acc(ev_base)}; ours {_acc(ev_ours)}; ours vs baseline max |d| {dv:.2e} px, {mv} tags missing")
    say()
    return min(p_trk, p_full)


def _backend(say, tmp: Path, log, log_dir: Path, det: dict, repeat: int) -> tuple[float, float]:
    """The back end, ours and the baseline's alternating; (ours, baseline) ms a frame."""
    try:   # no detection pool in the way of the timings
        from joblib.externals.loky import get_reusable_executor  # noqa: PLC0415
        get_reusable_executor().shutdown(wait=True)
    except Exception:  # noqa: BLE001
        pass
    from benchmarks.vio import _errors  # noqa: PLC0415
    n = len(log.cam_stamps_ns)
    span = float(log.cam_times_s[-1] - log.cam_times_s[0])
    save_detections(tmp / "det.npz", det["det_full"])
    dets = load_detections(tmp / "det.npz")
    ours, base = np.inf, np.inf
    res = None
    for _ in range(2):   # alternate: ours, baseline, ours, baseline
        for _ in range(repeat):
            c0 = time.process_time()
            res = run_vio(log, VioOptions(), detections=dets)
            ours = min(ours, time.process_time() - c0)
        b = _child(tmp / "base", "backend", {"log": str(log_dir), "detections": str(tmp / "det.npz"),
                                             "repeat": repeat, "out": str(tmp / "base_Tc.npy")})
        base = min(base, b["seconds"])
    e, eb = _errors(log, res), b["errors"]
    Tc_b = np.load(tmp / "base_Tc.npy")
    ok = np.isfinite(Tc_b[:, 0, 3]) & np.isfinite(res.T_world_cam[:, 0, 3])
    dT = float(np.abs(res.T_world_cam[ok, :3, 3] - Tc_b[ok, :3, 3]).max()) if ok.any() else float("nan")
    et = _errors(log, run_vio(log, VioOptions(), detections=det["det_trk"]))
    compile_s = _cold_compile(tmp, log_dir)
    say(f"back end (run_vio, the full search's detections given), process time, best of {2 * repeat} runs a side "
        "(warm: the kernels' compile time excluded)")
    say(f"  baseline        {base / n * 1e3:7.3f} ms a frame   {span / base:6.1f}x real time")
    say(f"  ours            {ours / n * 1e3:7.3f} ms a frame   {span / ours:6.1f}x real time   "
        f"({base / ours:.2f}x the baseline)")
    say("  estimates        ours | baseline | ours on the tracked detections")
    for key in ("ate_mm", "rpe_mm", "time_offset_error_ms", "time_offset_std_ms"):
        if key in e:
            say(f"  {key:22s} {e[key]:12.7f} | {eb[key]:12.7f} | {et[key]:12.7f}")
    for key, r in (("extrinsic_error_mm", 4), ("extrinsic_std_mm", 4), ("extrinsic_rotation_error_deg", 5)):
        say(f"  {key:28s} {np.round(e[key], r).tolist()} | {np.round(eb[key], r).tolist()} | "
            f"{np.round(et[key], r).tolist()}")
    say(f"  camera positions, ours - baseline: max {dT * 1e6:.3g} um over {int(ok.sum())} frames")
    once = _one_off_noise_estimate(log, dets)
    say(f"  of ours, once a run: the corner-noise estimate (vision.corner_noise.reprojection_scale, PnP of up to 60 "
        f"frames) {once * 1e3:.1f} ms, {once / n * 1e3:.3f} ms a frame of this {span:.1f} s log; the frames' own work "
        f"{(ours - once) / n * 1e3:.3f} ms a frame (what a long log tends to)")
    say(f"  compile time of our kernels on an empty numba cache (once per clean checkout; excluded above): "
        f"{compile_s:.1f} s CPU (run_vio's first run less its second)")
    say()
    return ours / n * 1e3, base / n * 1e3


def _one_off_noise_estimate(log, dets: list, repeat: int = 5) -> float:
    """CPU seconds (best of repeat) of the corner-noise estimate that run_vio makes once a run
    from the log's detections, with run_vio's default options."""
    from compensation.vision.corner_noise import reprojection_scale  # noqa: PLC0415
    frames = [d or {} for d in dets]
    best = np.inf
    for _ in range(repeat):
        c0 = time.process_time()
        reprojection_scale(log.camera, frames, log.boards, min_tags=VioOptions().min_init_tags)
        best = min(best, time.process_time() - c0)
    return best


def _goals(say, det: dict, path_det_s: float, be: float, be_b: float) -> None:
    det_ms = min(det["tracked"], det["full"]) * 1e3
    path_ms, path_b = det_ms + be, det["base"] * 1e3 + be_b
    say(f"whole camera path a frame (detection on the log's frames + back end): ours {path_ms:.2f} ms "
        f"({'tracked' if det['tracked'] <= det['full'] else 'full'} detection), baseline {path_b:.2f} ms "
        f"({path_b / path_ms:.2f}x)")
    say(f"goals of issue 17 (one core; load average at the end {os.getloadavg()[0]:.1f} on 2 shared cores: "
        "other sessions' work slows ours and the baseline's alike, the ratios hold, the absolute figures do not)")
    for what, value, goal in (("back end", be, GOAL_BACKEND_MS), ("detection (log frames)", det_ms, GOAL_DETECT_MS),
                              ("detection (rendered path)", path_det_s * 1e3, GOAL_DETECT_MS),
                              ("whole path", path_ms, GOAL_PATH_MS)):
        say(f"  {what:26s} {value:7.2f} ms a frame, goal <= {goal:.1f}: {'met' if value <= goal else 'NOT met'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", help="EuRoC log directory (default: render the short reference-cell log)")
    ap.add_argument("--baseline", default="main", help="commit or branch measured as the baseline (default main)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many back-end runs, each side, twice")
    ap.add_argument("--path-frames", type=int, default=120, help="rendered frames of the two-board path (100 Hz)")
    ap.add_argument("--views", type=int, default=48, help="oblique single-board views for the corner accuracy")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "camera_path.txt"))
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    report = Report()
    say = report.say
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        commit = _export(args.baseline, tmp / "base")
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        if args.log:
            log_dir = Path(args.log)
        else:
            from benchmarks.vio import _make_log  # noqa: PLC0415
            log_dir = _make_log(tmp)
        log = read_euroc(log_dir)
        span = float(log.cam_times_s[-1] - log.cam_times_s[0])
        say(f"# camera path benchmark (x86_64, python {platform.python_version()}, OpenCV {cv2.__version__}, "
            "one thread, OPENBLAS_NUM_THREADS=1)")
        say(f"# ours: this tree (HEAD {head} + working tree); baseline: {args.baseline} = {commit[:10]} "
            "(git archive; its back end in a child process of this run, its camera.py imported beside ours)")
        say(f"# log: {'given: ' + str(log_dir) if args.log else 'short reference-cell log (benchmarks/vio.py)'}: "
            f"{len(log.cam_stamps_ns)} frames at {log.camera.rate_hz:g} Hz over {span:.2f} s, IMU "
            f"{log.imu_model.rate_hz:g} Hz; load average at start {os.getloadavg()[0]:.1f} (2 cores, shared)")
        say()
        base_detect = _base_module(tmp / "base", "compensation.vision.camera").detect_tags
        det = _detection_on_log(say, log, base_detect)
        path_det = _detection_on_path(say, args.path_frames, args.views, base_detect)
        be, be_b = _backend(say, tmp, log, log_dir, det, args.repeat)
        _goals(say, det, path_det, be, be_b)
    report.write(Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
