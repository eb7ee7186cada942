"""The calibrated model's pose residual at commands near a start, without trigonometry.

The calibrated solve (compensation.correction.solve) evaluates the residual of the
calibrated model (gear, compliance, backlash, then the rigid chain) a few times per row,
each time within a few 1e-3 rad of where it started. On this hardware numpy's tan costs
22 ns an element against 0.5 ns for a multiply-add, so the cosines and sines of the DH
angles, not the chain's products, dominated an evaluation (two tans per joint: the gear
harmonics and the chain). Here the cosines and sines of the start's model angles are
computed once (:class:`NearStart`), and every evaluation turns them by the small angle
since the start (angle addition, cos and sin of the small angle by their Taylor series,
exact to rounding for |u| <= SMALL_ANGLE): the gear harmonics come from the turned model
angles, the chain's angles are those plus the deflection and the backlash offset, turned
the same way. A row whose angles since the start are larger (their norm over the joints
past SMALL_ANGLE) is evaluated with the full trigonometry (reference_residual:
CalibratedModel.rigid_angles, then robots.ik._tool_residual; :class:`Reference` gives it
NearStart's interface, for the reference path of the solve).

The numbers are those of the reference evaluation to rounding: 1e-16 in the cosines, 3e-15 m
in the residual (tests/test_correction_batched.py). An evaluation of 100 000 rows takes 43 ms
against 65 ms (this 2-core machine, loaded): the chain's products (robots.kinematics) and the
residual's log map are now most of it. Applies to a model whose joint map is diagonal and
whose gear terms are of orders 1 and 2 (``NearStart.applies``); the others take the reference.
"""
from __future__ import annotations

import numpy as np

from robots.ik import _residual_block, _tool_residual
from robots.kinematics import _chain, _cos_sin

from compensation.correction.models import CalibratedModel

SMALL_ANGLE = 0.05  # rad: the Taylor series below are exact to rounding up to here
_BLOCK = 8192  # rows per block: numpy's cost per call falls with it (1024: 66 ms an evaluation of 100 000 rows, 8192: 43)


_SIN = (-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0)  # the series' coefficients of u^2, u^4, u^6 (sin u / u)
_COS = (-1.0 / 2.0, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0)  # of u^2 .. u^8 (cos u)


def _cos_sin_small(u: np.ndarray, u2: np.ndarray, c: np.ndarray, s: np.ndarray) -> None:
    """cos and sin of |u| <= SMALL_ANGLE into c and s, u2 = u * u given: the series to u^8 and
    u^7 (the first term left out is below 3e-20 and 6e-18, under the rounding of the result)."""
    np.multiply(u2, _SIN[2], out=s)
    s += _SIN[1]
    s *= u2
    s += _SIN[0]
    s *= u2
    s += 1.0
    s *= u
    np.multiply(u2, _COS[3], out=c)
    c += _COS[2]
    c *= u2
    c += _COS[1]
    c *= u2
    c += _COS[0]
    c *= u2
    c += 1.0


def _turn(c0: np.ndarray, s0: np.ndarray, c: np.ndarray, s: np.ndarray, out_c: np.ndarray, out_s: np.ndarray,
          tmp: np.ndarray) -> None:
    """cos and sin of a + b into out_c, out_s from those of a (c0, s0) and of b (c, s)."""
    np.multiply(c0, c, out=out_c)
    np.multiply(s0, s, out=tmp)
    out_c -= tmp
    np.multiply(s0, c, out=out_s)
    np.multiply(c0, s, out=tmp)
    out_s += tmp


