"""The VIO window's compiled quadratics and bookkeeping (numba): the whitened IMU factors' and
the corner rows' normal equations (the IMU factors re-linearised in one pass:
``imu_quadratics``), their sum into the window's H and g at the current state
(``factors.WindowFactors``), the staleness tests that decide which factors are linearised
again, the window's step (``retract``), the prior's offsets from its linearisation point
and its scatter into the normal equations, and the pose covariances of the frames leaving
the window. Compiled as ``kernels`` (no ``parallel``, no ``fastmath``); the SO(3) helpers
are ``robots.so3_kernels``'.

Layouts: the window's frame order [d_p, d_theta, d_v, d_ba, d_bg] (``options.PERM``), a
frame's 15 columns followed by the 9 globals (``factors.WindowFactors``).
"""
from __future__ import annotations

import numba
import numpy as np

from compensation.vio.kernels import imu_interval
from robots.so3_kernels import exp_so3, hat, log_so3, log_so3_small, mm, mmt, mtm

# ---------------------------------------------------------------------------------------
# the window's quadratics and normal equations


@numba.njit(cache=True)
def imu_normal_equations(r, Ji, Jj, Lt, dt, Ri, G, perm):
    """(H (m, 32, 32), g (m, 32), c (m,)) of whitened IMU factors over [frame i (15), frame
    i + 1 (15), the gravity tilt (2)] in the window's frame order: r, Ji, Jj the whitened
    residuals and Jacobians (L^T r, L^T J), Lt their square-root informations, dt (m,),
    R_i (m, 3, 3), G (3, 2) = d gravity / d tilt, perm (15,) options.PERM. Gravity enters
    r_p as -1/2 R_i^T g dt^2 and r_v as -R_i^T g dt."""
    m = r.shape[0]
    H = np.empty((m, 32, 32))
    g = np.empty((m, 32))
    c = np.empty(m)
    J = np.empty((15, 32))
    RG = np.empty((3, 2))
    for n in range(m):
        mtm(Ri[n], G, RG)
        t = dt[n]
        cc = 0.0
        for a in range(15):
            for b in range(15):
                J[a, b] = Ji[n, a, perm[b]]
                J[a, 15 + b] = Jj[n, a, perm[b]]
            for b in range(2):
                sp = 0.0
                sv = 0.0
                for k in range(3):
                    sp += Lt[n, a, k] * (-0.5 * (t * t) * RG[k, b])
                    sv += Lt[n, a, 3 + k] * (-t * RG[k, b])
                J[a, 30 + b] = sp + sv
            cc += r[n, a] * r[n, a]
        c[n] = cc
        mtm(J, J, H[n])
        for a in range(32):
            s = 0.0
            for k in range(15):
                s += J[k, a] * r[n, k]
            g[n, a] = s
    return H, g, c


_JAC = np.bool_(True)     # with Jacobians: a typed bool (a literal True would compile imu_interval again)


