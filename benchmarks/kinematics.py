"""Kinematics benchmark: batched FK (numpy) and IK (damped least squares on the compiled chain,
robots.kernels) of the KUKA KR 210 R2700 against Drake.

    python benchmarks/kinematics.py [--configurations 100000] [--drake-ik-points 50]

For random configurations inside the joint limits it measures, in one run:
- batched forward kinematics (robots.kinematics.tool_pose, and link_frames for every link
  frame) in configurations per second, against Drake's forward kinematics of the plant
  from robots.plant.build_plant, one configuration at a time;
- batched inverse kinematics (robots.ik.inverse_kinematics) of the tool poses of
  those configurations, from seeds perturbed by 0.2 rad, against Drake's
  InverseKinematics solved point by point with SNOPT on a sample of the same targets from
  the same seeds, both to 1e-6 m and 1e-6 rad (Drake: a position box of +-1e-6 m per axis
  and an orientation constraint of 1e-6 rad; ours: the norm of each error below 1e-6).
The ratios are printed and written to benchmarks/results/kinematics.txt.

Timings pin BLAS to one thread (OPENBLAS_NUM_THREADS=1, set by benchmarks/_bench.py before
numpy is imported): threaded BLAS makes them swing widely on a small machine.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, before any installed copy
from benchmarks import _bench  # noqa: E402  (first: BLAS on one thread before numpy is imported)

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from robots.description import load_robot  # noqa: E402
from robots.kinematics import link_frames, tool_pose  # noqa: E402
from robots.ik import inverse_kinematics  # noqa: E402
from robots.transforms import rotation_error  # noqa: E402

ROBOT = "kuka_kr210_r2700"
TOLERANCE = 1e-6  # m and rad
SEED_NOISE = 0.2  # rad
FK_TARGET = 1e6  # configurations per second
IK_TARGET = 50.0  # times Drake's per-point rate


def best_time(fn, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def pose_errors(robot, q: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = tool_pose(robot, q)
    return (np.linalg.norm(T[:, :3, 3] - targets[:, :3, 3], axis=1),
            np.linalg.norm(rotation_error(targets[:, :3, :3], T[:, :3, :3]), axis=1))


def drake_fk(rp, q: np.ndarray) -> tuple[float, float]:
    """Seconds per configuration of Drake FK (SetPositions + CalcPoseInWorld of the tool frame),
    and the largest difference from the numpy tool poses."""
    plant, ctx, model, frame = rp.plant, rp.plant_context, rp.model_instance, rp.tool_frame
    positions = [rp.plant_positions(qi) for qi in q]  # controller -> plant angles, outside the timing
    out = np.empty((len(q), 4, 4))

    def run():
        for k, p in enumerate(positions):
            plant.SetPositions(ctx, model, p)
            out[k] = frame.CalcPoseInWorld(ctx).GetAsMatrix4()

    seconds = best_time(run, 3) / len(q)
    return seconds, float(np.abs(out - tool_pose(rp.robot, q)).max())


def drake_ik(rp, targets: np.ndarray, seeds: np.ndarray, *, tight: bool, repeats: int = 3) -> dict:
    """Drake InverseKinematics + SNOPT, one target at a time, from the given (in-limit) seeds.

    tight=False: the nominal constraints, a position box of +-1e-6 m per axis and an
    orientation bound of 1e-6 rad, SNOPT's default options. Drake writes the orientation
    bound as a constraint on the trace of R (trace >= 1 + 2 cos(theta_bound)), which SNOPT's
    default feasibility tolerance (1e-6) satisfies at about 1e-3 rad: not the same accuracy.
    tight=True: what it takes for Drake's answers to meet 1e-6 m (error norm) and 1e-6 rad:
    a box of +-0.99e-6 / sqrt(3) m, theta_bound 0.5e-6 rad, major feasibility tolerance 1e-13.
    """
    from pydrake.math import RotationMatrix  # noqa: PLC0415
    from pydrake.multibody.inverse_kinematics import InverseKinematics  # noqa: PLC0415
    from pydrake.solvers import SnoptSolver, SolverOptions  # noqa: PLC0415

    solver = SnoptSolver()
    if not solver.available() or not solver.enabled():
        raise SystemExit("SNOPT is not available in this Drake build")
    options = SolverOptions()
    if tight:
        box, theta = 0.99 * TOLERANCE / np.sqrt(3.0), 0.5 * TOLERANCE
        options.SetOption(SnoptSolver.id(), "Major feasibility tolerance", 1e-13)
    else:
        box, theta = TOLERANCE, TOLERANCE
    plant, world, tool = rp.plant, rp.plant.world_frame(), rp.tool_frame
    robot = rp.robot

    def solve_one(T, seed):
        t0 = time.perf_counter()
        ik = InverseKinematics(plant, rp.plant_context, with_joint_limits=True)
        p = T[:3, 3]
        ik.AddPositionConstraint(tool, np.zeros(3), world, p - box, p + box)
        ik.AddOrientationConstraint(world, RotationMatrix(T[:3, :3]), tool, RotationMatrix(), theta)
        prog = ik.prog()
        prog.SetInitialGuess(ik.q(), rp.plant_positions(seed))
        t1 = time.perf_counter()
        result = solver.Solve(prog, None, options)
        t2 = time.perf_counter()
        return result.is_success(), robot.controller_angles(result.GetSolution(ik.q())), t1 - t0, t2 - t1

    solve_one(targets[0], seeds[0])  # warm up (first solve loads and sets up SNOPT)
    q_out = np.empty_like(seeds)
    flags = np.zeros(len(targets), dtype=bool)
    setup = solve = np.inf
    for _ in range(repeats):  # the best of a few passes over the sample, as for the batched solver
        setup_pass = solve_pass = 0.0
        for k, (T, seed) in enumerate(zip(targets, seeds)):
            flags[k], q_out[k], t_setup, t_solve = solve_one(T, seed)
            setup_pass += t_setup
            solve_pass += t_solve
        setup, solve = min(setup, setup_pass), min(solve, solve_pass)
    pos, rot = pose_errors(robot, q_out, targets)
    met = (pos < TOLERANCE) & (rot < TOLERANCE) & robot.within_limits(q_out, margin=-1e-9)
    return {"q": q_out, "solver_success": flags, "position_error": pos, "orientation_error": rot,
            "met": met, "setup_s": setup / len(targets), "solve_s": solve / len(targets)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example: python benchmarks/kinematics.py --drake-ik-points 50")
    parser.add_argument("--configurations", type=int, default=100_000)
    parser.add_argument("--drake-fk-points", type=int, default=2000)
    parser.add_argument("--drake-ik-points", type=int, default=50)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "kinematics.txt")
    args = parser.parse_args(argv)

    from importlib.metadata import version  # noqa: PLC0415

    from robots.plant import build_plant  # noqa: PLC0415  (imports Drake: after the arguments)

    report = _bench.Report()
    robot = load_robot(ROBOT)
    rng = np.random.default_rng(args.seed)
    N = args.configurations
    q = rng.uniform(robot.q_min, robot.q_max, (N, robot.n_joints))
    targets = tool_pose(robot, q)
    seeds = np.clip(q + rng.normal(0.0, SEED_NOISE, q.shape), robot.q_min, robot.q_max)

    report.say(f"Kinematics benchmark: {robot.vendor} {robot.model} ({ROBOT}), {N} random configurations in the "
               "joint limits")
    for line in _bench.machine_lines(f"drake {version('drake')}"):
        report.say(line)
    report.say()
    rp = build_plant(robot, cell=None, cache=False)
    forward_kinematics(report.say, robot, rp, q, min(args.drake_fk_points, N))
    report.say()
    inverse_kinematics_section(report.say, robot, rp, targets, seeds, min(args.drake_ik_points, N))
    report.write(args.out)
    return 0


def forward_kinematics(say, robot, rp, q: np.ndarray, M: int) -> None:
    """Batched numpy FK (tool_pose, link_frames) against Drake's, one configuration at a time, on M of them."""
    N = len(q)
    t_tool = best_time(lambda: tool_pose(robot, q), 5)
    t_frames = best_time(lambda: link_frames(robot, q), 3)
    drake_fk_s, fk_diff = drake_fk(rp, q[:M])
    fk_rate, frames_rate, drake_fk_rate = N / t_tool, N / t_frames, 1.0 / drake_fk_s
    say("Forward kinematics")
    say(f"  numpy tool_pose, batched      : {fk_rate:12,.0f} configs/s  ({t_tool * 1e3:.1f} ms for {N})")
    say(f"  numpy link_frames (all frames): {frames_rate:12,.0f} configs/s  ({t_frames * 1e3:.1f} ms for {N})")
    say(f"  Drake plant, one at a time    : {drake_fk_rate:12,.0f} configs/s  ({drake_fk_s * 1e6:.2f} us each, {M} configs)")
    say(f"  ratio batched / Drake         : {fk_rate / drake_fk_rate:12.1f} x      (largest difference {fk_diff:.1e} m)")
    say(f"  target >= {FK_TARGET:,.0f} configs/s: {'met' if fk_rate >= FK_TARGET else 'NOT met'}")


