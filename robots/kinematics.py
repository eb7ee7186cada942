"""Batched forward kinematics and Jacobians of DH / MDH chains (inverse kinematics: ``robots.ik``).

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
the tool into the last joint) where the intermediate frames are not wanted. The
identification Jacobian comes from the same pass that gives the flange poses
(flange_and_identification_jacobian): every parameter's column is built from the link
frames of the block, all joints at once, so a caller that wants the predicted poses and
the Jacobian runs the chain once.
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.transforms import make_transform, rot_x, rot_y, rotvec_to_matrix, trans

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
        self._arrays = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The factors for the compiled kernels (robots.kernels): start (4, 4), pre (n, 4, 4)
        with has_pre (n,) uint8 (identity where None), post (n, 4, 4), untransposed, contiguous."""
        if self._arrays is None:
            eye = np.eye(4)
            pre = np.array([eye if M is None else M.T for M in self.pre], dtype=float)
            has_pre = np.array([M is not None for M in self.pre], dtype=np.uint8)
            post = np.array([M.T for M in self.post], dtype=float)
            self._arrays = (np.ascontiguousarray(self.start, dtype=float), np.ascontiguousarray(pre), has_pre,
                            np.ascontiguousarray(post))
        return self._arrays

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


def _last_pose(robot: Robot, q: np.ndarray, *, frames: bool, tool: bool) -> np.ndarray:
    """The last frame of _chain(robot, frames=frames, tool=tool) for every configuration, (N, 4, 4)."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    chain = _chain(robot, frames=frames, tool=tool)
    out = np.empty((q.shape[0], 4, 4))
    for b in _blocks(q.shape[0]):
        _to_transforms(chain.run(c[:, b], s[:, b]), out[b])
    return out


def tool_pose(robot: Robot, q: np.ndarray) -> np.ndarray:
    """World pose of the tool point, (N, 4, 4)."""
    return _last_pose(robot, q, frames=False, tool=True)


def flange_pose(robot: Robot, q: np.ndarray) -> np.ndarray:
    """World pose of the flange, (N, 4, 4): link_frames(robot, q)[:, -1] to the bit (the same chain, unfused),
    without keeping the other frames."""
    return _last_pose(robot, q, frames=True, tool=False)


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


def _jacobian_pass(robot: Robot, q: np.ndarray, on_block) -> np.ndarray:
    """geometric_jacobian() from one pass down the chain (tool included) that also hands each
    block's last frame to on_block(rows, F (3, 4, m)): what else the caller wants of the pass."""
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    N, n = q.shape
    chain = _chain(robot, frames=False, tool=True)
    joint_map = None if np.array_equal(robot.joint_map, np.eye(n)) else robot.joint_map
    J = np.empty((N, 6, n))
    axes = np.empty((n, 3, 2, min(N, _BLOCK)))
    for b in _blocks(N):
        m = b.stop - b.start
        F = chain.run(c[:, b], s[:, b], axes=axes[..., :m])
        on_block(b, F)
        J[b] = _jacobian_block(axes[..., :m], F[:, 3], joint_map).transpose(2, 0, 1)
    return J


