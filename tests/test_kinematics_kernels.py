"""The compiled row kernels of robots.kernels against the numpy paths they replace in the
correction (robots.kinematics, robots.error_model, robots.ik) and against finite differences:
every bundled robot (DH and MDH, diagonal and coupled joint maps, masses and payload)."""
import numpy as np
import pytest

from robots.description import bundled_names, load_robot
from robots.error_model import _gravity_torques
from robots.ik import _dls_solve, _pose_residual
from robots.kernels import damped_least_squares, residual_block, tool_poses, torques_and_jacobian
from robots.kinematics import geometric_jacobian, tool_pose
from robots.transforms import make_transform, rotvec_to_matrix


def _robot(name):
    robot = load_robot(name)
    return robot.replace(tool=make_transform(rotvec_to_matrix(np.array([0.1, -0.2, 0.3])), [0.03, 0.02, 0.25]),
                         payload_mass=5.0, payload_com=np.array([0.0, 0.01, 0.1]))


def _angles(robot, n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.q_min * 0.9, robot.q_max * 0.9, (n, robot.n_joints))


@pytest.mark.parametrize("name", bundled_names())
def test_compiled_poses_torques_and_jacobians_are_the_numpy_ones(name):
    """tool_poses is robots.kinematics.tool_pose to 1e-15 (a unit in the last place: numpy's small
    matrix products round differently where the tool is turned); the torques and the Jacobian of one
    pass are robots.error_model._gravity_torques' to rounding (1e-12 relative), and the Jacobian
    is the derivative of the pose (central differences, 1e-6): a wrong axis, sign, joint-map
    column or lever arm would be off by the whole column."""
    robot = _robot(name)
    q = _angles(robot, 150, 1)  # more than two blocks of 64 rows
    assert np.abs(tool_poses(robot, q) - tool_pose(robot, q)).max() < 1e-15
    tau, J = torques_and_jacobian(robot, q, robot.tool[:3, 3])
    tau_np, J_np = _gravity_torques(robot, q, robot.tool)
    assert np.abs(tau - tau_np).max() <= 1e-12 * np.abs(tau_np).max()
    assert np.abs(J - J_np).max() < 1e-12 and np.abs(J - geometric_jacobian(robot, q)).max() < 1e-12
    h = 1e-6
    for j in range(robot.n_joints):
        dq = np.zeros(robot.n_joints)
        dq[j] = h
        Tp, Tm = tool_pose(robot, q + dq), tool_pose(robot, q - dq)
        dp = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        dw = _pose_residual(Tp, Tm)[:, 3:] / (2 * h)
        assert np.abs(J[:, :3, j] - dp).max() < 1e-6 and np.abs(J[:, 3:, j] - dw).max() < 1e-6
    tau_only, none = torques_and_jacobian(robot, q, None)
    assert none is None and np.array_equal(tau_only, tau)


def test_compiled_residual_near_a_half_turn_is_the_rotation_vector():
    """residual_block's rotation part: the closed form, and near a half turn (cos < -0.9) the
    quaternion route; both against robots.ik._pose_residual (scipy near pi) to 1e-12 rad, for
    angles up to pi, position rows the difference of the translations."""
    rng = np.random.default_rng(4)
    N = 64
    axes = rng.normal(size=(N, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    angles = np.concatenate([rng.uniform(0, 3.0, N // 2), np.pi - rng.uniform(0, 0.3, N // 2)])
    A = make_transform(rotvec_to_matrix(rng.normal(size=(N, 3))), rng.normal(size=(N, 3)))
    B = A.copy()
    B[:, :3, :3] = rotvec_to_matrix(axes * angles[:, None]) @ A[:, :3, :3]
    B[:, :3, 3] += rng.normal(size=(N, 3)) * 1e-3
    F = np.ascontiguousarray(A[:, :3, :].reshape(N, 12).T)
    G = np.ascontiguousarray(B[:, :3, :].reshape(N, 12).T)
    e = np.empty((6, N))
    residual_block(F, G, N, e, np.empty((4, N)), np.empty((3, 3)))
    ref = _pose_residual(B, A)
    assert np.abs(e.T - ref).max() < 1e-12
    assert np.abs(np.linalg.norm(e[3:], axis=0) - angles).max() < 1e-12


@pytest.mark.parametrize("name", ["kuka_kr210_r2700", "puma560", "fanuc_m20ia"])
def test_compiled_damped_least_squares_is_the_numpy_loop(name):
    """robots.kernels.damped_least_squares against robots.ik._dls_solve (the numpy loop, which a
    custom model still runs) from seeds 0.3 rad off, some on a joint limit: the same rows
    converge, to the same joints (1e-8 rad: the iterations amplify rounding where they crawl),
    and the batch's iteration count is the same."""
    robot = _robot(name)
    q = _angles(robot, 300, 2)
    targets = tool_pose(robot, q)
    seeds = np.clip(q + np.random.default_rng(3).normal(0, 0.3, q.shape), robot.q_min, robot.q_max)
    options = (1e-7, 1e-6, 100, 1e-9, 0.5, 10)
    fast, slow = seeds.copy(), seeds.copy()
    it_fast = damped_least_squares(robot, targets, fast, *options)
    it_slow = _dls_solve(robot, targets, slow, lambda qq: (tool_pose(robot, qq), geometric_jacobian(robot, qq)),
                         None, *options)
    assert it_fast == it_slow
    pos_fast = np.linalg.norm(tool_pose(robot, fast)[:, :3, 3] - targets[:, :3, 3], axis=1)
    pos_slow = np.linalg.norm(tool_pose(robot, slow)[:, :3, 3] - targets[:, :3, 3], axis=1)
    assert np.array_equal(pos_fast < 1e-7, pos_slow < 1e-7) and (pos_fast < 1e-7).mean() > 0.8
    assert np.abs(fast - slow).max() < 1e-8