@numba.njit(cache=True)
def imu_quadratics(todo, dR, dv, dp, dt, Jb, bg0, ba0, Lt, p, v, R, ba, bg, R_g, gravity, G, perm, theta_in,
                   use_theta_in, H, g, c, pi0, Ri0, vi0, bai0, bgi0, pj0, Rj0, vj0, baj0, bgj0, Rg0, Xr):
    """The IMU factors todo (frames f, f + 1) linearised at the current state in one pass
    (factors.WindowFactors.refresh_imu): the residual and Jacobians
    (kernels.imu_interval), whitened by the rows' L^T (upper triangular, as
    imu_residual.imu_sqrt_information gives it; imu_residual.whitened), their
    quadratic (imu_normal_equations) into the rows f of H, g, c, and the linearisation point
    into the rows f of pi0 ... Rg0. r_theta = Log(X_r) by so3_log's closed form, or
    theta_in[a] where use_theta_in[a]; returns (m,) bool: the factors whose X_r (into Xr[a])
    that form flags and that were not written, for the caller to redo with so3_log's answer."""
    m = todo.shape[0]
    far = np.zeros(m, np.bool_)
    r = np.empty(15)
    Ji = np.empty((15, 15))
    Jj = np.empty((15, 15))
    Wi = np.empty(15)
    Wj = np.empty(15)
    rw = np.empty((m, 15))
    Jiw = np.empty((m, 15, 15))
    Jjw = np.empty((m, 15, 15))
    Lts = np.empty((m, 15, 15))
    dts = np.empty(m)
    Ris = np.empty((m, 3, 3))
    for a in range(m):
        f = todo[a]
        i, j = f, f + 1
        for e in range(15):
            for col in range(15):
                Ji[e, col] = 0.0
                Jj[e, col] = 0.0
        far[a] = imu_interval(dR[f], dv[f], dp[f], dt[f], Jb[f], bg0[f], ba0[f], p[i], v[i], R[i], ba[i], bg[i],
                              p[j], v[j], R[j], ba[j], bg[j], gravity, theta_in[a], use_theta_in[a], _JAC, r, Ji, Jj,
                              Xr[a]) and not use_theta_in[a]
        # L^T r, L^T J_i, L^T J_j: each entry summed over k in order (as a dot product), the
        # loop over the columns innermost (independent sums: the compiler may run them side by
        # side); L^T is upper triangular (imu_residual.imu_sqrt_information): k from e on
        for e in range(15):
            s = 0.0
            for k in range(e, 15):
                s += Lt[f, e, k] * r[k]
            rw[a, e] = s
            for col in range(15):
                Wi[col] = 0.0
                Wj[col] = 0.0
            for k in range(e, 15):
                lk = Lt[f, e, k]
                for col in range(15):
                    Wi[col] += lk * Ji[k, col]
                    Wj[col] += lk * Jj[k, col]
            for col in range(15):
                Jiw[a, e, col] = Wi[col]
                Jjw[a, e, col] = Wj[col]
                Lts[a, e, col] = Lt[f, e, col]
        dts[a] = dt[f]
        for k in range(3):
            for k2 in range(3):
                Ris[a, k, k2] = R[i, k, k2]
    Hn, gn, cn = imu_normal_equations(rw, Jiw, Jjw, Lts, dts, Ris, G, perm)
    for a in range(m):
        if far[a]:
            continue
        f = todo[a]
        i, j = f, f + 1
        for e in range(32):
            g[f, e] = gn[a, e]
            for col in range(32):
                H[f, e, col] = Hn[a, e, col]
        c[f] = cn[a]
        for k in range(3):
            pi0[f, k], vi0[f, k], bai0[f, k], bgi0[f, k] = p[i, k], v[i, k], ba[i, k], bg[i, k]
            pj0[f, k], vj0[f, k], baj0[f, k], bgj0[f, k] = p[j, k], v[j, k], ba[j, k], bg[j, k]
            for k2 in range(3):
                Ri0[f, k, k2] = R[i, k, k2]
                Rj0[f, k, k2] = R[j, k, k2]
                Rg0[f, k, k2] = R_g[k, k2]
    return far


@numba.njit(cache=True)
def frame_normal_equations(pose, Jtd, r, w, starts):
    """(H (m, 7, 7), g (m, 7)) per frame of the Huber-weighted corner rows over [camera pose
    (6), td]: rows starts[s] .. starts[s + 1] - 1 are frame s's, each row's Jacobian and
    residual scaled by its sqrt weight w."""
    m = starts.shape[0] - 1
    H = np.zeros((m, 7, 7))
    g = np.zeros((m, 7))
    a = np.empty(7)
    for s in range(m):
        Hs, gs = H[s], g[s]
        for i in range(starts[s], starts[s + 1]):
            wi = w[i]
            for k in range(2):
                for c in range(6):
                    a[c] = pose[i, k, c] * wi
                a[6] = Jtd[i, k] * wi
                rk = r[i, k] * wi
                for c in range(7):
                    for c2 in range(7):
                        Hs[c, c2] += a[c] * a[c2]
                    gs[c] += a[c] * rk
    return H, g


@numba.njit(cache=True)
def _camera_map_into(R_wc, R_bc_fej, p_bc_fej, M):
    """M (7, 13) of factors.camera_map (its numpy reference) for one camera rotation."""
    M[:] = 0.0
    R_lin = np.empty((3, 3))
    mmt(R_wc, R_bc_fej, R_lin)
    K = np.empty((3, 3))
    hat(p_bc_fej[0], p_bc_fej[1], p_bc_fej[2], K)
    T = np.empty((3, 3))
    mm(R_lin, K, T)
    for i in range(3):
        M[i, i] = 1.0
        M[3 + i, 9 + i] = 1.0
        for j in range(3):
            M[i, 3 + j] = -T[i, j]
            M[i, 6 + j] = R_lin[i, j]
            M[3 + i, 3 + j] = R_bc_fej[j, i]
    M[6, 12] = 1.0


