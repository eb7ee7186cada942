"""The VIO's compiled residuals (numba): the math of ``preintegration``, ``imu_residual``
and ``camera_residual``, for the small-matrix work that numpy spends its per-call overhead
on (3 x 3 to 15 x 15, a few to a few hundred at a time); the window's quadratics and
normal equations are in ``window_kernels``, the SO(3) helpers in ``robots.so3_kernels``.

Each kernel is the one implementation of its formulas; the modules named above keep their
documented, batched functions as thin wrappers (shapes checked and flattened, arrays made
float64 and contiguous: ``as_rows``, ``as_array``) and hold the derivations in their
docstrings. Compiled with ``numba.njit(cache=True)``: no ``parallel`` (the compensation
table forks worker processes), no ``fastmath`` (the answers must not change: the same
operations in the same order as the numpy they replace, up to the summation order inside
dot products).

Layouts: [p, v, theta, b_a, b_g] for the IMU residual and its Jacobians (``imu_residual``);
[p, v, theta] rows x [b_a, b_g] columns for the bias Jacobian (``preintegration``).
"""
from __future__ import annotations

import numba
import numpy as np

from robots.so3_kernels import exp_so3, hat, log_so3, mm, mmt, right_jacobian, right_jacobian_inv, series


def as_rows(x, *tail: int) -> np.ndarray:
    """x as a writable C-contiguous float64 array of rows (-1, *tail): the one array type
    the kernels are compiled for (a read-only or strided view would compile another)."""
    if (type(x) is np.ndarray and x.dtype == np.float64 and x.ndim == len(tail) + 1 and x.shape[1:] == tail
            and x.flags.c_contiguous and x.flags.writeable):
        return x
    x = np.ascontiguousarray(np.reshape(x, (-1,) + tail), dtype=np.float64)
    return x if x.flags.writeable else x.copy()


