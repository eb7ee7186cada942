"""The sliding window: its states, layout, membership, prior and updates (``Window``).

States: per window frame (p, R, v, b_a, b_g) of the IMU (body) in the world (the boards')
frame, in preallocated rows (``_Rows``); the camera-IMU extrinsic (p_bc, R_bc) and its
first estimate (``set_fej``); the time offset td; the gravity direction, g = R_g (0, 0, -g)
with R_g <- R_g Exp([a, b, 0]) (the boards' tilt, 2 DoF: a rotation about the level z
leaves gravity as it is); the 3-D corners of tags that are not on a known board
(landmarks). Layout of the normal equations: 15 per frame, the 9 globals, 3 per landmark
(``options.FRAME_DIM``, ``GLOBAL_DIM``). The factors' quadratics and the linearisation
are ``factors.WindowFactors`` (mixed in here); the solve is ``solve``; what leaves the
window is ``marginalization.marginalize_oldest``.
"""
from __future__ import annotations

import numpy as np

from compensation.vio import window_kernels
from compensation.vio.factors import WindowFactors
from compensation.vio.frames import Frame, ImuFactor
from compensation.vio.marginalization import MarginalPrior
from compensation.vio.options import FRAME_DIM, GLOBAL_DIM, GRAV, VioOptions
from robots.so3_kernels import log_so3, log_so3_small
from robots.transforms import skew, so3_exp, so3_log


