"""Correction benchmark: batched joint-space correction against Drake's InverseKinematics,
and compensation-table generation with parallel chunks.

    python benchmarks/correction.py [--targets 100000] [--drake-points 100] [--table-nodes 40000]

In one run, on the KUKA KR 210 R2700 of the reference cell with a calibrated-style model
(DH errors of REFERENCE_CELL.md size, base and tool frames, compliance, gear and backlash):

- batched correction (compensation.correction.targets.correct_targets: nominal solve, calibrated
  solve with every error term, virtual targets and the per-row checks, no collision check,
  backlash not compensated) of N random reachable targets, in targets per second, for two
  kinds of seeds: the nominal program's joints (the usual case: the targets come from the
  controller's program) and seeds 0.6 deg off on every joint; and the estimates (mean and
  largest corrections, rows refused), to be seen unchanged from run to run;
- the same correction by its reference path (correct_targets(reference=True): the same iteration
  with the full trigonometry in every evaluation and LAPACK's inverses, the path before the
  evaluations near the start), timed on the nominal seeds, and the agreement: the rows passing
  every check, the largest difference of the joint corrections on the rows passing in both (the
  rows right after a refused row counted apart with backlash along the rows: a refused row next
  to a singularity diverges chaotically in either path, and the next row's play state follows
  its command), the reference's residuals;
- the same with backlash compensated along the row order (approach_direction="sequence":
  robots.error_model.backlash_sequence, vectorised), on the first 10 000 targets (the figure
  of earlier runs) and on all N, each against the same targets without backlash;
- the bad-seed diagnostic of the refused rows (trajectories.configurations.reachable_from_candidate_seeds:
  the poses beyond the arm's reach told without IK, then the nearest seed, then the others for the
  poses not reached yet) against the rows one at a time (choose_configuration, every seed, as
  correct_targets did before), on the same rows, with the verdicts compared;
- Drake's InverseKinematics (SNOPT, position box +-1e-6 m, orientation 1e-6 rad, joint
  limits) point by point on a sample of the same targets from the off seeds. It solves the
  rigid nominal model only, half of what a correction needs (Drake's kinematics carry no
  compliance or gear terms), so the ratio flatters Drake;
- table generation (compensation.correction.table.cartesian_table) of a Cartesian grid with one
  process and with chunks in forked worker processes on every core, and the speedup
  (benchmarks/table_parallel.py measures it in repeated pairs, with CPU seconds).

The correction's inner loops are compiled (numba: robots/kernels.py, compensation/correction/kernels.py);
their first calls (compile, or load from numba's cache) are timed apart and printed, and excluded
from the timings, which are warm runs (best of --repeats).

The figures are printed and written to benchmarks/results/correction.txt. The correction,
the diagnostic and Drake's IK are timed in CPU seconds of this process (time.process_time:
the machine is shared, and wall time counts other users' work); the table in wall time
(its chunks run in forked workers).
Timings pin BLAS to one thread (benchmarks/table_common.py, imported before numpy), so the
parallel chunks, not BLAS threads, use the cores.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import platform
import sys
import time

from table_common import RESULTS, ROOT, calibrated_style_model, table_case, write_results

import numba
import numpy as np

from compensation.correction.models import CalibratedModel, controller_model
from compensation.correction.table import cartesian_table
from compensation.correction.targets import correct_targets
from trajectories.configurations import candidate_seeds


def workspace(controller, n: int, rng) -> np.ndarray:
    lo, hi = controller.q_min + np.deg2rad(5), controller.q_max - np.deg2rad(5)
    q = rng.uniform(lo, hi, (n, controller.n_joints))
    q[:, 3] = rng.uniform(-2.5, 2.5, n)
    q[:, 4] = rng.choice([-1, 1], n) * rng.uniform(0.3, 2.0, n)  # away from the wrist singularity
    q[:, 5] = rng.uniform(-3.0, 3.0, n)
    return q


def best_of(f, repeats: int, clock=time.process_time):
    """The best of ``repeats`` timings of f() by ``clock`` (CPU seconds of this process by
    default: on the shared, loaded machine the honest figure for single-process work), and f()'s
    last result."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = clock()
        out = f()
        best = min(best, clock() - t0)
    return best, out


