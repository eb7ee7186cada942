"""The two models of a correction: the controller's nominal model and the calibrated one.

The nominal model is the controller's: the bundled description the model was calibrated
from, registered in the model's world frame (its base and tool, see
:func:`controller_model`) -- after a tracker calibration the controller is given the base
frame and the tool point, and what remains for the correction is everything else. The
calibrated model (:class:`CalibratedModel`) is the forward model with every term the
calibration identified: geometry, compliance, gear and backlash.
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.kernels import torques_and_jacobian
from robots.error_model import GEAR_HIGH_ORDERS, _gravity_torques, error_terms_of, gear_basis, gravity_torques
from robots.kinematics import _cos_sin, _pose_and_jacobian, tool_pose

from compensation.correction.backlash import backlash_widths


def controller_model(model: Robot, nominal: Robot) -> Robot:
    """The controller's nominal model in the calibrated model's world: the nominal
    geometry, limits and joint map with the model's base frame and tool point (the
    payload kept where it is on the flange), and no identified error terms."""
    com_flange = nominal.tool[:3, :3] @ nominal.payload_com + nominal.tool[:3, 3]
    com = model.tool[:3, :3].T @ (com_flange - model.tool[:3, 3])
    out = nominal.replace(base=model.base.copy(), tool=model.tool.copy(), payload_com=com)
    for key in ("compliance", "gear", "targets", "calibration"):
        out.extras.pop(key, None)
    return out


def nominal_and_controller(model: Robot, nominal: Robot | None = None, model_name: str | None = None
                           ) -> tuple[Robot, Robot]:
    """The nominal robot a calibrated model was calibrated from (``nominal`` when given, else
    the description the model carries, else the bundled robot its calibration names), and
    the controller's model (see controller_model)."""
    from robots.description import DescriptionError, bundled_names, embedded_nominal, load_robot  # noqa: PLC0415

    if nominal is None:
        nominal = embedded_nominal(model)
    if nominal is None:
        cal = model.extras.get("calibration") if isinstance(model.extras.get("calibration"), dict) else {}
        name = cal.get("nominal") if isinstance(cal.get("nominal"), str) else model.name
        if name not in bundled_names():
            raise DescriptionError(f"{model_name or model.name}: cannot tell which robot '{model.name}' was calibrated "
                                   "from (the model carries no nominal description): pass --nominal R")
        nominal = load_robot(name)
    if nominal.n_joints != model.n_joints:
        raise DescriptionError(f"--nominal {nominal.name} has {nominal.n_joints} joints, the model {model.n_joints}")
    return nominal, controller_model(model, nominal)


class CalibratedModel:
    """The calibrated forward model, q (controller) -> tool pose, with the pieces the
    correction reuses: deflection from gear and compliance (torques given or computed)
    and the backlash offset for given approach directions."""

    def __init__(self, model: Robot, target: str | None = None):
        self.robot = model
        self.terms = error_terms_of(model)
        self.backlash = backlash_widths(model)
        self.target = target
        self.rigid = model
        if target is not None:
            if target not in self.terms.targets:
                raise KeyError(f"unknown target '{target}' (model has: {', '.join(self.terms.targets) or 'none'})")
            tool = np.eye(4)
            tool[:3, 3] = self.terms.targets[target]
            self.rigid = model.replace(tool=tool)
        self.compliant = bool(np.any(self.terms.compliance)) and (model.has_masses or model.payload_mass > 0)
        self.geared = bool(np.any(self.terms.gear))
        self.geared_high = bool(np.any(self.terms.gear_high))
        M = np.asarray(model.joint_map, dtype=float)
        self._diagonal = bool(np.allclose(M, np.diag(np.diag(M))))
        self._map = np.diag(M).copy() if self._diagonal else M.T.copy()
        self._unmap = 1.0 / np.diag(M) if self._diagonal else np.linalg.inv(M).T

    def _to_model(self, q):
        return q * self._map if self._diagonal else q @ self._map

    def _to_controller(self, delta):
        return delta * self._unmap if self._diagonal else delta @ self._unmap

    def torques(self, q: np.ndarray) -> np.ndarray | None:
        return gravity_torques(self.robot, q) if self.compliant else None

    def _torques_and_jacobian(self, q: np.ndarray, compiled: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
        """torques(q) and the rigid chain's Jacobian at q (the rigid angles at q itself, as
        the quasi-Newton uses it), from one pass down the chain where both are wanted;
        compiled: row by row (robots.kernels.torques_and_jacobian), the same to rounding."""
        if compiled:
            return torques_and_jacobian(self.robot, q, self.rigid.tool[:3, 3], torques=self.compliant)
        if self.compliant:
            return _gravity_torques(self.robot, np.atleast_2d(np.asarray(q, dtype=float)), self.rigid.tool)
        return None, _pose_and_jacobian(self.rigid, q)[1]

    def rigid_angles(self, q: np.ndarray, tau: np.ndarray | None, direction: np.ndarray | None) -> np.ndarray:
        """Controller angles the rigid chain sees at command q."""
        if self.geared:
            # the harmonics from one cos and sin: cos 2t = 2 cos^2 t - 1, sin 2t = 2 sin t cos t
            # (cos and sin from one tan, robots.kinematics._cos_sin)
            c, s = _cos_sin(self._to_model(q))
            g = self.terms.gear
            delta = s * (2.0 * g[:, 3])
            delta += g[:, 0]
            delta *= c
            s *= g[:, 1]
            delta += s
            c *= c
            c *= 2.0
            c -= 1.0
            c *= g[:, 2]
            delta += c
        else:
            delta = np.zeros_like(q)
        if self.geared_high:  # orders 3 and 4 (robots.error_model.GEAR_HIGH_TERMS)
            delta += np.einsum("nik,ik->ni", gear_basis(self._to_model(q), GEAR_HIGH_ORDERS), self.terms.gear_high)
        if tau is not None:
            delta += self.terms.compliance * tau
        q_eff = q + self._to_controller(delta) if (self.geared or self.geared_high or tau is not None) else q.copy()
        if direction is not None and np.any(self.backlash):
            q_eff -= 0.5 * self.backlash * direction
        return q_eff

    def pose(self, q: np.ndarray, direction: np.ndarray | None = None, tau: np.ndarray | None = None) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if tau is None:
            tau = self.torques(q)
        return tool_pose(self.rigid, self.rigid_angles(q, tau, direction))