@numba.njit(cache=True)
def _add_block(H, idx, Ht, rows, cols):
    """H[idx[a], idx[b]] += Ht[a, b] for a in rows, b in cols."""
    for a in rows:
        ia = idx[a]
        for b in cols:
            H[ia, idx[b]] += Ht[a, b]


@numba.njit(cache=True)
def _visual_into(H, g, index, g0, sv, p, R, p_bc, R_bc, td, pc0, Rc0, td0, Hc, gc, cc, R_bc_fej, p_bc_fej):
    """normal_equations' visual terms; returns their cost."""
    cost = 0.0
    for a in range(sv.shape[0]):
        cost += cc[sv[a]]
    extra = 0.0
    M = np.empty((7, 13))
    MH = np.empty((13, 7))
    Hv = np.empty((13, 13))
    gv = np.empty(13)
    Rwc = np.empty((3, 3))
    T = np.empty((3, 3))
    d = np.empty(7)
    q = np.empty(7)
    idx = np.empty(13, np.int64)
    rows = np.arange(13)
    for a in range(sv.shape[0]):
        s = sv[a]
        mm(R[s], R_bc, Rwc)
        for k in range(3):
            d[k] = p[s, k] + (R[s, k, 0] * p_bc[0] + R[s, k, 1] * p_bc[1] + R[s, k, 2] * p_bc[2]) - pc0[s, k]
        mtm(Rc0[s], Rwc, T)
        d[3], d[4], d[5] = log_so3_small(T)
        d[6] = td - td0[s]
        for i in range(7):
            acc = 0.0
            for k in range(7):
                acc += Hc[s, i, k] * d[k]
            extra += d[i] * (2.0 * gc[s, i] + acc)
            q[i] = gc[s, i] + acc
        _camera_map_into(Rwc, R_bc_fej, p_bc_fej, M)
        mtm(M, Hc[s], MH)
        mm(MH, M, Hv)
        for i in range(13):
            acc = 0.0
            for k in range(7):
                acc += M[k, i] * q[k]
            gv[i] = acc
        for i in range(6):
            idx[i] = index[15 * s + i]
        for i in range(7):
            idx[6 + i] = index[g0 + i]
        _add_block(H, idx, Hv, rows, rows)
        for i in range(13):
            g[idx[i]] += gv[i]
    return cost + extra


@numba.njit(cache=True)
def _imu_into(H, g, index, g0, fi, p, R, v, ba, bg, R_g, pi0, Ri0, vi0, bai0, bgi0, pj0, Rj0, vj0, baj0, bgj0, Rg0,
              Hq, gq, cq):
    """normal_equations' IMU terms; returns their cost."""
    m = fi.shape[0]
    cost = 0.0
    for a in range(m):
        cost += cq[fi[a]]
    extra = 0.0
    T = np.empty((3, 3))
    d = np.empty(32)
    gq_all = np.empty((m, 32))
    for a in range(m):
        f = fi[a]
        i, j = f, f + 1
        for k in range(3):
            d[k] = p[i, k] - pi0[f, k]
            d[6 + k] = v[i, k] - vi0[f, k]
            d[9 + k] = ba[i, k] - bai0[f, k]
            d[12 + k] = bg[i, k] - bgi0[f, k]
            d[15 + k] = p[j, k] - pj0[f, k]
            d[21 + k] = v[j, k] - vj0[f, k]
            d[24 + k] = ba[j, k] - baj0[f, k]
            d[27 + k] = bg[j, k] - bgj0[f, k]
        mtm(Ri0[f], R[i], T)
        d[3], d[4], d[5] = log_so3_small(T)
        mtm(Rj0[f], R[j], T)
        d[18], d[19], d[20] = log_so3_small(T)
        mtm(Rg0[f], R_g, T)
        d[30], d[31], _ = log_so3_small(T)
        for r in range(32):
            acc = 0.0
            for k in range(32):
                acc += Hq[f, r, k] * d[k]
            extra += d[r] * (2.0 * gq[f, r] + acc)
            gq_all[a, r] = gq[f, r] + acc
    idx = np.empty(32, np.int64)
    every = np.arange(32)
    for a in range(m):
        f = fi[a]
        for k in range(15):
            idx[k] = index[15 * f + k]
            idx[15 + k] = index[15 * (f + 1) + k]
        idx[30] = index[g0 + 7]
        idx[31] = index[g0 + 8]
        _add_block(H, idx, Hq[f], every, every)
        for k in range(32):
            g[idx[k]] += gq_all[a, k]
    return cost + extra