def as_array(x) -> np.ndarray:
    """x as a writable C-contiguous float64 array of its own shape (see ``as_rows``)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous and x.flags.writeable:
        return x
    x = np.ascontiguousarray(x, dtype=np.float64)
    return x if x.flags.writeable else x.copy()


# ---------------------------------------------------------------------------------------
# preintegration: the Gamma functions of a sub-step and the integrator


@numba.njit(cache=True)
def _gammas_into(phi, a, G1, G2, Jr, D1, D2):
    """Gamma1, Gamma2, Jr and d(Gamma1 a)/dphi, d(Gamma2 a)/dphi of one sub-step (the
    formulas of preintegration._gammas, its numpy reference)."""
    x, y, z = phi[0], phi[1], phi[2]
    k = np.empty(7)
    series(np.sqrt(x * x + y * y + z * z), k)
    c2, c3, c4, d2, d3, d4 = k[1], k[2], k[3], k[4], k[5], k[6]
    K = np.empty((3, 3))
    hat(x, y, z, K)
    KK = np.empty((3, 3))
    mm(K, K, KK)
    pxa = np.empty(3)
    for i in range(3):
        pxa[i] = K[i, 0] * a[0] + K[i, 1] * a[1] + K[i, 2] * a[2]
    pxpxa = np.empty(3)
    for i in range(3):
        pxpxa[i] = K[i, 0] * pxa[0] + K[i, 1] * pxa[1] + K[i, 2] * pxa[2]
    A = np.empty((3, 3))
    hat(a[0], a[1], a[2], A)
    pa = phi[0] * a[0] + phi[1] * a[1] + phi[2] * a[2]
    for i in range(3):
        for j in range(3):
            I = 1.0 if i == j else 0.0
            G1[i, j] = I + c2 * K[i, j] + c3 * KK[i, j]
            G2[i, j] = 0.5 * I + c3 * K[i, j] + c4 * KK[i, j]
            Jr[i, j] = I - c2 * K[i, j] + c3 * KK[i, j]
            dquad = pa * I + phi[i] * a[j] - 2 * a[i] * phi[j]
            opxa = pxa[i] * phi[j]
            opxpxa = pxpxa[i] * phi[j]
            D1[i, j] = -c2 * A[i, j] + d2 * opxa + c3 * dquad + d3 * opxpxa
            D2[i, j] = -c3 * A[i, j] + d3 * opxa + c4 * dquad + d4 * opxpxa


@numba.njit(cache=True)
def integrate(h, gyro, accel, w, bg, ba, q):
    """Past 80 lines: one linear pipeline per sub-step (its Gammas, the transition A and input
    B, the delta update, J <- A J - B, the covariance with the shared-sample term); split,
    the steps would pass a dozen small work matrices between them.

    (dR, dv, dp, cov, J) of N intervals of M sub-steps (preintegration._integrate): h (N, M),
    gyro, accel (N, M, 3), w (N, M, 2), bg, ba (N, 3), q (6,) per-sample variances."""
    N, M = h.shape
    dR_o = np.zeros((N, 3, 3))
    dv_o = np.zeros((N, 3))
    dp_o = np.zeros((N, 3))
    cov_o = np.zeros((N, 9, 9))
    J_o = np.zeros((N, 9, 6))
    G = np.empty((5, 3, 3))          # Gamma1, Gamma2, Jr, D1, D2
    E = np.empty((3, 3))
    S1 = np.empty((3, 3))
    S2 = np.empty((3, 3))
    dRn = np.empty((3, 3))
    A = np.empty((9, 9))
    B = np.zeros((9, 6))
    BQ = np.empty((9, 6))
    C = np.empty((9, 6))
    T96 = np.empty((9, 6))
    ACB = np.empty((9, 9))
    AP = np.empty((9, 9))
    APA = np.empty((9, 9))
    phi = np.empty(3)
    a = np.empty(3)
    G1a = np.empty(3)
    G2a = np.empty(3)
    for n in range(N):
        dR, dv, dp, cov, J = dR_o[n], dv_o[n], dp_o[n], cov_o[n], J_o[n]
        A[:] = 0.0
        C[:] = 0.0
        for i in range(9):
            A[i, i] = 1.0
        for i in range(3):
            dR[i, i] = 1.0
        for m in range(M):
            hm = h[n, m]
            h2 = hm * hm
            for i in range(3):
                phi[i] = (gyro[n, m, i] - bg[n, i]) * hm
                a[i] = accel[n, m, i] - ba[n, i]
            exp_so3(phi[0], phi[1], phi[2], E)
            _gammas_into(phi, a, G[0], G[1], G[2], G[3], G[4])
            for i in range(3):
                G1a[i] = G[0, i, 0] * a[0] + G[0, i, 1] * a[1] + G[0, i, 2] * a[2]
                G2a[i] = G[1, i, 0] * a[0] + G[1, i, 1] * a[1] + G[1, i, 2] * a[2]
            hat(G1a[0], G1a[1], G1a[2], S1)
            hat(G2a[0], G2a[1], G2a[2], S2)
            # transition and input (the delta before the step): dR Exp(dth) x ~ dR x - dR [x]x dth
            for i in range(3):
                A[i, 3 + i] = hm
                for j in range(3):
                    s1 = s2 = g1 = g2 = e1 = e2 = 0.0
                    for k in range(3):
                        r = dR[i, k]
                        s1 += r * S1[k, j]
                        s2 += r * S2[k, j]
                        g1 += r * G[0, k, j]
                        g2 += r * G[1, k, j]
                        e1 += r * G[3, k, j]
                        e2 += r * G[4, k, j]
                    A[i, 6 + j] = -h2 * s2
                    A[3 + i, 6 + j] = -hm * s1
                    A[6 + i, 6 + j] = E[j, i]
                    B[i, j] = h2 * g2
                    B[i, 3 + j] = hm ** 3.0 * e2
                    B[3 + i, j] = hm * g1
                    B[3 + i, 3 + j] = h2 * e1
                    B[6 + i, 3 + j] = hm * G[2, i, j]
            # the step itself
            for i in range(3):
                r2 = dR[i, 0] * G2a[0] + dR[i, 1] * G2a[1] + dR[i, 2] * G2a[2]
                r1 = dR[i, 0] * G1a[0] + dR[i, 1] * G1a[1] + dR[i, 2] * G1a[2]
                dp[i] = dp[i] + hm * dv[i] + h2 * r2
                dv[i] = dv[i] + hm * r1
            mm(dR, E, dRn)
            for i in range(3):
                for j in range(3):
                    dR[i, j] = dRn[i, j]
            # Jacobians and covariance
            mm(A, J, T96)
            for i in range(9):
                for j in range(6):
                    J[i, j] = T96[i, j] - B[i, j]
                    BQ[i, j] = B[i, j] * q[j]
            mm(A, C, T96)
            mmt(T96, B, ACB)
            mm(A, cov, AP)
            mmt(AP, A, APA)
            mmt(BQ, B, AP)                     # B Q B^T
            w0, w1 = w[n, m, 0], w[n, m, 1]
            ww = w0 * w0 + w1 * w1
            for i in range(9):
                for j in range(9):
                    cov[i, j] = APA[i, j] + w0 * (ACB[i, j] + ACB[j, i]) + ww * AP[i, j]
                for j in range(6):
                    C[i, j] = w1 * BQ[i, j]
        for i in range(9):
            for j in range(i + 1, 9):
                s = 0.5 * (cov[i, j] + cov[j, i])
                cov[i, j] = s
                cov[j, i] = s
    return dR_o, dv_o, dp_o, cov_o, J_o


# ---------------------------------------------------------------------------------------
# the IMU residual and its Jacobians


@numba.njit(cache=True)
def _corrected_into(dR, dv, dp, Jb, bg0, ba0, bg, ba, dRc, dvc, dpc, db):
    """The deltas at biases (bg, ba), first order from the linearisation biases (bg0, ba0)
    (preintegration.Preintegrated.corrected, its numpy reference); db = [ba - ba0, bg - bg0]
    is filled too."""
    for k in range(3):
        db[k] = ba[k] - ba0[k]
        db[3 + k] = bg[k] - bg0[k]
    d = np.empty(9)
    for i in range(9):
        s = 0.0
        for k in range(6):
            s += Jb[i, k] * db[k]
        d[i] = s
    E = np.empty((3, 3))
    exp_so3(d[6], d[7], d[8], E)
    mm(dR, E, dRc)
    for k in range(3):
        dvc[k] = dv[k] + d[3 + k]
        dpc[k] = dp[k] + d[k]


@numba.njit(cache=True)
def imu_interval(dR, dv, dp, t, Jb, bg0, ba0, pi, vi, Ri, bai, bgi, pj, vj, Rj, baj, bgj, gravity, th_in, use_th_in,
            jac, r, Ji, Jj, Xr):
    """One interval of imu_residual_jacobians: r (15,), and with jac J_i, J_j (15, 15, zeroed by
    the caller), X_r; returns so3_log's far flag of X_r (see there)."""
    dRc = np.empty((3, 3))
    dvc = np.empty(3)
    dpc = np.empty(3)
    db = np.empty(6)
    _corrected_into(dR, dv, dp, Jb, bg0, ba0, bgi, bai, dRc, dvc, dpc, db)
    dpw = np.empty(3)
    dvw = np.empty(3)
    for k in range(3):
        dpw[k] = pj[k] - pi[k] - vi[k] * t - 0.5 * gravity[k] * (t * t)
        dvw[k] = vj[k] - vi[k] - gravity[k] * t
    Rd0 = np.empty(3)
    Rd1 = np.empty(3)
    T = np.empty((3, 3))
    for k in range(3):
        Rd0[k] = Ri[0, k] * dpw[0] + Ri[1, k] * dpw[1] + Ri[2, k] * dpw[2]
        Rd1[k] = Ri[0, k] * dvw[0] + Ri[1, k] * dvw[1] + Ri[2, k] * dvw[2]
        for i in range(3):       # dR_c^T R_i^T
            T[k, i] = dRc[0, k] * Ri[i, 0] + dRc[1, k] * Ri[i, 1] + dRc[2, k] * Ri[i, 2]
    mm(T, Rj, Xr)
    th = np.empty(3)
    far = False
    if use_th_in:
        for k in range(3):
            th[k] = th_in[k]
    else:
        far = log_so3(Xr, th)
    for k in range(3):
        r[k] = Rd0[k] - dpc[k]
        r[3 + k] = Rd1[k] - dvc[k]
        r[6 + k] = th[k]
        r[9 + k] = baj[k] - bai[k]
        r[12 + k] = bgj[k] - bgi[k]
    if not jac:
        return far
    nJ = np.empty((3, 3))
    right_jacobian_inv(th[0], th[1], th[2], nJ)
    for i in range(3):
        for k in range(3):
            Jj[6 + i, 6 + k] = nJ[i, k]
            nJ[i, k] = -nJ[i, k]
            Rt = Ri[k, i]                         # R_i^T
            Ji[i, k] = -Rt
            Ji[i, 3 + k] = -Rt * t
            Ji[3 + i, 3 + k] = -Rt
            Jj[i, k] = Rt
            Jj[3 + i, 3 + k] = Rt
    Ji[0, 7], Ji[0, 8], Ji[1, 6], Ji[1, 8], Ji[2, 6], Ji[2, 7] = -Rd0[2], Rd0[1], Rd0[2], -Rd0[0], -Rd0[1], Rd0[0]
    Ji[3, 7], Ji[3, 8], Ji[4, 6], Ji[4, 8], Ji[5, 6], Ji[5, 7] = -Rd1[2], Rd1[1], Rd1[2], -Rd1[0], -Rd1[1], Rd1[0]
    for i in range(6):
        for k in range(6):
            Ji[i, 9 + k] = -Jb[i, k]
        Ji[9 + i, 9 + i] = -1.0
        Jj[9 + i, 9 + i] = 1.0
    # rotation block: r = Log(dR_c^T R_i^T R_j)
    T2 = np.empty((3, 3))
    mmt(nJ, Rj, T)                               # -Jr^-1 R_j^T
    mm(T, Ri, T2)
    JRbg = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            Ji[6 + i, 6 + k] = T2[i, k]
            JRbg[i, k] = Jb[6 + i, 3 + k]
    x = JRbg[0, 0] * db[3] + JRbg[0, 1] * db[4] + JRbg[0, 2] * db[5]
    y = JRbg[1, 0] * db[3] + JRbg[1, 1] * db[4] + JRbg[1, 2] * db[5]
    z = JRbg[2, 0] * db[3] + JRbg[2, 1] * db[4] + JRbg[2, 2] * db[5]
    Jrb = np.empty((3, 3))
    right_jacobian(x, y, z, Jrb)
    mmt(nJ, Xr, T)                               # -Jr^-1 X_r^T
    mm(T, Jrb, T2)
    mm(T2, JRbg, T)
    for i in range(3):
        for k in range(3):
            Ji[6 + i, 12 + k] = T[i, k]
    return far


