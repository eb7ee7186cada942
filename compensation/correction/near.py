"""The calibrated model's pose residual at commands near a start, without trigonometry.

The calibrated solve (compensation.correction.solve) evaluates the residual of the
calibrated model (gear, compliance, backlash, then the rigid chain) a few times per row,
each time within a few 1e-3 rad of where it started. The cosines and sines of the start's
model angles are computed once per row, and every evaluation turns them by the small angle
since the start (angle addition, cos and sin of the small angle by their Taylor series,
exact to rounding for |u| <= SMALL_ANGLE): the gear harmonics come from the turned model
angles, the chain's angles are those plus the deflection and the backlash offset, turned
the same way. A row whose angles since the start are larger (their norm over the joints
past SMALL_ANGLE) is evaluated with the full trigonometry (reference_residual:
CalibratedModel.rigid_angles, then robots.ik._tool_residual).

The math is compiled (compensation.correction.kernels: near_residual_row, one row at a time,
inside the calibrated solve's row loop); :class:`NearModel` holds the calibrated model's
constants for the kernels, :class:`NearStart` evaluates rows at given commands (its
interface is :class:`Reference`'s, the numpy path with the full trigonometry that the
reference solve uses). The numbers are those of the reference evaluation to rounding: 1e-16
in the cosines, 3e-15 m in the residual (tests/test_correction_batched.py). Applies to a model
whose joint map is diagonal and whose gear terms are of orders 1 and 2 (``NearStart.applies``);
the others take the reference.
"""
from __future__ import annotations

import numpy as np

from robots.error_model import GRAVITY, mass_layout
from robots.ik import _tool_residual
from robots.kernels import angle_arrays, chain_arrays

from compensation.correction import kernels
from compensation.correction.kernels import SMALL_ANGLE  # noqa: F401  (the series' range, tests read it here)
from compensation.correction.models import CalibratedModel


class NearModel:
    """A calibrated model's constants as the compiled kernels take them: ``chain`` (the rigid
    chain fused with the tool), ``angles`` (joint map, theta offsets, the map's diagonal and its
    inverse, the offsets' cos and sin), ``terms`` (gear (n, 4), compliance, backlash widths, half the widths in model
    angles), ``gravity`` (the model's unfused chain, masses, centres of mass, outboard masses,
    gravity) and the flags ``geared``, ``compliant``."""

    def __init__(self, cal: CalibratedModel):
        f = np.ascontiguousarray
        self.chain = chain_arrays(cal.rigid, frames=False, tool=True)
        joint_map, offset = angle_arrays(cal.rigid)
        self.angles = (joint_map, offset, f(cal._map, dtype=float), f(cal._unmap, dtype=float), np.cos(offset),
                       np.sin(offset))
        backlash = f(cal.backlash, dtype=float)
        self.terms = (f(cal.terms.gear, dtype=float), f(cal.terms.compliance, dtype=float), backlash,
                      f(0.5 * backlash * cal._map))
        self.gravity = chain_arrays(cal.robot, frames=True, tool=False) + mass_layout(cal.robot) + (GRAVITY,)
        self.geared = cal.geared
        self.compliant = cal.compliant


def near_model(cal: CalibratedModel) -> NearModel:
    """The kernels' constants of a calibrated model, made once per CalibratedModel."""
    model = getattr(cal, "_near_model", None)
    if model is None:
        model = cal._near_model = NearModel(cal)
    return model


def row_major_poses(targets_soa: np.ndarray) -> np.ndarray:
    """Poses in the chain's layout (3, 4, N) as rows (N, 3, 4), contiguous."""
    return np.ascontiguousarray(np.asarray(targets_soa).transpose(2, 0, 1))


class NearStart:
    """The residual of the calibrated model at commands near a start q0 (N, n), for the
    targets (3, 4, N) in the chain's layout (robots.ik._soa_poses) and the backlash states
    (N, n) (None: not compensated); commands held as structure of arrays (n, m), the gravity
    torques set for each pass (``phase``)."""

    @staticmethod
    def applies(cal: CalibratedModel) -> bool:
        return cal._diagonal and not cal.geared_high

    def __init__(self, cal: CalibratedModel, q0: np.ndarray, targets_soa: np.ndarray, direction: np.ndarray | None):
        self.cal, self.model = cal, near_model(cal)
        self.q0 = np.ascontiguousarray(q0, dtype=float)
        self.targets = row_major_poses(targets_soa)
        self.has_direction = direction is not None and bool(np.any(cal.backlash))
        self.direction = np.ascontiguousarray(direction if self.has_direction else np.zeros_like(self.q0), dtype=float)
        self.tau = None

    def phase(self, tau: np.ndarray | None) -> None:
        """The gravity torques (N, n) of the evaluations to come (None: no compliance)."""
        self.tau = tau

    def residual(self, rows, qT: np.ndarray) -> np.ndarray:
        """The residual (m, 6) at commands qT (n, m) of the given rows (a slice(None) for all, or indices)."""
        m = self.model
        tau = np.zeros_like(self.q0) if self.tau is None else np.ascontiguousarray(self.tau, dtype=float)
        q = np.ascontiguousarray(qT.T, dtype=float)
        out, far = np.empty((q.shape[0], 6)), np.zeros(q.shape[0], dtype=bool)
        kernels.near_rows(m.chain, m.angles, m.terms, m.geared, self.q0[rows], tau[rows], self.tau is not None,
                          self.direction[rows], self.has_direction, self.targets[rows], q, out, far)
        if far.any():  # rows far from the start: the reference evaluation
            k = np.nonzero(far)[0]
            r = np.arange(len(self.q0))[rows][k]
            out[k] = reference_residual(self.cal, np.ascontiguousarray(self.targets[r].transpose(1, 2, 0)), q[k],
                                        None if self.tau is None else self.tau[r],
                                        self.direction[r] if self.has_direction else None)
        return out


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
