"""Calibration benchmark: full-model identification of the KR 210 from 500 tracker poses.

    python benchmarks/calibration.py [--poses 500] [--seed 3]

The problem: the KUKA KR 210 R2700 of the full reference cell (every error source on),
500 random poses inside the joint limits visited in order (backlash, repeatability) and
measured with the AT960 noise model. The model: geometry (DH + Hayati beta2 + base +
tool point), compliance, gear harmonics (and backlash in a second row), from the
closed-form initial frames, weighted by the tracker's error model.

Timed, best of three:
- ours: compensation.calibration.fitting.fit (damped Gauss-Newton / LM with analytic Jacobians),
  with the robust loss (IRLS + outlier rejection, what `compensate calibrate` runs) and
  with the plain least-squares loss (the same problem the baseline solves);
- baseline: scipy.optimize.least_squares(method="lm") with finite-difference Jacobians
  ("2-point") on the same weighted residuals, parameters and starting point; and the same
  solver with our analytic Jacobian, to separate the Jacobian from the solver.
Printed: total time, iterations, time per iteration and per Jacobian, the ratio to the
baseline, and the agreement of the solutions. Then the whole `calibrate` with its 5-fold layer
selection (issue 17), against the code of BASELINE_COMMIT (before the fold refits shared their
linearisation) run in a subprocess on the same rows in the same run: CPU and wall time, their
ratio, and what must not change: the layers kept, the prior strength, the residual-GP decision,
the held-out CV error, and the final parameters (max difference over their standard deviations).
Then a breakdown of ours: the residual-GP layer's hyperparameter search (compensation.calibration.residual_gp.
gp_hyperparameters, each kernel) timed on its own on the residuals calibrate searched on (checked to find the
hyperparameters calibrate reported), and the rest of calibrate.
Every time is of warm runs: the compiled kernels (compensation/calibration/kernels.py, numba, cached on disk)
are compiled before the first timed run, and their compile time is excluded; it is printed separately, measured
in a fresh process with an empty compile cache (NUMBA_CACHE_DIR, a temporary directory) as its first calibrate
minus its second, on the same rows (what a clean clone's first run pays once).
Results go to benchmarks/results/calibration.txt.

Timings pin BLAS to one thread (OPENBLAS_NUM_THREADS=1, set by benchmarks/_bench.py before
numpy is imported): threaded BLAS makes them swing widely on a small machine.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, before any installed copy
from benchmarks import _bench  # noqa: E402  (first: BLAS on one thread before numpy is imported)

import argparse  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from compensation.calibration.fitting import fit  # noqa: E402
from compensation.calibration.identification import structural_identifiability  # noqa: E402
from compensation.calibration.noise import measurement_sigma  # noqa: E402
from compensation.calibration.options import CalibrationOptions  # noqa: E402
from compensation.calibration.pipeline import calibrate  # noqa: E402
from compensation.calibration.residual_gp import gp_hyperparameters  # noqa: E402
from compensation.calibration.model import (apply_step, candidate_parameters, initial_frames,  # noqa: E402
                                            initial_state, predict, predict_and_jacobian)
from compensation.io.measurements import Measurements  # noqa: E402
from compensation.cell.tracker import TrackerModel  # noqa: E402
from robots.description import load_robot  # noqa: E402
from robots.transforms import xyz_rpy_to_transform  # noqa: E402
from robots.error_model import backlash_sequence  # noqa: E402
from compensation.cell.true_robot import draw_true_robot, with_tool  # noqa: E402

TARGET_S = 0.5
CV_GOAL_S = 1.0  # s: the whole calibrate with k-fold layer selection (issue 17)
# main before issue 17's fold refits (a fold's fit re-linearised at every step, from its own closed-form frames)
BASELINE_COMMIT = "8582f5aaf3c2554f03730a33c234ac6a14cfcfb2"
TOOL_XYZ = (0.06, 0.04, 0.10)  # m, the benchmark's tool point on the KR 210's flange
RESULTS = _bench.ROOT / "benchmarks" / "results" / "calibration.txt"


def best_time(fn, repeats=3):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def make_problem(n_poses: int, seed: int):
    nominal = with_tool(load_robot("kuka_kr210_r2700"), xyz_rpy_to_transform(np.array(TOOL_XYZ), np.zeros(3)))
    true = draw_true_robot(nominal, 210)
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(nominal.q_min + 0.09, -np.pi), np.minimum(nominal.q_max - 0.09, np.pi)
    q = rng.uniform(lo, hi, size=(n_poses, 6))
    states = backlash_sequence(q, true.backlash)
    p_true = true.tool_position(q, states, displacement=true.draw_displacements(n_poses, rng))
    return nominal, Measurements(q, TrackerModel().measure(p_true, rng))


# run by a subprocess with the baseline's checkout first on sys.path: the same calibrate on the same rows, timed
# by this file's time_calibrate and _outcome (their source is passed along)
_BASELINE_HEAD = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
from benchmarks import _bench  # noqa: F401  (BLAS on one thread)
import numpy as np
from compensation.calibration.options import CalibrationOptions
from compensation.calibration.pipeline import calibrate
from compensation.cell.true_robot import with_tool
from compensation.io.measurements import Measurements
from robots.description import load_robot
from robots.transforms import xyz_rpy_to_transform
rows = np.load(sys.argv[2])
nominal = with_tool(load_robot("kuka_kr210_r2700"), xyz_rpy_to_transform(rows["tool"], np.zeros(3)))
data = Measurements(rows["q"], rows["p"])
"""