@numba.njit(cache=True)
def imu_residual_jacobians(dR, dv, dp, dt, Jb, bg0, ba0, k, p, v, R, ba, bg, i, j, gravity, theta_in, use_theta_in,
                           with_jacobians):
    """(r (m, 15), J_i, J_j (m, 15, 15), X_r (m, 3, 3), far (m,)) of m intervals
    (imu_residual.imu_residual_jacobians): interval a is row k[a] of the preintegration rows
    (dR, dv, dp, dt, bias Jacobian Jb, linearisation biases bg0, ba0) between the states
    i[a] and j[a] of one state table (p, v, R, ba, bg); gravity (3,). r_theta = Log(X_r) by
    so3_log's closed form, or theta_in where use_theta_in (so3_log's answer where far flags
    its scipy rows). Without with_jacobians J_i, J_j are left zero."""
    m = k.shape[0]
    r = np.empty((m, 15))
    Ji = np.zeros((m, 15, 15))
    Jj = np.zeros((m, 15, 15))
    Xr = np.empty((m, 3, 3))
    far = np.zeros(m, np.bool_)
    for a in range(m):
        f, s, e = k[a], i[a], j[a]
        far[a] = imu_interval(dR[f], dv[f], dp[f], dt[f], Jb[f], bg0[f], ba0[f], p[s], v[s], R[s], ba[s], bg[s],
                         p[e], v[e], R[e], ba[e], bg[e], gravity, theta_in[a], use_theta_in[a], with_jacobians,
                         r[a], Ji[a], Jj[a], Xr[a])
    return r, Ji, Jj, Xr, far



