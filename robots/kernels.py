"""Compiled row kernels of the robot's model: the chain, the pose residual, the geometric
Jacobian, gravity torques and the damped-least-squares IK, one configuration at a time.

The batched numpy of ``robots.kinematics``, ``robots.ik`` and ``robots.error_model`` costs
a few numpy calls per joint, each over a block of rows; a solver that evaluates a row a few
times and leaves it once it has converged pays that overhead many times over. These kernels
(numba, ``@njit(cache=True)``, no ``parallel``, no ``fastmath``: the same operations in the
same order as the numpy path, so the answers agree to rounding) do the same math for one row,
and loops over rows call them: ``dls_rows`` (the rigid chain's damped least squares of
``robots.ik.inverse_kinematics``), and the correction's kernels
(``compensation.correction.kernels``). The numpy functions stay the public interface and the
reference the kernels are tested against (tests/test_kinematics.py).

Arguments are float64 arrays; a chain is given by its constant factors (``chain_arrays``):
``start`` (4, 4), ``pre`` (n, 4, 4) with ``has_pre`` (n,) (MDH's P_i in the unfused chain)
and ``post`` (n, 4, 4), as robots.kinematics._Chain holds them (untransposed). A frame is
held as its first three rows, (3, 4).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from robots.description import Robot
from robots.error_model import GRAVITY, mass_layout
from robots.kinematics import _chain
from robots.so3_kernels import rotvec_of


def chain_arrays(robot: Robot, *, frames: bool, tool: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(start (4, 4), pre (n, 4, 4), has_pre (n,) uint8, post (n, 4, 4)) of
    robots.kinematics._chain(robot, frames=frames, tool=tool), contiguous float64."""
    return _chain(robot, frames=frames, tool=tool).arrays()


