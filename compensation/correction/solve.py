"""The solvers of a correction: the nominal IK near the seeds and the calibrated model's
inverse from there, batched, with the smallest singular values of the Jacobians.

Speed (100 000 targets a second is the target, benchmarks/correction.py):

- the nominal solve is a batched Newton iteration (full step, fresh Jacobian), each target
  leaving the batch once it has converged; its first pass is the residual alone (from a
  program's seeds nearly every row has converged there, and needs no Jacobian); the rows it
  cannot solve (a far seed, a singularity) go through robots.ik.inverse_kinematics
  (damped least squares);
- the calibrated solve starts from the nominal solution and is a quasi-Newton iteration
  with the nominal Jacobian there, factorised once: the two models differ by millimetres,
  so the iteration contracts by about 1e-3 per step and needs two or three model poses;
- gravity torques (the compliance term) are evaluated once, at the nominal solution:
  the correction moves the joints by a few 1e-3 rad, which changes the deflection by
  1e-3 of itself (a few 1e-9 rad); the final residual is evaluated with the torques at
  the corrected command;
- the residuals come straight from the chain's structure-of-arrays blocks
  (robots.ik._residual_block), the torques and the Jacobian at the nominal solution
  from one pass down the chain, and the inverse of the scaled Jacobian serves both the
  quasi-Newton step and the singular values; each row keeps its residual from its last
  evaluation;
- every evaluation of the calibrated model is near its start (a few 1e-3 rad), so it turns
  the start's cosines and sines by the angle since it instead of calling the trigonometry
  (compensation.correction.near: numpy's tan was half an evaluation); the step matrices
  are inverted by 3 x 3 blocks (inverse_soa), 2.5x faster than LAPACK's small inverses;
  while most rows are active an iteration evaluates and steps every row, block by block,
  the converged rows' steps zero (no gathers of the active rows).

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
from robots.ik import _pose_residual, _residual_and_jacobian, _soa_poses, _tool_residual, inverse_kinematics
from robots.kinematics import tool_pose

from compensation.correction.models import CalibratedModel
from compensation.correction.near import NearStart, Reference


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


def _mul3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A B of 3 x 3 blocks held as structure of arrays (3, 3, m)."""
    out = A[:, 0, None] * B[0]
    out += A[:, 1, None] * B[1]
    out += A[:, 2, None] * B[2]
    return out


