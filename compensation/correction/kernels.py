"""Compiled row kernels of the correction: the nominal Newton solve, the calibrated model's
residual near its start (compensation.correction.near's math), its quasi-Newton solve in two
torque phases, the 6 x 6 block inverses of the step matrices and the smallest singular values.

Each kernel is a loop over rows (numba, ``@njit(cache=True)``, no ``parallel``, no
``fastmath``) that runs one row's whole iteration before the next: the same operations in the
same order as the numpy path they replace, so the joints agree with the reference path
(correct_targets(reference=True): numpy, full trigonometry, LAPACK's inverses) to rounding
(tests/test_correction_batched.py). The chain, the pose residual, the Jacobian and the gravity
torques are the robot's (robots.kernels). Arguments are float64 arrays (flags as booleans);
the calibrated model's constants come from ``compensation.correction.near.NearModel``.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from robots.kernels import (angles_block, chain_block, frames_block, gravity_block, load_columns, pose_jacobian_row,
                            residual_block, residual_row, solve_linear)

SMALL_ANGLE = 0.05  # rad: the Taylor series below are exact to rounding up to here
_S0, _S1, _S2 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0  # the series' coefficients of u^2, u^4, u^6 (sin u / u)
_C0, _C1, _C2, _C3 = -1.0 / 2.0, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0  # of u^2 .. u^8 (cos u)


@numba.njit(cache=True)
def _cos_sin_small(u, u2):
    """cos and sin of |u| <= SMALL_ANGLE, u2 = u * u: the series to u^8 and u^7 (the first term
    left out is below 3e-20 and 6e-18, under the rounding of the result)."""
    s = (((u2 * _S2 + _S1) * u2 + _S0) * u2 + 1.0) * u
    c = (((u2 * _C3 + _C2) * u2 + _C1) * u2 + _C0) * u2 + 1.0
    return c, s


@numba.njit(cache=True)
def _turn(c0, s0, c, s):
    """cos and sin of a + b from those of a (c0, s0) and of b (c, s)."""
    return c0 * c - s0 * s, s0 * c + c0 * s


@numba.njit(cache=True)
def near_block(start, pre, has_pre, post, mapd, gear, geared, q0, c0, s0, cc0, cs0, joint_offset, q, G, m, e, far,
               c, s, tot, F, W, Rb):
    """The calibrated model's residual into e (6, B) at the commands q (n, B) of the first m rows of
    a block near their starts q0 (n, B) (near.NearStart: the starts' cosines c0, s0 of their model
    angles and cc0, cs0 of their chains' angles turned by the angles since them; joint_offset
    (n, B) from joint_offsets), targets G (12, B) (robots.kernels.chain_block's layout). far (B,)
    is set where the angles since the start exceed SMALL_ANGLE (their norm over the joints): those
    rows' e is not the residual, the caller evaluates them with the full trigonometry. Structure
    of arrays, the loops over rows innermost (vectorised); c, s (n, B), tot (2, B), F (12, B),
    W (4, B), Rb (3, 3) scratch."""
    n = q.shape[0]
    limit = SMALL_ANGLE ** 2
    t1, t2 = tot[0], tot[1]
    for r in range(m):
        t1[r] = 0.0
        t2[r] = 0.0
    for i in range(n):
        mi = mapd[i]
        qi, q0i, joi = q[i], q0[i], joint_offset[i]
        c0i, s0i, cc0i, cs0i, ci, si = c0[i], s0[i], cc0[i], cs0[i], c[i], s[i]
        g0, g1, g2, g3 = gear[i, 0], gear[i, 1], gear[i, 2], 2.0 * gear[i, 3]
        for r in range(m):
            z = (qi[r] - q0i[r]) * mi
            t1[r] += z * z
            v = z
            if geared:
                cz, sz = _cos_sin_small(z, z * z)
                cm, sm = _turn(c0i[r], s0i[r], cz, sz)
                delta = sm * g3
                delta += g0
                delta *= cm
                delta += sm * g1
                delta += ((cm * cm) * 2.0 - 1.0) * g2
                v += delta
            v += joi[r]
            t2[r] += v * v
            cy, sy = _cos_sin_small(v, v * v)
            ci[r], si[r] = _turn(cc0i[r], cs0i[r], cy, sy)
    for r in range(m):
        far[r] = t1[r] > limit or t2[r] > limit
    chain_block(start, pre, has_pre, post, c, s, m, F)
    residual_block(F, G, m, e, W, Rb)


@numba.njit(cache=True)
def _load_targets(targets, b0, m, G):
    """Targets b0 .. b0 + m (N, 3, 4) into G (12, B)."""
    for r in range(m):
        for i in range(3):
            for j in range(4):
                G[4 * i + j, r] = targets[b0 + r, i, j]


@numba.njit(cache=True)
def start_block(q0, m, mapd, cos_off, sin_off, c0, s0, cc0, cs0):
    """The cosines and sines (n, B) of the starts' model angles (c0, s0) and of their chains'
    angles (cc0, cs0: plus theta_offset, whose cos and sin are cos_off, sin_off), from the
    starts' controller angles q0 (n, B), first m rows."""
    n = q0.shape[0]
    for i in range(n):
        for r in range(m):
            t = math.tan(0.5 * (q0[i, r] * mapd[i]))
            t2 = t * t
            den = 1.0 / (1.0 + t2)
            c0[i, r] = (1.0 - t2) * den
            s0[i, r] = (2.0 * t) * den
        co, so = cos_off[i], sin_off[i]
        for r in range(m):
            cc0[i, r], cs0[i, r] = _turn(c0[i, r], s0[i, r], co, so)


@numba.njit(cache=True)
def offsets_block(compliance, tau, has_tau, half_band, direction, has_direction, m, out):
    """joint_offsets of the first m rows of a block: tau, direction, out (n, B)."""
    for i in range(out.shape[0]):
        for r in range(m):
            v = 0.0
            if has_tau:
                v = compliance[i] * tau[i, r]
                if has_direction:
                    v = v + (-half_band[i]) * direction[i, r]
            elif has_direction:
                v = (-half_band[i]) * direction[i, r]
            out[i, r] = v


_B = 64  # rows per block of the structure-of-arrays kernels: their arrays stay in the L1/L2 cache


@numba.njit(cache=True)
def _scratch(n):
    """The arrays of a block: (n, B) q0, q, tau, d, c0, s0, cc0, cs0, jo, c, s; and G, F (12, B),
    e (6, B), W (4, B), tot (2, B), far (B,)."""
    B = _B
    two = (np.empty((n, B)), np.empty((n, B)), np.empty((n, B)), np.zeros((n, B)), np.empty((n, B)),
           np.empty((n, B)), np.empty((n, B)), np.empty((n, B)), np.empty((n, B)), np.empty((n, B)),
           np.empty((n, B)))
    block = (np.empty((12, B)), np.empty((12, B)), np.empty((6, B)), np.empty((4, B)), np.empty((2, B)),
             np.zeros(B, dtype=np.bool_))
    return two, block


@numba.njit(cache=True)
def near_rows(chain, angles, terms, geared, q0, tau, has_tau, direction, has_direction, targets, q, out, far_rows):
    """The calibrated model's residuals (N, 6) into out at commands q (N, n) near the starts q0
    (N, n) (near_block), torques tau and backlash states direction (N, n), targets (N, 3, 4);
    far_rows (N,) set where a row is far from its start (its out is not the residual: the caller
    evaluates it with the full trigonometry, near.reference_residual). chain, angles, terms:
    near.NearModel's tuples."""
    start, pre, has_pre, post = chain
    mapd, cos_off, sin_off = angles[2], angles[4], angles[5]
    gear, compliance, half_band = terms[0], terms[1], terms[3]
    N, n = q.shape
    two, block = _scratch(n)
    bq0, bq, btau, bd, c0, s0, cc0, cs0, jo, c, s = two
    G, F, e, W, tot, far = block
    Rb = np.empty((3, 3))
    for b0 in range(0, N, _B):
        m = min(_B, N - b0)
        load_columns(q0, b0, m, bq0)
        load_columns(q, b0, m, bq)
        load_columns(tau, b0, m, btau)
        load_columns(direction, b0, m, bd)
        _load_targets(targets, b0, m, G)
        start_block(bq0, m, mapd, cos_off, sin_off, c0, s0, cc0, cs0)
        offsets_block(compliance, btau, has_tau, half_band, bd, has_direction, m, jo)
        near_block(start, pre, has_pre, post, mapd, gear, geared, bq0, c0, s0, cc0, cs0, jo, bq, G, m, e, far, c, s,
                   tot, F, W, Rb)
        for r in range(m):
            far_rows[b0 + r] = far[r]
            for k in range(6):
                out[b0 + r, k] = e[k, r]


@numba.njit(cache=True)
def calibrated_rows(chain, angles, terms, gravity, geared, compliant, tau_given, tau_start, direction,
                    has_direction, targets, q_start, P, orientation, length, tolerance, rot_tolerance, iterations,
                    q_out, pos, rot, conv, tau_out, fresh_out, far_out):
    """One linear pipeline per block of rows (its start, torque phases and steps share the block's
    arrays; split, each step would reload them). The calibrated solve (solve._solve_calibrated),
    block by block of rows: the quasi-Newton from
    q_start (N, n) with the step matrices P (N, n, k) (k = 6, or 3 for the position alone), the
    residuals near the start (near_block, every row of the block while any is active; the others'
    results unused, as the numpy path's dense passes); with compliance, a first pass with the
    torques at the start (tau_start (N, n) where tau_given, else computed) and a second with those
    at its end (into tau_out). Into q_out (N, n), pos, rot (N,) (the residual of each row's last
    evaluation), conv (N,); fresh_out (N,) False where the row stepped after it (the caller
    evaluates it again), far_out (N,) True where an evaluation fell farther than SMALL_ANGLE from
    the start: the row stopped there, for the caller's full trigonometry. chain, angles, terms,
    gravity: near.NearModel's tuples."""
    start, pre, has_pre, post = chain
    joint_map, offset, mapd, cos_off, sin_off = angles[0], angles[1], angles[2], angles[4], angles[5]
    gear, compliance, half_band = terms[0], terms[1], terms[3]
    gstart, gpre, ghas_pre, gpost, masses, com, outboard, g = gravity
    N, n = q_start.shape
    k = P.shape[2]
    two, block = _scratch(n)
    bq0, bq, btau, bd, c0, s0, cc0, cs0, jo, c, s = two
    G, F, e, W, tot, far = block
    Rb = np.empty((3, 3))
    frames, axes, moment = np.empty((n + 1, 12, _B)), np.empty((n, 6, _B)), np.empty((3, _B))
    active = np.zeros(_B, dtype=np.bool_)
    tol2, rtol2 = tolerance ** 2, rot_tolerance ** 2
    idx = np.zeros(_B, dtype=np.int64)  # the row of each column: the active columns are kept first
    state = (bq0, bq, btau, bd, c0, s0, cc0, cs0, jo)
    for b0 in range(0, N, _B):
        m = min(_B, N - b0)
        load_columns(q_start, b0, m, bq0)
        load_columns(q_start, b0, m, bq)
        load_columns(direction, b0, m, bd)
        _load_targets(targets, b0, m, G)
        start_block(bq0, m, mapd, cos_off, sin_off, c0, s0, cc0, cs0)
        if compliant and tau_given:
            load_columns(tau_start, b0, m, btau)
        for r in range(m):
            idx[r] = b0 + r
            fresh_out[b0 + r] = False
            far_out[b0 + r] = False
        for phase in range(2 if compliant else 1):
            if compliant and (phase == 1 or not tau_given):  # the torques at the block's commands
                angles_block(joint_map, offset, bq, m, c, s)
                frames_block(gstart, gpre, ghas_pre, gpost, c, s, m, frames, axes)
                gravity_block(frames, axes, masses, com, outboard, g, m, moment, btau)
            offsets_block(compliance, btau, compliant, half_band, bd, has_direction, m, jo)
            for r in range(m):
                conv[idx[r]] = False
                active[r] = not far_out[idx[r]]
            ma = _compact(active, m, idx, state, G)
            for _ in range(iterations):
                if ma == 0:
                    break
                near_block(start, pre, has_pre, post, mapd, gear, geared, bq0, c0, s0, cc0, cs0, jo, bq, G, ma, e,
                           far, c, s, tot, F, W, Rb)
                for r in range(ma):
                    row = idx[r]
                    if far[r]:
                        far_out[row] = True
                        active[r] = False
                        continue
                    p2 = e[0, r] * e[0, r] + e[1, r] * e[1, r] + e[2, r] * e[2, r]
                    r2 = e[3, r] * e[3, r] + e[4, r] * e[4, r] + e[5, r] * e[5, r]
                    pos[row], rot[row] = math.sqrt(p2), math.sqrt(r2)
                    fresh_out[row] = True
                    if p2 < tol2 and (r2 < rtol2 or not orientation):
                        conv[row] = True
                        active[r] = False
                        continue
                    e[0, r] /= length
                    e[1, r] /= length
                    e[2, r] /= length
                    for j in range(n):
                        dq = P[row, j, 0] * e[0, r]
                        for i in range(1, k):
                            dq += P[row, j, i] * e[i, r]
                        bq[j, r] += dq
                    fresh_out[row] = False
                ma = _compact(active, ma, idx, state, G)
        for r in range(m):
            for i in range(n):
                q_out[idx[r], i] = bq[i, r]
                tau_out[idx[r], i] = btau[i, r]


@numba.njit(cache=True)
def _compact(active, m, idx, state, G):
    """The active columns of a block's first m moved to its front (swapped with inactive ones, in
    every array of the rows' state (n, B), the targets G (12, B) and the column-to-row index idx), so
    that the evaluations run over the active rows alone; returns how many are active."""
    i, j = 0, m - 1
    while True:
        while i <= j and active[i]:
            i += 1
        while j >= i and not active[j]:
            j -= 1
        if i >= j:
            return i
        for a in state:
            for k in range(a.shape[0]):
                a[k, i], a[k, j] = a[k, j], a[k, i]
        for k in range(12):
            G[k, i], G[k, j] = G[k, j], G[k, i]
        idx[i], idx[j] = idx[j], idx[i]
        active[i], active[j] = True, False


@numba.njit(cache=True)
def newton_rows(chain, angles, targets, q, length, tolerance, rot_tolerance, iterations, max_step, square, done,
                pos, rot):
    """The nominal solve's batched full-step Newton (solve._newton_nominal) row by row, q (N, n)
    updated in place from the seeds, targets (N, 3, 4): the residual alone first, then the
    residual and the rigid chain's Jacobian, the step solved, a row given up on where the step
    would exceed max_step (for the damped solver); done, pos, rot (N,) of the converged rows.
    square: n == 6 (else no step is taken)."""
    start, pre, has_pre, post = chain
    joint_map, offset = angles[0], angles[1]
    N, n = q.shape
    theta, c, s = np.empty(n), np.empty(n), np.empty(n)
    F, Rb = np.empty((3, 4)), np.empty((3, 3))
    axes = np.empty((n, 3, 2))
    J, Jm = np.empty((6, n)), np.empty((6, n))
    e, x, A = np.empty(6), np.empty(n), np.empty((6, n))
    tol2, rtol2 = tolerance ** 2, rot_tolerance ** 2
    qb, cb, sb = np.empty((n, _B)), np.empty((n, _B)), np.empty((n, _B))
    Gb, Fb, eb, W = np.empty((12, _B)), np.empty((12, _B)), np.empty((6, _B)), np.empty((4, _B))
    for b0 in range(0, N, _B):  # the residual alone first, by blocks (from a program's seeds most rows end here)
        m = min(_B, N - b0)
        load_columns(q, b0, m, qb)
        _load_targets(targets, b0, m, Gb)
        angles_block(joint_map, offset, qb, m, cb, sb)
        chain_block(start, pre, has_pre, post, cb, sb, m, Fb)
        residual_block(Fb, Gb, m, eb, W, Rb)
        for r in range(m):
            for k in range(6):
                e[k] = eb[k, r]
            done[b0 + r] = False
            _converged(e, tol2, rtol2, b0 + r, done, pos, rot)
    for row in range(N):
        if done[row]:
            continue
        qr = q[row]
        G = targets[row]
        for _ in range(iterations):
            pose_jacobian_row(start, pre, has_pre, post, joint_map, offset, qr, theta, c, s, F, axes, J, Jm)
            residual_row(F, G, e, Rb)
            if _converged(e, tol2, rtol2, row, done, pos, rot) or not square:
                break
            for i in range(3):
                e[i] /= length
                for j in range(n):
                    J[i, j] /= length
            for i in range(6):
                for j in range(n):
                    A[i, j] = J[i, j]
            if not solve_linear(A, e, x):
                break
            big = 0.0
            for j in range(n):
                big = max(big, abs(x[j]))
            if big > max_step:
                break
            for j in range(n):
                qr[j] += x[j]


@numba.njit(cache=True)
def _converged(e, tol2, rtol2, row, done, pos, rot):
    p2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    r2 = e[3] * e[3] + e[4] * e[4] + e[5] * e[5]
    if p2 < tol2 and r2 < rtol2:
        done[row] = True
        pos[row], rot[row] = math.sqrt(p2), math.sqrt(r2)
        return True
    return False


@numba.njit(cache=True, error_model="numpy")  # a singular block: inf, not an exception
def _inv3(M, r0, c0, out, o0, p0):
    """The inverse of the 3 x 3 block M[r0:, c0:] in closed form (the adjugate over the
    determinant) into out[o0:, p0:]; returns |det| over the product of the block's columns'
    norms (1 for orthogonal columns, 0 for a singular block)."""
    a, b, c = M[r0, c0], M[r0, c0 + 1], M[r0, c0 + 2]
    d, e, f = M[r0 + 1, c0], M[r0 + 1, c0 + 1], M[r0 + 1, c0 + 2]
    g, h, i = M[r0 + 2, c0], M[r0 + 2, c0 + 1], M[r0 + 2, c0 + 2]
    A00, A01, A02 = e * i - f * h, c * h - b * i, b * f - c * e
    A10, A11, A12 = f * g - d * i, a * i - c * g, c * d - a * f
    A20, A21, A22 = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * A00 + b * A10 + c * A20
    norms = math.sqrt(a * a + d * d + g * g) * math.sqrt(b * b + e * e + h * h) * math.sqrt(c * c + f * f + i * i)
    out[o0, p0], out[o0, p0 + 1], out[o0, p0 + 2] = A00 / det, A01 / det, A02 / det
    out[o0 + 1, p0], out[o0 + 1, p0 + 1], out[o0 + 1, p0 + 2] = A10 / det, A11 / det, A12 / det
    out[o0 + 2, p0], out[o0 + 2, p0 + 1], out[o0 + 2, p0 + 2] = A20 / det, A21 / det, A22 / det
    return abs(det) / norms


@numba.njit(cache=True, error_model="numpy")  # a singular block: inf, not an exception
def _mul3(A, ar, ac, B, br, bc, out, orow, ocol, sign):
    """out[orow:, ocol:] = sign x A[ar:, ac:] B[br:, bc:], 3 x 3 blocks (solve._mul3's order)."""
    for i in range(3):
        for j in range(3):
            v = A[ar + i, ac] * B[br, bc + j]
            v += A[ar + i, ac + 1] * B[br + 1, bc + j]
            v += A[ar + i, ac + 2] * B[br + 2, bc + j]
            out[orow + i, ocol + j] = sign * v


@numba.njit(cache=True, error_model="numpy")  # a singular block: inf, not an exception
def inverse6_rows(J, row_scale, well_conditioned, P, ok):
    """The inverses of diag(row_scale) J (N, 6, 6) into P (N, 6, 6) by 3 x 3 blocks, J = [[A, B],
    [C, D]], S = A - B D^-1 C (solve.inverse_soa); ok (N,) False where D or S is nearer singular
    than well_conditioned or the inverse is not finite (the caller inverts those by LAPACK)."""
    N = J.shape[0]
    M = np.empty((6, 6))
    W = np.empty((6, 12))  # D^-1, D^-1 C, B D^-1, S, scratch
    for row in range(N):
        for i in range(6):
            for j in range(6):
                M[i, j] = J[row, i, j] * row_scale[i]
        Pr = P[row]
        d_ok = _inv3(M, 3, 3, W, 0, 0)  # Di in W[0:3, 0:3]
        _mul3(W, 0, 0, M, 3, 0, W, 0, 3, 1.0)  # DiC in W[0:3, 3:6]
        _mul3(M, 0, 3, W, 0, 3, W, 3, 0, 1.0)  # B DiC in W[3:6, 0:3]
        for i in range(3):
            for j in range(3):
                W[3 + i, 3 + j] = M[i, j] - W[3 + i, j]  # S
        s_ok = _inv3(W, 3, 3, Pr, 0, 0)  # Si in P[:3, :3]
        _mul3(M, 0, 3, W, 0, 0, W, 0, 6, 1.0)  # BDi in W[0:3, 6:9]
        _mul3(Pr, 0, 0, W, 0, 6, Pr, 0, 3, -1.0)  # -Si BDi
        _mul3(W, 0, 3, Pr, 0, 0, Pr, 3, 0, -1.0)  # -DiC Si
        _mul3(Pr, 3, 0, W, 0, 6, W, 3, 9, 1.0)  # P21 BDi in W[3:6, 9:12]
        finite = True
        for i in range(3):
            for j in range(3):
                Pr[3 + i, 3 + j] = W[i, j] - W[3 + i, 9 + j]
        for i in range(6):
            for j in range(6):
                if not np.isfinite(Pr[i, j]):
                    finite = False
        ok[row] = d_ok >= well_conditioned and s_ok >= well_conditioned and finite


@numba.njit(cache=True)
def smallest_singular_rows(P, iterations, out):
    """The smallest singular values (N,) of the matrices whose inverses are P (N, n, n): 1 / the
    largest singular value of P, by power iteration on P^T P from the unit diagonal vector
    (solve._smallest_singular_values), block by block of rows, the loops over rows innermost; 0
    where it is not finite or not positive."""
    N, n = P.shape[0], P.shape[1]
    Pb = np.empty((n, n, _B))
    A = np.empty((n, n, _B))
    v, w = np.empty((n, _B)), np.empty((n, _B))
    lam = np.empty(_B)
    for b0 in range(0, N, _B):
        m = min(_B, N - b0)
        for r in range(m):
            for i in range(n):
                for j in range(n):
                    Pb[i, j, r] = P[b0 + r, i, j]
        for i in range(n):  # the loops over rows innermost (vectorised), each row's sums in order
            for j in range(i, n):
                Aij, Pi, Pj = A[i, j], Pb[0, i], Pb[0, j]
                for r in range(m):
                    Aij[r] = Pi[r] * Pj[r]
                for k in range(1, n):
                    Pi, Pj = Pb[k, i], Pb[k, j]
                    for r in range(m):
                        Aij[r] += Pi[r] * Pj[r]
                if j > i:
                    Aji = A[j, i]
                    for r in range(m):
                        Aji[r] = Aij[r]
        for i in range(n):
            for r in range(m):
                v[i, r] = 1.0 / math.sqrt(n)
        for r in range(m):
            lam[r] = 1.0
        for _ in range(iterations):
            for i in range(n):
                wi, Ai, vj = w[i], A[i, 0], v[0]
                for r in range(m):
                    wi[r] = Ai[r] * vj[r]
                for j in range(1, n):
                    Ai, vj = A[i, j], v[j]
                    for r in range(m):
                        wi[r] += Ai[r] * vj[r]
            w0 = w[0]
            for r in range(m):
                lam[r] = w0[r] * w0[r]
            for i in range(1, n):
                wi = w[i]
                for r in range(m):
                    lam[r] += wi[r] * wi[r]
            for r in range(m):
                lam[r] = math.sqrt(lam[r])
            for i in range(n):
                vi, wi = v[i], w[i]
                for r in range(m):
                    vi[r] = wi[r] / max(lam[r], 1e-300)
        for r in range(m):
            out[b0 + r] = 1.0 / math.sqrt(lam[r]) if (np.isfinite(lam[r]) and lam[r] > 0) else 0.0