def angle_arrays(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(joint_map (n, n), theta_offset (n,)) contiguous float64: the chain's angles of controller angles."""
    return (np.ascontiguousarray(robot.joint_map, dtype=float), np.ascontiguousarray(robot.theta_offset, dtype=float))


def _rows(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def torques_and_jacobian(robot: Robot, q: np.ndarray, tool_point: np.ndarray | None, torques: bool = True
                         ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Gravity torques (N, n) (torques=True, else None) and the geometric Jacobian (N, 6, n) of the
    flange point tool_point (3,) (None: no Jacobian) at controller angles q (N, n), one pass down
    the chain per row: robots.error_model._gravity_torques compiled."""
    q = _rows(np.atleast_2d(q))
    N, n = q.shape
    masses, com, outboard = mass_layout(robot)
    tau = np.empty((N, n)) if torques else np.empty((0, n))
    J = np.empty((N, 6, n)) if tool_point is not None else np.empty((0, 6, n))
    point = _rows(np.zeros(3) if tool_point is None else tool_point)
    gravity_jacobian_rows(*chain_arrays(robot, frames=True, tool=False), *angle_arrays(robot), masses, com, outboard,
                          GRAVITY, point, q, tau, J, torques, tool_point is not None)
    return (tau if torques else None), (J if tool_point is not None else None)


def damped_least_squares(robot: Robot, targets: np.ndarray, q: np.ndarray, position_tolerance: float,
                         orientation_tolerance: float, max_iterations: int, damping: float, max_step: float,
                         stall_iterations: int) -> int:
    """robots.ik._dls_solve of the robot's rigid chain, compiled: q (N, n) updated in place;
    returns the iterations of the batch (the slowest row's)."""
    N = q.shape[0]
    if N == 0:
        return 0
    work = _rows(q)
    left = np.zeros(N, dtype=np.int64)
    dls_rows(*chain_arrays(robot, frames=False, tool=True), *angle_arrays(robot), _rows(robot.q_min),
             _rows(robot.q_max), _rows(np.asarray(targets)[:, :3, :]), work, float(position_tolerance),
             float(orientation_tolerance), int(max_iterations), float(damping), float(max_step),
             int(stall_iterations), left)
    q[...] = work
    return int(left.max())


@numba.njit(cache=True)
def cos_sin_half(theta, c, s):
    """cos and sin of theta (n,) into c, s from the half-angle tangent (robots.kinematics._cos_sin)."""
    for i in range(theta.shape[0]):
        t = math.tan(0.5 * theta[i])
        t2 = t * t
        den = 1.0 / (1.0 + t2)
        c[i] = (1.0 - t2) * den
        s[i] = (2.0 * t) * den


@numba.njit(cache=True)
def dh_angles(joint_map, offset, q, theta):
    """The chain's angles theta (n,) = joint_map q + theta_offset of controller angles q (n,)."""
    n = q.shape[0]
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += joint_map[i, k] * q[k]
        theta[i] = acc + offset[i]


@numba.njit(cache=True)
def _times(F, M, i):
    """F <- F M[i], F (3, 4) rows of a transform, M[i] (4, 4) a rigid transform (last row 0, 0, 0,
    1: the terms it zeroes are left out, which changes no rounding). Indexed, not sliced: a view
    inside the loop costs a reference count."""
    for r in range(3):
        a0, a1, a2, a3 = F[r, 0], F[r, 1], F[r, 2], F[r, 3]
        for j in range(3):
            F[r, j] = a0 * M[i, 0, j] + a1 * M[i, 1, j] + a2 * M[i, 2, j]
        F[r, 3] = a0 * M[i, 0, 3] + a1 * M[i, 1, 3] + a2 * M[i, 2, 3] + a3


@numba.njit(cache=True)
def chain_row(start, pre, has_pre, post, c, s, F, axes):
    """The chain of one configuration: c, s (n,) cos and sin of its angles; the last frame into
    F (3, 4) and each joint's world z axis and origin into axes (n, 3, 2) (robots.kinematics._Chain.run)."""
    n = c.shape[0]
    for r in range(3):
        for k in range(4):
            F[r, k] = start[r, k]
    for i in range(n):
        if has_pre[i]:
            _times(F, pre, i)
        for r in range(3):
            axes[i, r, 0] = F[r, 2]
            axes[i, r, 1] = F[r, 3]
        ci, si = c[i], s[i]
        for r in range(3):
            f0, f1 = F[r, 0], F[r, 1]
            F[r, 0] = f0 * ci + f1 * si
            F[r, 1] = f1 * ci - f0 * si
        _times(F, post, i)


@numba.njit(cache=True)
def residual_row(F, G, e, Rbuf):
    """Target G minus actual F (3, 4) each, into e (6,): world position, then the rotation
    vector of R_G R_F^T (robots.ik._residual_block: its closed form, rotvec_of near a half
    turn). Rbuf: (3, 3) scratch."""
    for k in range(3):
        e[k] = G[k, 3] - F[k, 3]
    for i in range(3):
        for j in range(3):
            Rbuf[i, j] = G[i, 0] * F[j, 0] + G[i, 1] * F[j, 1] + G[i, 2] * F[j, 2]
    w0 = Rbuf[2, 1] - Rbuf[1, 2]
    w1 = Rbuf[0, 2] - Rbuf[2, 0]
    w2 = Rbuf[1, 0] - Rbuf[0, 1]
    cos = ((Rbuf[0, 0] + Rbuf[1, 1]) + Rbuf[2, 2] - 1.0) * 0.5
    if cos < -0.9:
        rotvec_of(Rbuf, e[3:])
        return
    sin2 = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    angle = math.atan2(0.5 * sin2, cos)
    f = 0.5 if sin2 < 1e-8 else angle / sin2
    e[3] = w0 * f
    e[4] = w1 * f
    e[5] = w2 * f


@numba.njit(cache=True)
def jacobian_row(axes, p0, p1, p2, joint_map, J, Jm):
    """The geometric Jacobian (6, n) w.r.t. controller angles into J from the joints' axes
    (n, 3, 2) and the tool point (p0, p1, p2) (robots.kinematics._jacobian_block); Jm (6, n) scratch."""
    n = axes.shape[0]
    for i in range(n):
        z0, z1, z2 = axes[i, 0, 0], axes[i, 1, 0], axes[i, 2, 0]
        d0, d1, d2 = p0 - axes[i, 0, 1], p1 - axes[i, 1, 1], p2 - axes[i, 2, 1]
        Jm[0, i] = z1 * d2 - z2 * d1
        Jm[1, i] = z2 * d0 - z0 * d2
        Jm[2, i] = z0 * d1 - z1 * d0
        Jm[3, i] = z0
        Jm[4, i] = z1
        Jm[5, i] = z2
    diagonal = True
    for i in range(n):
        for k in range(n):
            diagonal &= i == k or joint_map[k, i] == 0.0
    for r in range(6):
        for i in range(n):
            if diagonal:  # the same number as the product: its other terms are zeros
                J[r, i] = Jm[r, i] * joint_map[i, i]
                continue
            acc = 0.0
            for k in range(n):
                acc += Jm[r, k] * joint_map[k, i]
            J[r, i] = acc


@numba.njit(cache=True)
def solve_linear(A, b, x):
    """x = A^-1 b for a small square A (m, m) by Gaussian elimination with partial pivoting (A and b
    are overwritten); returns False where A is exactly singular."""
    m = A.shape[0]
    for k in range(m):
        p = k
        big = abs(A[k, k])
        for i in range(k + 1, m):
            if abs(A[i, k]) > big:
                big = abs(A[i, k])
                p = i
        if big == 0.0:
            return False
        if p != k:
            for j in range(m):
                A[k, j], A[p, j] = A[p, j], A[k, j]
            b[k], b[p] = b[p], b[k]
        for i in range(k + 1, m):
            f = A[i, k] / A[k, k]
            if f != 0.0:
                for j in range(k + 1, m):
                    A[i, j] -= f * A[k, j]
                b[i] -= f * b[k]
    for k in range(m - 1, -1, -1):
        acc = b[k]
        for j in range(k + 1, m):
            acc -= A[k, j] * x[j]
        x[k] = acc / A[k, k]
    return True


@numba.njit(cache=True)
def _dls_step(J, e, lam2, blocked, A, y, rhs, step):
    """step = J^T (J J^T + lam2 I)^-1 e with the blocked joints' columns removed (robots.ik._dls_step)."""
    n = J.shape[1]
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(n):
                if not blocked[k]:
                    acc += J[i, k] * J[j, k]
            A[i, j] = acc
        A[i, i] += lam2
        rhs[i] = e[i]
    ok = solve_linear(A, rhs, y)
    for k in range(n):
        acc = 0.0
        if not blocked[k]:
            for i in range(6):
                acc += J[i, k] * y[i]
        step[k] = acc
    return ok


@numba.njit(cache=True)
def pose_jacobian_row(start, pre, has_pre, post, joint_map, offset, q, theta, c, s, F, axes, J, Jm):
    """The last frame F (3, 4) and the geometric Jacobian J (6, n) of the fused chain (tool
    included) at controller angles q (n,)."""
    dh_angles(joint_map, offset, q, theta)
    cos_sin_half(theta, c, s)
    chain_row(start, pre, has_pre, post, c, s, F, axes)
    jacobian_row(axes, F[0, 3], F[1, 3], F[2, 3], joint_map, J, Jm)


@numba.njit(cache=True)
def dls_rows(start, pre, has_pre, post, joint_map, offset, q_min, q_max, targets, q, position_tolerance,
             orientation_tolerance, max_iterations, damping, max_step, stall_iterations, iterations):
    """robots.ik._dls_solve of the rigid chain, row by row: q (N, n) updated in place from its
    seeds, targets (N, 3, 4); iterations (N,) receives the iteration at which each row left (done
    or stalled; max_iterations if it ran them all). One linear pipeline per row; its steps share
    the row's state (mu, the best error and when), so it stays one loop."""
    N, n = q.shape
    theta, c, s = np.empty(n), np.empty(n), np.empty(n)
    F = np.empty((3, 4))
    axes = np.empty((n, 3, 2))
    J, Jm = np.empty((6, n)), np.empty((6, n))
    e, Rbuf = np.empty(6), np.empty((3, 3))
    A, y, rhs = np.empty((6, 6)), np.empty(6), np.empty(6)
    step = np.empty(n)
    blocked = np.zeros(n, dtype=np.bool_)
    none = np.zeros(n, dtype=np.bool_)
    pt2, rt2 = position_tolerance ** 2, orientation_tolerance ** 2
    for row in range(N):
        qr = q[row]
        mu, last, best, best_at = 1.0, np.inf, np.inf, 0
        left = max_iterations
        for it in range(1, max_iterations + 1):
            pose_jacobian_row(start, pre, has_pre, post, joint_map, offset, qr, theta, c, s, F, axes, J, Jm)
            residual_row(F, targets[row], e, Rbuf)
            p2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
            r2 = e[3] * e[3] + e[4] * e[4] + e[5] * e[5]
            err2 = p2 + r2
            if err2 < best * (1.0 - 1e-3):
                best, best_at = err2, it
            if (p2 < pt2 and r2 < rt2) or it - best_at > stall_iterations:
                left = it
                break
            m = mu * 4.0 if err2 > last else max(mu * 0.5, 1.0)
            mu, last = m, err2
            lam2 = m * (damping ** 2 + 0.3 * err2)
            _dls_step(J, e, lam2, none, A, y, rhs, step)
            any_blocked = False
            for k in range(n):
                blocked[k] = (qr[k] <= q_min[k] and step[k] < 0) or (qr[k] >= q_max[k] and step[k] > 0)
                any_blocked |= blocked[k]
            if any_blocked:
                _dls_step(J, e, lam2, blocked, A, y, rhs, step)
            biggest = 0.0
            for k in range(n):
                biggest = max(biggest, abs(step[k]))
            scale = min(1.0, max_step / max(biggest, 1e-300))
            for k in range(n):
                qr[k] = min(max(qr[k] + step[k] * scale, q_min[k]), q_max[k])
        iterations[row] = left


@numba.njit(cache=True)
def _times_block(F, M, i, m):
    """F <- F M[i] for the first m configurations of a block F (12, B) (frame row r, column k in
    row 4 r + k), M[i] (4, 4) rigid; the loop over configurations innermost, so that it is
    vectorised (each configuration's operations in the scalar order)."""
    M00, M01, M02, M03 = M[i, 0, 0], M[i, 0, 1], M[i, 0, 2], M[i, 0, 3]
    M10, M11, M12, M13 = M[i, 1, 0], M[i, 1, 1], M[i, 1, 2], M[i, 1, 3]
    M20, M21, M22, M23 = M[i, 2, 0], M[i, 2, 1], M[i, 2, 2], M[i, 2, 3]
    for row in range(3):
        f0, f1, f2, f3 = F[4 * row], F[4 * row + 1], F[4 * row + 2], F[4 * row + 3]
        for r in range(m):
            a0, a1, a2 = f0[r], f1[r], f2[r]
            f0[r] = a0 * M00 + a1 * M10 + a2 * M20
            f1[r] = a0 * M01 + a1 * M11 + a2 * M21
            f2[r] = a0 * M02 + a1 * M12 + a2 * M22
            f3[r] = a0 * M03 + a1 * M13 + a2 * M23 + f3[r]


@numba.njit(cache=True)
def _rotate_block(F, c, s, i, m):
    """F <- F Rz(theta_i) for the first m configurations of a block F (12, B): only the first two
    columns change; c, s (n, B) cos and sin of the angles."""
    ci, si = c[i], s[i]
    for row in range(3):
        f0, f1 = F[4 * row], F[4 * row + 1]
        for r in range(m):
            a0, a1 = f0[r], f1[r]
            f0[r] = a0 * ci[r] + a1 * si[r]
            f1[r] = a1 * ci[r] - a0 * si[r]


@numba.njit(cache=True)
def chain_block(start, pre, has_pre, post, c, s, m, F):
    """chain_row's last frame for the first m configurations of a block: c, s (n, B) cos and sin of
    their angles, F (12, B) out (frame row r, column k in row 4 r + k). Structure of arrays, the
    loops over configurations innermost: 4x the scalar chain's speed here, the same numbers."""
    n = c.shape[0]
    for k in range(12):
        v = start[k // 4, k % 4]
        for r in range(m):
            F[k, r] = v
    for i in range(n):
        if has_pre[i]:
            _times_block(F, pre, i, m)
        _rotate_block(F, c, s, i, m)
        _times_block(F, post, i, m)


@numba.njit(cache=True)
def residual_block(F, G, m, e, W, Rb):
    """residual_row for the first m configurations of a block: actual F and target G (12, B) each
    (chain_block's layout), into e (6, B); W (4, B), Rb (3, 3) scratch."""
    for k in range(3):
        fk, gk, ek = F[4 * k + 3], G[4 * k + 3], e[k]
        for r in range(m):
            ek[r] = gk[r] - fk[r]
    w0, w1, w2, cs = W[0], W[1], W[2], W[3]
    for r in range(m):
        r00 = G[0, r] * F[0, r] + G[1, r] * F[1, r] + G[2, r] * F[2, r]
        r11 = G[4, r] * F[4, r] + G[5, r] * F[5, r] + G[6, r] * F[6, r]
        r22 = G[8, r] * F[8, r] + G[9, r] * F[9, r] + G[10, r] * F[10, r]
        r21 = G[8, r] * F[4, r] + G[9, r] * F[5, r] + G[10, r] * F[6, r]
        r12 = G[4, r] * F[8, r] + G[5, r] * F[9, r] + G[6, r] * F[10, r]
        r02 = G[0, r] * F[8, r] + G[1, r] * F[9, r] + G[2, r] * F[10, r]
        r20 = G[8, r] * F[0, r] + G[9, r] * F[1, r] + G[10, r] * F[2, r]
        r10 = G[4, r] * F[0, r] + G[5, r] * F[1, r] + G[6, r] * F[2, r]
        r01 = G[0, r] * F[4, r] + G[1, r] * F[5, r] + G[2, r] * F[6, r]
        w0[r] = r21 - r12
        w1[r] = r02 - r20
        w2[r] = r10 - r01
        cs[r] = ((r00 + r11) + r22 - 1.0) * 0.5
    for r in range(m):
        if cs[r] < -0.9:  # near a half turn: the rotation vector of the whole matrix
            for i in range(3):
                for j in range(3):
                    Rb[i, j] = (G[4 * i, r] * F[4 * j, r] + G[4 * i + 1, r] * F[4 * j + 1, r]
                                + G[4 * i + 2, r] * F[4 * j + 2, r])
            v = np.empty(3)
            rotvec_of(Rb, v)
            e[3, r], e[4, r], e[5, r] = v[0], v[1], v[2]
            continue
        sin2 = math.sqrt(w0[r] * w0[r] + w1[r] * w1[r] + w2[r] * w2[r])
        angle = math.atan2(0.5 * sin2, cs[r])
        f = 0.5 if sin2 < 1e-8 else angle / sin2
        e[3, r] = w0[r] * f
        e[4, r] = w1[r] * f
        e[5, r] = w2[r] * f


_B = 64  # configurations per block of the structure-of-arrays kernels: their arrays stay in the cache


@numba.njit(cache=True)
def load_columns(src, b0, m, dst):
    """Rows b0 .. b0 + m of src (N, k) into the columns of a block dst (k, B)."""
    for r in range(m):
        for i in range(src.shape[1]):
            dst[i, r] = src[b0 + r, i]


@numba.njit(cache=True)
def angles_block(joint_map, offset, q, m, c, s):
    """cos and sin (n, B) of the chain's angles joint_map q + theta_offset of the first m
    controller angles q (n, B) of a block (dh_angles and cos_sin_half, structure of arrays)."""
    n = q.shape[0]
    for i in range(n):
        ci, si = c[i], s[i]
        for r in range(m):
            acc = 0.0
            for k in range(n):
                acc += joint_map[i, k] * q[k, r]
            t = math.tan(0.5 * (acc + offset[i]))
            t2 = t * t
            den = 1.0 / (1.0 + t2)
            ci[r] = (1.0 - t2) * den
            si[r] = (2.0 * t) * den


@numba.njit(cache=True)
def frames_block(start, pre, has_pre, post, c, s, m, frames, axes):
    """The chain with every link frame into frames (n + 1, 12, B) and each joint's world z axis
    and origin into axes (n, 6, B: z, then the origin) for the first m configurations of a block
    (chain_block's layout)."""
    n = c.shape[0]
    F = frames[0]
    for k in range(12):
        v = start[k // 4, k % 4]
        for r in range(m):
            F[k, r] = v
    for i in range(n):
        F = frames[i + 1]
        prev = frames[i]
        for k in range(12):
            Fk, pk = F[k], prev[k]
            for r in range(m):
                Fk[r] = pk[r]
        if has_pre[i]:
            _times_block(F, pre, i, m)
        for k in range(3):
            zk, ok_, z_src, o_src = axes[i, k], axes[i, 3 + k], F[4 * k + 2], F[4 * k + 3]
            for r in range(m):
                zk[r] = z_src[r]
                ok_[r] = o_src[r]
        _rotate_block(F, c, s, i, m)
        _times_block(F, post, i, m)


@numba.njit(cache=True)
def gravity_block(frames, axes, masses, com, outboard, gravity, m, moment, tau):
    """gravity_row for the first m configurations of a block: frames (n + 1, 12, B), axes (n, 6, B)
    from frames_block, into tau (n, B); moment (3, B) scratch."""
    n = axes.shape[0]
    m0, m1, m2 = moment[0], moment[1], moment[2]
    for r in range(m):
        m0[r] = 0.0
        m1[r] = 0.0
        m2[r] = 0.0
    g0, g1, g2 = gravity[0], gravity[1], gravity[2]
    for i in range(n - 1, -1, -1):
        for pass_ in range(2):
            j = i
            if pass_ == 0:
                if i != n - 1:
                    continue
                j = n
            mass = masses[j]
            if mass != 0.0:
                F = frames[min(j + 1, n)]
                cx, cy, cz = com[j, 0], com[j, 1], com[j, 2]
                for r in range(m):
                    m0[r] += (F[3, r] + F[0, r] * cx + F[1, r] * cy + F[2, r] * cz) * mass
                    m1[r] += (F[7, r] + F[4, r] * cx + F[5, r] * cy + F[6, r] * cz) * mass
                    m2[r] += (F[11, r] + F[8, r] * cx + F[9, r] * cy + F[10, r] * cz) * mass
        A = axes[i]
        out = outboard[i]
        ti = tau[i]
        for r in range(m):
            a0 = m0[r] - A[3, r] * out
            a1 = m1[r] - A[4, r] * out
            a2 = m2[r] - A[5, r] * out
            x0 = A[1, r] * a2 - A[2, r] * a1
            x1 = A[2, r] * a0 - A[0, r] * a2
            x2 = A[0, r] * a1 - A[1, r] * a0
            ti[r] = g0 * x0 + g1 * x1 + g2 * x2


@numba.njit(cache=True)
def jacobian_block(axes, F, tool_point, joint_map, diagonal, m, J):
    """jacobian_row for the first m configurations of a block: the geometric Jacobian (6, n, B)
    w.r.t. controller angles into J, of the point tool_point (3,) of the last frame F (12, B),
    from the axes (n, 6, B) of frames_block; diagonal: the joint map is diagonal (its columns
    scale the Jacobian's: the same numbers as the product)."""
    n = axes.shape[0]
    t0, t1, t2 = tool_point[0], tool_point[1], tool_point[2]
    for i in range(n):
        A = axes[i]
        for r in range(m):
            p0 = F[3, r] + F[0, r] * t0 + F[1, r] * t1 + F[2, r] * t2
            p1 = F[7, r] + F[4, r] * t0 + F[5, r] * t1 + F[6, r] * t2
            p2 = F[11, r] + F[8, r] * t0 + F[9, r] * t1 + F[10, r] * t2
            d0, d1, d2 = p0 - A[3, r], p1 - A[4, r], p2 - A[5, r]
            J[0, i, r] = A[1, r] * d2 - A[2, r] * d1
            J[1, i, r] = A[2, r] * d0 - A[0, r] * d2
            J[2, i, r] = A[0, r] * d1 - A[1, r] * d0
            J[3, i, r] = A[0, r]
            J[4, i, r] = A[1, r]
            J[5, i, r] = A[2, r]
    if diagonal:
        for i in range(n):
            d = joint_map[i, i]
            for k in range(6):
                for r in range(m):
                    J[k, i, r] *= d
    else:
        col = np.empty(n)
        for k in range(6):
            for r in range(m):
                for i in range(n):
                    acc = 0.0
                    for j in range(n):
                        acc += J[k, j, r] * joint_map[j, i]
                    col[i] = acc
                for i in range(n):
                    J[k, i, r] = col[i]


@numba.njit(cache=True)
def gravity_jacobian_rows(start, pre, has_pre, post, joint_map, offset, masses, com, outboard, gravity, tool_point,
                          q, tau, J, want_tau, want_jacobian):
    """For every row of controller angles q (N, n), on the unfused chain, block by block: the
    gravity torques into tau (N, n) (want_tau) and the geometric Jacobian of the flange point
    tool_point (3,) into J (N, 6, n) (want_jacobian) (robots.error_model._gravity_torques)."""
    N, n = q.shape
    diagonal = True
    for i in range(n):
        for k in range(n):
            if i != k and joint_map[i, k] != 0.0:
                diagonal = False
    qb, c, s, tb = np.empty((n, _B)), np.empty((n, _B)), np.empty((n, _B)), np.empty((n, _B))
    frames, axes = np.empty((n + 1, 12, _B)), np.empty((n, 6, _B))
    Jb, moment = np.empty((6, n, _B)), np.empty((3, _B))
    for b0 in range(0, N, _B):
        m = min(_B, N - b0)
        load_columns(q, b0, m, qb)
        angles_block(joint_map, offset, qb, m, c, s)
        frames_block(start, pre, has_pre, post, c, s, m, frames, axes)
        if want_tau:
            gravity_block(frames, axes, masses, com, outboard, gravity, m, moment, tb)
            for r in range(m):
                for i in range(n):
                    tau[b0 + r, i] = tb[i, r]
        if want_jacobian:
            jacobian_block(axes, frames[n], tool_point, joint_map, diagonal, m, Jb)
            for r in range(m):
                for k in range(6):
                    for i in range(n):
                        J[b0 + r, k, i] = Jb[k, i, r]


@numba.njit(cache=True)
def pose_rows(start, pre, has_pre, post, joint_map, offset, q, out):
    """The last frames (N, 4, 4) of the chain at controller angles q (N, n) into out, block by
    block (angles_block, chain_block): robots.kinematics.tool_pose compiled."""
    N, n = q.shape
    qb, c, s, F = np.empty((n, _B)), np.empty((n, _B)), np.empty((n, _B)), np.empty((12, _B))
    for b0 in range(0, N, _B):
        m = min(_B, N - b0)
        load_columns(q, b0, m, qb)
        angles_block(joint_map, offset, qb, m, c, s)
        chain_block(start, pre, has_pre, post, c, s, m, F)
        for r in range(m):
            for k in range(12):
                out[b0 + r, k // 4, k % 4] = F[k, r]
            out[b0 + r, 3, 0], out[b0 + r, 3, 1], out[b0 + r, 3, 2], out[b0 + r, 3, 3] = 0.0, 0.0, 0.0, 1.0


def tool_poses(robot: Robot, q: np.ndarray) -> np.ndarray:
    """robots.kinematics.tool_pose (N, 4, 4) by the compiled chain (pose_rows): the same numbers to a
    unit in the last place (numpy's small matrix products may round a turned tool differently)."""
    q = _rows(np.atleast_2d(q))
    out = np.empty((q.shape[0], 4, 4))
    pose_rows(*chain_arrays(robot, frames=False, tool=True), *angle_arrays(robot), q, out)
    return out