def _inv3(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of 3 x 3 blocks (3, 3, m) in closed form (the adjugate over the determinant),
    and how far each is from singular: |det| over the product of its columns' norms (1 for
    orthogonal columns, 0 for a singular block)."""
    (a, b, c), (d, e, f), (g, h, i) = A
    out = np.empty_like(A)
    np.subtract(e * i, f * h, out=out[0, 0])
    np.subtract(c * h, b * i, out=out[0, 1])
    np.subtract(b * f, c * e, out=out[0, 2])
    np.subtract(f * g, d * i, out=out[1, 0])
    np.subtract(a * i, c * g, out=out[1, 1])
    np.subtract(c * d, a * f, out=out[1, 2])
    np.subtract(d * h, e * g, out=out[2, 0])
    np.subtract(b * g, a * h, out=out[2, 1])
    np.subtract(a * e, b * d, out=out[2, 2])
    det = a * out[0, 0]
    det += b * out[1, 0]
    det += c * out[2, 0]
    norms = np.sqrt(a * a + d * d + g * g)
    norms *= np.sqrt(b * b + e * e + h * h)
    norms *= np.sqrt(c * c + f * f + i * i)
    with np.errstate(divide="ignore", invalid="ignore"):
        out /= det
        return out, np.abs(det) / norms


def inverse_soa(J: np.ndarray, well_conditioned: float = 1e-4, block: int = 2048,
                row_scale: np.ndarray | None = None) -> np.ndarray:
    """The inverses of square matrices J (N, n, n) as structure of arrays (n, n, N) (entry i, j
    of every inverse a contiguous row); with row_scale (n,), of diag(row_scale) J. For n = 6 by
    3 x 3 blocks, J = [[A, B], [C, D]]: with S = A - B D^-1 C (the Schur complement of D),
    J^-1 = [[S^-1, -S^-1 B D^-1], [-D^-1 C S^-1, D^-1 + D^-1 C S^-1 B D^-1]], the 3 x 3 inverses
    in closed form -- for the scaled Jacobian of an arm with a (near-)spherical wrist D holds
    the wrist's axes and S is the wrist point's Jacobian, both well conditioned away from the
    wrist and arm singularities, and det J = det D det S. Rows where D or S is nearer singular
    than ``well_conditioned`` (see _inv3), and any other n, go through np.linalg.inv (LAPACK,
    pinv where one is exactly singular): 2.5x faster than LAPACK's 100 000 small inverses, the
    same to rounding (1e-14 relative at the 99.9th percentile of the benchmark's rows, 1e-12
    at worst, next to singularities, where the rows are refused on their singular value)."""
    N, n = J.shape[0], J.shape[1]
    M = np.ascontiguousarray(J.transpose(1, 2, 0))  # (n, n, N)
    if row_scale is not None:
        M *= np.asarray(row_scale, dtype=float)[:, None, None]
    if n != 6 or J.shape[2] != 6:
        return np.ascontiguousarray(_inverse(M.transpose(2, 0, 1)).transpose(1, 2, 0))
    P = np.empty((6, 6, N))
    ok = np.empty(N, dtype=bool)
    for start in range(0, N, block):
        b = slice(start, min(start + block, N))
        ok[b] = _inverse6_block(M[:3, :3, b], M[:3, 3:, b], M[3:, :3, b], M[3:, 3:, b], P[..., b], well_conditioned)
    bad = np.nonzero(~ok)[0]
    if bad.size:
        P[..., bad] = _inverse(M[..., bad].transpose(2, 0, 1)).transpose(1, 2, 0)
    return P


def _inverse6_block(A, B, C, D, P, well_conditioned: float) -> np.ndarray:
    """inverse_soa() of one block of 3 x 3 blocks (3, 3, m) each into P (6, 6, m); returns
    the rows (m,) where it holds (else the caller inverts them by LAPACK)."""
    Di, d_ok = _inv3(D)
    DiC = _mul3(Di, C)
    Si, s_ok = _inv3(A - _mul3(B, DiC))
    BDi = _mul3(B, Di)
    P[:3, :3] = Si
    np.negative(_mul3(Si, BDi), out=P[:3, 3:])
    P[3:, :3] = _mul3(DiC, Si)
    np.negative(P[3:, :3], out=P[3:, :3])
    P[3:, 3:] = Di
    P[3:, 3:] -= _mul3(P[3:, :3], BDi)
    return (d_ok >= well_conditioned) & (s_ok >= well_conditioned) & np.isfinite(P).all(axis=(0, 1))


def _smallest_singular_values(P: np.ndarray, iterations: int = 12, block: int = 8192) -> np.ndarray:
    """smallest_singular_values() from the inverses P (n, n, N) (inverse_soa), the power iteration
    held as structure of arrays (A[i, j] a contiguous row), block by block of ``block`` rows so that
    a block's A stays in the cache over the iterations (the rows are independent: the same
    numbers as one pass over all of them)."""
    n, N = P.shape[0], P.shape[2]
    out = np.empty(N)
    for start in range(0, N, block):
        Pb = P[..., start:start + block]
        m = Pb.shape[2]
        A = Pb[0][:, None] * Pb[0][None]  # A = P^T P: A[i, j] = sum_k P[k, i] P[k, j]
        for k in range(1, n):
            A += Pb[k][:, None] * Pb[k][None]
        v = np.full((n, m), 1.0 / np.sqrt(n))
        lam = np.ones(m)
        w = np.empty((n, m))
        for _ in range(iterations):
            np.multiply(A[:, 0], v[0], out=w)
            for j in range(1, n):
                w += A[:, j] * v[j]
            lam = np.sqrt((w * w).sum(axis=0))
            np.divide(w, np.maximum(lam, 1e-300), out=v)
        with np.errstate(divide="ignore"):
            out[start:start + m] = np.where(np.isfinite(lam) & (lam > 0), 1.0 / np.sqrt(lam), 0.0)
    return out


def _scaled(J: np.ndarray, length: float) -> np.ndarray:
    Js = J.copy()
    Js[:, :3] /= length
    return Js


def _newton_nominal(robot: Robot, targets: np.ndarray, seeds: np.ndarray, tolerance: float,
                    rot_tolerance: float, iterations: int = 8, max_step: float = 0.2):
    """Batched full-step Newton from seeds; returns q, converged (N,) and the position and
    orientation errors (N,) of the converged rows at their solution (where done). Rows leave
    the batch once converged; a row whose step would exceed max_step is given up on (the
    damped solver takes it)."""
    N, n = seeds.shape
    q = seeds.copy()
    done = np.zeros(N, dtype=bool)
    pos, rot = np.zeros(N), np.zeros(N)
    active = np.arange(N)
    targets_soa = _soa_poses(targets)
    L = max(robot.reach(), 1e-3)
    for it in range(iterations):
        if active.size == 0:
            break
        G = targets_soa if active.size == N else targets_soa[..., active]
        if it == 0:  # from a program's seeds most rows have converged: their residual alone first
            conv = _record(_tool_residual(robot, q[active], G), active, done, pos, rot, tolerance, rot_tolerance)
            active = active[~conv]
            if active.size == 0:
                break
            G = targets_soa[..., active]
        e, J = _residual_and_jacobian(robot, q[active], G)
        conv = _record(e, active, done, pos, rot, tolerance, rot_tolerance)
        if conv.any():
            keep = ~conv
            active, J, e = active[keep], J[keep], e[keep]
        if active.size == 0 or n != 6:
            break
        e[:, :3] /= L
        Js = J  # scaled in place: J is not used again
        Js[:, :3] /= L
        try:
            step = np.linalg.solve(Js, e[..., None])[..., 0]
        except np.linalg.LinAlgError:  # an exactly singular row in the batch
            step = np.einsum("nij,nj->ni", np.linalg.pinv(Js), e)
        big = np.abs(step).max(axis=1) > max_step
        if np.any(big):
            active, step = active[~big], step[~big]
        q[active] += step
    return q, done, pos, rot


def _record(e: np.ndarray, active: np.ndarray, done: np.ndarray, pos: np.ndarray, rot: np.ndarray,
            tolerance: float, rot_tolerance: float) -> np.ndarray:
    """The rows of residuals e (m, 6) of the ``active`` rows that have converged; their
    errors written into pos and rot and their ``done`` set."""
    conv = (np.einsum("ij,ij->i", e[:, :3], e[:, :3]) < tolerance ** 2) & \
           (np.einsum("ij,ij->i", e[:, 3:], e[:, 3:]) < rot_tolerance ** 2)
    done[active[conv]] = True
    pos[active[conv]] = np.linalg.norm(e[conv, :3], axis=1)
    rot[active[conv]] = np.linalg.norm(e[conv, 3:], axis=1)
    return conv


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


def _evaluator(cal: CalibratedModel, q_start: np.ndarray, targets_soa: np.ndarray, direction: np.ndarray | None,
               reference: bool):
    """The calibrated model's residuals at commands near q_start: near.NearStart where it applies
    (and not reference), else near.Reference (the full trigonometry)."""
    if not reference and NearStart.applies(cal):
        return NearStart(cal, q_start, targets_soa, direction)
    return Reference(cal, targets_soa, direction)


def _solve_calibrated(cal: CalibratedModel, targets: np.ndarray, q_start: np.ndarray, P: np.ndarray, *,
                      direction: np.ndarray | None = None, tolerance: float = 1e-7, rot_tolerance: float = 1e-6,
                      orientation: bool = True, iterations: int = 6, tau_start=False, reference: bool = False):
    """solve_calibrated() with the step matrix P given (_step_matrix). The residual of each
    row is kept from its last evaluation; only rows that stepped after it are evaluated again.
    tau_start: the gravity torques at q_start (False: computed here; None: no compliance).
    The commands are held as structure of arrays (n, N) while the iteration runs."""
    N, n = q_start.shape
    L = max(cal.robot.reach(), 1e-3)
    tau = cal.torques(q_start) if tau_start is False else tau_start  # False: not given (None: no compliance)
    qT = np.array(q_start.T, order="C")  # a copy (for one row the transpose is contiguous already)
    conv = np.zeros(N, dtype=bool)
    pos = np.empty(N)
    rot = np.empty(N)
    fresh = np.zeros(N, dtype=bool)  # pos, rot hold the residual at the current q
    model = _evaluator(cal, q_start, _soa_poses(targets), direction, reference)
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
        T = tool_pose(cal.rigid, cal.rigid_angles(q[stale], None if tau is None else tau[stale],
                                                  None if direction is None else direction[stale]))
        pos[stale] = np.linalg.norm(targets[stale, :3, 3] - T[:, :3, 3], axis=1)
        rot[stale] = np.linalg.norm(_pose_residual(targets[stale], T)[:, 3:], axis=1)
    return q, pos, rot, conv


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
