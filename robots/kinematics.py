"""Batched forward kinematics, Jacobians and inverse kinematics of DH / MDH chains.

Every function takes controller joint angles of shape (N, n) (rad) and a Robot, and
works on all N configurations at once. Per joint the transform is split as
T_i = P_i Rz(theta_i) Q_i, with constant P_i, Q_i:

- standard DH:  P = I,                    Q = Tz(d) Tx(a) Rx(alpha) Ry(beta)
- modified DH:  P = Rx(alpha) Tx(a) Ry(beta),  Q = Tz(d)

Identification parameters (the order of the identification Jacobian's columns):
per joint (a, alpha, d, theta_offset, beta), then the base (translation along world
x, y, z; rotation about world x, y, z through the base origin), then the tool
(translation along flange x, y, z; rotation about tool x, y, z).

Speed: the chain is evaluated in blocks of configurations held as "structure of
arrays" (a (3, 4, m) array per frame: row, column, configuration), so that a joint
costs six element-wise operations for Rz(theta) and one small BLAS product (4 x 4 times
4 x m) for its constant factor. Constant factors are fused ahead of time (Q_i P_{i+1},
the tool into the last joint) where the intermediate frames are not wanted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.description import Robot
from robots.transforms import make_transform, rot_x, rot_y, rotation_error, rotvec_to_matrix, trans

JOINT_PARAMETERS = ("a", "alpha", "d", "theta_offset", "beta")
FRAME_PARAMETERS = ("tx", "ty", "tz", "rx", "ry", "rz")

_BLOCK = 4096  # configurations per block: the working set of a block stays in the L2 cache


def parameter_names(n_joints: int) -> list[str]:
    names = [f"{p}{i + 1}" for i in range(n_joints) for p in JOINT_PARAMETERS]
    names += [f"base_{p}" for p in FRAME_PARAMETERS] + [f"tool_{p}" for p in FRAME_PARAMETERS]
    return names


def _joint_factors(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    n = robot.n_joints
    if robot.convention == "dh":
        P = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        Q = trans(z=robot.d) @ trans(x=robot.a) @ rot_x(robot.alpha) @ rot_y(robot.beta)
    else:
        P = rot_x(robot.alpha) @ trans(x=robot.a) @ rot_y(robot.beta)
        Q = trans(z=robot.d)
    return P, Q


def _rz_times(theta: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Rz(theta) @ Q for a batch of angles and one constant Q, without building Rz."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    out = np.empty(theta.shape + (4, 4))
    out[:, 0] = c * Q[0] - s * Q[1]
    out[:, 1] = s * Q[0] + c * Q[1]
    out[:, 2] = Q[2]
    out[:, 3] = Q[3]
    return out


def _as_configurations(robot: Robot, q: np.ndarray) -> np.ndarray:
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.ndim != 2 or q.shape[1] != robot.n_joints:
        raise ValueError(f"expected joint angles of shape (N, {robot.n_joints}), got {q.shape}")
    return q


def _model_theta(robot: Robot, q: np.ndarray) -> np.ndarray:
    """DH angles theta_i + theta_offset_i, joint-major (n, N) so that each row is contiguous."""
    theta = robot.joint_map @ q.T  # = robot.model_angles(q).T
    theta += robot.theta_offset[:, None]
    return theta


def _cos_sin(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin from the half-angle tangent: one vectorised tan instead of cos and sin.

    numpy's float64 tan is SIMD and about four times as fast as cos plus sin; the
    rational forms agree with np.cos / np.sin to 2.3e-16 everywhere (t stays finite:
    tan(theta / 2) of a double never overflows).
    """
    t = np.tan(0.5 * theta)
    t2 = t * t
    den = 1.0 + t2
    np.reciprocal(den, out=den)
    c = 1.0 - t2
    c *= den
    t *= 2.0
    t *= den
    return c, t