def drake_ik(controller, targets, seeds) -> tuple[float, np.ndarray]:
    from pydrake.math import RotationMatrix  # noqa: PLC0415
    from pydrake.multibody.inverse_kinematics import InverseKinematics  # noqa: PLC0415
    from pydrake.solvers import SnoptSolver  # noqa: PLC0415

    from robots.plant import build_plant  # noqa: PLC0415
    rp = build_plant(controller, None)
    solver = SnoptSolver()
    plant, world, tool = rp.plant, rp.plant.world_frame(), rp.tool_frame
    ok = np.zeros(len(targets), dtype=bool)

    def one(T, seed):
        ik = InverseKinematics(plant, rp.plant_context, with_joint_limits=True)
        ik.AddPositionConstraint(tool, np.zeros(3), world, T[:3, 3] - 1e-6, T[:3, 3] + 1e-6)
        ik.AddOrientationConstraint(world, RotationMatrix(T[:3, :3]), tool, RotationMatrix(), 1e-6)
        ik.prog().SetInitialGuess(ik.q(), rp.plant_positions(seed))
        return solver.Solve(ik.prog()).is_success()

    one(targets[0], seeds[0])  # warm up
    t0 = time.process_time()
    for k, (T, s) in enumerate(zip(targets, seeds)):
        ok[k] = one(T, s)
    return (time.process_time() - t0) / len(targets), ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", type=int, default=100_000)
    ap.add_argument("--drake-points", type=int, default=100)
    ap.add_argument("--table-nodes", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(RESULTS / "correction.txt"))
    args = ap.parse_args(argv)

    model, nominal = calibrated_style_model()
    controller = controller_model(model, nominal)
    rng = np.random.default_rng(0)
    q = workspace(controller, args.targets, rng)
    targets = CalibratedModel(model).pose(q)  # reachable by the calibrated model
    jit = jit_line(model, controller, targets[:200], q[:200])
    # the nominal program's joints for these targets: what a user's targets file carries
    exact = correct_targets(model, controller, targets, q)
    q_nominal = exact.q_nominal
    off = q_nominal + np.deg2rad(0.6) * rng.choice([-1.0, 1.0], q.shape)
    lines = [f"correction benchmark ({platform.node()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
             f"numpy {np.__version__}, numba {numba.__version__}, BLAS 1 thread)",
             f"model: {nominal.name} calibrated-style (DH, base, tool, compliance, gear, backlash); "
             f"{args.targets} random reachable targets", jit]
    for label, seeds, kwargs in (("seeds = the nominal program's joints", q_nominal, {}),
                                 ("seeds 0.6 deg off on every joint", off, {})):
        t, corr = best_of(lambda: correct_targets(model, controller, targets, seeds, **kwargs), args.repeats)
        rate = args.targets / t
        lines.append(f"batched correction, {label}: {t:.3f} s CPU = {rate:,.0f} targets/s "
                     f"({100 * corr.reached.mean():.2f} % reached, {100 * corr.ok.mean():.2f} % pass every check); "
                     + residual_text(corr))
        if label.startswith("seeds 0.6"):
            rate_off = rate
        else:
            rate_nominal, corr_nominal = rate, corr
    t_ref, ref = best_of(lambda: correct_targets(model, controller, targets, q_nominal, reference=True), 1)
    lines.append(f"reference path (reference=True: full trigonometry in every evaluation, LAPACK's inverses), nominal "
                 f"seeds: {t_ref:.3f} s CPU = {args.targets / t_ref:,.0f} targets/s (the fast path "
                 f"{rate_nominal * t_ref / args.targets:.2f} x of it); " + agreement_text(corr_nominal, ref))
    widths = CalibratedModel(model).backlash
    for m in sorted({min(10_000, args.targets), args.targets}):
        t_plain, plain = best_of(lambda: correct_targets(model, controller, targets[:m], q_nominal[:m]), args.repeats)
        t_b, seq = best_of(lambda: correct_targets(model, controller, targets[:m], q_nominal[:m],
                                                   approach_direction="sequence"), args.repeats)
        lines.append(f"with backlash compensated along the row order (play model, robots.error_model.backlash_sequence, "
                     f"vectorised), {m} targets: {t_b:.3f} s CPU = {m / t_b:,.0f} targets/s; the same targets without "
                     f"backlash {m / t_plain:,.0f} targets/s ({t_plain / t_b:.2f} x of it); {seq.unreachable.sum()} "
                     f"unreachable rows checked against the candidate seeds in each call; " + residual_text(seq))
        rate_seq = m / t_b
    ref_seq = correct_targets(model, controller, targets[:m], q_nominal[:m], approach_direction="sequence",
                              reference=True)
    lines.append(f"  the same against the reference path, {m} targets: " + agreement_text(seq, ref_seq))
    d_seq = np.abs(seq.q_corrected - plain.q_corrected).max(axis=1)[seq.ok & plain.ok]
    lines.append(f"  backlash changes the corrected joints by {np.rad2deg(np.median(d_seq)) * 3600:.2f} arcsec median, "
                 f"{np.rad2deg(d_seq.max()) * 3600:.2f} max "
                 f"(widths {np.array2string(np.rad2deg(widths) * 3600, precision=1)} arcsec)")
    # the estimates, to be seen unchanged from run to run
    jc = corr.joint_correction_rad[corr.ok]
    lines.append(f"estimates (off seeds, rows passing every check): joint correction {np.rad2deg(jc.mean()):.6f} deg "
                 f"mean, {np.rad2deg(jc.max()):.6f} max; position correction "
                 f"{corr.position_correction_m[corr.ok].mean() * 1e3:.6f} mm mean; "
                 f"{int((~corr.ok).sum())} rows refused, {int(corr.unreachable.sum())} unreachable")
    lines.append(bad_seed_line(controller, targets, np.nonzero(exact.unreachable | ~exact.reached)[0][:40]))
    sample = rng.choice(args.targets, size=min(args.drake_points, args.targets), replace=False)
    t_drake, ok = drake_ik(controller, targets[sample], off[sample])
    lines.append(f"Drake InverseKinematics + SNOPT, point by point, {len(sample)} of the targets from the off seeds "
                 f"(nominal model only): {t_drake * 1e3:.2f} ms CPU per target = {1 / t_drake:,.0f} targets/s "
                 f"({100 * ok.mean():.0f} % solved)")
    lines.append(f"ratio batched correction / Drake IK: {rate_nominal * t_drake:,.0f} x (nominal seeds), "
                 f"{rate_off * t_drake:,.0f} x (off seeds); with backlash along the rows {rate_seq * t_drake:,.0f} x")
    lines.append(f"goal >= 200 x Drake IK (nominal seeds): {'met' if rate_nominal * t_drake >= 200 else 'NOT met'}; "
                 f"goal >= 100,000 targets/s with backlash along the rows: {'met' if rate_seq >= 100_000 else 'NOT met'}")
    lines.append(f"load average after the correction runs: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
                 "(other users' work slows both sides of each ratio)")

    lines += table_lines(model, args.table_nodes)
    return write_results(lines, args.out)