@numba.njit(cache=True)
def predict_state(p, v, R, dR, dv, dp, dt, gravity):
    """(p_j, v_j, R_j) of the state after a preintegrated interval (dR, dv, dp over dt) from
    (p, v, R), gravity (3,) in the world: R_j = R dR, v_j = v + g dt + R dv,
    p_j = p + v dt + 1/2 g dt^2 + R dp (the IMU prediction of a new frame)."""
    Rn = np.empty((3, 3))
    mm(R, dR, Rn)
    vn = np.empty(3)
    pn = np.empty(3)
    for k in range(3):
        Rdv = R[k, 0] * dv[0] + R[k, 1] * dv[1] + R[k, 2] * dv[2]
        Rdp = R[k, 0] * dp[0] + R[k, 1] * dp[1] + R[k, 2] * dp[2]
        vn[k] = v[k] + gravity[k] * dt + Rdv
        pn[k] = p[k] + v[k] * dt + 0.5 * gravity[k] * dt * dt + Rdp
    return pn, vn, Rn


@numba.njit(cache=True)
def gyro_at(t, k, imu_t, gyro, bg):
    """The bias-corrected angular rate (3,) at time t, linear between the IMU samples
    (imu_t (K,) increasing, gyro (K, 3)) around it: k = searchsorted(imu_t, t), the end
    samples' interval outside their span."""
    k = min(max(k, 1), imu_t.shape[0] - 1)
    w = (t - imu_t[k - 1]) / (imu_t[k] - imu_t[k - 1])
    out = np.empty(3)
    for i in range(3):
        out[i] = (1 - w) * gyro[k - 1, i] + w * gyro[k, i] - bg[i]
    return out