class _Chain:
    """The constant factors of a robot's chain, arranged for block evaluation.

    With ``frames=True`` every link frame is produced (P_i applied before Rz, Q_i after);
    otherwise the constants are fused: start = base P_1, after joint i: Q_i P_{i+1},
    and the tool after the last joint if ``tool=True``.
    """

    def __init__(self, robot: Robot, *, frames: bool, tool: bool):
        P, Q = _joint_factors(robot)
        n = robot.n_joints
        eye = np.eye(4)
        self.n = n
        if frames:
            self.start = robot.base.copy()
            self.pre = [None if np.array_equal(P[i], eye) else np.ascontiguousarray(P[i].T) for i in range(n)]
            self.post = [np.ascontiguousarray(Q[i].T) for i in range(n)]
        else:
            self.start = robot.base @ P[0]
            self.pre = [None] * n
            post = [Q[i] @ P[i + 1] for i in range(n - 1)] + [Q[n - 1] @ robot.tool if tool else Q[n - 1]]
            self.post = [np.ascontiguousarray(M.T) for M in post]

    def run(self, c: np.ndarray, s: np.ndarray, frames: np.ndarray | None = None,
            axes: np.ndarray | None = None) -> np.ndarray:
        """Evaluate one block. c, s: (n, m) cos and sin of the DH angles.

        frames, if given, (n + 1, 3, 4, m), receives every link frame; axes, if given,
        (n, 3, 2, m), receives the world z axis and origin of every joint's rotation.
        Returns the last frame, (3, 4, m): rows 0..2 of the homogeneous transform.
        """
        m = c.shape[1]
        F = np.empty((3, 4, m))
        F[...] = self.start[:3, :, None]
        if frames is not None:
            frames[0] = F
        B = np.empty_like(F)
        t0, t1 = np.empty((3, m)), np.empty((3, m))
        for i in range(self.n):
            if self.pre[i] is not None:
                np.matmul(self.pre[i], F, out=B)
                F, B = B, F
            if axes is not None:
                axes[i] = F[:, 2:]
            # F <- F Rz(theta): only the first two columns change
            F0, F1 = F[:, 0], F[:, 1]
            np.multiply(F0, s[i], out=t0)
            np.multiply(F1, s[i], out=t1)
            F0 *= c[i]
            F0 += t1
            F1 *= c[i]
            F1 -= t0
            # F <- F Q: (4 x 4) times (4 x m) for each of the three rows
            np.matmul(self.post[i], F, out=B)
            F, B = B, F
            if frames is not None:
                frames[i + 1] = F
        return F


_CHAINS: dict = {}


def _chain(robot: Robot, *, frames: bool, tool: bool) -> _Chain:
    """_Chain(robot, ...), kept for the next call with the same geometry (the solvers build
    the same chain many times, often for a few rows); the key is the parameters' bytes, so
    an edited robot gets a new chain."""
    key = (robot.convention, frames, tool) + tuple(
        np.asarray(v, dtype=float).tobytes() for v in (robot.a, robot.alpha, robot.d, robot.beta, robot.base,
                                                       robot.tool))
    chain = _CHAINS.get(key)
    if chain is None:
        if len(_CHAINS) >= 64:
            _CHAINS.clear()
        chain = _CHAINS[key] = _Chain(robot, frames=frames, tool=tool)
    return chain


def _blocks(N: int):
    for start in range(0, N, _BLOCK):
        yield slice(start, min(start + _BLOCK, N))


def link_frames(robot: Robot, q: np.ndarray) -> np.ndarray:
    """World poses of the base (index 0) and of every link frame after joint i (index i).

    q: controller angles (N, n). Returns (N, n + 1, 4, 4); the flange is index n.
    """
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    N, n = q.shape
    chain = _chain(robot, frames=True, tool=False)
    out = np.empty((N, n + 1, 4, 4))
    out[:, :, 3, :3] = 0.0
    out[:, :, 3, 3] = 1.0
    buf = np.empty((n + 1, 3, 4, min(N, _BLOCK)))
    for b in _blocks(N):
        m = b.stop - b.start
        chain.run(c[:, b], s[:, b], frames=buf[..., :m])
        out[b, :, :3, :] = buf[..., :m].transpose(3, 0, 1, 2)
    return out


def _to_transforms(F: np.ndarray, out: np.ndarray) -> None:
    """(3, 4, m) block rows into homogeneous transforms out (m, 4, 4)."""
    out[:, :3, :] = F.transpose(2, 0, 1)
    out[:, 3, :3] = 0.0
    out[:, 3, 3] = 1.0


def tool_pose(robot: Robot, q: np.ndarray) -> np.ndarray:
    """World pose of the tool point, (N, 4, 4)."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    chain = _chain(robot, frames=False, tool=True)
    out = np.empty((q.shape[0], 4, 4))
    for b in _blocks(q.shape[0]):
        _to_transforms(chain.run(c[:, b], s[:, b]), out[b])
    return out


def tool_position(robot: Robot, q: np.ndarray) -> np.ndarray:
    return tool_pose(robot, q)[:, :3, 3]


def _joint_axes(robot: Robot, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World z axis and origin of each joint's rotation, (N, n, 3) each, from link_frames()."""
    if robot.convention == "dh":
        J = frames[:, :-1]
    else:
        P, _ = _joint_factors(robot)
        J = frames[:, :-1] @ P
    return J[..., :3, 2], J[..., :3, 3]


