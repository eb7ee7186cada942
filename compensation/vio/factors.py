"""The window's factors as Gauss-Newton quadratics, cached at their linearisation points
(``WindowFactors``, mixed into ``window.Window``), and the normal equations over them.

- the reprojection of every known-board corner (``camera_residual``), Huber-robust,
  whitened by the corner noise through the distortion Jacobian: one 7 x 7 quadratic per
  frame in its camera pose and td (what the corners depend on);
- the IMU preintegration between consecutive window frames (``imu_residual.whitened``):
  one 32 x 32 quadratic per interval over its two frames and the 2 tilt coordinates
  (the residual is linear in g: r_p -1/2 R_i^T g dt^2, r_v -R_i^T g dt);
- the landmark corners (tags not on a known board), exact at every linearisation (few).

Each quadratic (H, g, cost) is kept at its own linearisation point and re-linearised when
its states move past ``relinearize_m`` / ``relinearize_rad`` (iSAM2's fluid
relinearisation; thresholds set from the second-order error bounds, far below the noise).
A frame's corner quadratic is mapped to body pose and extrinsic by the chain rule at the
first-estimate extrinsic (``camera_map``, ``Window.set_fej``): every factor sees the same
null space along the body-extrinsic split that the data cannot tell at rest, which keeps
the window consistent with the batch problem (measured: without it the prior gains
extrinsic information the data does not hold and the estimate wanders by mm).

Image velocity for td: predicted from the body's velocity and gyro rate
(``camera_residual.predicted_image_velocity``) instead of VINS-Mono's difference of a
corner in consecutive frames, which is correlated with the corner's own noise and pulls
td towards half a frame period (measured: td drifting by 5 ms a frame at rest).
"""
from __future__ import annotations

import numpy as np

from compensation.estimation.robust import huber_cost, huber_sqrt_weights
from compensation.vio.camera_residual import camera_jacobians, camera_residual
from compensation.vio.imu_residual import ImuState, imu_residual, whitened
from compensation.vio.options import FRAME_DIM, GLOBAL_DIM, GRAV, PERM
from compensation.vio.preintegration import Preintegrated
from robots.transforms import skew, so3_log_small, vee


def _rot_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """sin |Log(R_a^T R_b)| (the angle, for the small angles it is used on)."""
    return np.linalg.norm(vee(np.swapaxes(R_a, -1, -2) @ R_b), axis=-1)


