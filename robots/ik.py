"""Batched inverse kinematics of DH / MDH chains, and the pose residual it drives to zero.

The residual of a tool pose against its target is the world position difference (m) and
the rotation vector of R_target R^T (rad), in closed form on the chain's blocks (see
``robots.kinematics``); the solver is damped least squares, every target of the batch on
its own (``inverse_kinematics``). The joint-space correction reuses the residual and the
solver with its own error model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.description import Robot
from robots.kinematics import (_as_configurations, _blocks, _chain, _cos_sin, _model_theta,
                               _pose_and_jacobian, geometric_jacobian, tool_pose)
from robots.kernels import damped_least_squares
from robots.transforms import rotation_error


def _log_map_into(w0: np.ndarray, w1: np.ndarray, w2: np.ndarray, trace: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rotation vectors into out (m, 3) from the skew parts (R32 - R23, ...) and the trace of
    R, in closed form; returns the rows near a half turn, where the closed form loses
    accuracy and the caller falls back to transforms.rotation_error. Works in place."""
    cos = trace
    cos -= 1.0
    cos *= 0.5
    sin2 = w0 * w0
    sin2 += w1 * w1
    sin2 += w2 * w2
    np.sqrt(sin2, out=sin2)  # 2 sin(angle)
    angle = np.arctan2(0.5 * sin2, cos)
    small = sin2 < 1e-8
    if small.any():
        f = np.where(small, 0.5, angle / np.where(small, 1.0, sin2))
    else:
        f = np.divide(angle, sin2, out=angle)
    np.multiply(w0, f, out=out[:, 0])
    np.multiply(w1, f, out=out[:, 1])
    np.multiply(w2, f, out=out[:, 2])
    return cos < -0.9


