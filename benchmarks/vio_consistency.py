"""Consistency of the VIO's reported covariance on seeded reference-cell logs (NEES).

    python benchmarks/vio_consistency.py [--seeds 1 2 3 4 5 6] [--tilt-deg 0] [--cache DIR] [--out FILE]
                                         [--level-gravity] [--no-inflation] [--full-search]

For each seed: the short three-stop log of tests/test_vio.py rendered with that seed (true
robot, noise; cached under --cache), the detections, and run_vio started from an extrinsic
perturbed by a seeded draw (4 mm / 0.5 deg scale). Against the cell's truth:
- extrinsic translation and rotation errors, their reported std, and the NEES of each
  3-vector, e^T C^-1 e (chi-square with 3 dof: 99 % bound 11.34);
- time offset error / std;
- IMU (body) pose ATE (SE(3)-aligned) and unaligned camera position rms; the per-frame
  camera-position NEES (3 dof) and the fraction of frames under 11.34;
- with --tilt-deg: the boards described in a frame tilted by that angle about a seeded
  horizontal axis (the boards as a user who did not level them describes them), the truth
  expressed in that frame, and the tilt estimate against it.
Prints a table and the rates; writes it to --out (default benchmarks/results/vio_consistency.txt).
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from compensation.io.euroc import GroundTruth, read_euroc  # noqa: E402
from compensation.vio.estimator import run_vio  # noqa: E402
from compensation.vio.options import VioOptions  # noqa: E402
from compensation.vision.frontend import FrontendOptions, detect_log  # noqa: E402
from robots.transforms import invert_transform, make_transform, matrix_to_rotvec, rotvec_to_matrix  # noqa: E402

POSES = "q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n10,-90,100,0,70,0\n14,-87,97,8,62,10\n6,-92,103,-8,76,-10\n"
CHI2_3_99 = 11.345


def scenario(seed: int) -> dict:
    return {"name": f"vio_nees_{seed}", "robot": "kuka_kr6_r900", "seed": int(seed), "errors": {"seed": int(seed) + 100},
            "tool": {"xyz_mm": [60, 40, 100], "rpy_deg": [0, 0, 0]},
            "poses": {"kind": "file", "path": "poses.csv"},
            "program": {"dwell_s": 0.3, "settle_s": 0.1, "speed": 0.3, "lead_in_s": 0.8, "tail_s": 0.3,
                        "repetitions": 1},
            "camera": {"model": {}, "mount": {"xyz_mm": [0, 80, 50], "rpy_deg": [0, 0, 0]}, "capture": "all"},
            "imu": {"model": {}, "mount": {"xyz_mm": [0, 60, 20], "rpy_deg": [0, 0, 0]}},
            "boards": "default"}


def make_log(seed: int, cache: Path, tracking: bool = True):
    """The seeded log and its detections (rendered and detected once, then cached)."""
    from compensation.cell.scenario import load_scenario  # noqa: PLC0415
    from compensation.cell.run import simulate_run  # noqa: PLC0415
    d = cache / f"seed{seed}"
    if not (d / "log" / "cam0" / "data.csv").exists():
        d.mkdir(parents=True, exist_ok=True)
        (d / "poses.csv").write_text(POSES)
        (d / "scenario.yaml").write_text(yaml.safe_dump(scenario(seed)))
        simulate_run(load_scenario(d / "scenario.yaml"), d / "log")
    log = read_euroc(d / "log")
    detections, _ = detect_log(log, FrontendOptions(workers=2, tracking=tracking), cache_dir=d / "log")
    return log, detections


def tilted(log, tilt_deg: float, rng):
    """The same log with its boards (and truth) described in a frame tilted by tilt_deg
    about a random horizontal axis: (log, R_tilt) with gravity R_tilt^T (0, 0, -g) there."""
    axis = np.r_[rng.normal(size=2), 0.0]
    axis /= np.linalg.norm(axis)
    T_w_b = make_transform(rotvec_to_matrix(axis * np.deg2rad(tilt_deg)), np.zeros(3))   # world <- tilted frame
    T_b_w = invert_transform(T_w_b)
    from compensation.vision.boards import boards_to_dict  # noqa: PLC0415
    extras = dict(log.cam_extras)
    boards = boards_to_dict([dataclasses.replace(b, T_world_board=T_b_w @ b.T_world_board) for b in log.boards])
    extras["boards"] = boards
    gt = log.groundtruth
    gt2 = GroundTruth(gt.stamps_ns, T_b_w[None] @ gt.T_world_imu, gt.v_world @ T_b_w[:3, :3].T, gt.gyro_bias,
                      gt.accel_bias)
    return dataclasses.replace(log, cam_extras=extras, groundtruth=gt2), T_w_b[:3, :3]


def _gt_at(log, t):
    from scipy.interpolate import CubicSpline  # noqa: PLC0415
    from scipy.spatial.transform import Rotation, Slerp  # noqa: PLC0415
    gt = log.groundtruth
    tg = log.time_s(gt.stamps_ns)
    p = CubicSpline(tg, gt.T_world_imu[:, :3, 3], axis=0)(t)
    R = Slerp(tg, Rotation.from_matrix(gt.T_world_imu[:, :3, :3]))(t).as_matrix()
    return make_transform(R, p)


def evaluate(log, res, R_tilt=None) -> dict:
    from compensation.vio.report import ground_truth_metrics  # noqa: PLC0415
    out = {}
    e_p = res.T_imu_cam[:3, 3] - log.T_imu_cam[:3, 3]
    e_r = matrix_to_rotvec(log.T_imu_cam[:3, :3].T @ res.T_imu_cam[:3, :3])
    C = res.T_imu_cam_cov
    out["ext_err_mm"] = e_p * 1e3
    out["ext_std_mm"] = np.sqrt(np.diag(C)[:3]) * 1e3
    out["ext_rot_err_deg"] = np.rad2deg(e_r)
    out["nees_p"] = float(e_p @ np.linalg.solve(C[:3, :3], e_p))
    out["nees_r"] = float(e_r @ np.linalg.solve(C[3:, 3:], e_r))
    tt = float(log.cam_extras["time_offset_truth"]["timeshift_cam_imu_s"])
    out["td_err_over_std"] = (res.time_offset_s - tt) / res.time_offset_std_s
    gtm = ground_truth_metrics(log, res)
    out["ate_mm"] = gtm["ate"]["rmse"] * 1e3
    tg = log.time_s(log.groundtruth.stamps_ns)
    with np.errstate(invalid="ignore"):
        ok = res.supported & (res.t_s >= tg[0]) & (res.t_s <= tg[-1])
    T_ref = _gt_at(log, res.t_s[ok])
    cam_ref = T_ref @ log.T_imu_cam
    e = res.T_world_cam[ok, :3, 3] - cam_ref[:, :3, 3]
    out["cam_rms_mm"] = float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) * 1e3
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(res.cov_cam[ok][:, :3, :3], e[:, :, None])[..., 0])
    out["cam_nees_mean"] = float(np.mean(nees))
    out["cam_nees_in99"] = float(np.mean(nees < CHI2_3_99))
    eb = res.T_world_imu[ok, :3, 3] - T_ref[:, :3, 3]
    neesb = np.einsum("ni,ni->n", eb, np.linalg.solve(res.cov_pose[ok][:, :3, :3], eb[:, :, None])[..., 0])
    out["imu_rms_mm"] = float(np.sqrt(np.mean(np.sum(eb * eb, axis=1)))) * 1e3
    out["imu_nees_in99"] = float(np.mean(neesb < CHI2_3_99))
    s = res.summary
    if "gravity_board" in s:
        g_est = np.asarray(s["gravity_board"], float)
        g_true = (R_tilt.T if R_tilt is not None else np.eye(3)) @ np.array([0, 0, -1.0])
        out["tilt_err_deg"] = float(np.rad2deg(np.arccos(np.clip(g_est @ g_true / np.linalg.norm(g_est), -1, 1))))
        out["tilt_std_deg"] = float(np.rad2deg(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(s["gravity_cov"]))))))
    tc = s.get("tilt_choice") or {}
    out["tilt_choice"] = ("" if tc.get("mode") != "auto" else "tilt never tested, estimated" if "statistic" not in tc
                          else f"tilt chi2 {tc['statistic']:.1f} at {tc['decided_at_s']:.1f} s: "
                               + ("estimated" if tc["estimated"] else "held level"))
    out["inflation"] = s.get("covariance_inflation", {}).get("factor", 1.0) if isinstance(
        s.get("covariance_inflation"), dict) else 1.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--tilt-deg", type=float, default=0.0)
    ap.add_argument("--cache", default="/tmp/vio_consistency")
    ap.add_argument("--level-gravity", action="store_true", help="hold gravity along -z of the boards' frame")
    ap.add_argument("--estimate-tilt", action="store_true",
                    help="estimate the boards' tilt to the end (default: the estimator's, chosen by the data)")
    ap.add_argument("--no-inflation", action="store_true", help="report the plain inverse-information covariance")
    ap.add_argument("--full-search", action="store_true",
                    help="detect every frame in full (the front end's default follows tags between full searches)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "vio_consistency.txt"))
    args = ap.parse_args(argv)
    fields = {f.name for f in dataclasses.fields(VioOptions)}
    lines = []

    def say(m=""):
        print(m, flush=True)
        lines.append(m)

    say(f"# {' '.join(['python benchmarks/vio_consistency.py'] + (argv if argv is not None else sys.argv[1:]))}")
    rows = []
    for seed in args.seeds:
        log, det = make_log(seed, Path(args.cache), tracking=not args.full_search)
        rng = np.random.default_rng(1000 + seed)
        R_tilt = None
        if args.tilt_deg:
            log, R_tilt = tilted(log, args.tilt_deg, rng)
        pert = make_transform(rotvec_to_matrix(np.deg2rad(rng.normal(0, 0.3, 3))), rng.normal(0, 0.0025, 3))
        kw = {"T_imu_cam": log.T_imu_cam @ pert}
        if "estimate_gravity" in fields and (args.level_gravity or args.estimate_tilt):
            kw["estimate_gravity"] = not args.level_gravity
        if "inflate_covariance" in fields:
            kw["inflate_covariance"] = not args.no_inflation
        res = run_vio(log, VioOptions(**kw), detections=det)
        r = evaluate(log, res, R_tilt)
        rows.append(r)
        say(f"seed {seed}: ATE {r['ate_mm']:.4f} mm, cam rms {r['cam_rms_mm']:.4f} mm, IMU rms {r['imu_rms_mm']:.4f} mm; "
            f"ext err {np.round(r['ext_err_mm'], 3).tolist()} mm std {np.round(r['ext_std_mm'], 3).tolist()}, "
            f"rot err {np.round(r['ext_rot_err_deg'], 4).tolist()} deg; NEES p {r['nees_p']:.2f} r {r['nees_r']:.2f}; "
            f"td err/std {r['td_err_over_std']:+.2f}; cam NEES mean {r['cam_nees_mean']:.2f} "
            f"({100 * r['cam_nees_in99']:.0f} % < 11.34), IMU pose {100 * r['imu_nees_in99']:.0f} % < 11.34"
            + (f"; tilt err {r['tilt_err_deg']:.3f} deg (std {r['tilt_std_deg']:.3f})" if "tilt_err_deg" in r else "")
            + f"; inflation {r['inflation']:.2f}" + (f"; {r['tilt_choice']}" if r["tilt_choice"] else ""))
    n = len(rows)
    say()
    say(f"{n} logs: extrinsic translation NEES < 11.34 in {sum(r['nees_p'] < CHI2_3_99 for r in rows)}/{n}, "
        f"rotation in {sum(r['nees_r'] < CHI2_3_99 for r in rows)}/{n}; mean NEES p {np.mean([r['nees_p'] for r in rows]):.2f}"
        f" r {np.mean([r['nees_r'] for r in rows]):.2f} (3 if consistent); |td err| < 3 std in "
        f"{sum(abs(r['td_err_over_std']) < 3 for r in rows)}/{n}; camera-position NEES < 11.34 in "
        f"{100 * np.mean([r['cam_nees_in99'] for r in rows]):.0f} % of frames, IMU position "
        f"{100 * np.mean([r['imu_nees_in99'] for r in rows]):.0f} %; ATE mean {np.mean([r['ate_mm'] for r in rows]):.4f} mm"
        + (f"; tilt err mean {np.mean([r['tilt_err_deg'] for r in rows]):.3f} deg" if "tilt_err_deg" in rows[0] else ""))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
