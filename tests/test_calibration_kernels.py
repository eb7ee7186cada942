"""The calibration's compiled kernels (compensation/calibration/kernels.py), checked against finite differences:
the model's Jacobian columns (parameter_columns, through predict_and_jacobian) of every layer's parameters."""
from __future__ import annotations

import numpy as np
import pytest

from compensation.calibration.model import (_torques, apply_step, candidate_parameters, initial_state, predict,
                                            predict_and_jacobian)
from compensation.io.measurements import Measurements
from robots.description import load_robot
from robots.transforms import make_transform

STEP = {"length": 1e-7, "angle": 1e-7, "compliance": 1e-10, "gear": 1e-7, "backlash": 1e-7}  # central differences


@pytest.mark.parametrize("name", ["fanuc_m20ia", "kuka_kr210_r2700"])  # a coupled joint_map (J3 with J2), and masses
def test_jacobian_columns_of_every_layer_match_central_differences(name):
    robot = load_robot(name).replace(tool=make_transform(np.eye(3), [0.06, 0.04, 0.10]))  # a point off joint 6
    rng = np.random.default_rng(7)
    n = robot.n_joints
    q = rng.uniform(np.maximum(robot.q_min, -2.5), np.minimum(robot.q_max, 2.5), size=(40, n))
    data = Measurements(q, np.zeros((40, 3)))  # the directions from the row order: both signs on every joint
    state = initial_state(robot, data)
    state.terms.compliance[:] = rng.uniform(0.5e-6, 2e-6, n)
    state.terms.gear[:] = rng.normal(0, 1e-4, (n, 4))
    state.terms.gear_high[:] = rng.normal(0, 3e-5, (n, 4))
    state.terms.backlash[:] = rng.uniform(1e-4, 3e-4, n)
    params = candidate_parameters(state.robot, data.target_names,
                                  ("geometry", "compliance", "gear", "gear_high", "backlash"))
    kinds = {p.group for p in params}
    assert {"joint", "base", "compliance", "gear", "gear_high", "backlash"} <= kinds
    tau = _torques(state, data.q, True)  # held fixed: the compliance columns leave out the torques' own derivative
    if name == "kuka_kr210_r2700":
        assert tau is not None and np.abs(tau).max() > 100.0  # N m: the compliance columns are not trivially zero
    _, J = predict_and_jacobian(state, data, params, tau)
    numeric = np.empty_like(J)
    for c, p in enumerate(params):
        h = np.zeros(len(params))
        h[c] = STEP[p.kind]
        numeric[:, :, c] = (predict(apply_step(state, params, h), data, tau) -
                            predict(apply_step(state, params, -h), data, tau)) / (2 * h[c])
    scale = np.maximum(np.abs(numeric).max(axis=(0, 1)), 1e-12)
    error = np.abs(J - numeric).max(axis=(0, 1)) / scale
    worst = int(np.argmax(error))
    assert error.max() < 1e-5, (params[worst].name, error[worst])