def inverse_kinematics_section(say, robot, rp, targets: np.ndarray, seeds: np.ndarray, K: int) -> None:
    """Batched damped-least-squares IK against Drake IK + SNOPT (at the same tolerance, and nominal) on K targets."""
    N = len(targets)
    t_ik = np.inf
    for _ in range(2):  # best of two runs: the machine may be busy with something else
        t0 = time.perf_counter()
        res = inverse_kinematics(robot, targets, seeds, position_tolerance=TOLERANCE, orientation_tolerance=TOLERANCE)
        t_ik = min(t_ik, time.perf_counter() - t0)
    ik_rate = N / t_ik
    pos, rot = pose_errors(robot, res.q, targets)
    ok = res.success
    tight = drake_ik(rp, targets[:K], seeds[:K], tight=True)
    nominal = drake_ik(rp, targets[:K], seeds[:K], tight=False)
    say(f"Inverse kinematics (tolerance {TOLERANCE:g} m / {TOLERANCE:g} rad on the error norms; "
        f"seeds = solutions + N(0, {SEED_NOISE} rad), clamped to the limits)")
    say(f"  batched DLS (compiled chain) : {ik_rate:12,.0f} targets/s ({t_ik:.2f} s for {N}, best of 2; "
        f"{res.iterations} iterations; "
        f"{int((res.starts > 1).sum())} targets restarted)")
    say(f"      success {ok.mean() * 100:.3f} % ({int((~ok).sum())} failed, reported as such); "
        f"on the Drake sample {int(ok[:K].sum())}/{K}")
    say(f"      largest error of the solved: {pos[ok].max():.2e} m, {rot[ok].max():.2e} rad; all within limits: "
        f"{bool(robot.within_limits(res.q).all())}")

    def drake_lines(label, d):
        say(f"  {label:30s}: {1.0 / d['solve_s']:12,.1f} targets/s ({d['solve_s'] * 1e3:.2f} ms per solve, best of 3 passes; "
            f"{(d['solve_s'] + d['setup_s']) * 1e3:.2f} ms with building the program), {K} targets")
        say(f"      SNOPT success {int(d['solver_success'].sum())}/{K}; {int(d['met'].sum())}/{K} meet "
            f"{TOLERANCE:g} m / {TOLERANCE:g} rad; largest error {d['position_error'].max():.2e} m, "
            f"{d['orientation_error'].max():.2e} rad")

    drake_lines("Drake IK+SNOPT, same tolerance", tight)
    drake_lines("Drake IK+SNOPT, nominal", nominal)
    say("      (nominal: box +-1e-6 m, theta_bound 1e-6 rad, SNOPT defaults: the orientation ends near 1e-3 rad;")
    say("       same tolerance: box +-0.99e-6/sqrt(3) m, theta_bound 0.5e-6 rad, major feasibility tolerance 1e-13)")
    ratio = ik_rate * tight["solve_s"]
    say(f"  ratio batched / Drake solve   : {ratio:12.1f} x      at the same tolerance "
        f"(with building the program: {ik_rate * (tight['solve_s'] + tight['setup_s']):.1f} x; "
        f"against the nominal, less accurate Drake: {ik_rate * nominal['solve_s']:.1f} x)")
    say(f"  target >= {IK_TARGET:.0f} x: {'met' if ratio >= IK_TARGET else 'NOT met'}")


if __name__ == "__main__":
    sys.exit(main())