# ---------------------------------------------------------------------------------------
# the camera residual and its Jacobians


@numba.njit(cache=True)
def camera_jacobians(p, R, pose_of, p_bc, R_bc, td, P_w, z, vel, td_ref, S, with_jacobians):
    """(r (n, 2), pose (n, 2, 6), extrinsic (n, 2, 6), td (n, 2), point (n, 2, 3), depth (n,))
    of n observations (camera_residual.camera_jacobians), observation i seen from the body
    pose (p, R)[pose_of[i]]; without with_jacobians only r and depth, the Jacobians
    zero-sized."""
    n = P_w.shape[0]
    nj = n if with_jacobians else 0
    r = np.empty((n, 2))
    pose = np.empty((nj, 2, 6))
    ext = np.empty((nj, 2, 6))
    Jtd = np.empty((nj, 2))
    point = np.empty((nj, 2, 3))
    depth = np.empty(n)
    Pb = np.empty(3)
    Pc = np.empty(3)
    A = np.empty((2, 3))
    for i in range(n):
        o = pose_of[i]
        d0, d1, d2 = P_w[i, 0] - p[o, 0], P_w[i, 1] - p[o, 1], P_w[i, 2] - p[o, 2]
        for k in range(3):
            Pb[k] = R[o, 0, k] * d0 + R[o, 1, k] * d1 + R[o, 2, k] * d2
        for k in range(3):
            Pc[k] = (Pb[0] - p_bc[0]) * R_bc[0, k] + (Pb[1] - p_bc[1]) * R_bc[1, k] + (Pb[2] - p_bc[2]) * R_bc[2, k]
        X, Y, Z = Pc[0], Pc[1], Pc[2]
        iz = 1.0 / Z
        sh = td - td_ref[i]
        e0 = X * iz - (z[i, 0] - sh * vel[i, 0])
        e1 = Y * iz - (z[i, 1] - sh * vel[i, 1])
        r[i, 0] = S[i, 0, 0] * e0 + S[i, 0, 1] * e1
        r[i, 1] = S[i, 1, 0] * e0 + S[i, 1, 1] * e1
        depth[i] = Z
        if not with_jacobians:
            continue
        for k in range(2):
            A[k, 0] = S[i, k, 0] * iz
            A[k, 1] = S[i, k, 1] * iz
            A[k, 2] = -(S[i, k, 0] * (X * iz * iz) + S[i, k, 1] * (Y * iz * iz))
            B0 = A[k, 0] * R_bc[0, 0] + A[k, 1] * R_bc[0, 1] + A[k, 2] * R_bc[0, 2]    # B = A R_bc^T
            B1 = A[k, 0] * R_bc[1, 0] + A[k, 1] * R_bc[1, 1] + A[k, 2] * R_bc[1, 2]
            B2 = A[k, 0] * R_bc[2, 0] + A[k, 1] * R_bc[2, 1] + A[k, 2] * R_bc[2, 2]
            for j in range(3):
                jp = B0 * R[o, j, 0] + B1 * R[o, j, 1] + B2 * R[o, j, 2]              # B R^T
                point[i, k, j] = jp
                pose[i, k, j] = -jp
            ext[i, k, 0], ext[i, k, 1], ext[i, k, 2] = -B0, -B1, -B2
            pose[i, k, 3] = B1 * Pb[2] - B2 * Pb[1]
            pose[i, k, 4] = B2 * Pb[0] - B0 * Pb[2]
            pose[i, k, 5] = B0 * Pb[1] - B1 * Pb[0]
            ext[i, k, 3] = A[k, 1] * Pc[2] - A[k, 2] * Pc[1]
            ext[i, k, 4] = A[k, 2] * Pc[0] - A[k, 0] * Pc[2]
            ext[i, k, 5] = A[k, 0] * Pc[1] - A[k, 1] * Pc[0]
            Jtd[i, k] = S[i, k, 0] * vel[i, 0] + S[i, k, 1] * vel[i, 1]
    return r, pose, ext, Jtd, point, depth


