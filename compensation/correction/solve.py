"""The solvers of a correction: the nominal IK near the seeds and the calibrated model's
inverse from there, batched, with the smallest singular values of the Jacobians.

Speed (200 x Drake's IK is the goal, benchmarks/correction.py): the inner loops are compiled
(compensation.correction.kernels and robots.kernels, numba), block by block of 64 rows held as
structure of arrays, so that the loops over rows vectorise and a row's numbers stay in the cache
from its first evaluation to its last:

- the nominal solve is a full-step Newton iteration with a fresh Jacobian (kernels.newton_rows);
  its first pass is the residual alone (from a program's seeds nearly every row has converged
  there, and needs no Jacobian); the rows it cannot solve (a far seed, a singularity) go through
  robots.ik.inverse_kinematics (damped least squares, robots.kernels.dls_rows);
- the calibrated solve starts from the nominal solution and is a quasi-Newton iteration
  with the nominal Jacobian there, factorised once: the two models differ by millimetres,
  so the iteration contracts by about 1e-3 per step and needs two or three model poses;
- gravity torques (the compliance term) are evaluated once, at the nominal solution, with the
  Jacobian there (robots.kernels.torques_and_jacobian): the correction moves the joints by a few
  1e-3 rad, which changes the deflection by 1e-3 of itself (a few 1e-9 rad); a second pass
  iterates with the torques at the corrected command;
- every evaluation of the calibrated model is near its start (a few 1e-3 rad), so it turns
  the start's cosines and sines by the angle since it instead of calling the trigonometry
  (compensation.correction.near); the step matrices are inverted by 3 x 3 blocks (inverse_soa),
  whose inverse serves both the quasi-Newton step and the singular values; each row keeps its
  residual from its last evaluation.

reference=True (solve_calibrated, correction.targets.correct_targets) runs the same
iteration with the full trigonometry in every evaluation and LAPACK's inverses: the path
the fast one is checked against (tests/test_correction_batched.py, benchmarks/correction.py),
the same joints to rounding (5e-14 rad on the benchmark's rows that pass every check).
Rows that diverge next to a singularity (refused there) are chaotic: rounding alone sends
them elsewhere, in either path.
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.ik import _pose_residual, _soa_poses, inverse_kinematics
from robots.kernels import angle_arrays, chain_arrays
from robots.kinematics import tool_pose

from compensation.correction import kernels
from compensation.correction.models import CalibratedModel
from compensation.correction.near import NearStart, Reference, near_model, row_major_poses


def smallest_singular_values(J: np.ndarray, iterations: int = 12) -> np.ndarray:
    """Smallest singular value (N,) of square matrices J (N, n, n): 1 / the largest of J^-1,
    by batched power iteration on J^-T J^-1 (near a singularity, where the value matters,
    the smallest singular value is well separated and the iteration converges in a few
    steps; where the two smallest are close it may overestimate, by up to their ratio). Singular rows give 0."""
    return _smallest_singular_values(inverse_soa(J), iterations)


def _inverse(J: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(J)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(J)


def inverse_soa(J: np.ndarray, well_conditioned: float = 1e-4, row_scale: np.ndarray | None = None) -> np.ndarray:
    """The inverses of square matrices J (N, n, n) as structure of arrays (n, n, N) (entry i, j
    of every inverse a contiguous row of the view; the rows' matrices contiguous underneath:
    ``.transpose(2, 0, 1)`` of it is C-contiguous); with row_scale (n,), of diag(row_scale) J.
    For n = 6 by 3 x 3 blocks (compensation.correction.kernels.inverse6_rows), J = [[A, B], [C, D]]:
    with S = A - B D^-1 C (the Schur complement of D), J^-1 = [[S^-1, -S^-1 B D^-1], [-D^-1 C S^-1,
    D^-1 + D^-1 C S^-1 B D^-1]], the 3 x 3 inverses in closed form -- for the scaled Jacobian of an
    arm with a (near-)spherical wrist D holds the wrist's axes and S is the wrist point's Jacobian,
    both well conditioned away from the wrist and arm singularities, and det J = det D det S. Rows
    where D or S is nearer singular than ``well_conditioned`` (see kernels._inv3), and any other n,
    go through np.linalg.inv (LAPACK, pinv where one is exactly singular): the same to rounding
    (1e-14 relative at the 99.9th percentile of the benchmark's rows, 1e-12 at worst, next to
    singularities, where the rows are refused on their singular value)."""
    N, n = J.shape[0], J.shape[1]
    scale = np.ones(n) if row_scale is None else np.asarray(row_scale, dtype=float)
    if n != 6 or J.shape[2] != 6:
        return _inverse(J * scale[:, None]).transpose(1, 2, 0)
    J = np.ascontiguousarray(J, dtype=float)
    P = np.empty((N, 6, 6))
    ok = np.empty(N, dtype=bool)
    kernels.inverse6_rows(J, np.ascontiguousarray(scale), float(well_conditioned), P, ok)
    bad = np.nonzero(~ok)[0]
    if bad.size:
        P[bad] = _inverse(J[bad] * scale[:, None])
    return P.transpose(1, 2, 0)


def _smallest_singular_values(P: np.ndarray, iterations: int = 12) -> np.ndarray:
    """smallest_singular_values() from the inverses P (n, n, N) (inverse_soa): the power iteration
    of compensation.correction.kernels.smallest_singular_rows, row by row."""
    rows = np.ascontiguousarray(np.asarray(P).transpose(2, 0, 1), dtype=float)
    out = np.empty(rows.shape[0])
    kernels.smallest_singular_rows(rows, int(iterations), out)
    return out


def _scaled(J: np.ndarray, length: float) -> np.ndarray:
    Js = J.copy()
    Js[:, :3] /= length
    return Js


def _newton_nominal(robot: Robot, targets: np.ndarray, seeds: np.ndarray, tolerance: float,
                    rot_tolerance: float, iterations: int = 8, max_step: float = 0.2):
    """Full-step Newton from seeds, row by row (compensation.correction.kernels.newton_rows: the
    residual alone first, from a program's seeds nearly every row has converged there); returns q,
    converged (N,) and the position and orientation errors (N,) of the converged rows at their
    solution. A row whose step would exceed max_step is given up on (the damped solver takes it)."""
    N, n = seeds.shape
    q = np.array(seeds, dtype=float, order="C")
    done = np.zeros(N, dtype=bool)
    pos, rot = np.zeros(N), np.zeros(N)
    kernels.newton_rows(chain_arrays(robot, frames=False, tool=True), angle_arrays(robot), row_major_poses(
        _soa_poses(targets)), q, max(robot.reach(), 1e-3), float(tolerance), float(rot_tolerance), int(iterations),
        float(max_step), n == 6, done, pos, rot)
    return q, done, pos, rot


def solve_nominal(robot: Robot, targets: np.ndarray, seeds: np.ndarray, *, tolerance: float = 1e-7,
                  rot_tolerance: float = 1e-6):
    """Nominal IK near the seeds (Newton, then damped least squares for the rest, no
    restarts: the seeds choose the configuration). Returns an IKResult-like tuple
    (q, success, position_error, orientation_error)."""
    N, n = targets.shape[0], robot.n_joints
    seeds = np.array(np.broadcast_to(seeds, (N, n)), dtype=float)
    q, done, pos, rot = _newton_nominal(robot, targets, np.clip(seeds, robot.q_min, robot.q_max),
                                                  tolerance, rot_tolerance)
    rest = np.nonzero(~done | ~robot.within_limits(q))[0]
    if rest.size:
        res = inverse_kinematics(robot, targets[rest], seeds[rest], position_tolerance=tolerance,
                                 orientation_tolerance=rot_tolerance, restarts=0, max_iterations=200)
        q[rest] = res.q
        # the errors of the rows the damped solver took (the others: from the Newton's last evaluation)
        T = tool_pose(robot, q[rest])
        pos[rest] = np.linalg.norm(targets[rest, :3, 3] - T[:, :3, 3], axis=1)
        rot[rest] = np.linalg.norm(_pose_residual(targets[rest], T)[:, 3:], axis=1)
    ok = (pos < 10 * tolerance) & (rot < 10 * rot_tolerance) & robot.within_limits(q)
    return q, ok, pos, rot


def solve_calibrated(cal: CalibratedModel, targets: np.ndarray, q_start: np.ndarray, J_start: np.ndarray, *,
                     direction: np.ndarray | None = None, tolerance: float = 1e-7, rot_tolerance: float = 1e-6,
                     orientation: bool = True, iterations: int = 6, reference: bool = False, tau_start=False):
    """Quasi-Newton from q_start with the (rigid) Jacobian J_start there, factorised once;
    gravity torques at q_start (tau_start if the caller has them). Returns q, position error,
    orientation error, converged. reference: the same iteration with the full trigonometry in
    every evaluation and LAPACK's inverse (the path the fast one is checked against)."""
    return _solve_calibrated(cal, targets, q_start, _step_matrix(cal, J_start, orientation, reference),
                             direction=direction, tolerance=tolerance, rot_tolerance=rot_tolerance,
                             orientation=orientation, iterations=iterations, tau_start=tau_start, reference=reference)


def _step_matrix(cal: CalibratedModel, J_start: np.ndarray, orientation: bool, reference: bool = False) -> np.ndarray:
    """(n, 6 or 3, N), structure of arrays: the scaled residual to the joint step (the inverse
    of the scaled Jacobian, inverse_soa, or the least-norm inverse of its position rows).
    reference: LAPACK's inverses."""
    L = max(cal.robot.reach(), 1e-3)
    if not orientation:
        # position only: least-norm step from the position rows
        Jp = _scaled(J_start, L)[:, :3]
        return np.ascontiguousarray((Jp.transpose(0, 2, 1) @ np.linalg.inv(Jp @ Jp.transpose(0, 2, 1))).transpose(1, 2, 0))
    if reference:
        return np.ascontiguousarray(_inverse(_scaled(J_start, L)).transpose(1, 2, 0))
    return inverse_soa(J_start, row_scale=_row_scale(J_start.shape[1], L))


def _row_scale(rows: int, length: float) -> np.ndarray:
    """The scaling of the Jacobian's rows (_scaled): the position rows over the length."""
    scale = np.ones(rows)
    scale[:3] = 1.0 / length
    return scale


def _solve_calibrated(cal: CalibratedModel, targets: np.ndarray, q_start: np.ndarray, P: np.ndarray, *,
                      direction: np.ndarray | None = None, tolerance: float = 1e-7, rot_tolerance: float = 1e-6,
                      orientation: bool = True, iterations: int = 6, tau_start=False, reference: bool = False):
    """solve_calibrated() with the step matrix P given (_step_matrix). The residual of each
    row is kept from its last evaluation; only rows that stepped after it are evaluated again.
    tau_start: the gravity torques at q_start (False: computed here; None: no compliance).
    Compiled, row by row, with the evaluations near the start (_solve_compiled) where they apply
    and not reference; else this batched numpy loop with the full trigonometry (near.Reference),
    the commands held as structure of arrays (n, N) while the iteration runs."""
    if not reference and NearStart.applies(cal):
        return _solve_compiled(cal, targets, q_start, P, direction, tolerance, rot_tolerance, orientation, iterations,
                               tau_start)
    N, n = q_start.shape
    L = max(cal.robot.reach(), 1e-3)
    tau = cal.torques(q_start) if tau_start is False else tau_start  # False: not given (None: no compliance)
    qT = np.array(q_start.T, order="C")  # a copy (for one row the transpose is contiguous already)
    conv = np.zeros(N, dtype=bool)
    pos = np.empty(N)
    rot = np.empty(N)
    fresh = np.zeros(N, dtype=bool)  # pos, rot hold the residual at the current q
    model = Reference(cal, _soa_poses(targets), direction)
    everything = np.arange(N)
    k = slice(None) if orientation else slice(0, 3)

    def iterate(steps: int) -> None:
        active = everything
        for _ in range(steps):
            if active.size == 0:
                return
            dense = active.size > N // 4  # most rows: evaluate and step every row (no gathers), keep the active ones'
            rows = slice(None) if dense else active
            e = model.residual(rows, qT[:, rows])
            p2 = np.einsum("ij,ij->i", e[:, :3], e[:, :3])
            r2 = np.einsum("ij,ij->i", e[:, 3:], e[:, 3:])
            c = p2 < tolerance ** 2
            if orientation:
                c &= r2 < rot_tolerance ** 2
            sel = slice(None)  # the active rows among those evaluated
            if dense:
                sel = np.zeros(N, dtype=bool)
                sel[active] = True
            pos[active], rot[active] = np.sqrt(p2[sel]), np.sqrt(r2[sel])
            fresh[active] = True
            conv[active] = c[sel]
            if dense:
                still = sel & ~c
                active = np.nonzero(still)[0]
            else:
                active, e = active[~c], e[~c]
            if active.size == 0:
                return
            e[:, :3] /= L
            if dense:
                _dense_step(qT, P, e[:, k], still)
            else:
                _step(qT, P, active, e[:, k])
            fresh[active] = False

    model.phase(tau)
    iterate(iterations)
    if tau is not None:
        # the torques at the converged command, and the last few nanometres with them; the
        # command moves by ~1e-6 rad more, which changes the torques by ~1e-6 of themselves
        tau = cal.torques(qT.T)
        model.phase(tau)
        conv[:] = False
        iterate(iterations)
    q = np.ascontiguousarray(qT.T)
    stale = np.nonzero(~fresh)[0]
    if stale.size:
        pos[stale], rot[stale] = _errors(cal, targets[stale], q[stale], None if tau is None else tau[stale],
                                         None if direction is None else direction[stale])
    return q, pos, rot, conv


def _solve_compiled(cal: CalibratedModel, targets: np.ndarray, q_start: np.ndarray, P: np.ndarray,
                    direction: np.ndarray | None, tolerance: float, rot_tolerance: float, orientation: bool,
                    iterations: int, tau_start):
    """_solve_calibrated() by compensation.correction.kernels.calibrated_rows: P (n, k, N) as
    structure of arrays (its rows' matrices contiguous underneath when it comes from inverse_soa).
    The rows whose evaluations fall far from their start (rare: a correction of degrees, refused)
    are solved again by the reference path from their start, and the rows that stepped after their
    last evaluation evaluated again, both with the full trigonometry (numpy)."""
    N, n = q_start.shape
    m = near_model(cal)
    zeros = np.zeros((N, n))
    has_direction = direction is not None and bool(np.any(cal.backlash))
    tau_given = tau_start is not False and tau_start is not None
    q, pos, rot, tau = np.empty((N, n)), np.empty(N), np.empty(N), np.zeros((N, n))
    conv, fresh, far = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
    kernels.calibrated_rows(m.chain, m.angles, m.terms, m.gravity, m.geared, m.compliant, tau_given,
                            np.ascontiguousarray(tau_start, dtype=float) if tau_given else zeros,
                            np.ascontiguousarray(direction, dtype=float) if has_direction else zeros, has_direction,
                            row_major_poses(_soa_poses(targets)), np.ascontiguousarray(q_start, dtype=float),
                            np.ascontiguousarray(np.asarray(P).transpose(2, 0, 1), dtype=float), bool(orientation),
                            max(cal.robot.reach(), 1e-3), float(tolerance), float(rot_tolerance), int(iterations),
                            q, pos, rot, conv, tau, fresh, far)
    rows = np.nonzero(far)[0]
    if rows.size:
        q[rows], pos[rows], rot[rows], conv[rows] = _solve_calibrated(
            cal, targets[rows], q_start[rows], P[..., rows], direction=None if direction is None else direction[rows],
            tolerance=tolerance, rot_tolerance=rot_tolerance, orientation=orientation, iterations=iterations,
            tau_start=tau_start[rows] if tau_given else (False if tau_start is False else None), reference=True)
    stale = np.nonzero(~fresh & ~far)[0]
    if stale.size:
        pos[stale], rot[stale] = _errors(cal, targets[stale], q[stale], tau[stale] if m.compliant else None,
                                         None if direction is None else direction[stale])
    return q, pos, rot, conv


def _errors(cal: CalibratedModel, targets: np.ndarray, q: np.ndarray, tau: np.ndarray | None,
            direction: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The calibrated model's position and orientation errors (m,) at commands q (m, n), the full
    trigonometry (CalibratedModel.rigid_angles, then the rigid chain)."""
    T = tool_pose(cal.rigid, cal.rigid_angles(q, tau, direction))
    return np.linalg.norm(targets[:, :3, 3] - T[:, :3, 3], axis=1), np.linalg.norm(_pose_residual(targets, T)[:, 3:],
                                                                                   axis=1)


def _step(qT: np.ndarray, P: np.ndarray, active: np.ndarray, e: np.ndarray) -> None:
    """qT[:, active] += P e row by row, in place: qT (n, N) the commands, P (n, k, N) the step
    matrices, e (m, k) the scaled residuals of the active rows."""
    E = np.ascontiguousarray(e.T)
    Pk = P[..., active]
    dq = Pk[:, 0] * E[0]
    for j in range(1, P.shape[1]):
        dq += Pk[:, j] * E[j]
    qT[:, active] += dq


def _dense_step(qT: np.ndarray, P: np.ndarray, e: np.ndarray, still: np.ndarray, block: int = 4096) -> None:
    """qT += P e for the rows ``still`` (N,), the others unchanged (their step zero), in place:
    qT (n, N) the commands, e (N, k) the scaled residuals of every row; block by block, so
    that the products stay in the cache and nothing is gathered."""
    n, N = qT.shape
    k = P.shape[1]
    E = np.empty((k, min(N, block)))
    d = np.empty((n, min(N, block)))
    t = np.empty((n, min(N, block)))
    for start in range(0, N, block):
        b = slice(start, min(start + block, N))
        m = b.stop - b.start
        Eb, db, tb = E[:, :m], d[:, :m], t[:, :m]
        np.copyto(Eb, e[b].T)
        Eb *= still[b]  # the rows that stay: their steps, the others zero (their residuals are finite: converged)
        np.multiply(P[:, 0, b], Eb[0], out=db)
        for j in range(1, k):
            np.multiply(P[:, j, b], Eb[j], out=tb)
            db += tb
        qT[:, b] += db