KERNEL_DIRS = (ROOT / "robots", ROOT / "compensation" / "correction")


def jit_line(model, controller, targets, seeds) -> str:
    """The compiled kernels' first calls (numba: compiled, or loaded from its cache in the modules'
    __pycache__, or NUMBA_CACHE_DIR), timed apart: every path the benchmark takes, on a few rows; the
    timings below are warm runs and exclude it. For the cold compile (a clean clone's): delete
    __pycache__/*.nbi and *.nbc under robots/ and compensation/correction/ first, or point
    NUMBA_CACHE_DIR at an empty folder."""
    where = [Path(numba.config.CACHE_DIR)] if numba.config.CACHE_DIR else [d / "__pycache__" for d in KERNEL_DIRS]
    cached = sum(len(list(d.rglob(f"*.{ext}"))) for d in where for ext in ("nbi", "nbc"))
    t0 = time.perf_counter()
    for kwargs in ({}, {"approach_direction": "sequence"}, {"orientation": False}):
        correct_targets(model, controller, targets, seeds, **kwargs)
    seconds = time.perf_counter() - t0
    how = f"loaded from numba's cache, {cached} files" if cached else "cold compile, no cache"
    return (f"compiled kernels (numba): first calls {seconds:.2f} s wall ({how}), excluded from every timing below "
            "(warm runs, best of the repeats)")