@numba.njit(cache=True)
def predicted_image_velocity(p, R, v, omega_b, p_bc, R_bc, P_w):
    """Image velocity (n, 2) of world points (camera_residual.predicted_image_velocity)."""
    n = P_w.shape[0]
    out = np.empty((n, 2))
    Pb = np.empty(3)
    Pc = np.empty(3)
    dPb = np.empty(3)
    dPc = np.empty(3)
    Rv = np.empty(3)
    for k in range(3):
        Rv[k] = R[0, k] * v[0] + R[1, k] * v[1] + R[2, k] * v[2]
    for i in range(n):
        d0, d1, d2 = P_w[i, 0] - p[0], P_w[i, 1] - p[1], P_w[i, 2] - p[2]
        for k in range(3):
            Pb[k] = d0 * R[0, k] + d1 * R[1, k] + d2 * R[2, k]
        for k in range(3):
            Pc[k] = (Pb[0] - p_bc[0]) * R_bc[0, k] + (Pb[1] - p_bc[1]) * R_bc[1, k] + (Pb[2] - p_bc[2]) * R_bc[2, k]
        dPb[0] = -(omega_b[1] * Pb[2] - omega_b[2] * Pb[1]) - Rv[0]
        dPb[1] = -(omega_b[2] * Pb[0] - omega_b[0] * Pb[2]) - Rv[1]
        dPb[2] = -(omega_b[0] * Pb[1] - omega_b[1] * Pb[0]) - Rv[2]
        for k in range(3):
            dPc[k] = dPb[0] * R_bc[0, k] + dPb[1] * R_bc[1, k] + dPb[2] * R_bc[2, k]
        iz = 1.0 / Pc[2]
        f = dPc[2] * iz
        out[i, 0] = (dPc[0] - Pc[0] * f) * iz
        out[i, 1] = (dPc[1] - Pc[1] * f) * iz
    return out