def _log_rel(R0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Log(R0^T R) of one pair: the series below 10 degrees (so3_log_small), the general
    form above (so3_log; compiled, scipy where its closed form flags the matrix)."""
    T = R0.T @ R
    if T[0, 0] + T[1, 1] + T[2, 2] > 2.97:
        return np.array(log_so3_small(T))
    out = np.empty(3)
    return so3_log(T) if log_so3(T, out) else out


# the prior's block kinds (window_kernels.prior_offsets): 0 a frame, 1 the extrinsic, 2 td,
# 3 the tilt, 4 a landmark (their places in the window: Window.block)
_KIND = {"ext": 1, "td": 2, "grav": 3}


def _factor_rows(factor: ImuFactor) -> dict:
    """An IMU factor's entries of the window's factor rows (its preintegration, stacked)."""
    p = factor.pre
    return dict(dR=p.dR, dv=p.dv, dp=p.dp, dt=p.dt, bias_jacobian=p.bias_jacobian, bg=p.bg, ba=p.ba,
                sqrt_info=factor.sqrt_info)


class _Rows:
    """Named arrays with one row per window frame (or per IMU factor), in preallocated
    buffers: attribute access gives the view of the rows in use (kept as plain attributes,
    renewed when the rows change). The rows in use start at an offset: the oldest rows leave
    by moving it (the window's usual removal), and the rows move back to the buffers' start
    only when a new one would not fit."""

    def __init__(self, capacity: int, **shapes):
        object.__setattr__(self, "_shapes", shapes)
        object.__setattr__(self, "_n", 0)
        object.__setattr__(self, "_s", 0)          # the first row in use
        object.__setattr__(self, "_buf", {k: np.zeros((capacity,) + s, dtype=bool if k == "valid" else float)
                                          for k, s in shapes.items()})
        object.__setattr__(self, "_flags", [k for k in shapes if k == "valid"])   # bool fields: False when new
        object.__setattr__(self, "_cache", {})     # (offset, row count) -> its views (until the buffers grow)
        self._views()

    def _views(self):
        s, n = self._s, self._n
        views = self._cache.get((s, n))
        if views is None:
            views = self._cache[(s, n)] = {k: b[s:s + n] for k, b in self._buf.items()}
        self.__dict__.update(views)

    def __setattr__(self, k, value):
        self._buf[k][self._s:self._s + self._n] = value

    def __len__(self):
        return self._n

    def append(self, **values):
        s, n = self._s, self._n
        buf = self._buf
        if s + n == len(next(iter(buf.values()))):
            if s:                          # room at the start: the rows move back there
                for b in buf.values():
                    b[:n] = b[s:s + n]
                s = 0
                object.__setattr__(self, "_s", 0)
            else:
                for k in buf:
                    b = buf[k]
                    buf[k] = np.concatenate([b, np.zeros_like(b)])
                self._cache.clear()
        i = s + n
        for k, v in values.items():
            buf[k][i] = v
        for k in self._flags:            # the rows' other fields are set before they are read
            if k not in values:
                buf[k][i] = False
        object.__setattr__(self, "_n", n + 1)
        self._views()

    def set_row(self, i: int, **values):
        i += self._s
        for k, v in values.items():
            self._buf[k][i] = v

    def delete(self, i: int, count: int = 1):
        """Rows i .. i + count - 1 out."""
        s, n = self._s, self._n
        if i == 0:                       # the oldest rows: the offset moves past them
            object.__setattr__(self, "_s", s + count)
        else:
            for b in self._buf.values():
                b[s + i:s + n - count] = b[s + i + count:s + n]
        object.__setattr__(self, "_n", n - count)
        self._views()


class Window(WindowFactors):
    """States, factors and prior of the sliding window, and the normal equations over them."""

    def __init__(self, options: VioOptions, gravity: np.ndarray):
        self.o = options
        # gravity in the boards' (world) frame: R_g (0, 0, -g); R_g <- R_g Exp([a, b, 0]) tilts it
        # (a rotation about the level z leaves it as it is: 2 degrees of freedom)
        self.g_level = np.array([0.0, 0.0, -float(np.linalg.norm(gravity))])
        self.R_g = np.eye(3)
        self.frames: list[Frame] = []
        cap = options.window + 3
        self.x = _Rows(cap, p=(3,), R=(3, 3), v=(3,), ba=(3,), bg=(3,))
        # visual quadratic of each frame's known corners (nk of them), in camera-pose coordinates
        # [d_p_wc (world), d_psi (camera, right), d_td] at its linearisation point
        self.vis = _Rows(cap, valid=(), nk=(), pc0=(3,), Rc0=(3, 3), td0=(), H=(7, 7), g=(7,), c=())
        # IMU quadratic of each factor (k, k + 1) at its linearisation point
        self.factors: list[ImuFactor] = []
        # and the factor's preintegration and square-root information, stacked (``preintegrated``)
        self.imu = _Rows(cap, valid=(), pi0=(3,), Ri0=(3, 3), vi0=(3,), bai0=(3,), bgi0=(3,), pj0=(3,), Rj0=(3, 3),
                         vj0=(3,), baj0=(3,), bgj0=(3,), Rg0=(3, 3), H=(32, 32), g=(32,), c=(),
                         dR=(3, 3), dv=(3,), dp=(3,), dt=(), bias_jacobian=(9, 6), bg=(3,), ba=(3,), sqrt_info=(15, 15))
        self.p_bc = np.zeros(3)
        self.R_bc = np.eye(3)
        self.td = 0.0
        # the extrinsic's first estimate: every visual Jacobian is evaluated there (set_fej)
        self.p_bc_fej = np.zeros(3)
        self.R_bc_fej = np.eye(3)
        self.lm_keys: list[int] = []
        self.L = np.zeros((0, 3))
        self.prior = MarginalPrior()
        self._lm_cache = None
        self._layout = 0          # bumped when frames or landmarks join or leave (the prior's cached layout)
        self._kc = None           # the known corners stacked at a layout (factors.WindowFactors.known_corners)
        # state epoch: bumped by every move; the staleness of the cached quadratics was last
        # checked for the whole window at these epochs (only new entries can be stale since)
        self._epoch = 0
        self._vis_epoch = -1
        self._imu_epoch = -1
        self.fixed = np.zeros(GLOBAL_DIM, bool)
        self.fixed[:6] = not options.estimate_extrinsic
        self.fixed[6] = not options.estimate_time_offset
        self.fixed[GRAV] = options.estimate_gravity is False     # auto: free until initialisation.choose_tilt

    @property
    def gravity(self) -> np.ndarray:
        return self.R_g @ self.g_level

    def set_gravity(self, g_world: np.ndarray):
        """R_g from a gravity direction in the boards' frame (the smallest rotation from level)."""
        u = np.asarray(g_world, float) / np.linalg.norm(g_world)
        axis = np.cross([0.0, 0.0, -1.0], u)
        s_, c = np.linalg.norm(axis), -u[2]
        self.R_g = np.eye(3) if s_ < 1e-12 else so3_exp(axis / s_ * np.arctan2(s_, c))

    def gravity_jacobian(self) -> np.ndarray:
        """d gravity / d [a, b] (3, 2) at the current tilt."""
        return -(self.R_g @ skew(self.g_level))[:, :2]

    # --- layout ---------------------------------------------------------------------
    @property
    def W(self) -> int:
        return len(self.frames)

    @property
    def g0(self) -> int:
        return FRAME_DIM * self.W

    @property
    def dim(self) -> int:
        return FRAME_DIM * self.W + GLOBAL_DIM + 3 * len(self.lm_keys)

    def set_fej(self):
        """Fix the extrinsic's linearisation point at its current value (its first estimate).

        First-estimate Jacobians (Huang, Mourikis, Roumeliotis): at rest the extrinsic is not
        observable (it trades with the body pose: only the camera pose is seen), so every
        factor that the prior absorbs must be linearised at the same extrinsic, or the
        marginalised prior gains information the problem does not have (measured on the
        reference cell: 1.2-2.4 mm of extrinsic std after one static second instead of the
        prior's 4.9 mm, and the estimate wandering by mm). Residuals use the current value."""
        self.p_bc_fej = self.p_bc.copy()
        self.R_bc_fej = self.R_bc.copy()

    def slot_of(self, index: int) -> int:
        for s, f in enumerate(self.frames):
            if f.index == index:
                return s
        raise KeyError(index)

    def block(self, key) -> tuple[int, int]:
        if key == "ext":
            return self.g0, 6
        if key == "td":
            return self.g0 + 6, 1
        if key == "grav":
            return self.g0 + GRAV.start, 2
        kind, ident = key
        if kind == "f":
            return FRAME_DIM * self.slot_of(ident), FRAME_DIM
        return self.g0 + GLOBAL_DIM + 3 * self.lm_keys.index(ident), 3

    def _current(self, key):
        """``value`` without the copies (read only)."""
        if key == "ext":
            return (self.p_bc, self.R_bc)
        if key == "td":
            return self.td
        if key == "grav":
            return self.R_g
        kind, ident = key
        if kind == "f":
            s = self.slot_of(ident)
            x = self.x
            return (x.p[s], x.R[s], x.v[s], x.ba[s], x.bg[s])
        return self.L[self.lm_keys.index(ident)]

    def value(self, key):
        if key == "ext":
            return (self.p_bc.copy(), self.R_bc.copy())
        if key == "td":
            return self.td
        if key == "grav":
            return self.R_g.copy()
        kind, ident = key
        if kind == "f":
            s = self.slot_of(ident)
            x = self.x
            return (x.p[s].copy(), x.R[s].copy(), x.v[s].copy(), x.ba[s].copy(), x.bg[s].copy())
        return self.L[self.lm_keys.index(ident)].copy()

    def boxminus(self, key, x0) -> np.ndarray:
        x = self._current(key)
        if key == "ext":
            return np.concatenate([x[0] - x0[0], _log_rel(x0[1], x[1])])
        if key == "td":
            return np.array([x - x0])
        if key == "grav":
            return _log_rel(x0, x)[:2]
        if key[0] == "f":
            return np.concatenate([x[0] - x0[0], _log_rel(x0[1], x[1]), x[2] - x0[2], x[3] - x0[3], x[4] - x0[4]])
        return x - x0

    # --- membership -----------------------------------------------------------------
    def append(self, frame: Frame, p, v, R, ba, bg, factor: ImuFactor | None):
        if self.frames:
            self.factors.append(factor)
            self.imu.append(**_factor_rows(factor))
        self.frames.append(frame)
        self.x.append(p=p, R=R, v=v, ba=ba, bg=bg)
        self.vis.append(nk=frame.n_known)     # its known-board corners (prepared before it joins)
        self._lm_cache = None
        self._layout += 1

    def remove(self, s: int, count: int = 1):
        """Remove frames s .. s + count - 1 (their IMU factors are the caller's business)."""
        del self.frames[s:s + count]
        self.x.delete(s, count)
        self.vis.delete(s, count)
        self._lm_cache = None
        self._layout += 1

    def set_factor(self, k: int, factor: ImuFactor):
        self.factors[k] = factor
        self.imu.set_row(k, valid=False, **_factor_rows(factor))

    def delete_factor(self, k: int, count: int = 1):
        del self.factors[k:k + count]
        self.imu.delete(k, count)

    def add_landmark(self, key: int, P: np.ndarray, H_block: np.ndarray):
        self.lm_keys.append(key)
        self.L = np.vstack([self.L, P[None]])
        self.prior.add_block(("l", key), 3, P.copy(), H_block)
        self._lm_cache = None
        self._layout += 1

    def remove_landmarks(self, keys: list[int]):
        if not keys:
            return
        keep = [i for i, k in enumerate(self.lm_keys) if k not in keys]
        self.lm_keys = [self.lm_keys[i] for i in keep]
        self.L = self.L[keep]
        self._lm_cache = None
        self._layout += 1

    def landmark_obs(self):
        """Landmark corners of the window frames, stacked."""
        if self._lm_cache is not None:
            return self._lm_cache
        index = {k: i for i, k in enumerate(self.lm_keys)}
        ls, li, lz, lv, lS, lt = [], [], [], [], [], []
        if index:
            for s, f in enumerate(self.frames):
                hit = np.array([int(k) in index for k in f.ukeys], bool)
                if hit.any():
                    ls.append(np.full(int(hit.sum()), s))
                    li.append(np.array([index[int(k)] for k in f.ukeys[hit]], int))
                    lz.append(f.uz[hit])
                    lv.append(f.uvel[hit])
                    lS.append(f.uS[hit])
                    lt.append(np.full(int(hit.sum()), f.td_ref))
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros((0,) + shape)  # noqa: E731
        self._lm_cache = dict(slot=cat(ls, ()).astype(int), idx=cat(li, ()).astype(int), z=cat(lz, (2,)),
                              vel=cat(lv, (2,)), S=cat(lS, (2, 2)), td_ref=cat(lt, ()))
        return self._lm_cache

    def landmarks_seen(self, slots) -> list[int]:
        if not self.lm_keys:
            return []
        seen = set()
        for s in slots:
            seen.update(int(k) for k in self.frames[s].ukeys)
        return [k for k in self.lm_keys if k in seen]

    # --- prior and update -------------------------------------------------------------
    def _prior_layout(self):
        """The prior's blocks as prior_offsets' kernel takes them: (kind, src, start, x0 rows
        P0, R0, V0, BA0, BG0, t0, window indices). The linearisation point's rows are kept on
        the prior until it changes; the blocks' places in the window with them, until the
        window's layout changes (its count)."""
        pr = self.prior
        if pr._stacked is None:
            keys, x0 = pr.keys, pr.x0
            nb = len(keys)
            kind = np.array([_KIND.get(k, 0 if k[0] == "f" else 4) for k in keys], np.int64)
            P0, R0 = np.zeros((nb, 3)), np.zeros((nb, 3, 3))
            V0, BA0, BG0, t0 = np.zeros((nb, 3)), np.zeros((nb, 3)), np.zeros((nb, 3)), np.zeros(nb)
            for b, (key, kd) in enumerate(zip(keys, kind.tolist())):
                v0 = x0[key]
                if kd == 0:
                    P0[b], R0[b], V0[b], BA0[b], BG0[b] = v0
                elif kd == 1:
                    P0[b], R0[b] = v0
                elif kd == 2:
                    t0[b] = v0
                elif kd == 3:
                    R0[b] = v0
                else:
                    P0[b] = v0
            pr._stacked = [kind, (P0, R0, V0, BA0, BG0, t0), None]
        kind, x0_rows, placed = pr._stacked
        if placed is None or placed[0] != self._layout:
            slot = {f.index: s for s, f in enumerate(self.frames)}
            lm = {k: i for i, k in enumerate(self.lm_keys)} if self.lm_keys else {}
            src = np.array([slot[k[1]] if kd == 0 else lm[k[1]] if kd == 4 else 0
                            for k, kd in zip(pr.keys, kind.tolist())], np.int64)
            # block(key), without its search per frame key
            starts, sizes = np.array([(FRAME_DIM * j, FRAME_DIM) if kd == 0 else self.block(k)
                                      for k, kd, j in zip(pr.keys, kind.tolist(), src.tolist())], np.int64).T
            ends = np.cumsum(sizes)
            idx = np.arange(ends[-1]) + np.repeat(starts - (ends - sizes), sizes)
            placed = pr._stacked[2] = (self._layout, src, (ends - sizes).astype(np.int64), idx)
        _, src, start, idx = placed
        return (kind, src, start) + x0_rows + (idx,)

    def prior_offsets(self):
        """(window indices of the prior's blocks, x boxminus x0 there): one compiled pass
        (``window_kernels.prior_offsets``) over the blocks as ``_prior_layout`` stacks them."""
        kind, src, start, P0, R0, V0, BA0, BG0, t0, idx = self._prior_layout()
        d = np.empty(len(idx))
        x = self.x
        flag = window_kernels.prior_offsets(kind, src, start, x.p, x.R, x.v, x.ba, x.bg, self.p_bc, self.R_bc,
                                            float(self.td), self.R_g, self.L, P0, R0, V0, BA0, BG0, t0, d)
        for b in np.nonzero(flag)[0]:     # near a half turn: scipy's log, as _log_rel
            key = self.prior.keys[b]
            a = start[b]
            r = self.boxminus(key, self.prior.x0[key])
            d[a:a + len(r)] = r
        return idx, d

    def snapshot(self):
        x = self.x
        return (x.p.copy(), x.v.copy(), x.R.copy(), x.ba.copy(), x.bg.copy(), self.p_bc.copy(), self.R_bc.copy(),
                self.td, self.L.copy(), self.R_g.copy())

    def restore(self, snap):
        x = self.x
        x.p, x.v, x.R, x.ba, x.bg, self.p_bc, self.R_bc, self.td, self.L, self.R_g = snap
        self._epoch += 1

    def retract(self, dx: np.ndarray):
        """Move the states by the step dx (window_kernels.retract: the frames' rows in place)."""
        x = self.x
        self.p_bc, self.R_bc, self.R_g, L = window_kernels.retract(np.ascontiguousarray(dx, dtype=float), self.g0,
                                                                   x.p, x.R, x.v, x.ba, x.bg, self.p_bc, self.R_bc,
                                                                   self.R_g, self.L)
        self.td = self.td + float(dx[self.g0 + 6])
        if self.lm_keys:
            self.L = L
        self._epoch += 1

    def fix(self, H, g):
        """Hold the globals that are not estimated: identity rows, zero gradient."""
        fixed = np.nonzero(self.fixed)[0] + self.g0
        if len(fixed):
            H[fixed, :] = 0.0
            H[:, fixed] = 0.0
            H[fixed, fixed] = 1.0
            g[fixed] = 0.0
        return H, g