def _pose_residual(targets: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Target minus actual pose, (m, 6): world position (m), then rotation_error() (rad).

    The rotation vector of R_target R^T in closed form, which is what the solver loop
    needs many times; near a half turn, where the closed form loses accuracy, the rows
    go through transforms.rotation_error.
    """
    e = np.empty((T.shape[0], 6))
    np.subtract(targets[:, :3, 3], T[:, :3, 3], out=e[:, :3])
    R = (targets[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1)).reshape(-1, 9)
    w0 = R[:, 7] - R[:, 5]  # contiguous columns of 2 sin(angle) axis
    w1 = R[:, 2] - R[:, 6]
    w2 = R[:, 3] - R[:, 1]
    cos = R[:, 0] + R[:, 4]
    cos += R[:, 8]
    far = _log_map_into(w0, w1, w2, cos, e[:, 3:])
    if np.any(far):
        e[far, 3:] = rotation_error(targets[far, :3, :3], T[far, :3, :3])
    return e


def _soa_poses(poses: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) as the chain's structure of arrays: rows 0..2, (3, 4, N) contiguous."""
    return np.ascontiguousarray(poses[:, :3, :].transpose(1, 2, 0))


def _residual_block(F: np.ndarray, G: np.ndarray, e: np.ndarray) -> None:
    """_pose_residual() of one block in the chain's layout: actual F and target G, (3, 4, m)
    each, into e (m, 6). R = R_target R^T entry by entry on contiguous rows."""
    e[:, :3] = (G[:, 3] - F[:, 3]).T

    def r(i, j):
        out = G[i, 0] * F[j, 0]
        out += G[i, 1] * F[j, 1]
        out += G[i, 2] * F[j, 2]
        return out

    w0 = r(2, 1) - r(1, 2)
    w1 = r(0, 2) - r(2, 0)
    w2 = r(1, 0) - r(0, 1)
    cos = r(0, 0) + r(1, 1)
    cos += r(2, 2)
    far = _log_map_into(w0, w1, w2, cos, e[:, 3:])
    if np.any(far):
        e[far, 3:] = rotation_error(G[:, :3, far].transpose(2, 0, 1), F[:, :3, far].transpose(2, 0, 1))


def _tool_residual(robot: Robot, q: np.ndarray, targets_soa: np.ndarray) -> np.ndarray:
    """_pose_residual(targets, tool_pose(robot, q)), (N, 6), without the (N, 4, 4) poses:
    targets_soa (3, 4, N) from _soa_poses()."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    chain = _chain(robot, frames=False, tool=True)
    e = np.empty((q.shape[0], 6))
    for b in _blocks(q.shape[0]):
        _residual_block(chain.run(c[:, b], s[:, b]), targets_soa[..., b], e[b])
    return e


def _dls_step(J: np.ndarray, e: np.ndarray, lam2: np.ndarray) -> np.ndarray:
    """Damped least-squares step J^T (J J^T + lam2 I)^-1 e, batched: (m, 6, n), (m, 6), (m,) -> (m, n)."""
    A = J @ J.transpose(0, 2, 1)
    A[:, range(6), range(6)] += lam2[:, None]
    y = np.linalg.solve(A, e[..., None])
    return (J.transpose(0, 2, 1) @ y)[..., 0]


@dataclass
class IKResult:
    q: np.ndarray  # controller angles (N, n)
    success: np.ndarray  # (N,) bool: converged within tolerance and limits
    position_error: np.ndarray  # (N,) m
    orientation_error: np.ndarray  # (N,) rad
    iterations: int  # iterations of the batch from the seeds (the slowest target's)
    starts: np.ndarray | None = None  # (N,) starts each target used: 1 = from its seed alone


def _dls_solve(robot: Robot, targets: np.ndarray, q: np.ndarray, evaluate, jacobian_function,
               position_tolerance: float, orientation_tolerance: float, max_iterations: int,
               damping: float, max_step: float, stall_iterations: int) -> int:
    """The damped-least-squares loop of inverse_kinematics(); updates q (N, n) in place.

    evaluate(q) returns (poses, Jacobians or None); with None, jacobian_function is called
    on the targets that are still running. Returns the number of iterations run.
    """
    N = q.shape[0]
    q_min, q_max = robot.q_min, robot.q_max
    active = np.arange(N)
    mu = np.ones(N)
    last = np.full(N, np.inf)
    best = np.full(N, np.inf)
    best_at = np.zeros(N, dtype=int)
    it = 0
    for it in range(1, max_iterations + 1):
        qa = q[active]
        T, J = evaluate(qa)
        e = _pose_residual(targets[active], T)
        err2 = np.einsum("ij,ij->i", e, e)
        done = (np.einsum("ij,ij->i", e[:, :3], e[:, :3]) < position_tolerance ** 2) & \
               (np.einsum("ij,ij->i", e[:, 3:], e[:, 3:]) < orientation_tolerance ** 2)
        improved = err2 < best[active] * (1.0 - 1e-3)
        best[active] = np.where(improved, err2, best[active])
        best_at[active] = np.where(improved, it, best_at[active])
        stalled = it - best_at[active] > stall_iterations
        leave = done | stalled
        if np.any(leave):
            keep = ~leave
            active, qa, e, err2 = active[keep], qa[keep], e[keep], err2[keep]
            if J is not None:
                J = J[keep]
        if active.size == 0:
            break
        if J is None:
            J = jacobian_function(qa)
        grew = err2 > last[active]
        m = np.where(grew, mu[active] * 4.0, np.maximum(mu[active] * 0.5, 1.0))
        mu[active], last[active] = m, err2
        lam2 = m * (damping ** 2 + 0.3 * err2)
        step = _dls_step(J, e, lam2)
        blocked = ((qa <= q_min) & (step < 0)) | ((qa >= q_max) & (step > 0))
        rows = np.nonzero(blocked.any(axis=1))[0]
        if rows.size:
            Jb = J[rows] * ~blocked[rows][:, None, :]
            step[rows] = _dls_step(Jb, e[rows], lam2[rows])
        biggest = np.abs(step).max(axis=1)
        step *= np.minimum(1.0, max_step / np.maximum(biggest, 1e-300))[:, None]
        qa += step
        q[active] = np.clip(qa, q_min, q_max)
    return it


def _evaluators(robot: Robot, pose_function, jacobian_function):
    """(pose_function, jacobian_function, evaluate) of inverse_kinematics(): the given functions or
    the robot's rigid kinematics; evaluate(q) gives (poses, Jacobians), the Jacobians in the same
    pass for the rigid chain, None (computed later for the running targets only) for a custom model."""
    custom = pose_function is not None or jacobian_function is not None
    pose_function = pose_function or (lambda qq: tool_pose(robot, qq))
    jacobian_function = jacobian_function or (lambda qq: geometric_jacobian(robot, qq))
    if custom:
        def evaluate(qq):
            return pose_function(qq), None
    else:
        def evaluate(qq):
            return _pose_and_jacobian(robot, qq)
    return pose_function, jacobian_function, evaluate


def _out_of_reach(robot: Robot, targets: np.ndarray, position_tolerance: float) -> np.ndarray:
    """(N,) targets farther from the base than the longest the chain can stretch (the sum of
    |a|, |d| and the tool offset): no restart helps them."""
    longest = np.sum(np.abs(robot.a)) + np.sum(np.abs(robot.d)) + np.linalg.norm(robot.tool[:3, 3])
    return np.linalg.norm(targets[:, :3, 3] - robot.base[:3, 3], axis=1) > longest * (1 + 1e-9) + position_tolerance


def inverse_kinematics(robot: Robot, targets: np.ndarray, seeds: np.ndarray, *,
                       position_tolerance: float = 1e-6, orientation_tolerance: float = 1e-6,
                       max_iterations: int = 100, damping: float = 1e-9, max_step: float = 0.5,
                       restarts: int = 8, restart_scale: float = 0.4, stall_iterations: int = 10,
                       pose_function=None, jacobian_function=None) -> IKResult:
    """Batched damped-least-squares IK from seed configurations, within joint limits.

    targets: (N, 4, 4) world tool poses; seeds: (N, n) or (n,) controller angles.
    Each target converges (or not) on its own: it leaves the batch once its position
    and orientation errors are below the tolerances (or once its error has not dropped
    by 0.1 % for stall_iterations iterations), and ``success`` says, per target, whether
    it got there within the joint limits.

    The step is Levenberg-Marquardt style (after Sugihara 2011):
    J^T (J J^T + lambda^2 I)^-1 e with lambda^2 = mu (damping^2 + 0.3 |e|^2), e the
    6-vector of position (m) and orientation (rad) errors. The damping vanishes with the
    error, so the last iterations are Gauss-Newton (quadratic convergence), and it stays
    in proportion to the error, so the step stays bounded (|step| <= |e| / (2 lambda))
    near a singularity where plain Newton diverges; mu grows for a target whose error grew
    and relaxes back to 1 as it shrinks. No joint moves more than max_step (rad) per
    iteration. Joint limits: iterates are clamped to them, and a joint resting on a limit
    that the step would push further out is frozen for that step (its Jacobian column
    removed) so that the other joints take up the motion.

    Restarts: a target that failed from its seed (a local minimum on a joint limit, or a
    seed closer to another solution, typically next to a singularity) is tried again up
    to ``restarts`` times from its seed plus normal noise, restart_scale * sqrt(k) rad per
    joint at the k-th restart (a fixed random generator, so results repeat); the best
    attempt is kept and ``starts`` says how many starts each target used. A target farther
    from the base than the chain can stretch (the sum of |a|, |d| and the tool offset) is
    not restarted. restarts=0 solves from the seeds only.

    pose_function / jacobian_function let a model with extra error terms reuse the solver;
    by default the robot's rigid kinematics are used (pose and Jacobian in one pass).
    """
    custom = pose_function is not None or jacobian_function is not None
    pose_function, jacobian_function, evaluate = _evaluators(robot, pose_function, jacobian_function)
    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    N, n = targets.shape[0], robot.n_joints
    seeds = np.array(np.broadcast_to(seeds, (N, n)), dtype=float)
    q = np.clip(seeds, robot.q_min, robot.q_max)
    starts = np.ones(N, dtype=int)
    if N == 0:
        return IKResult(q=q, success=np.zeros(0, bool), position_error=np.zeros(0),
                        orientation_error=np.zeros(0), iterations=0, starts=starts)
    options = (position_tolerance, orientation_tolerance, max_iterations, damping, max_step, stall_iterations)

    def errors(qq, tt):
        T = pose_function(qq)
        pos = np.linalg.norm(tt[:, :3, 3] - T[:, :3, 3], axis=1)
        rot = np.linalg.norm(rotation_error(tt[:, :3, :3], T[:, :3, :3]), axis=1)
        ok = (pos < position_tolerance) & (rot < orientation_tolerance) & robot.within_limits(qq)
        return pos, rot, ok

    def solve(tt, qq):  # the rigid chain's loop compiled (robots.kernels); a custom model's in numpy
        if custom:
            return _dls_solve(robot, tt, qq, evaluate, jacobian_function, *options)
        return damped_least_squares(robot, tt, qq, *options)

    iterations = solve(targets, q)
    pos_err, rot_err, success = errors(q, targets)
    hopeless = _out_of_reach(robot, targets, position_tolerance)
    rng = np.random.default_rng(0)
    for attempt in range(2, restarts + 2):
        failed = np.nonzero(~success & ~hopeless)[0]
        if failed.size == 0:
            break
        scale = restart_scale * np.sqrt(attempt - 1)
        q2 = np.clip(seeds[failed] + rng.normal(0.0, scale, (failed.size, n)), robot.q_min, robot.q_max)
        solve(targets[failed], q2)
        pos2, rot2, ok2 = errors(q2, targets[failed])
        better = ok2 | (pos2 ** 2 + rot2 ** 2 < pos_err[failed] ** 2 + rot_err[failed] ** 2)
        k = failed[better]
        q[k], pos_err[k], rot_err[k], success[k] = q2[better], pos2[better], rot2[better], ok2[better]
        starts[failed] = attempt
    return IKResult(q=q, success=success, position_error=pos_err, orientation_error=rot_err,
                    iterations=iterations, starts=starts)