def agreement_text(fast, ref) -> str:
    """The fast correction against the reference path: rows passing, their joint corrections and residuals."""
    both = fast.ok & ref.ok
    dq = np.abs((fast.q_corrected - fast.q_nominal) - (ref.q_corrected - ref.q_nominal)).max(axis=1)
    after_refused = np.zeros(len(dq), dtype=bool)
    after_refused[1:] = ~fast.ok[:-1] | ~ref.ok[:-1]  # along the rows: a refused row's command before it
    text = (f"same rows pass every check: {bool(np.array_equal(fast.ok, ref.ok))}, reached: "
            f"{int((fast.reached != ref.reached).sum())} rows differ; joint corrections of the rows passing in both: "
            f"max difference {dq[both].max():.1e} rad")
    if (dq[both] > 1e-9).any():
        text += (f" ({int((dq[both] > 1e-9).sum())} rows past 1e-9 rad, {int((dq[both & after_refused] > 1e-9).sum())} "
                 f"of them right after a refused row; the others {dq[both & ~after_refused].max():.1e} rad)")
    return text + f"; reference {residual_text(ref)}"


def residual_text(corr) -> str:
    """The calibrated model's position error left at the corrected joints, rows reached."""
    r = corr.residual_m[corr.reached]
    return f"residual {np.median(r) * 1e9:.3f} nm median, {r.max() * 1e9:.3f} nm max"


def bad_seed_line(controller, targets: np.ndarray, rows: np.ndarray) -> str:
    """The bad-seed diagnostic, batched against the rows one at a time (choose_configuration, as before)."""
    from trajectories.configurations import beyond_reach, choose_configuration, reachable_from_candidate_seeds  # noqa: PLC0415
    from trajectories.plan_options import PlanningError  # noqa: PLC0415
    t_rows, batched = best_of(lambda: reachable_from_candidate_seeds(controller, targets[rows]), 1)

    def one_by_one():
        found = []
        for k in rows:
            try:
                choose_configuration(controller, targets[k])
                found.append(True)
            except PlanningError:
                found.append(False)
        return np.array(found)
    t_one, single = best_of(one_by_one, 1)
    return (f"bad-seed diagnostic on {len(rows)} refused rows x {len(candidate_seeds(controller))} candidate seeds: "
            f"batched {t_rows:.3f} s CPU, row by row (as before) {t_one:.3f} s: {t_one / t_rows:.1f} x; "
            f"same verdicts: {bool(np.array_equal(batched, single))} ({int(batched.sum())} reachable elsewhere, "
            f"{int(beyond_reach(controller, targets[rows]).sum())} told beyond the arm's reach without IK)")


def table_lines(model, table_nodes: int) -> list[str]:
    """Table generation with one process and with forked chunks on every core."""
    case = table_case(table_nodes)
    controller, side, step, box, rpy = case.controller, case.side, case.step, case.box, case.rpy
    base = controller.base
    cores = os.cpu_count() or 1
    chunk = max(1000, -(-side ** 3 // (2 * cores)))
    wall = time.perf_counter  # forked workers: their CPU is not this process's
    t1, r1 = best_of(lambda: cartesian_table(model, controller, box, step, rpy, jobs=1, chunk=chunk, holdout=0,
                                             frame=base), 1, wall)
    t2, r2 = best_of(lambda: cartesian_table(model, controller, box, step, rpy, jobs=cores, chunk=chunk,
                                             holdout=200, frame=base), 1, wall)
    nodes = len(r1.frame)
    h = r2.holdout
    return [f"table, {nodes} nodes ({side}^3, step {step * 1e3:.1f} mm), {r1.chunks} chunks: 1 process "
            f"{r1.seconds:.2f} s ({nodes / r1.seconds:,.0f} nodes/s), {r2.workers} {r2.seconds:.2f} s "
            f"({nodes / r2.seconds:,.0f} nodes/s): speedup {r1.seconds / r2.seconds:.2f} x "
            f"(whole command incl. seeding: {t1:.2f} s / {t2:.2f} s)",
            f"table interpolation error on {h['points']} held-out points: position "
            f"{h['position_error_mm']['mean']:.5f} mm mean, {h['position_error_mm']['max']:.5f} mm max"]


if __name__ == "__main__":
    sys.exit(main())