@numba.njit(cache=True)
def normal_equations(H, g, index, g0, sv, p, R, v, ba, bg, p_bc, R_bc, td, R_g, pc0, Rc0, td0, Hc, gc, cc,
                     R_bc_fej, p_bc_fej, fi, pi0, Ri0, vi0, bai0, bgi0, pj0, Rj0, vj0, baj0, bgj0, Rg0, Hq, gq, cq):
    """Add the cached quadratics at the current state to the normal equations H, g (in
    place; window index w goes to index[w]); returns (visual cost, IMU cost).

    Visual (factors.WindowFactors): each slot s of sv, its corner quadratic (Hc, gc, cc at
    camera pose pc0, Rc0 and td0) at the camera pose (p + R p_bc, R R_bc) and td, offset
    d = [p_wc - pc0, Log(Rc0^T R_wc), td - td0], mapped by camera_map onto [d_p, d_theta of
    the frame, the 7 globals]: M^T Hc M, M^T (gc + Hc d), cc + d^T (2 gc + Hc d). IMU: each
    factor f of fi (frames f, f + 1), its 32 x 32 quadratic at its linearisation states
    (pi0 ... bgj0, tilt Rg0) and offset d over [frame f, frame f + 1, tilt]."""
    cost_v = _visual_into(H, g, index, g0, sv, p, R, p_bc, R_bc, td, pc0, Rc0, td0, Hc, gc, cc, R_bc_fej, p_bc_fej)
    cost_q = _imu_into(H, g, index, g0, fi, p, R, v, ba, bg, R_g, pi0, Ri0, vi0, bai0, bgi0, pj0, Rj0, vj0, baj0,
                       bgj0, Rg0, Hq, gq, cq)
    return cost_v, cost_q


# ---------------------------------------------------------------------------------------
# the window's staleness tests and rotation offsets


@numba.njit(cache=True)
def _angle(Ra, Rb):
    """sin |Log(Ra^T Rb)|: the angle, for the small angles it is tested on."""
    T = np.empty((3, 3))
    mtm(Ra, Rb, T)
    w0 = 0.5 * (T[2, 1] - T[1, 2])
    w1 = 0.5 * (T[0, 2] - T[2, 0])
    w2 = 0.5 * (T[1, 0] - T[0, 1])
    return np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)


@numba.njit(cache=True)
def _dist(a, b):
    d0, d1, d2 = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@numba.njit(cache=True)
def moved_cameras(p, R, p_bc, R_bc, slots, pc0, Rc0, max_m, max_rad):
    """(m,) bool: the camera pose (p + R p_bc, R R_bc) of each slot moved more than max_m or
    turned more than max_rad from its visual quadratic's (pc0, Rc0) (factors._stale_visual)."""
    m = slots.shape[0]
    out = np.zeros(m, np.bool_)
    p_wc = np.empty(3)
    R_wc = np.empty((3, 3))
    for a in range(m):
        s = slots[a]
        for k in range(3):
            p_wc[k] = p[s, k] + (R[s, k, 0] * p_bc[0] + R[s, k, 1] * p_bc[1] + R[s, k, 2] * p_bc[2])
        mm(R[s], R_bc, R_wc)
        out[a] = _dist(p_wc, pc0[s]) > max_m or _angle(Rc0[s], R_wc) > max_rad
    return out


@numba.njit(cache=True)
def moved_intervals(p, R, v, bg, R_g, fi, pi0, Ri0, vi0, bgi0, pj0, Rj0, Rg0, max_m, max_rad):
    """(m,) bool: the IMU factors fi (frames f, f + 1) whose states moved past the
    re-linearisation thresholds (factors._stale_imu): the relative rotation more than
    max_rad, the common rotation, the tilt or b_g more than 5 max_rad, the relative
    displacement more than max_m, the velocity more than 100 max_m."""
    m = fi.shape[0]
    out = np.zeros(m, np.bool_)
    rel0 = np.empty((3, 3))
    rel = np.empty((3, 3))
    dp = np.empty(3)
    dp0 = np.empty(3)
    for a in range(m):
        f = fi[a]
        i, j = f, f + 1
        mtm(Ri0[f], Rj0[f], rel0)
        mtm(R[i], R[j], rel)
        for k in range(3):
            dp[k] = p[j, k] - p[i, k]
            dp0[k] = pj0[f, k] - pi0[f, k]
        out[a] = (_angle(rel0, rel) > max_rad or _angle(Ri0[f], R[i]) > 5 * max_rad or _dist(dp, dp0) > max_m
                  or _dist(v[i], vi0[f]) > 100 * max_m or _dist(bg[i], bgi0[f]) > 5 * max_rad
                  or _angle(Rg0[f], R_g) > 5 * max_rad)
    return out