def _jacobian_block(axes: np.ndarray, p: np.ndarray, joint_map: np.ndarray | None) -> np.ndarray:
    """Geometric Jacobian of one block, (6, n, m), from joint axes (n, 3, 2, m) and tool point (3, m)."""
    z, o = axes[:, :, 0], axes[:, :, 1]
    d = p[None] - o  # (n, 3, m)
    J = np.empty((6,) + z.shape[:1] + z.shape[2:])
    np.subtract(z[:, 1] * d[:, 2], z[:, 2] * d[:, 1], out=J[0])
    np.subtract(z[:, 2] * d[:, 0], z[:, 0] * d[:, 2], out=J[1])
    np.subtract(z[:, 0] * d[:, 1], z[:, 1] * d[:, 0], out=J[2])
    J[3:] = z.transpose(1, 0, 2)
    if joint_map is not None:
        if np.count_nonzero(joint_map - np.diag(np.diag(joint_map))) == 0:  # a diagonal map: scale the columns
            J *= np.diag(joint_map)[None, :, None]
        else:
            J = np.matmul(joint_map.T, J)  # J_controller = J_model joint_map, for each of the six rows
    return J


def _pose_and_jacobian(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tool_pose() and geometric_jacobian() from one pass down the chain."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    N, n = q.shape
    chain = _chain(robot, frames=False, tool=True)
    joint_map = None if np.array_equal(robot.joint_map, np.eye(n)) else robot.joint_map
    T = np.empty((N, 4, 4))
    J = np.empty((N, 6, n))
    axes = np.empty((n, 3, 2, min(N, _BLOCK)))
    for b in _blocks(N):
        m = b.stop - b.start
        F = chain.run(c[:, b], s[:, b], axes=axes[..., :m])
        _to_transforms(F, T[b])
        J[b] = _jacobian_block(axes[..., :m], F[:, 3], joint_map).transpose(2, 0, 1)
    return T, J


def geometric_jacobian(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Tool-point Jacobian w.r.t. controller angles, (N, 6, n): rows v (world), then omega."""
    return _pose_and_jacobian(robot, q)[1]


def identification_jacobian(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Derivative of the tool pose w.r.t. every kinematic parameter, (N, 6, 5 n + 12).

    Rows: tool position (world, m), then orientation (world rotation vector, rad).
    Columns: see the module docstring and parameter_names().
    """
    q = _as_configurations(robot, q)
    frames = link_frames(robot, q)
    theta = robot.model_angles(q) + robot.theta_offset
    N, n = theta.shape
    T_tool = frames[:, -1] @ robot.tool
    p = T_tool[:, :3, 3]
    J = np.zeros((N, 6, 5 * n + 12))

    def rotation(col, axis, origin):
        r = p - origin  # axis x r, written out: np.cross's axis handling costs more than the product here
        J[:, 0, col] = axis[..., 1] * r[:, 2] - axis[..., 2] * r[:, 1]
        J[:, 1, col] = axis[..., 2] * r[:, 0] - axis[..., 0] * r[:, 2]
        J[:, 2, col] = axis[..., 0] * r[:, 1] - axis[..., 1] * r[:, 0]
        J[:, 3:, col] = axis

    def translation(col, axis):
        J[:, :3, col] = axis

    for i in range(n):
        F = frames[:, i]
        c = 5 * i
        if robot.convention == "dh":
            Fz = F  # theta and d act along z of the previous frame
            Fx = F @ _rz_times(theta[:, i], trans(z=robot.d[i]))  # after Rz Tz: a and alpha act along its x
            o_alpha = (Fx @ trans(x=robot.a[i]))[:, :3, 3]
            Fy = Fx @ rot_x(robot.alpha[i])
            translation(c + 0, Fx[:, :3, 0])
            rotation(c + 1, Fx[:, :3, 0], o_alpha)
            translation(c + 2, Fz[:, :3, 2])
            rotation(c + 3, Fz[:, :3, 2], Fz[:, :3, 3])
            rotation(c + 4, Fy[:, :3, 1], o_alpha)
        else:
            G = F @ rot_x(robot.alpha[i]) @ trans(x=robot.a[i])
            H = G @ rot_y(robot.beta[i])
            rotation(c + 1, F[:, :3, 0], F[:, :3, 3])
            translation(c + 0, F[:, :3, 0])
            rotation(c + 4, G[:, :3, 1], G[:, :3, 3])
            rotation(c + 3, H[:, :3, 2], H[:, :3, 3])
            translation(c + 2, H[:, :3, 2])
    b = 5 * n
    for k in range(3):
        axis = np.zeros((N, 3))
        axis[:, k] = 1.0
        translation(b + k, axis)
        rotation(b + 3 + k, axis, np.broadcast_to(robot.base[:3, 3], (N, 3)))
        J[:, :3, b + 6 + k] = frames[:, -1, :3, k]
        J[:, 3:, b + 9 + k] = T_tool[:, :3, k]
    return J


def apply_parameter_update(robot: Robot, delta: np.ndarray) -> Robot:
    """The robot with a step in identification parameters applied (the Jacobian's local chart)."""
    delta = np.asarray(delta, dtype=float)
    n = robot.n_joints
    joint = delta[: 5 * n].reshape(n, 5)
    base_d, tool_d = delta[5 * n: 5 * n + 6], delta[5 * n + 6: 5 * n + 12]
    base = robot.base.copy()
    base[:3, :3] = rotvec_to_matrix(base_d[3:]) @ base[:3, :3]
    base[:3, 3] += base_d[:3]
    tool = robot.tool.copy()
    tool[:3, 3] += tool_d[:3]
    tool[:3, :3] = tool[:3, :3] @ rotvec_to_matrix(tool_d[3:])
    return robot.replace(
        a=robot.a + joint[:, 0], alpha=robot.alpha + joint[:, 1], d=robot.d + joint[:, 2],
        theta_offset=robot.theta_offset + joint[:, 3], beta=robot.beta + joint[:, 4],
        base=base, tool=tool)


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


def _residual_and_jacobian(robot: Robot, q: np.ndarray, targets_soa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_tool_residual() and geometric_jacobian() from one pass down the chain."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    N, n = q.shape
    chain = _chain(robot, frames=False, tool=True)
    joint_map = None if np.array_equal(robot.joint_map, np.eye(n)) else robot.joint_map
    e = np.empty((N, 6))
    J = np.empty((N, 6, n))
    axes = np.empty((n, 3, 2, min(N, _BLOCK)))
    for b in _blocks(N):
        m = b.stop - b.start
        F = chain.run(c[:, b], s[:, b], axes=axes[..., :m])
        _residual_block(F, targets_soa[..., b], e[b])
        J[b] = _jacobian_block(axes[..., :m], F[:, 3], joint_map).transpose(2, 0, 1)
    return e, J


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
    pose_function = pose_function or (lambda qq: tool_pose(robot, qq))
    jacobian_function = jacobian_function or (lambda qq: geometric_jacobian(robot, qq))
    if custom:
        def evaluate(qq):
            return pose_function(qq), None
    else:
        def evaluate(qq):
            return _pose_and_jacobian(robot, qq)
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

    iterations = _dls_solve(robot, targets, q, evaluate, jacobian_function, *options)
    pos_err, rot_err, success = errors(q, targets)
    # no restart for a target beyond the longest the chain can stretch (base to tool point)
    longest = np.sum(np.abs(robot.a)) + np.sum(np.abs(robot.d)) + np.linalg.norm(robot.tool[:3, 3])
    hopeless = np.linalg.norm(targets[:, :3, 3] - robot.base[:3, 3], axis=1) > longest * (1 + 1e-9) + position_tolerance
    rng = np.random.default_rng(0)
    for attempt in range(2, restarts + 2):
        failed = np.nonzero(~success & ~hopeless)[0]
        if failed.size == 0:
            break
        scale = restart_scale * np.sqrt(attempt - 1)
        q2 = np.clip(seeds[failed] + rng.normal(0.0, scale, (failed.size, n)), robot.q_min, robot.q_max)
        _dls_solve(robot, targets[failed], q2, evaluate, jacobian_function, *options)
        pos2, rot2, ok2 = errors(q2, targets[failed])
        better = ok2 | (pos2 ** 2 + rot2 ** 2 < pos_err[failed] ** 2 + rot_err[failed] ** 2)
        k = failed[better]
        q[k], pos_err[k], rot_err[k], success[k] = q2[better], pos2[better], rot2[better], ok2[better]
        starts[failed] = attempt
    return IKResult(q=q, success=success, position_error=pos_err, orientation_error=rot_err,
                    iterations=iterations, starts=starts)


def make_pose(position: np.ndarray, rotvec: np.ndarray | None = None) -> np.ndarray:
    position = np.asarray(position, dtype=float)
    R = np.broadcast_to(np.eye(3), position.shape[:-1] + (3, 3)) if rotvec is None else rotvec_to_matrix(rotvec)
    return make_transform(R, position)
