"""Marginalisation: the Schur complement that turns dropped states into a prior (the first
term of the seed paper's equation 2, VINS-Mono's MarginalizationFactor).

A Gauss-Newton problem linearised at x* has the cost ||r + J dx||^2 = c + 2 g^T dx +
dx^T H dx with H = J^T J, g = J^T r, c = r^T r. Splitting dx into the marginalised block
m and the kept block k and minimising over dx_m gives the prior on dx_k

    H' = H_kk - H_km H_mm^-1 H_mk
    g' = g_k  - H_km H_mm^-1 g_m
    c' = c    - g_m^T H_mm^-1 g_m

(``schur_complement``: by block Cholesky, backward stable; a singular H_mm is inverted on
its range instead, eigenvalues below a relative threshold dropped, like VINS-Mono). The prior keeps its
linearisation point x* fixed: later,
at a state x, it contributes

    cost(x) = c' + 2 g'^T d + d^T H' d,   gradient g' + H' d,   Hessian H'    (d = x boxminus x*)

with the Jacobian of d with respect to the state's perturbation taken as the identity
(the first-estimate Jacobian of the prior: its H' never changes).

The prior is a list of keyed parameter blocks with their dimensions; what a key means and
how x boxminus x* is computed is the estimator's business. The prior's linearisation point
is stored here as the estimator gives it (any object per key).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dtrtrs

from compensation.vio import window_kernels
from compensation.vio.factors import scatter_terms
from compensation.vio.frames import ImuFactor, compose_preintegrated, inflated
from compensation.vio.imu_residual import imu_sqrt_information
from compensation.vio.options import FRAME_DIM, VioOptions
from robots.transforms import so3_log


def _pinv_sym(H: np.ndarray, rel_eps: float = 1e-10) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix, computed on its
    Jacobi-scaled form (eigenvalues <= rel_eps x the largest treated as zero)."""
    if H.size == 0:
        return H.copy()
    d = np.sqrt(np.maximum(np.diag(H), 0.0))
    d = np.where(d > 0, d, 1.0)
    Hs = H / d[:, None] / d[None, :]
    w, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    keep = w > rel_eps * max(float(w.max()), 0.0) if w.size else w > 0
    inv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    return ((V * inv) @ V.T) / d[:, None] / d[None, :]