# ---------------------------------------------------------------------------------------
# the window's update


@numba.njit(cache=True)
def retract(dx, g0, p, R, v, ba, bg, p_bc, R_bc, R_g, L):
    """The window's states moved by the step dx (window.Window.retract): frame s's
    [d_p, d_theta, d_v, d_ba, d_bg] at dx[15 s:], the globals [d_pbc, d_phi, d_td, tilt a, b]
    at dx[g0:], the landmarks' 3 each after them; p, v, ba, bg += their offsets and
    R <- R Exp(d_theta) in place (the window's rows); returns the new (p_bc, R_bc Exp(d_phi),
    R_g Exp([a, b, 0]), L) (td, a float, is the caller's)."""
    W = p.shape[0]
    E = np.empty((3, 3))
    T = np.empty((3, 3))
    for s in range(W):
        o = 15 * s
        for k in range(3):
            p[s, k] += dx[o + k]
            v[s, k] += dx[o + 6 + k]
            ba[s, k] += dx[o + 9 + k]
            bg[s, k] += dx[o + 12 + k]
        exp_so3(dx[o + 3], dx[o + 4], dx[o + 5], E)
        mm(R[s], E, T)
        for k in range(3):
            for k2 in range(3):
                R[s, k, k2] = T[k, k2]
    p_bc2 = np.empty(3)
    for k in range(3):
        p_bc2[k] = p_bc[k] + dx[g0 + k]
    R_bc2 = np.empty((3, 3))
    exp_so3(dx[g0 + 3], dx[g0 + 4], dx[g0 + 5], E)
    mm(R_bc, E, R_bc2)
    R_g2 = np.empty((3, 3))
    exp_so3(dx[g0 + 7], dx[g0 + 8], 0.0, E)
    mm(R_g, E, R_g2)
    L2 = np.empty((L.shape[0], 3))
    for i in range(L.shape[0]):
        for k in range(3):
            L2[i, k] = L[i, k] + dx[g0 + 9 + 3 * i + k]
    return p_bc2, R_bc2, R_g2, L2


# ---------------------------------------------------------------------------------------
# the prior's offsets


@numba.njit(cache=True)
def _log_rel_into(R0, R, T, out):
    """out = Log(R0^T R) as window._log_rel (the series below 10 degrees, the closed form
    above); True where that form hands the matrix to scipy (the caller redoes those)."""
    mtm(R0, R, T)
    if T[0, 0] + T[1, 1] + T[2, 2] > 2.97:
        out[0], out[1], out[2] = log_so3_small(T)
        return False
    return log_so3(T, out)


@numba.njit(cache=True)
def prior_offsets(kind, src, start, p, R, v, ba, bg, p_bc, R_bc, td, R_g, L, P0, R0, V0, BA0, BG0, t0, d):
    """d = x boxminus x0 over the prior's blocks (window.Window.prior_offsets), into d: block b
    of kind[b] (0 a frame at slot src[b], 1 the extrinsic, 2 td, 3 the tilt, 4 the landmark
    at row src[b]) at d[start[b]:], its linearisation point in the rows b of P0 (p, p_bc or
    the landmark), R0 (R, R_bc or R_g), V0, BA0, BG0, t0 (td). Returns (n_blocks,) bool: the
    blocks whose rotation offset the closed form flags (near pi), for the caller to redo."""
    nb = kind.shape[0]
    flag = np.zeros(nb, np.bool_)
    T = np.empty((3, 3))
    w = np.empty(3)
    for b in range(nb):
        a = start[b]
        k = kind[b]
        s = src[b]
        if k == 0:
            for i in range(3):
                d[a + i] = p[s, i] - P0[b, i]
            flag[b] = _log_rel_into(R0[b], R[s], T, w)
            for i in range(3):
                d[a + 3 + i] = w[i]
                d[a + 6 + i] = v[s, i] - V0[b, i]
                d[a + 9 + i] = ba[s, i] - BA0[b, i]
                d[a + 12 + i] = bg[s, i] - BG0[b, i]
        elif k == 1:
            for i in range(3):
                d[a + i] = p_bc[i] - P0[b, i]
            flag[b] = _log_rel_into(R0[b], R_bc, T, w)
            for i in range(3):
                d[a + 3 + i] = w[i]
        elif k == 2:
            d[a] = td - t0[b]
        elif k == 3:
            flag[b] = _log_rel_into(R0[b], R_g, T, w)
            d[a] = w[0]
            d[a + 1] = w[1]
        else:
            for i in range(3):
                d[a + i] = L[s, i] - P0[b, i]
    return flag


