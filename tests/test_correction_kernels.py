"""The correction's compiled kernels (compensation.correction.kernels) where the batched tests do
not reach: the nominal Newton solve against the damped least squares from the same seeds, and
the rows whose evaluations fall far from their start (taken by the numpy reference path)."""
import numpy as np
import pytest

from compensation.correction.models import CalibratedModel
from compensation.correction.near import SMALL_ANGLE
from compensation.correction.solve import _solve_calibrated, _step_matrix, solve_nominal
from robots.ik import inverse_kinematics
from robots.kinematics import tool_pose
from test_correction_batched import kr210_with_every_error_term


@pytest.fixture(scope="module")
def setup():
    model, controller = kr210_with_every_error_term()
    rng = np.random.default_rng(8)
    N = 150
    q = rng.uniform(controller.q_min + np.deg2rad(10), controller.q_max - np.deg2rad(10), (N, 6))
    q[:, 4] = rng.choice([-1, 1], N) * rng.uniform(0.3, 2.0, N)
    return model, controller, q, rng


def test_compiled_newton_is_the_damped_solvers_solution(setup):
    """solve_nominal (kernels.newton_rows: the residual alone, then Newton steps) from seeds 0.02 rad
    off converges where the damped least squares does, to the same joints (1e-10 rad at a 1e-12 m
    tolerance), and rows already on target are left exactly where they are."""
    _, controller, q, rng = setup
    targets = tool_pose(controller, q)
    seeds = q + rng.normal(0.0, 0.02, q.shape)
    qn, ok, pos, _ = solve_nominal(controller, targets, seeds, tolerance=1e-12, rot_tolerance=1e-12)
    ref = inverse_kinematics(controller, targets, seeds, position_tolerance=1e-12, orientation_tolerance=1e-12,
                             restarts=0, max_iterations=200)
    both = ok & ref.success
    assert both.mean() > 0.95 and np.abs(qn[both] - ref.q[both]).max() < 1e-10 and pos[ok].max() < 1e-11
    same, _, _, _ = solve_nominal(controller, targets, qn)
    assert np.array_equal(same[ok], qn[ok])


def test_rows_far_from_their_start_take_the_reference_path(setup):
    """A calibrated solve whose rows must move farther than SMALL_ANGLE from their start (a start
    0.06 rad from the answer on one joint) leaves the evaluations near the start for the reference
    path, row by row: the same joints as reference=True to 1e-12 rad, with and without backlash
    states, and the rows near their start unchanged by it."""
    model, _, q, rng = setup
    cal = CalibratedModel(model)
    targets = cal.pose(q)
    start = q.copy()
    far = np.arange(0, len(q), 3)
    start[far, 1] += 0.06  # past SMALL_ANGLE (0.05) from the answer
    start[~np.isin(np.arange(len(q)), far)] += 1e-3
    assert 0.06 > SMALL_ANGLE
    tau, J = cal._torques_and_jacobian(start)
    P = _step_matrix(cal, J, True)
    for direction in (None, rng.choice([-1.0, 1.0], q.shape)):
        fast = _solve_calibrated(cal, targets, start, P, direction=direction, tau_start=tau)
        ref = _solve_calibrated(cal, targets, start, P, direction=direction, tau_start=tau, reference=True)
        assert np.array_equal(fast[3], ref[3]) and fast[3].mean() > 0.9
        assert np.abs(fast[0] - ref[0]).max() < 1e-12 and np.abs(fast[1] - ref[1]).max() < 1e-13


def test_block_inverses_of_exactly_singular_matrices_fall_back_to_lapack():
    """inverse_soa's compiled blocks meet an exactly singular block (a zero column, a zero wrist
    block: a zero determinant) without an exception, and those rows get LAPACK's pseudo-inverse;
    the regular rows their inverse."""
    from compensation.correction.solve import inverse_soa
    J = np.random.default_rng(0).normal(size=(5, 6, 6))
    J[0, :, 5] = 0.0
    J[1, 3:, 3:] = 0.0
    P = inverse_soa(J).transpose(2, 0, 1)
    assert np.allclose(P[0], np.linalg.pinv(J[0]), atol=1e-10)
    assert np.allclose(P[2:] @ J[2:], np.eye(6), atol=1e-10) and np.isfinite(P).all()