class WindowFactors:
    """The factors of a ``window.Window`` (whose states, rows and prior it reads): exact
    residuals, the cached quadratics, their staleness, and ``linearize``."""

    # --- residuals (exact) ------------------------------------------------------------
    def visual_residuals(self, slots: np.ndarray) -> list[np.ndarray]:
        """Whitened residuals (n_s, 2) of the known-board corners of each of the frames ``slots``
        at the current state (one batched evaluation)."""
        fr = [self.frames[s] for s in slots]
        counts = np.array([f.n_known for f in fr], dtype=int)
        if not counts.sum():
            return [np.zeros((0, 2)) for _ in fr]
        rep = np.repeat(np.asarray(slots, int), counts)
        x = self.x
        use = [f for f in fr if f.n_known]
        r = camera_residual(x.p[rep], x.R[rep], self.p_bc, self.R_bc, self.td, np.concatenate([f.kP for f in use]),
                            np.concatenate([f.kz for f in use]), np.concatenate([f.kvel for f in use]),
                            np.repeat([f.td_ref for f in fr], counts), np.concatenate([f.kS for f in use]))
        return np.split(r, np.cumsum(counts)[:-1])

    def imu_residuals(self, fi: np.ndarray) -> np.ndarray:
        """Whitened residuals (m, 15) of the IMU factors fi (frame fi to fi + 1) at the current state."""
        x = self.x
        pre, L = self.preintegrated(fi)
        i, j = fi, fi + 1
        r = imu_residual(pre, ImuState(x.p[i], x.v[i], x.R[i], x.ba[i], x.bg[i]),
                         ImuState(x.p[j], x.v[j], x.R[j], x.ba[j], x.bg[j]), self.gravity)
        return np.einsum("...ij,...j->...i", L, r)     # whitened, as imu_residual.whitened (no Jacobians)

    def preintegrated(self, fi: np.ndarray) -> tuple[Preintegrated, np.ndarray]:
        """(a batched Preintegrated of the IMU factors fi, without covariance or sub-steps: for the
        residual; their square-root informations (m, 15, 15)), from the window's factor rows."""
        q, p0 = self.imu, self.factors[int(fi[0])].pre
        return (Preintegrated(q.dR[fi], q.dv[fi], q.dp[fi], q.dt[fi], None, q.bias_jacobian[fi], q.bg[fi], q.ba[fi],
                              p0.noise, p0.sample_period, None, None), q.sqrt_info[fi])

    # --- linearisation --------------------------------------------------------------
    def camera_poses(self, slots) -> tuple[np.ndarray, np.ndarray]:
        """(p_wc (m, 3), R_wc (m, 3, 3)) of window frames under the current extrinsic."""
        x = self.x
        return x.p[slots] + x.R[slots] @ self.p_bc, x.R[slots] @ self.R_bc

    def _stale_visual(self, slots: np.ndarray) -> np.ndarray:
        """The slots whose visual quadratic must be (re)computed: new, or the camera moved
        (the residual depends on the camera pose and td only, and is linear in td)."""
        o, vis = self.o, self.vis
        nk = np.array([self.frames[s].n_known for s in slots])
        slots = slots[nk > 0]
        if not len(slots):
            return slots
        valid = vis.valid[slots]
        stale = ~valid
        if valid.any() and self._vis_epoch != self._epoch:
            p_wc, R_wc = self.camera_poses(slots)
            stale |= ((np.linalg.norm(p_wc - vis.pc0[slots], axis=1) > o.relinearize_m)
                      | (_rot_angle(vis.Rc0[slots], R_wc) > o.relinearize_rad))
        return slots[stale]

    def camera_map(self, R_wc: np.ndarray) -> np.ndarray:
        """M (m, 7, 13): the camera-pose-and-td perturbation [d_p_wc, d_psi, d_td] of a frame
        as a linear map of [d_p, d_theta (body), d_pbc, d_phi (extrinsic), d_td]:

            d_p_wc = d_p - R [p_bc]x d_theta + R d_pbc,   d_psi = R_bc^T d_theta + d_phi

        evaluated at the first-estimate extrinsic and the body rotation R = R_wc R_bc^T it
        implies (first-estimate Jacobians, see set_fej): every factor of every frame sees
        the same null space (body and extrinsic moving together, the camera still), at every
        time, whatever the estimate does along it meanwhile."""
        m = len(R_wc)
        R_lin = R_wc @ self.R_bc_fej.T
        M = np.zeros((m, 7, 13))
        M[:, 0:3, 0:3] = np.eye(3)
        M[:, 0:3, 3:6] = -R_lin @ skew(self.p_bc_fej)
        M[:, 0:3, 6:9] = R_lin
        M[:, 3:6, 3:6] = self.R_bc_fej.T
        M[:, 3:6, 9:12] = np.eye(3)
        M[:, 6, 12] = 1.0
        return M

    def _stale_imu(self, fi: np.ndarray) -> np.ndarray:
        """The IMU factors to re-linearise. The residual is linear in p, v, b_a, b_g given the
        rotations; what is nonlinear is its dependence on the relative rotation R_i^T R_j and
        (through the rotation Jacobians) on the relative displacement, both of which the IMU
        pins to micro-units, while the absolute attitude enters only through gravity and
        the commutator with the interval's rotation (second order: ~g dt theta^2, theta^2 w dt).
        So: tight thresholds on the relative motion, a loose one on the common rotation (the
        whole window turns when the extrinsic estimate does, the camera held by the tags)."""
        if not len(fi):
            return fi
        o, x, q = self.o, self.x, self.imu
        valid = q.valid[fi]
        stale = ~valid
        if valid.any() and self._imu_epoch != self._epoch:
            i, j = fi, fi + 1
            m, r = o.relinearize_m, o.relinearize_rad
            n = len(fi)
            R, Ri0 = x.R, q.Ri0[fi]
            rel0 = np.swapaxes(Ri0, 1, 2) @ q.Rj0[fi]
            rel = np.swapaxes(R[i], 1, 2) @ R[j]
            # the angles of the relative, common and tilt rotations since the linearisation, in one batch
            ang = _rot_angle(np.concatenate([rel0, Ri0, q.Rg0[fi]]),
                             np.concatenate([rel, R[i], np.broadcast_to(self.R_g, (n, 3, 3))]))
            p = x.p
            stale |= ((ang[:n] > r)                                                       # relative rotation
                      | (ang[n:2 * n] > 5 * r)                                            # common rotation
                      | (np.linalg.norm((p[j] - p[i]) - (q.pj0[fi] - q.pi0[fi]), axis=1) > m)
                      | (np.linalg.norm(x.v[i] - q.vi0[fi], axis=1) > 100 * m)
                      | (np.linalg.norm(x.bg[i] - q.bgi0[fi], axis=1) > 5 * r)
                      | (ang[2 * n:] > 5 * r))                                            # tilt
        return fi[stale]

    def exact_quadratic(self) -> tuple[bool, tuple | None]:
        """(True when every factor's quadratic is current (no state moved past the
        re-linearisation thresholds, no landmark term): the Gauss-Newton model is then the
        cost itself to second order, and a step on it needs no new linearisation; else the
        stale slots and IMU factors found, for ``linearize(stale=...)`` at this same state)."""
        W = self.W
        if len(self.landmark_obs()["slot"]):
            return False, None
        sv = self._stale_visual(np.arange(W))
        if len(sv):
            return False, (sv, None)
        fi = self._stale_imu(np.arange(len(self.factors)))
        if len(fi):
            return False, (sv, fi)
        self._vis_epoch = self._imu_epoch = self._epoch
        return True, None

    def refresh_visual(self, slots: np.ndarray, todo: np.ndarray | None = None):
        """(Re)compute the visual quadratics of the stale slots among ``slots`` (todo: those,
        when the caller has just found them)."""
        o, vis = self.o, self.vis
        todo = self._stale_visual(slots) if todo is None else todo
        if not len(todo):
            return
        fr = [self.frames[s] for s in todo]
        counts = np.array([f.n_known for f in fr])
        rep = np.repeat(np.arange(len(todo)), counts)
        p_wc, R_wc = self.camera_poses(todo)
        # the camera pose as the "body" with an identity extrinsic: Jacobians w.r.t. the camera pose
        J = camera_jacobians(p_wc[rep], R_wc[rep], np.zeros(3), np.eye(3), self.td,
                             np.concatenate([f.kP for f in fr]), np.concatenate([f.kz for f in fr]),
                             np.concatenate([f.kvel for f in fr]), np.repeat([f.td_ref for f in fr], counts),
                             np.concatenate([f.kS for f in fr]))
        k = o.huber_threshold
        w = huber_sqrt_weights(J.r, k)
        cost = huber_cost(J.r, k)
        A = np.concatenate([J.pose, J.td[:, :, None]], axis=2) * w[:, None, None]
        r = J.r * w[:, None]
        ends = np.cumsum(counts)
        for s, a, b in zip(todo, ends - counts, ends):
            Af = A[a:b].reshape(-1, 7)
            vis.H[s] = Af.T @ Af
            vis.g[s] = Af.T @ r[a:b].ravel()
            vis.c[s] = float(cost[a:b].sum())
        vis.pc0[todo] = p_wc
        vis.Rc0[todo] = R_wc
        vis.td0[todo] = self.td
        vis.valid[todo] = True

    def refresh_imu(self, fi: np.ndarray, todo: np.ndarray | None = None):
        """(Re)compute the quadratics of the stale IMU factors among ``fi`` (todo: as refresh_visual)."""
        x, q = self.x, self.imu
        todo = self._stale_imu(fi) if todo is None else todo
        if not len(todo):
            return
        pre, L = self.preintegrated(todo)
        i, j = todo, todo + 1
        xi = ImuState(x.p[i], x.v[i], x.R[i], x.ba[i], x.bg[i])
        xj = ImuState(x.p[j], x.v[j], x.R[j], x.ba[j], x.bg[j])
        r, Ji, Jj = whitened(pre, xi, xj, self.gravity, L)
        # gravity enters r_p as -1/2 R_i^T g dt^2 and r_v as -R_i^T g dt (imu_residual)
        dt = np.asarray(pre.dt, float)[:, None, None]
        RiT_G = np.swapaxes(x.R[i], 1, 2) @ self.gravity_jacobian()
        Jg = L[:, :, 0:3] @ (-0.5 * dt ** 2 * RiT_G) + L[:, :, 3:6] @ (-dt * RiT_G)       # (m, 15, 2)
        J = np.concatenate([Ji[..., PERM], Jj[..., PERM], Jg], axis=2)        # (m, 15, 32)
        JT = np.swapaxes(J, 1, 2)
        q.H[todo] = JT @ J
        q.g[todo] = np.einsum("nij,nj->ni", JT, r)
        q.c[todo] = np.sum(r * r, axis=1)
        q.pi0[todo], q.Ri0[todo], q.vi0[todo], q.bai0[todo], q.bgi0[todo] = x.p[i], x.R[i], x.v[i], x.ba[i], x.bg[i]
        q.pj0[todo], q.Rj0[todo], q.vj0[todo], q.baj0[todo], q.bgj0[todo] = x.p[j], x.R[j], x.v[j], x.ba[j], x.bg[j]
        q.Rg0[todo] = self.R_g
        q.valid[todo] = True

    def visual_terms(self, sv: np.ndarray):
        """(Hv (m, 13, 13), gv (m, 13), cost) of the visual quadratics of slots sv (valid
        caches) at the current state, over [d_p, d_theta of the frame, the 7 globals]."""
        vis = self.vis
        p_wc, R_wc = self.camera_poses(sv)
        d = np.concatenate([p_wc - vis.pc0[sv], so3_log_small(np.swapaxes(vis.Rc0[sv], 1, 2) @ R_wc),
                            (self.td - vis.td0[sv])[:, None]], axis=1)
        Hc = vis.H[sv]
        Hd = np.einsum("nij,nj->ni", Hc, d)
        cost = float(np.sum(vis.c[sv]) + np.sum(d * (2.0 * vis.g[sv] + Hd)))
        M = self.camera_map(R_wc)       # current camera rotations: one null space for all frames
        MT = np.swapaxes(M, 1, 2)
        return MT @ Hc @ M, np.einsum("nij,nj->ni", MT, vis.g[sv] + Hd), cost

    def imu_terms(self, fi: np.ndarray):
        """(Hq (m, 32, 32), gq (m, 32), cost) of the IMU quadratics fi at the current state, over
        [frame i (15), frame i + 1 (15), the gravity tilt (2)]."""
        x, q = self.x, self.imu
        i, j = fi, fi + 1
        m = len(fi)
        R = x.R
        # the three rotation offsets of every factor in one batch
        th = so3_log_small(np.swapaxes(np.concatenate([q.Ri0[fi], q.Rj0[fi], q.Rg0[fi]]), 1, 2)
                           @ np.concatenate([R[i], R[j], np.broadcast_to(self.R_g, (m, 3, 3))]))
        d = np.empty((m, 32))
        for off, k, p0, v0, ba0, bg0, t in ((0, i, q.pi0, q.vi0, q.bai0, q.bgi0, th[:m]),
                                           (15, j, q.pj0, q.vj0, q.baj0, q.bgj0, th[m:2 * m])):
            d[:, off:off + 3] = x.p[k] - p0[fi]
            d[:, off + 3:off + 6] = t
            d[:, off + 6:off + 9] = x.v[k] - v0[fi]
            d[:, off + 9:off + 12] = x.ba[k] - ba0[fi]
            d[:, off + 12:off + 15] = x.bg[k] - bg0[fi]
        d[:, 30:32] = th[2 * m:, :2]
        Hq = q.H[fi]
        Hd = np.einsum("nij,nj->ni", Hq, d)
        cost = float(np.sum(q.c[fi]) + np.sum(d * (2.0 * q.g[fi] + Hd)))
        return Hq, q.g[fi] + Hd, cost

    def landmark_terms(self, slots: np.ndarray):
        """(A (n, 2, 16) weighted Jacobians, r (n, 2) weighted residuals, window indices
        (n, 16), cost) of the landmark corners seen from ``slots`` (exact, every time)."""
        lm = self.landmark_obs()
        sel = np.isin(lm["slot"], slots)
        if not sel.any():
            return None
        s = lm["slot"][sel]
        li = lm["idx"][sel]
        args = (self.L[li], lm["z"][sel], lm["vel"][sel], lm["td_ref"][sel], lm["S"][sel])
        p_wc, R_wc = self.camera_poses(s)
        J = camera_jacobians(p_wc, R_wc, np.zeros(3), np.eye(3), self.td, *args)
        k = self.o.huber_threshold
        w = huber_sqrt_weights(J.r, k)
        Jc = np.concatenate([J.pose, J.td[:, :, None]], axis=2) @ self.camera_map(R_wc)   # (n, 2, 13)
        A = np.concatenate([Jc, J.point], axis=2) * w[:, None, None]
        g0 = self.g0
        idx = np.concatenate([FRAME_DIM * s[:, None] + np.arange(6)[None], np.broadcast_to(g0 + np.arange(7), (len(s), 7)),
                              g0 + GLOBAL_DIM + 3 * li[:, None] + np.arange(3)[None]], axis=1)
        return A, J.r * w[:, None], idx, float(huber_cost(J.r, k).sum())

    def linearize(self, slots=None, factors=None, prior: bool = True, stale: tuple | None = None):
        """(H, g, cost) of the window's cost at the current state (cost = ||r||^2, H = J^T J,
        g = J^T r): all terms, or the visual terms of ``slots``, the IMU factors ``factors``
        and the prior. stale: what ``exact_quadratic`` found at this state (all terms)."""
        W = self.W
        slots = np.arange(W) if slots is None else np.asarray(slots, int)
        fi = np.arange(len(self.factors)) if factors is None else np.asarray(factors, int)
        sv_todo, fi_todo = stale if stale is not None else (None, None)
        self.refresh_visual(slots, sv_todo)
        self.refresh_imu(fi, fi_todo)
        if len(slots) == W:
            self._vis_epoch = self._epoch
        if len(fi) == len(self.factors):
            self._imu_epoch = self._epoch
        N, F, g0 = self.dim, FRAME_DIM * W, self.g0
        H = np.zeros((N, N))
        g = np.zeros(N)
        cost = 0.0
        Hb = H[:F, :F].reshape(W, FRAME_DIM, W, FRAME_DIM)
        gb = g[:F].reshape(W, FRAME_DIM)
        # visual quadratics (known-board corners)
        sv = slots[self.vis.valid[slots]]
        if len(sv):
            Hv, gv, c = self.visual_terms(sv)
            cost += c
            Hb[sv, 0:6, sv, 0:6] += Hv[:, :6, :6]
            H[:F, g0:g0 + 7].reshape(W, FRAME_DIM, 7)[sv, 0:6, :] += Hv[:, :6, 6:]
            H[g0:g0 + 7, :F].reshape(7, W, FRAME_DIM)[:, sv, 0:6] += np.swapaxes(Hv[:, 6:, :6], 0, 1)
            H[g0:g0 + 7, g0:g0 + 7] += Hv[:, 6:, 6:].sum(axis=0)
            gb[sv, 0:6] += gv[:, :6]
            g[g0:g0 + 7] += gv[:, 6:].sum(axis=0)
        # landmark corners (exact every time: few)
        if len(self.landmark_obs()["slot"]):
            t = self.landmark_terms(slots)
            if t is not None:
                A, r, idx, c = t
                cost += c
                vals = np.einsum("nki,nkj->nij", A, A)
                flat = (idx[:, :, None] * N + idx[:, None, :]).ravel()
                H += np.bincount(flat, vals.ravel(), minlength=N * N).reshape(N, N)
                g += np.bincount(idx.ravel(), np.einsum("nki,nk->ni", A, r).ravel(), minlength=N)
        # IMU quadratics
        if len(fi):
            Hq, gq, c = self.imu_terms(fi)
            cost += c
            i, j = fi, fi + 1
            Hb[i, :, i, :] += Hq[:, :15, :15]
            Hb[i, :, j, :] += Hq[:, :15, 15:30]
            Hb[j, :, i, :] += Hq[:, 15:30, :15]
            Hb[j, :, j, :] += Hq[:, 15:30, 15:30]
            gb[i] += gq[:, :15]          # the factors are distinct: no index repeats within i, or within j
            gb[j] += gq[:, 15:30]
            # the gravity tilt: its cross terms with the frames, its own block
            gg = g0 + np.arange(GRAV.start, GRAV.stop)
            cross = np.zeros((W, FRAME_DIM, 2))
            cross[i] += Hq[:, :15, 30:]
            cross[j] += Hq[:, 15:30, 30:]
            H[:F, gg] += cross.reshape(F, 2)
            H[gg, :F] += cross.reshape(F, 2).T
            H[np.ix_(gg, gg)] += Hq[:, 30:, 30:].sum(axis=0)
            g[gg] += gq[:, 30:].sum(axis=0)
        # prior
        if prior and self.prior.keys:
            idx, d = self.prior_offsets()
            Hp, gp, cp = self.prior.evaluate(d)
            H[np.ix_(idx, idx)] += Hp
            g[idx] += gp
            cost += cp
        return H, g, cost