@numba.njit(cache=True)
def scatter_prior(H, g, index, idx, Hp, gp):
    """H[index[idx[a]], index[idx[b]]] += Hp[a, b], g[index[idx[a]]] += gp[a]: the prior's
    quadratic (MarginalPrior.evaluate) into the normal equations (in place; idx without repeats)."""
    n = idx.shape[0]
    for a in range(n):
        ia = index[idx[a]]
        g[ia] += gp[a]
        for b in range(n):
            H[ia, index[idx[b]]] += Hp[a, b]


# ---------------------------------------------------------------------------------------
# the covariances of the frames leaving the window


@numba.njit(cache=True)
def _sandwich(J, C, T, out):
    """out = J C J^T (J (6, 12), C (12, 12); T (6, 12) scratch)."""
    mm(J, C, T)
    mmt(T, J, out)


@numba.njit(cache=True)
def pose_covariances(Call, held, R, R_bc, p_bc_fej, R_bc_fej, rows, cov_imu, cov_cam):
    """The emitted frames' pose covariances as [x, y, z, rx, ry, rz] (world position, rotation
    about the world axes), of the IMU into cov_imu[rows[a]] and of the camera into
    cov_cam[rows[a]] (6, 6), from the window's marginal covariance Call (6 m + 6, 6 m + 6)
    of the m frames' [d_p, d_theta (body)] (6 each) and the extrinsic [d_pbc, d_phi] (the
    last 6), held (6,) the extrinsic coordinates held fixed (no uncertainty); R (m, 3, 3)
    the frames' body rotations. Frame a's 12 x 12 block C of [d_p, d_theta, d_pbc, d_phi]:

        IMU:    M C M^T,   M = [[I, 0, 0, 0], [0, R, 0, 0]]
        camera: J C J^T,   J = [[I, -R_lin [p_bc]x, R_lin, 0], [0, R_lin, 0, R_wc]]

    (d_p_wc = d_p - R [p_bc]x d_theta + R d_pbc, world rotation R_wc (R_bc^T d_theta + d_phi))
    with R_wc = R R_bc, R_lin = R_wc R_bc_fej^T and p_bc the first estimate: the map the
    corners' information was built with (factors.camera_map), so that the body-extrinsic
    trade the data cannot tell (large when gravity is free: the body's roll and pitch are
    then known through the extrinsic only) cancels here as it does in the information."""
    m = R.shape[0]
    e0 = 6 * m
    C = np.empty((12, 12))
    M = np.zeros((6, 12))
    J = np.zeros((6, 12))
    T = np.empty((6, 12))
    R_wc = np.empty((3, 3))
    R_lin = np.empty((3, 3))
    K = np.empty((3, 3))
    A = np.empty((3, 3))
    hat(p_bc_fej[0], p_bc_fej[1], p_bc_fej[2], K)
    for i in range(3):
        M[i, i] = 1.0
        J[i, i] = 1.0
    for a in range(m):
        for i in range(12):
            ri = 6 * a + i if i < 6 else e0 + i - 6
            for j in range(12):
                cj = 6 * a + j if j < 6 else e0 + j - 6
                zero = (i >= 6 and held[i - 6]) or (j >= 6 and held[j - 6])
                C[i, j] = 0.0 if zero else Call[ri, cj]
        mm(R[a], R_bc, R_wc)
        mmt(R_wc, R_bc_fej, R_lin)
        mm(R_lin, K, A)
        for i in range(3):
            for j in range(3):
                M[3 + i, 3 + j] = R[a, i, j]
                J[i, 3 + j] = -A[i, j]
                J[i, 6 + j] = R_lin[i, j]
                J[3 + i, 3 + j] = R_lin[i, j]
                J[3 + i, 9 + j] = R_wc[i, j]
        _sandwich(M, C, T, cov_imu[rows[a]])
        _sandwich(J, C, T, cov_cam[rows[a]])