class NearStart:
    """The residual of the calibrated model at commands near a start q0 (N, n), for the
    targets (3, 4, N) in the chain's layout (robots.ik._soa_poses) and the backlash states
    (N, n) (None: not compensated); commands held as structure of arrays (n, m), the gravity
    torques set for each pass (``phase``)."""

    @staticmethod
    def applies(cal: CalibratedModel) -> bool:
        return cal._diagonal and not cal.geared_high

    def __init__(self, cal: CalibratedModel, q0: np.ndarray, targets_soa: np.ndarray, direction: np.ndarray | None):
        self.cal = cal
        self.targets_soa = targets_soa
        self.direction = direction
        self.tau = None
        self.map = cal._map[:, None]  # the diagonal of the joint map: model angle = map * controller angle
        self.q0 = np.array(q0.T, order="C")  # (n, N), a copy
        self.chain = _chain(cal.rigid, frames=False, tool=True)
        self.c0, self.s0 = _cos_sin(self.q0 * self.map)  # the model angles at the start
        offset = cal.rigid.theta_offset[:, None]
        self.cc0, self.cs0 = np.empty_like(self.c0), np.empty_like(self.c0)  # the chain's angles at the start
        _turn(self.c0, self.s0, np.cos(offset), np.sin(offset), self.cc0, self.cs0, np.empty_like(self.c0))
        g = cal.terms.gear
        self.gear = [g[:, k, None].copy() for k in range(4)] if cal.geared else None
        self.compliance = cal.terms.compliance[:, None]
        self.offset = None  # (n, N): compliance x torques - backlash, model angles
        self.backlash = None
        if direction is not None and np.any(cal.backlash):
            self.backlash = -(0.5 * cal.backlash[:, None] * self.map) * direction.T

    def phase(self, tau: np.ndarray | None) -> None:
        """The gravity torques (N, n) of the evaluations to come (None: no compliance)."""
        self.tau = tau
        self.offset = None if tau is None else self.compliance * tau.T
        if self.backlash is not None:
            self.offset = self.backlash.copy() if self.offset is None else self.offset + self.backlash

    def residual(self, rows, qT: np.ndarray) -> np.ndarray:
        """The residual (m, 6) at commands qT (n, m) of the given rows (a slice(None) for all, or indices)."""
        n, m = qT.shape
        z = qT - self.q0[:, rows]
        z *= self.map  # model angles since the start
        everything = isinstance(rows, slice)
        e = np.empty((m, 6))
        far = np.zeros(m, dtype=bool)
        buf = np.empty((9, n, min(m, _BLOCK)))
        for start in range(0, m, _BLOCK):
            b = slice(start, min(start + _BLOCK, m))
            cols = b if everything else rows[b]
            c, s = self._chain_cos_sin(z[:, b], self.c0[:, cols], self.s0[:, cols], self.cc0[:, cols],
                                       self.cs0[:, cols], None if self.offset is None else self.offset[:, cols],
                                       far[b], buf[..., :b.stop - b.start])
            _residual_block(self.chain.run(c, s), self.targets_soa[..., cols], e[b])
        if far.any():  # rows far from the start: the reference evaluation
            k = np.nonzero(far)[0]
            r = k if everything else rows[k]
            e[k] = reference_residual(self.cal, self.targets_soa[..., r], qT[:, k].T,
                                      None if self.tau is None else self.tau[r],
                                      None if self.direction is None else self.direction[r])
        return e

    def _chain_cos_sin(self, z, c0, s0, cc0, cs0, offset, far, buf):
        """cos and sin (n, m) of the chain's angles of one block, from the model angles since the
        start z, in buf (9, n, m); far (m,) is set where the angles since the start's may exceed
        SMALL_ANGLE (their norm does: those columns are evaluated as if at the start, for the
        caller to evaluate them again)."""
        u2, c, s, cm, sm, y, tmp, cc, cs = buf
        limit = SMALL_ANGLE ** 2
        np.multiply(z, z, out=u2)
        np.greater(u2.sum(axis=0), limit, out=far)
        if far.any():
            z = z.copy()
            z[:, far] = 0.0
            u2[:, far] = 0.0
        y[...] = z
        if self.gear is not None:
            # the harmonics as CalibratedModel.rigid_angles has them: cos 2t = 2 cos^2 t - 1, sin 2t = 2 sin t cos t
            if z.any():
                _cos_sin_small(z, u2, c, s)
                _turn(c0, s0, c, s, cm, sm, tmp)
            else:  # at the start itself (the first evaluation): its angles, bit for bit what the turn by 0 gives
                np.copyto(cm, c0)
                np.copyto(sm, s0)
            g0, g1, g2, g3 = self.gear
            delta = c  # c and s are free again
            np.multiply(sm, 2.0 * g3, out=delta)
            delta += g0
            delta *= cm
            sm *= g1
            delta += sm
            cm *= cm
            cm *= 2.0
            cm -= 1.0
            cm *= g2
            delta += cm
            y += delta
        if offset is not None:
            y += offset
        np.multiply(y, y, out=u2)
        far_y = u2.sum(axis=0) > limit
        if far_y.any():
            y[:, far_y] = 0.0
            u2[:, far_y] = 0.0
            far |= far_y
        _cos_sin_small(y, u2, c, s)
        _turn(cc0, cs0, c, s, cc, cs, tmp)
        return cc, cs


def reference_residual(cal: CalibratedModel, targets_soa: np.ndarray, q: np.ndarray, tau: np.ndarray | None,
                       direction: np.ndarray | None) -> np.ndarray:
    """The calibrated model's residual (m, 6) at commands q (m, n) with the full trigonometry:
    CalibratedModel.rigid_angles, then robots.ik._tool_residual."""
    return _tool_residual(cal.rigid, cal.rigid_angles(q, tau, direction), targets_soa)


class Reference:
    """NearStart's interface on reference_residual (the path the fast one is checked against)."""

    def __init__(self, cal: CalibratedModel, targets_soa: np.ndarray, direction: np.ndarray | None):
        self.cal, self.targets_soa, self.direction, self.tau = cal, targets_soa, direction, None

    def phase(self, tau: np.ndarray | None) -> None:
        self.tau = tau

    def residual(self, rows, qT: np.ndarray) -> np.ndarray:
        G = self.targets_soa if isinstance(rows, slice) else self.targets_soa[..., rows]
        return reference_residual(self.cal, G, qT.T, None if self.tau is None else self.tau[rows],
                                  None if self.direction is None else self.direction[rows])
