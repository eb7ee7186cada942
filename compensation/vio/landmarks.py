"""Landmarks: the corners of tags that are not on a known board, tracked while their frames
leave the window, triangulated once seen from enough parallax (``triangulate``), then
states of the window (3 each) until no window frame sees them (``LandmarkTracks``).
"""
from __future__ import annotations

import numpy as np

from compensation.vio.kernels import gyro_at
from compensation.vio.marginalization import _pinv_sym
from compensation.vio.solve import covariance
from robots.transforms import so3_exp


def triangulate(views: list, sigma: float, min_parallax_deg: float):
    """(point, information 3 x 3) of a corner from views [(R_wc, c_w, z, D)] with the
    camera poses held, or None (too little parallax, behind a camera, or inconsistent)."""
    Rs = np.stack([v[0] for v in views])
    cs = np.stack([v[1] for v in views])
    zs = np.stack([v[2] for v in views])
    Ss = np.stack([v[3] for v in views]) / sigma
    rays = np.einsum("nij,nj->ni", Rs, np.concatenate([zs, np.ones((len(zs), 1))], axis=1))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if np.rad2deg(np.arccos(np.clip((rays @ rays.T).min(), -1, 1))) < min_parallax_deg:
        return None
    M = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
    P = np.linalg.solve(M.sum(0), np.einsum("nij,nj->i", M, cs))
    for _ in range(5):  # Gauss-Newton on the whitened reprojection, poses held
        Pc = np.einsum("nji,nj->ni", Rs, P - cs)
        if np.any(Pc[:, 2] <= 0):
            return None
        iz = 1.0 / Pc[:, 2]
        r = np.einsum("nij,nj->ni", Ss, Pc[:, :2] * iz[:, None] - zs)
        dpi = np.zeros((len(zs), 2, 3))
        dpi[:, 0, 0] = iz
        dpi[:, 1, 1] = iz
        dpi[:, :, 2] = -Pc[:, :2] * (iz ** 2)[:, None]
        J = Ss @ dpi @ np.swapaxes(Rs, 1, 2)
        Hh = np.einsum("nki,nkj->ij", J, J)
        P = P - np.linalg.solve(Hh, np.einsum("nki,nk->i", J, r))
    if float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) * sigma > 2.0:   # px
        return None
    return P, Hh


class LandmarkTracks:
    """Views of the unknown corners (``pending``: key -> [(R_wc, c_w, z, D)]) until they are
    triangulated, and the landmarks that left the window (``landmarks``: key -> {"tag",
    "corner", "P_w", "cov"})."""

    def __init__(self):
        self.pending: dict[int, list] = {}
        self.landmarks: dict[int, dict] = {}

    def leave(self, win, imu, slot: int):
        """A frame leaving the window: its unknown corners feed the landmark tracks."""
        f = win.frames[slot]
        if not len(f.ukeys):
            return
        x = win.x
        # the camera pose at the observation's time stamp + td (the state is at stamp + td_ref):
        # moved along the body's velocity and gyro rate (no depth needed, unlike the image velocity)
        shift = win.td - f.td_ref
        w_b = gyro_at(float(f.t), int(np.searchsorted(imu.t, f.t)), imu.t, imu.gyro, x.bg[slot])
        R_wb = x.R[slot] @ so3_exp(w_b * shift)
        p_wb = x.p[slot] + x.v[slot] * shift
        R_wc = R_wb @ win.R_bc
        c_w = p_wb + R_wb @ win.p_bc
        active = set(win.lm_keys)
        for key, z, D in zip(f.ukeys, f.uz, f.uD):
            if int(key) not in active:
                self.pending.setdefault(int(key), []).append((R_wc, c_w, z, D))

    def triangulate_ready(self, win, o) -> bool:
        """Landmarks of the pending corners seen often enough (added to the window). Returns
        whether any was created (their window corners then need their image velocity)."""
        created = False
        for k in list(self.pending):
            views = self.pending[k]
            if len(views) < o.landmark_min_views:
                continue
            res = triangulate(views[-50:], o.corner_sigma_px, o.landmark_min_parallax_deg)
            if res is None:
                if len(views) > 400:
                    self.pending[k] = views[-200:]
                continue
            win.add_landmark(k, res[0], res[1])
            del self.pending[k]
            created = True
        return created

    def close(self, win, keys, factor=None):
        """Landmarks ``keys`` out of the window, with their covariance (from the window's
        factor, or from the prior when no window frame sees them any more)."""
        offs = win.prior.offsets()
        prior_cov = None
        for k in keys:
            if factor is not None:
                o_, _ = win.block(("l", k))
                cov = covariance(factor, win.dim, o_, 3)
            elif ("l", k) in offs:      # seen by no window frame any more: all it knows is in the prior
                if prior_cov is None:
                    prior_cov = _pinv_sym(win.prior.H)
                o_, _ = offs[("l", k)]
                cov = prior_cov[o_:o_ + 3, o_:o_ + 3].copy()
            else:
                cov = np.full((3, 3), np.nan)
            self.landmarks[k] = {"tag": k // 4, "corner": k % 4, "P_w": win.L[win.lm_keys.index(k)].copy(), "cov": cov}
        win.prior.marginalize_keys([("l", k) for k in keys if ("l", k) in win.prior.keys])
        win.remove_landmarks(keys)