def _outcome(res, cpu_s: float, wall_s: float) -> dict:
    kept = next(r for r in res.layer_report if r["kept"])
    return {"cpu_s": cpu_s, "wall_s": wall_s, "layers": list(res.layers), "heldout_mm": kept["score_mm"],
            "prior": (res.summary.get("priors") or {}).get("strength"),
            "gp": (res.summary.get("residual_gp") or {}).get("kept"),
            "parameters": {p["name"]: [p["delta"], p["std"]] for p in res.parameters}}


def time_calibrate(nominal, data, repeats: int) -> dict:
    """The whole calibrate with its default 5-fold layer selection, best CPU time of repeats."""
    best, res = None, None
    for _ in range(repeats):
        cpu0, wall0 = time.process_time(), time.perf_counter()
        res = calibrate(nominal, data, CalibrationOptions())
        t = (time.process_time() - cpu0, time.perf_counter() - wall0)
        best = t if best is None or t[0] < best[0] else best
    return _outcome(res, *best)


def baseline_tree(tmp: Path) -> Path | str:
    """The code of BASELINE_COMMIT in tmp/baseline (git archive of this checkout), or why it is not there."""
    tree = tmp / "baseline"
    tree.mkdir()
    archive = subprocess.run(["git", "-C", str(_bench.ROOT), "archive", BASELINE_COMMIT, "compensation", "robots",
                              "trajectories", "analysis", "benchmarks"], capture_output=True)
    if archive.returncode != 0:
        return f"git archive {BASELINE_COMMIT[:9]} failed: {archive.stderr.decode().strip()}"
    untar = subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, capture_output=True)
    if untar.returncode != 0:
        return f"tar failed: {untar.stderr.decode().strip()}"
    return tree


def baseline_calibrate(tree: Path, data) -> dict | str:
    """One timed calibrate on the baseline's code in tree, in a subprocess with this interpreter (time_calibrate
    and _outcome of this file, their source passed along): its outcome, or why it could not run."""
    rows = tree.parent / "rows.npz"
    np.savez(rows, q=data.q, p=data.p, tool=np.array(TOOL_XYZ))
    script = "\n".join([_BASELINE_HEAD, inspect.getsource(_outcome), inspect.getsource(time_calibrate),
                        "print(json.dumps(time_calibrate(nominal, data, 1)))"])
    run = subprocess.run([sys.executable, "-c", script, str(tree), str(rows)], capture_output=True, text=True,
                         cwd=tree.parent)
    if run.returncode != 0:
        return f"baseline run failed: {run.stderr.strip().splitlines()[-1] if run.stderr.strip() else '?'}"
    return json.loads(run.stdout.strip().splitlines()[-1])


