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
from compensation.vio import window_kernels
from compensation.vio.camera_residual import camera_jacobians, camera_residual
from compensation.vio.imu_residual import residual_rows
from compensation.vio.options import FRAME_DIM, GLOBAL_DIM, PERM
from robots.transforms import matrix_to_rotvec, skew


_ZERO3, _EYE3 = np.zeros(3), np.eye(3)      # the identity extrinsic of the camera-pose Jacobians


def camera_map(R_wc: np.ndarray, R_bc_fej: np.ndarray, p_bc_fej: np.ndarray) -> np.ndarray:
    """M (m, 7, 13): the camera-pose-and-td perturbation [d_p_wc, d_psi, d_td] of a frame
    as a linear map of [d_p, d_theta (body), d_pbc, d_phi (extrinsic), d_td]:

        d_p_wc = d_p - R [p_bc]x d_theta + R d_pbc,   d_psi = R_bc^T d_theta + d_phi

    evaluated at the first-estimate extrinsic and the body rotation R = R_wc R_bc^T it
    implies (first-estimate Jacobians, see Window.set_fej): every factor of every frame sees
    the same null space (body and extrinsic moving together, the camera still), at every
    time, whatever the estimate does along it meanwhile. (The landmark terms use it; the
    compiled normal equations carry the same map, checked against this one in
    tests/test_vio_kernels.py.)"""
    m = len(R_wc)
    R_lin = R_wc @ R_bc_fej.T
    M = np.zeros((m, 7, 13))
    M[:, 0:3, 0:3] = np.eye(3)
    M[:, 0:3, 3:6] = -R_lin @ skew(p_bc_fej)
    M[:, 0:3, 6:9] = R_lin
    M[:, 3:6, 3:6] = R_bc_fej.T
    M[:, 3:6, 9:12] = np.eye(3)
    M[:, 6, 12] = 1.0
    return M


def scatter_terms(H: np.ndarray, g: np.ndarray, idx: np.ndarray, Hs: np.ndarray, gs: np.ndarray) -> None:
    """H[idx[k], idx[k]] += Hs[k], g[idx[k]] += gs[k] over the terms k (one pass)."""
    n = len(g)
    flat = (idx[:, :, None] * n + idx[:, None, :]).ravel()
    H += np.bincount(flat, Hs.ravel(), minlength=n * n).reshape(n, n)
    g += np.bincount(idx.ravel(), gs.ravel(), minlength=n)