def _pose_and_jacobian(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tool_pose() and geometric_jacobian() from one pass down the chain."""
    T = np.empty((_as_configurations(robot, q).shape[0], 4, 4))
    J = _jacobian_pass(robot, q, lambda b, F: _to_transforms(F, T[b]))
    return T, J


def geometric_jacobian(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Tool-point Jacobian w.r.t. controller angles, (N, 6, n): rows v (world), then omega."""
    return _pose_and_jacobian(robot, q)[1]


def _cross_into(axis: np.ndarray, r: np.ndarray, out: np.ndarray) -> None:
    """out[k] = (axis x r)[k] for (3, ...) arrays (written out: np.cross's axis handling costs more here)."""
    np.multiply(axis[1], r[2], out=out[0])
    out[0] -= axis[2] * r[1]
    np.multiply(axis[2], r[0], out=out[1])
    out[1] -= axis[0] * r[2]
    np.multiply(axis[0], r[1], out=out[2])
    out[2] -= axis[1] * r[0]


def _identification_block(robot: Robot, frames: np.ndarray, axes: np.ndarray, p: np.ndarray,
                          J: np.ndarray) -> None:
    """Identification Jacobian of one block into J (6, 5 n + 12, m), or its position rows alone into J
    (3, 5 n + 12, m), every joint at once.

    frames (n + 1, 3, 4, m) and axes (n, 3, 2, m) from _Chain.run(frames=True), p (3, m) the
    tool point. Each joint parameter moves the tool as a translation along, or a rotation about,
    an axis that is a column of a link frame (or a constant mix of two), through a frame origin:
    - theta_offset and d: the joint's rotation axis (axes), both conventions;
    - standard DH, T_i = Rz Tz(d) Tx(a) Rx(alpha) Ry(beta): a and alpha act along the x axis of
      the frame before Rx(alpha), = cos(beta) x_{i+1} + sin(beta) z_{i+1}, alpha and beta through
      the origin o_{i+1}, beta about y_{i+1};
    - modified DH, T_i = Rx(alpha) Tx(a) Ry(beta) Rz Tz(d): a and alpha along x_i (alpha through
      o_i), beta about cos(alpha) y_i + sin(alpha) z_i through o_i + a x_i.
    """
    n = robot.n_joints
    X, Y, Z, O = (np.moveaxis(frames[:, :, k], 1, 0) for k in range(4))  # (3, n + 1, m) each
    Az, Ao = np.moveaxis(axes[:, :, 0], 1, 0), np.moveaxis(axes[:, :, 1], 1, 0)  # (3, n, m)
    if robot.convention == "dh":
        cb, sb = np.cos(robot.beta)[:, None], np.sin(robot.beta)[:, None]
        ax_a = cb * X[:, 1:] + sb * Z[:, 1:]
        o_alpha = o_beta = O[:, 1:]
        ax_beta = Y[:, 1:]
    else:
        ca, sa = np.cos(robot.alpha)[:, None], np.sin(robot.alpha)[:, None]
        ax_a = X[:, :-1]
        o_alpha = O[:, :-1]
        ax_beta = ca * Y[:, :-1] + sa * Z[:, :-1]
        o_beta = O[:, :-1] + robot.a[:, None] * X[:, :-1]
    rows = J.shape[0]
    Jj = J[:, : 5 * n].reshape(rows, n, 5, -1)  # rows, joint, parameter (a, alpha, d, theta_offset, beta), block
    pb = p[:, None]
    Jj[:3, :, 0] = ax_a
    Jj[:3, :, 2] = Az
    for k, axis, origin in ((1, ax_a, o_alpha), (3, Az, Ao), (4, ax_beta, o_beta)):
        _cross_into(axis, pb - origin, Jj[:3, :, k])
        if rows == 6:
            Jj[3:, :, k] = axis
    Jj[3:, :, 0] = 0.0
    Jj[3:, :, 2] = 0.0
    b = 5 * n
    J[:, b:] = 0.0
    r = p - robot.base[:3, 3, None]
    for k in range(3):  # the base: along and about world x, y, z (through the base origin)
        J[k, b + k] = 1.0
        if rows == 6:
            J[3 + k, b + 3 + k] = 1.0
    J[0, b + 4], J[0, b + 5] = r[2], -r[1]  # e_k x r
    J[1, b + 3], J[1, b + 5] = -r[2], r[0]
    J[2, b + 3], J[2, b + 4] = r[1], -r[0]
    J[:3, b + 6: b + 9] = frames[n, :, :3]  # the tool point: along the flange axes
    if rows == 6:  # about the tool axes: R_flange R_tool
        np.matmul(robot.tool[:3, :3].T, frames[n, :, :3], out=J[3:, b + 9:])


def flange_and_identification_jacobian(robot: Robot, q: np.ndarray, tool_points: np.ndarray | None = None,
                                       orientation: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Flange poses (N, 4, 4) and the identification Jacobian (N, 6, 5 n + 12) from one pass down the chain.

    The flange poses are link_frames(robot, q)[:, -1], to the bit. The Jacobian is that of the tool
    point at tool_points (N, 3) or (3,), flange-frame points (one per row: several targets on one
    flange), robot.tool's translation by default; its orientation rows and tool rotation columns are
    those of robot.tool's frame. Rows and columns as in identification_jacobian(); orientation=False:
    the position rows alone, (N, 3, 5 n + 12).
    """
    q = _as_configurations(robot, q)
    theta = _model_theta(robot, q)
    c, s = _cos_sin(theta)
    N, n = q.shape
    t = robot.tool[:3, 3] if tool_points is None else np.asarray(tool_points, dtype=float)
    if t.shape not in ((3,), (N, 3)):
        raise ValueError(f"expected tool points of shape (3,) or ({N}, 3), got {t.shape}")
    chain = _chain(robot, frames=True, tool=False)
    flange = np.empty((N, 4, 4))
    rows = 6 if orientation else 3
    J = np.empty((N, rows, 5 * n + 12))
    M = min(N, _BLOCK)
    frames, axes = np.empty((n + 1, 3, 4, M)), np.empty((n, 3, 2, M))
    for b in _blocks(N):
        m = b.stop - b.start
        F = chain.run(c[:, b], s[:, b], frames=frames[..., :m], axes=axes[..., :m])
        tb = t[:, None] if t.ndim == 1 else t[b].T
        p = F[:, 3] + F[:, 0] * tb[0] + F[:, 1] * tb[1] + F[:, 2] * tb[2]
        Jb = np.empty((rows, 5 * n + 12, m))
        _identification_block(robot, frames[..., :m], axes[..., :m], p, Jb)
        J[b] = Jb.transpose(2, 0, 1)
        _to_transforms(F, flange[b])
    return flange, J


def identification_jacobian(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Derivative of the tool pose w.r.t. every kinematic parameter, (N, 6, 5 n + 12).

    Rows: tool position (world, m), then orientation (world rotation vector, rad).
    Columns: see the module docstring and parameter_names(). With the flange poses, and for
    other points on the flange: flange_and_identification_jacobian().
    """
    return flange_and_identification_jacobian(robot, q)[1]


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


def make_pose(position: np.ndarray, rotvec: np.ndarray | None = None) -> np.ndarray:
    position = np.asarray(position, dtype=float)
    R = np.broadcast_to(np.eye(3), position.shape[:-1] + (3, 3)) if rotvec is None else rotvec_to_matrix(rotvec)
    return make_transform(R, position)