# run by a subprocess with an empty numba cache: the first calibrate (the kernels compiled) and the second, CPU time
_COLD_SCRIPT = _BASELINE_HEAD + """
def once():
    cpu0 = time.process_time()
    calibrate(nominal, data, CalibrationOptions())
    return time.process_time() - cpu0
first = once()
print(json.dumps({"first_s": first, "second_s": once()}))
"""


def cold_compile(data) -> dict | str:
    """The kernels' compile time: a fresh process with an empty compile cache runs calibrate twice on the same
    rows (CPU time of each); or why it could not run."""
    with tempfile.TemporaryDirectory() as tmp:
        rows = Path(tmp) / "rows.npz"
        np.savez(rows, q=data.q, p=data.p, tool=np.array(TOOL_XYZ))
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        run = subprocess.run([sys.executable, "-c", _COLD_SCRIPT, str(_bench.ROOT), str(rows)], capture_output=True,
                             text=True, cwd=tmp, env=env)
    if run.returncode != 0:
        return f"cold run failed: {run.stderr.strip().splitlines()[-1] if run.stderr.strip() else '?'}"
    return json.loads(run.stdout.strip().splitlines()[-1])


def compare_outcomes(ours: dict, base: dict) -> list[str]:
    """What must not change between the two runs of calibrate, one line each."""
    common = [k for k in ours["parameters"] if k in base["parameters"]]
    z = max((abs(ours["parameters"][k][0] - base["parameters"][k][0]) / max(base["parameters"][k][1], 1e-300)
             for k in common), default=float("nan"))
    same = ours["layers"] == base["layers"] and ours["prior"] == base["prior"] and ours["gp"] == base["gp"]
    return [f"  layers kept: {', '.join(ours['layers'])} (baseline: {', '.join(base['layers'])}); prior strength "
            f"{ours['prior']} ({base['prior']}); residual GP kept: {ours['gp']} ({base['gp']}): "
            f"{'same selection' if same else 'SELECTION DIFFERS'}",
            f"  held-out CV error of the kept layers (mean of random and blocked folds): {ours['heldout_mm']:.5f} mm "
            f"(baseline {base['heldout_mm']:.5f} mm)",
            f"  final parameters: {len(common)} in common of {len(ours['parameters'])}/{len(base['parameters'])}, "
            f"max |difference| / std {z:.2e}"]


def gp_search_breakdown(nominal, data, repeats: int) -> tuple[dict, float]:
    """The residual-GP layer's hyperparameter search inside calibrate, timed on its own: the residuals calibrate
    searches on (its final fit's inliers, in the robot's base frame, as layer_selection.select_residual_gp forms
    them), each kernel of CalibrationOptions.gp_kernels, best CPU time of repeats; each kernel's (CPU s, whether
    the hyperparameters found are the ones calibrate reported) and calibrate's own CPU time (one warm run)."""
    options = CalibrationOptions()
    cpu0 = time.process_time()
    res = calibrate(nominal, data, options)
    total = time.process_time() - cpu0
    inl = ~res.fit.outliers
    R = res.state.robot.base[:3, :3]
    e_base = (data.p[inl] - predict(res.state, data.subset(inl))) @ R
    reported = (res.summary.get("residual_gp") or {}).get("kernels", {})
    out = {}
    for kernel in options.gp_kernels:
        best, hyper = np.inf, None
        for _ in range(repeats):
            cpu0 = time.process_time()
            hyper = gp_hyperparameters(data.q[inl], e_base, res.sigma[inl], seed=options.seed, kernel=kernel)
            best = min(best, time.process_time() - cpu0)
        same = kernel in reported and np.allclose(np.atleast_1d(hyper.signal) * 1e3, reported[kernel]["signal_mm"],
                                                  rtol=1e-12, atol=0.0)
        out[kernel] = (best, bool(same))
    return out, total