class WindowFactors:
    """The factors of a ``window.Window`` (whose states, rows and prior it reads): exact
    residuals, the cached quadratics, their staleness, and ``linearize``."""

    # --- residuals (exact) ------------------------------------------------------------
    def known_corners(self):
        """(starts (W + 1,), P_w, z, vel, S, td_ref) of the window frames' known-board corners
        stacked in slot order (slot s's rows starts[s] .. starts[s + 1] - 1), kept until the
        window's layout changes (a frame's corners do not change once it is in the window)."""
        kc = self._kc
        if kc is not None and kc[0] == self._layout:
            return kc[1]
        fr = self.frames
        counts = np.array([f.n_known for f in fr], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        use = [f for f in fr if f.n_known]

        def cat(name, shape):
            return np.concatenate([getattr(f, name) for f in use]) if use else np.zeros((0,) + shape)
        out = (starts, cat("kP", (3,)), cat("kz", (2,)), cat("kvel", (2,)), cat("kS", (2, 2)),
               np.repeat(np.array([f.td_ref for f in fr], dtype=float), counts))
        self._kc = (self._layout, out)
        return out

    def corners_of(self, slots: np.ndarray) -> tuple:
        """(counts per slot, P_w, z, vel, S, td_ref) of the known corners of the (increasing)
        window slots: views of ``known_corners`` when the slots are consecutive."""
        starts, *rows = self.known_corners()
        slots = np.asarray(slots, np.int64)
        counts = starts[slots + 1] - starts[slots]
        if len(slots) and slots[-1] - slots[0] == len(slots) - 1:
            sl = slice(int(starts[slots[0]]), int(starts[slots[-1] + 1]))
            return (counts, *(a[sl] for a in rows))
        take = np.arange(int(counts.sum())) + np.repeat(starts[slots] - (np.cumsum(counts) - counts), counts)
        return (counts, *(a[take] for a in rows))

    def visual_residuals(self, slots: np.ndarray) -> list[np.ndarray]:
        """Whitened residuals (n_s, 2) of the known-board corners of each of the frames ``slots``
        (increasing) at the current state (one batched evaluation)."""
        counts, P, z, vel, S, td_ref = self.corners_of(slots)
        if not counts.sum():
            return [np.zeros((0, 2)) for _ in counts]
        rep = np.repeat(np.asarray(slots, int), counts)
        x = self.x
        r = camera_residual(x.p, x.R, self.p_bc, self.R_bc, self.td, P, z, vel, td_ref, S, rep)
        return np.split(r, np.cumsum(counts)[:-1])

    def imu_residuals(self, fi: np.ndarray) -> np.ndarray:
        """Whitened residuals (m, 15) of the IMU factors fi (frame fi to fi + 1) at the current state."""
        r = self._imu_rows(np.asarray(fi, int), False)[0]
        return np.einsum("...ij,...j->...i", self.imu.sqrt_info[fi], r)     # whitened, as imu_residual.whitened

    def _imu_rows(self, fi: np.ndarray, with_jacobians: bool):
        """imu_residual.residual_rows of the IMU factors fi from the window's factor and state rows."""
        q, x = self.imu, self.x
        return residual_rows((q.dR, q.dv, q.dp, q.dt, q.bias_jacobian, q.bg, q.ba), fi, (x.p, x.v, x.R, x.ba, x.bg),
                             fi, fi + 1, self.gravity, with_jacobians)

    # --- linearisation --------------------------------------------------------------
    def camera_poses(self, slots) -> tuple[np.ndarray, np.ndarray]:
        """(p_wc (m, 3), R_wc (m, 3, 3)) of window frames under the current extrinsic."""
        x = self.x
        return x.p[slots] + x.R[slots] @ self.p_bc, x.R[slots] @ self.R_bc

    def _stale_visual(self, slots: np.ndarray) -> np.ndarray:
        """The slots whose visual quadratic must be (re)computed: new, or the camera moved
        (the residual depends on the camera pose and td only, and is linear in td)."""
        o, vis = self.o, self.vis
        slots = slots[vis.nk[slots] > 0]
        if not len(slots):
            return slots
        valid = vis.valid[slots]
        stale = ~valid
        if valid.any() and self._vis_epoch != self._epoch:
            x = self.x
            stale |= window_kernels.moved_cameras(x.p, x.R, self.p_bc, self.R_bc, slots, vis.pc0, vis.Rc0, o.relinearize_m,
                                           o.relinearize_rad)
        return slots[stale]

    def camera_map(self, R_wc: np.ndarray) -> np.ndarray:
        """``camera_map`` at the window's first-estimate extrinsic."""
        return camera_map(R_wc, self.R_bc_fej, self.p_bc_fej)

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
            stale |= window_kernels.moved_intervals(x.p, x.R, x.v, x.bg, self.R_g, fi, q.pi0, q.Ri0, q.vi0, q.bgi0, q.pj0,
                                             q.Rj0, q.Rg0, o.relinearize_m, o.relinearize_rad)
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
        counts, P, z, vel, S, td_ref = self.corners_of(todo)
        rep = np.repeat(np.arange(len(todo)), counts)
        p_wc, R_wc = self.camera_poses(todo)
        # the camera pose as the "body" with an identity extrinsic: Jacobians w.r.t. the camera pose
        J = camera_jacobians(p_wc, R_wc, _ZERO3, _EYE3, self.td, P, z, vel, td_ref, S, rep)
        k = o.huber_threshold
        starts = np.concatenate([[0], np.cumsum(counts)])
        vis.H[todo], vis.g[todo] = window_kernels.frame_normal_equations(J.pose, J.td, J.r, huber_sqrt_weights(J.r, k), starts)
        vis.c[todo] = np.add.reduceat(huber_cost(J.r, k), starts[:-1])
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
        todo = np.asarray(todo, np.int64)
        args = (q.dR, q.dv, q.dp, q.dt, q.bias_jacobian, q.bg, q.ba, q.sqrt_info, x.p, x.v, x.R, x.ba, x.bg, self.R_g,
                self.gravity, np.ascontiguousarray(self.gravity_jacobian()), PERM)
        out = (q.H, q.g, q.c, q.pi0, q.Ri0, q.vi0, q.bai0, q.bgi0, q.pj0, q.Rj0, q.vj0, q.baj0, q.bgj0, q.Rg0)
        m = len(todo)
        theta, use, Xr = np.zeros((m, 3)), np.zeros(m, bool), np.empty((m, 3, 3))
        far = window_kernels.imu_quadratics(todo, *args, theta, use, *out, Xr)
        if far.any():     # so3_log goes to scipy there (near pi): those again with its answer
            redo = todo[far]
            window_kernels.imu_quadratics(redo, *args, matrix_to_rotvec(Xr[far]), np.ones(len(redo), bool), *out,
                                          np.empty((len(redo), 3, 3)))
        q.valid[todo] = True

    def add_terms(self, H: np.ndarray, g: np.ndarray, index: np.ndarray, sv: np.ndarray, fi: np.ndarray):
        """Add the cached quadratics of the visual slots sv (valid caches) and the IMU factors fi
        at the current state to H, g, window index w at index[w] (``window_kernels.normal_equations``:
        each visual quadratic over [d_p, d_theta of the frame, the 7 globals] through
        ``camera_map`` at the current camera rotation, one null space for all frames; each IMU
        quadratic over [frame i (15), frame i + 1 (15), the gravity tilt (2)]). Returns
        (visual cost, IMU cost)."""
        x, vis, q = self.x, self.vis, self.imu
        return window_kernels.normal_equations(
            H, g, index, self.g0, sv, x.p, x.R, x.v, x.ba, x.bg, self.p_bc, self.R_bc, float(self.td), self.R_g,
            vis.pc0, vis.Rc0, vis.td0, vis.H, vis.g, vis.c, self.R_bc_fej, self.p_bc_fej, fi, q.pi0, q.Ri0, q.vi0,
            q.bai0, q.bgi0, q.pj0, q.Rj0, q.vj0, q.baj0, q.bgj0, q.Rg0, q.H, q.g, q.c)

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
        J = camera_jacobians(p_wc, R_wc, _ZERO3, _EYE3, self.td, *args)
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
        N = self.dim
        H = np.zeros((N, N))
        g = np.zeros(N)
        sv = slots[self.vis.valid[slots]]
        cost_v, cost_q = self.add_terms(H, g, np.arange(N), sv, fi)
        cost = cost_v
        # landmark corners (exact every time: few)
        if len(self.landmark_obs()["slot"]):
            t = self.landmark_terms(slots)
            if t is not None:
                A, r, idx, c = t
                cost += c
                scatter_terms(H, g, idx, np.einsum("nki,nkj->nij", A, A), np.einsum("nki,nk->ni", A, r))
        cost += cost_q
        # prior
        if prior and self.prior.keys:
            idx, d = self.prior_offsets()
            Hp, gp, cp = self.prior.evaluate(d)
            window_kernels.scatter_prior(H, g, np.arange(N), idx, Hp, gp)
            cost += cp
        return H, g, cost