def _solve_lower(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """L^-1 B (scipy.linalg.solve_triangular(L, B, lower=True, check_finite=False)) by LAPACK's
    dtrtrs directly."""
    x, info = dtrtrs(L, B, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtrtrs: info {info}")
    return x


def schur_complement(H: np.ndarray, g: np.ndarray, marg: np.ndarray | slice, keep: np.ndarray | slice,
                     c: float = 0.0, rel_eps: float = 1e-10) -> tuple[np.ndarray, np.ndarray, float]:
    """(H', g', c') of the quadratic c + 2 g^T x + x^T H x with the indices ``marg``
    minimised out, over the indices ``keep`` (in that order; or two slices).

    By block Cholesky: H_mm = L L^T, Y = L^-1 H_mk, H' = H_kk - Y^T Y. This is backward
    stable (the result is the exact Schur complement of an H perturbed by ~eps per entry),
    which matters here: a frame block carries ~1e11 of information on its pose from the
    tag corners and ~1e2 on its biases, and what is left for the extrinsic after the
    elimination is small; an eigendecomposition inverse errs by eps x cond(H_mm) and
    would hand the prior information the data never had. When H_mm is singular (a block
    the factors do not constrain in every direction) it falls back to the pseudo-inverse
    of its Jacobi-scaled form, eigenvalues below rel_eps dropped (VINS-Mono's way)."""
    if isinstance(marg, slice) and isinstance(keep, slice):     # contiguous blocks: views
        Hmm, Hmk, Hkk = H[marg, marg], H[marg, keep], H[keep, keep]
    else:
        marg = np.asarray(marg, dtype=int)
        keep = np.asarray(keep, dtype=int)
        Hmm = H[marg[:, None], marg]
        Hmk = H[marg[:, None], keep]
        Hkk = H[keep[:, None], keep]
    gm, gk = g[marg], g[keep]
    try:
        L = np.linalg.cholesky(0.5 * (Hmm + Hmm.T))
        if not np.all(np.isfinite(L)) or np.min(np.diag(L)) <= 0:
            raise np.linalg.LinAlgError
        Y = _solve_lower(L, Hmk)
        y = _solve_lower(L, gm)
        Hn = Hkk - Y.T @ Y
        gn = gk - Y.T @ y
        cn = float(c - y @ y)
    except np.linalg.LinAlgError:
        inv = _pinv_sym(Hmm, rel_eps)
        K = Hmk.T @ inv
        Hn = Hkk - K @ Hmk
        gn = gk - K @ gm
        cn = float(c - gm @ inv @ gm)
    return 0.5 * (Hn + Hn.T), gn, cn


@dataclass
class MarginalPrior:
    """A quadratic prior over keyed parameter blocks, fixed at its linearisation point.

    keys: block keys in order; dims: their dimensions; H (n, n), g (n,), c: the quadratic
    at the linearisation point ``x0`` (one entry per key, as the estimator stores it)."""

    keys: list = field(default_factory=list)
    dims: list = field(default_factory=list)
    H: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    g: np.ndarray = field(default_factory=lambda: np.zeros(0))
    c: float = 0.0
    x0: dict = field(default_factory=dict)
    # the window's stacked view of the blocks (window.Window._prior_layout), None when changed
    _stacked: list | None = field(default=None, repr=False, compare=False)

    @property
    def size(self) -> int:
        return int(sum(self.dims))

    def offsets(self) -> dict:
        out, o = {}, 0
        for k, d in zip(self.keys, self.dims):
            out[k] = (o, d)
            o += d
        return out

    def evaluate(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(H, gradient, cost) at the offset d (n,) = x boxminus x0 from the linearisation point."""
        Hd = self.H @ d
        return self.H, self.g + Hd, float(self.c + 2.0 * self.g @ d + d @ Hd)

    def add_block(self, key, dim: int, x0, H_block: np.ndarray | None = None) -> None:
        """Append a new block (not yet in the prior) with an information H_block (dim x dim)
        about its value x0 (zero gradient there); None adds it without information."""
        if key in self.keys:
            raise KeyError(f"prior already has block {key!r}")
        n = self.size
        H = np.zeros((n + dim, n + dim))
        H[:n, :n] = self.H
        if H_block is not None:
            H[n:, n:] = H_block
        self.H = H
        self.g = np.concatenate([self.g, np.zeros(dim)])
        self.keys.append(key)
        self.dims.append(int(dim))
        self.x0[key] = x0
        self._stacked = None

    def marginalize_keys(self, drop: list) -> None:
        """Minimise the blocks ``drop`` out of the prior alone (when no other factor touches
        them any more). The kept blocks keep their linearisation point: minimising a
        quadratic over some of its variables does not depend on where those are now."""
        if not drop:
            return
        offs = self.offsets()
        g = self.g
        marg = np.concatenate([np.arange(offs[k][0], offs[k][0] + offs[k][1]) for k in drop])
        keep_keys = [k for k in self.keys if k not in drop]
        keep = np.concatenate([np.arange(offs[k][0], offs[k][0] + offs[k][1]) for k in keep_keys]) \
            if keep_keys else np.zeros(0, int)
        self.H, self.g, self.c = schur_complement(self.H, g, marg, keep, self.c)
        self.dims = [offs[k][1] for k in keep_keys]
        self.keys = keep_keys
        for k in drop:
            self.x0.pop(k, None)
        self._stacked = None


# ------------------------------------------------------------------------------------
# the window's bookkeeping: the states that leave it


def marginalize_oldest(win, n: int = 1) -> list[int]:
    """Schur the n oldest frames out of their factors (their corners, the IMU factors
    from them, the prior) into the new prior, linearised at the current values. The
    system is built over the blocks those factors touch only. Returns the landmarks no
    window frame sees any more."""
    n = min(n, win.W - 1)
    marg_keys = [("f", f.index) for f in win.frames[:n]]
    keep_keys = [k for k in win.prior.keys if k not in marg_keys]
    for k in ("ext", "td", "grav"):
        if k not in keep_keys:
            keep_keys.append(k)
    if ("f", win.frames[n].index) not in keep_keys:
        keep_keys.append(("f", win.frames[n].index))
    for k in win.landmarks_seen(range(n)):
        if ("l", k) not in keep_keys:
            keep_keys.append(("l", k))
    keys = marg_keys + keep_keys
    blocks = [win.block(k) for k in keys]                 # window (offset, size)
    # window index -> local index (the blocks in the order of keys), for the blocks involved
    wo, size = np.array(blocks, dtype=np.int64).T
    n_loc = int(size.sum())
    to_local = np.full(win.dim, -1, dtype=np.int64)
    to_local[np.arange(n_loc) + np.repeat(wo - (np.cumsum(size) - size), size)] = np.arange(n_loc)
    H = np.zeros((n_loc, n_loc))
    g = np.zeros(n_loc)
    slots0 = np.arange(n)
    win.refresh_visual(slots0)
    fi = np.arange(n)
    win.refresh_imu(fi)
    cost = 0.0
    sv = slots0[win.vis.valid[slots0]]
    cost_v, cost_q = win.add_terms(H, g, to_local, sv, fi)
    cost += cost_v + cost_q
    if len(win.landmark_obs()["slot"]):
        t = win.landmark_terms(slots0)
        if t is not None:
            A, r, widx, c = t
            scatter_terms(H, g, to_local[widx], np.einsum("nki,nkj->nij", A, A), np.einsum("nki,nk->ni", A, r))
            cost += c
    if win.prior.keys:
        widx, d = win.prior_offsets()
        Hp, gp, cp = win.prior.evaluate(d)
        window_kernels.scatter_prior(H, g, to_local, widx, Hp, gp)
        cost += cp
    m = FRAME_DIM * n
    Hn, gn, cn = schur_complement(H, g, slice(0, m), slice(m, n_loc), cost)
    x0 = {k: win.value(k) for k in keep_keys}
    win.prior = MarginalPrior(keep_keys, [size for _, size in blocks[n:]], Hn, gn, cn, x0)
    win.delete_factor(0, n)
    win.remove(0, n)
    return [k for k in win.lm_keys if k not in win.landmarks_seen(range(win.W))]


def second_newest_if_not_keyframe(win, o: VioOptions) -> int | None:
    """The second-newest window slot when it is not a keyframe (moved less than
    ``keyframe_translation_m`` / ``keyframe_rotation_deg`` and younger than
    ``keyframe_interval_s`` since the frame before it, and not in the prior), else None."""
    s = win.W - 2
    ref = s - 1
    if ("f", win.frames[s].index) in win.prior.keys:
        return None
    x = win.x
    dp = np.linalg.norm(x.p[s] - x.p[ref])
    dth = np.rad2deg(np.linalg.norm(so3_log(x.R[ref].T @ x.R[s])))
    dt = win.frames[s].t - win.frames[ref].t
    if dp >= o.keyframe_translation_m or dth >= o.keyframe_rotation_deg or dt >= o.keyframe_interval_s:
        return None
    return s


def drop_second_newest(win):
    """VINS-Mono's non-keyframe removal: the second-newest frame's corners are discarded
    and its two IMU intervals composed into one."""
    s = win.W - 2
    f1, f2 = win.factors[s - 1], win.factors[s]
    pre = compose_preintegrated(f1.pre, f2.pre)
    infl = None
    for x in (f1.inflation, f2.inflation):
        if x is not None:
            infl = x if infl is None else infl + x
    win.set_factor(s - 1, ImuFactor(pre, imu_sqrt_information(inflated(pre, infl)), infl, f1.flags | f2.flags))
    win.delete_factor(s)
    win.remove(s)