def report_whole_calibrate(say, nominal, data, repeats: int):
    """The whole calibrate, without and with its 5-fold layer selection, ours against the baseline's."""
    t_cal, _ = best_time(lambda: calibrate(nominal, data, CalibrationOptions(folds=0)), 1)
    say(f"whole `calibrate` without cross-validation (checks, closed-form frames, identifiability, robust fit, "
        f"report): {t_cal:.2f} s; with 5-fold selection of the layers (best CPU time of {repeats} runs each, ours and "
        "the baseline's alternated; CPU time is what a loaded machine changes least):")
    runs, base_runs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tree = baseline_tree(Path(tmp))
        for _ in range(repeats):  # alternated: a change of the machine's load reaches both
            runs.append(time_calibrate(nominal, data, 1))
            base_runs.append(tree if isinstance(tree, str) else baseline_calibrate(tree, data))
    ours = min(runs, key=lambda r: r["cpu_s"])
    failed = [b for b in base_runs if isinstance(b, str)]
    base = failed[0] if failed else min(base_runs, key=lambda r: r["cpu_s"])
    say(f"  ours    : {ours['cpu_s']:.2f} s CPU ({ours['wall_s']:.2f} s wall)")
    if isinstance(base, str):
        say(f"  baseline: not run ({base})")
    else:
        say(f"  baseline: {base['cpu_s']:.2f} s CPU ({base['wall_s']:.2f} s wall), main at {BASELINE_COMMIT[:9]}, "
            "same rows, same run")
        say(f"  ratio baseline / ours: {base['cpu_s'] / ours['cpu_s']:.2f} x CPU, "
            f"{base['wall_s'] / ours['wall_s']:.2f} x wall")
        for line in compare_outcomes(ours, base):
            say(line)
    say(f"  goal (issue 17) <= {CV_GOAL_S:g} s CPU: {'met' if ours['cpu_s'] <= CV_GOAL_S else 'NOT met'}")
    gp, total = gp_search_breakdown(nominal, data, repeats)
    t_gp = sum(t for t, _ in gp.values())
    say(f"  breakdown (ours, one more warm calibrate: {total:.2f} s CPU): the residual-GP layer's hyperparameter "
        f"search {t_gp:.2f} s (" + ", ".join(f"{k} kernel {t * 1e3:.0f} ms" + ("" if same else " (NOT the "
                                             "hyperparameters calibrate reported)") for k, (t, same) in gp.items())
        + f"; timed on its own on calibrate's residuals, best of {repeats}), the rest {total - t_gp:.2f} s: "
        "identification, the layer selection's fits and fold refits, the report")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=500)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3, help="runs of the whole calibrate (best CPU time)")
    args = parser.parse_args(argv)
    report = _bench.Report()
    say = report.say

    nominal, data = make_problem(args.poses, args.seed)
    options = CalibrationOptions()
    calibrate(nominal, data, options)  # every kernel compiled (or loaded from its cache) before anything is timed
    sigma = measurement_sigma(nominal, data, options)
    start = initial_frames(initial_state(nominal, data), data, sigma)
    say(f"Calibration benchmark: {nominal.vendor} {nominal.model}, full reference cell, {len(data)} tracker poses")
    for line in _bench.machine_lines():
        say(line)
    say("load average (1, 5, 15 min) at the start: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()) +
        " (the machine is shared: the ratios against the baseline in the same run are what count)")
    cold = cold_compile(data)
    if isinstance(cold, str):
        say(f"compile time of the compiled kernels: not measured ({cold})")
    else:
        say(f"compile time of the compiled kernels (numba; compensation/calibration/kernels.py), excluded from every "
            f"time below (warm runs): {cold['first_s'] - cold['second_s']:.2f} s CPU (a fresh process with an empty "
            f"compile cache: first calibrate {cold['first_s']:.2f} s, second {cold['second_s']:.2f} s)")
    say()

    rows = []
    for layers in (("geometry", "compliance", "gear"), ("geometry", "compliance", "gear", "backlash")):
        cands = candidate_parameters(start.robot, data.target_names, layers)
        ident = structural_identifiability(start, cands, 1, options.rank_tolerance)
        params = [cands[j] for j in ident.kept]
        P = len(params)
        t_jac, _ = best_time(lambda: predict_and_jacobian(start, data, params), 5)
        t_robust, f_robust = best_time(lambda: fit(start, data, params, sigma))
        t_linear, f_linear = best_time(lambda: fit(start, data, params, sigma, loss="linear", robust=False))

        w = 1.0 / sigma

        def residuals(x):
            return ((data.p - predict(apply_step(start, params, x), data)) * w[:, None]).reshape(-1)

        def jacobian(x):
            _, J = predict_and_jacobian(apply_step(start, params, x), data, params)
            return -(J * w[:, None, None]).reshape(-1, P)

        x0 = np.zeros(P)
        x_scale = np.array([{"length": 1e-4, "angle": 1e-4, "compliance": 1e-8, "gear": 1e-4,
                             "backlash": 1e-5}[p.kind] for p in params])
        t_fd, r_fd = best_time(lambda: least_squares(residuals, x0, jac="2-point", method="lm", x_scale=x_scale), 1)
        t_an, r_an = best_time(lambda: least_squares(residuals, x0, jac=jacobian, method="lm", x_scale=x_scale), 1)
        ours = f_linear.state
        # agreement: predicted positions of the two solutions, and the costs
        dp = np.abs(predict(ours, data) - predict(apply_step(start, params, r_fd.x), data)).max()
        cost_ours = float(np.sum((f_linear.residuals * w[:, None]) ** 2))
        name = "+".join(layers)
        say(f"{name}: {P} parameters, {3 * len(data)} residuals")
        say(f"  ours, robust (what calibrate runs): {t_robust * 1e3:8.1f} ms  {f_robust.iterations:3d} iterations, "
            f"{f_robust.jacobian_evaluations} Jacobians, {t_robust / f_robust.iterations * 1e3:.2f} ms per iteration")
        say(f"  ours, least squares               : {t_linear * 1e3:8.1f} ms  {f_linear.iterations:3d} iterations, "
            f"{t_linear / f_linear.iterations * 1e3:.2f} ms per iteration")
        say(f"  one analytic Jacobian ({len(data)} x 3 x {P})  : {t_jac * 1e3:8.2f} ms")
        say(f"  scipy LM, finite differences      : {t_fd * 1e3:8.1f} ms  nfev {r_fd.nfev} (as scipy counts), "
            f"{r_fd.njev if r_fd.njev is not None else '-'} Jacobians")
        say(f"  scipy LM, our analytic Jacobian   : {t_an * 1e3:8.1f} ms  nfev {r_an.nfev}, "
            f"{r_an.njev} Jacobians")
        say(f"  ratio scipy-FD / ours (least squares): {t_fd / t_linear:6.1f} x;  scipy-analytic / ours: "
            f"{t_an / t_linear:5.1f} x")
        say(f"  solutions agree: max position difference {dp * 1e6:.3f} um; cost ours {cost_ours:.2f}, "
            f"scipy-FD {2 * r_fd.cost:.2f}, scipy-analytic {2 * r_an.cost:.2f}")
        say(f"  target: robust identification < {TARGET_S} s: {'met' if t_robust < TARGET_S else 'NOT met'}")
        say()
        rows.append((name, t_robust))

    report_whole_calibrate(say, nominal, data, args.repeats)
    say("load average at the end: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    report.write(RESULTS)
    return 0 if all(t < TARGET_S for _, t in rows[:1]) else 1


if __name__ == "__main__":
    sys.exit(main())
