"""Arm configurations (front/back, elbow up/down, wrist sign) and the choice of one for a job.

The configuration of a joint solution is what a controller's Status bits (KUKA) or cfx
(ABB) say; a job keeps the one chosen at its first point. The choice: IK from the job's
seed, or from a set of candidate seeds covering the usual configurations (axis 1 turned
towards the pose), the converged solution furthest from the joint limits winning.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.description import Robot
from robots.ik import inverse_kinematics
from robots.kinematics import link_frames

from trajectories.plan_options import PlanningError

POSITION_TOLERANCE = 1e-7  # m, rad: what the IK from the candidate seeds must reach
ORIENTATION_TOLERANCE = 1e-6


@dataclass
class ArmConfiguration:
    """Per configuration: wrist point in front of axis 1, elbow up (A3 beyond the stretched
    arm angle), wrist sign (A5 > 0). The KUKA Status bits and ABB cfx follow from these."""

    front: np.ndarray
    elbow_up: np.ndarray
    wrist_positive: np.ndarray

    def key(self, k: int) -> tuple:
        return bool(self.front[k]), bool(self.elbow_up[k]), bool(self.wrist_positive[k])

    def describe(self, k: int) -> str:
        return (f"{'front' if self.front[k] else 'back'}, elbow {'up' if self.elbow_up[k] else 'down'}, "
                f"wrist {'+' if self.wrist_positive[k] else '-'}")


def wrist_point(robot: Robot, q: np.ndarray) -> np.ndarray:
    """World position of the wrist point (N, 3): the origin of the frame after joint 5
    (the intersection of the wrist axes of a spherical wrist)."""
    F = link_frames(robot, np.atleast_2d(q))
    return F[:, min(5, robot.n_joints), :3, 3]


def stretched_elbow_angle(robot: Robot) -> float:
    """Controller angle of joint 3 (rad) at which the arm is stretched (wrist point farthest
    from the joint-2 axis): the elbow singularity that separates elbow up from down."""
    grid = np.linspace(max(robot.q_min[2], -np.pi), min(robot.q_max[2], np.pi), 3601)
    q = np.zeros((grid.size, robot.n_joints))
    q[:, 2] = grid
    F = link_frames(robot, q)
    d = np.linalg.norm(F[:, min(5, robot.n_joints), :3, 3] - F[:, 1, :3, 3], axis=1)
    return float(grid[int(np.argmax(d))])


def arm_configuration(robot: Robot, q: np.ndarray) -> ArmConfiguration:
    q = np.atleast_2d(q)
    F = link_frames(robot, q)
    w = F[:, min(5, robot.n_joints), :3, 3]
    # the "A1 coordinate system": the base frame turned with axis 1; its x is frame 1's x
    # projected on the base's xy plane (frame 1's x points from axis 1 towards axis 2)
    base_z = robot.base[:3, 2]
    x1 = F[:, 1, :3, 0] - np.einsum("ij,j->i", F[:, 1, :3, 0], base_z)[:, None] * base_z
    front = np.einsum("ij,ij->i", w - robot.base[:3, 3], x1) >= 0.0
    phi = stretched_elbow_angle(robot)
    elbow_up = q[:, 2] >= phi
    wrist = q[:, 4] > 0.0 if robot.n_joints >= 5 else np.ones(len(q), bool)
    return ArmConfiguration(front=front, elbow_up=elbow_up, wrist_positive=wrist)


def candidate_seeds(robot: Robot) -> np.ndarray:
    """Seeds that cover the usual arm configurations (elbow up, wrist either way, front)."""
    seeds = []
    for q2 in (-30, -60, -90, -120):
        for q3 in (60, 90, 120, 30):
            for q5 in (45, -45, 90):
                seeds.append([0, q2, q3, 0, q5, 0] + [0] * (robot.n_joints - 6))
    return np.clip(np.deg2rad(np.array(seeds, dtype=float))[:, :robot.n_joints], robot.q_min, robot.q_max)


def _from_candidate_seeds(robot: Robot, poses: np.ndarray, seeds: np.ndarray | None = None):
    """IK of each pose (N, 4, 4) from every candidate seed, axis 1 turned towards the pose, in
    one batch (each pose-seed pair converges on its own): an IKResult of N x S rows, pose-major.
    seeds: (N, S, n) the seeds themselves (_turned_seeds), if already made."""
    seeds = _turned_seeds(robot, poses) if seeds is None else seeds
    N, S, n = seeds.shape
    return inverse_kinematics(robot, np.repeat(poses, S, axis=0), seeds.reshape(N * S, n), restarts=0,
                              position_tolerance=POSITION_TOLERANCE, orientation_tolerance=ORIENTATION_TOLERANCE,
                              max_iterations=200)


def _turned_seeds(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """The candidate seeds of each pose (N, S, n), axis 1 turned towards it."""
    seeds = candidate_seeds(robot)
    N, S = len(poses), len(seeds)
    p = np.linalg.solve(robot.base, np.concatenate([poses[:, :3, 3], np.ones((N, 1))], axis=1).T)[:3]
    a1 = np.clip(np.arctan2(p[1], p[0]) * np.sign(robot.joint_map[0, 0]), robot.q_min[0], robot.q_max[0])
    seeds = np.broadcast_to(seeds, (N, S, robot.n_joints)).copy()
    seeds[:, :, 0] = a1[:, None]
    return seeds


@dataclass
class ShoulderReach:
    """What the wrist point of a reachable pose satisfies, for an arm whose structure allows
    telling it without IK (see shoulder_reach): its distance from the shoulder (the origin of
    the frame after joint 1, on a circle about axis 1) is at most ``longest``."""

    wrist_in_tool: np.ndarray  # (3,) the wrist point in the tool frame (fixed for a spherical wrist)
    axis_point: np.ndarray  # (3,) world point on axis 1
    axis: np.ndarray  # (3,) world direction of axis 1 (unit)
    radius: float  # the shoulder's distance from axis 1
    height: float  # the shoulder's height along axis 1 from axis_point
    longest: float  # the longest shoulder-to-wrist distance (m), over every joint 3 angle

    def gap(self, poses: np.ndarray) -> np.ndarray:
        """(N,) how far (m) each pose's wrist point lies beyond the longest stretch (negative: within)."""
        w = poses[:, :3, :3] @ self.wrist_in_tool + poses[:, :3, 3] - self.axis_point
        z = w @ self.axis
        r = np.linalg.norm(w - z[:, None] * self.axis, axis=1)
        return np.hypot(r - self.radius, z - self.height) - self.longest


_REACH: dict = {}


def shoulder_reach(robot: Robot, samples: int = 16, tol: float = 1e-9) -> ShoulderReach | None:
    """_shoulder_reach(), kept for the next call with the same geometry (every correction with
    unreachable rows asks for it, and it costs 27 ms); the key is the parameters' bytes, so an
    edited robot gets its own."""
    key = (robot.convention, samples, tol) + tuple(
        np.asarray(v, dtype=float).tobytes() for v in (robot.a, robot.alpha, robot.d, robot.beta, robot.theta_offset,
                                                       robot.joint_map, robot.base, robot.tool))
    if key not in _REACH:
        if len(_REACH) >= 64:
            _REACH.clear()
        _REACH[key] = _shoulder_reach(robot, samples, tol)
    return _REACH[key]


def _shoulder_reach(robot: Robot, samples: int = 16, tol: float = 1e-9) -> ShoulderReach | None:
    """The reach test of a six-axis arm with a spherical wrist (ShoulderReach), or None where
    its structure does not hold: the wrist point (origin of the frame after joint 5) fixed in
    the tool frame, the shoulder fixed relative to axis 1, and their distance a function of
    joint 3 alone. The structure is checked on seeded random configurations, to ``tol`` m;
    the longest distance is the maximum over joint 3 on a 0.1 deg grid, refined (scipy),
    joint limits ignored (so the bound never refuses a pose IK could reach)."""
    from scipy.optimize import minimize_scalar  # noqa: PLC0415

    from robots.kinematics import _joint_axes  # noqa: PLC0415
    n = robot.n_joints
    if n != 6:
        return None
    Q = np.random.default_rng(0).uniform(-np.pi, np.pi, (samples, n))
    Q3 = np.zeros_like(Q)
    Q3[:, 2] = Q[:, 2]
    F = link_frames(robot, np.concatenate([Q, Q3]))
    tool = F[:, n] @ robot.tool
    wrist = np.einsum("nji,nj->ni", tool[:, :3, :3], F[:, 5, :3, 3] - tool[:, :3, 3])  # in the tool frame
    axis, point = (v[:, 0] for v in _joint_axes(robot, F))
    u, p0 = axis[0] / np.linalg.norm(axis[0]), point[0]
    s = F[:, 1, :3, 3] - p0
    h = s @ u
    rho = np.linalg.norm(s - h[:, None] * u, axis=1)
    dist = np.linalg.norm(F[:, 5, :3, 3] - F[:, 1, :3, 3], axis=1)
    fixed = [np.abs(wrist - wrist[0]).max(), np.abs(axis - axis[0]).max(), np.abs(point - p0).max(),
             np.ptp(h), np.ptp(rho), np.abs(dist[:samples] - dist[samples:]).max()]
    if max(fixed) > tol:
        return None

    def stretch(q3):
        q = np.zeros((np.size(q3), n))
        q[:, 2] = q3
        G = link_frames(robot, q)
        return np.linalg.norm(G[:, 5, :3, 3] - G[:, 1, :3, 3], axis=1)
    grid = np.linspace(-np.pi, np.pi, 3601)
    d = stretch(grid)
    k = int(np.argmax(d))
    step = grid[1] - grid[0]
    best = minimize_scalar(lambda t: -stretch(t)[0], bounds=(grid[k] - step, grid[k] + step), method="bounded",
                           options={"xatol": 1e-12})
    longest = max(float(d[k]), -float(best.fun)) * (1 + 1e-9) + tol
    return ShoulderReach(wrist_in_tool=wrist[0], axis_point=p0, axis=u, radius=float(rho[0]), height=float(h[0]),
                         longest=longest)


def beyond_reach(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """(N,) bool: the pose's wrist point lies beyond the arm's longest stretch from the shoulder
    (shoulder_reach) by more than the candidate seeds' IK tolerances allow, so that no seed
    reaches it; all False where the arm's structure does not allow telling it."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    reach = shoulder_reach(robot)
    if reach is None:
        return np.zeros(len(poses), dtype=bool)
    # IK success needs the position within its tolerance and the orientation within its own, which
    # moves the wrist point by at most the orientation tolerance times its distance from the tool point
    slack = POSITION_TOLERANCE + ORIENTATION_TOLERANCE * np.linalg.norm(reach.wrist_in_tool)
    return reach.gap(poses) > slack


def reachable_from_candidate_seeds(robot: Robot, poses: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the pose is reached from one of the candidate seeds, as choose_configuration
    finds it (its test, batched over the poses), with the same verdicts for less work:

    - a pose beyond the arm's reach (beyond_reach: its wrist point farther from the shoulder
      than the longest stretch, by more than IK's tolerances allow) is not reached from any
      seed, and is told so without IK;
    - each pose tries its nearest seed first (to its row of ``near`` (N, n), e.g. where its
      own seed's IK stopped, when given), and only the poses it did not reach try the other
      seeds, in one batch (each pose-seed pair converges on its own, so the verdict is that
      of every seed at once). Smaller batches after the first cost more than they save: a
      batch of a few poses is the solver's per-iteration overhead, up to 200 iterations,
      for the few poses that no seed reaches (0.31 s against 0.15 s for the benchmark's 200
      diagnostic rows with batches of 1, 2, 4, ...)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    N = len(poses)
    found = np.zeros(N, dtype=bool)
    if N == 0:
        return found
    todo = np.nonzero(~beyond_reach(robot, poses))[0]
    seeds = _turned_seeds(robot, poses[todo])
    if near is not None:
        d = np.abs(seeds - np.asarray(near, dtype=float).reshape(N, 1, -1)[todo]).sum(axis=2)
        seeds = np.take_along_axis(seeds, np.argsort(d, axis=1, kind="stable")[..., None], axis=1)
    left = np.arange(todo.size)  # indices into todo / seeds
    for batch in (slice(0, 1), slice(1, None)):
        if left.size == 0:
            break
        res = _from_candidate_seeds(robot, poses[todo[left]], seeds[left, batch])
        hit = res.success.reshape(left.size, -1).any(axis=1)
        found[todo[left[hit]]] = True
        left = left[~hit]
    return found


def choose_configuration(robot: Robot, pose: np.ndarray, seed: np.ndarray | None = None) -> np.ndarray:
    """The joint solution of the job's first pose: from the seed if given, else the best of
    the candidate seeds (converged, furthest from the joint limits, nearest the seed pose)."""
    if seed is not None:
        res = inverse_kinematics(robot, pose[None], seed, restarts=0, position_tolerance=1e-7, max_iterations=200)
        if res.success[0]:
            return res.q[0]
        raise PlanningError(f"the job's seed configuration does not reach its first point "
                            f"(IK error {res.position_error[0] * 1e3:.2f} mm)")
    res = _from_candidate_seeds(robot, pose[None])
    if not np.any(res.success):
        raise PlanningError(f"the job's first point is out of reach of {robot.name} "
                            f"(best IK error {res.position_error.min() * 1e3:.1f} mm)")
    q = res.q[res.success]
    margin = np.minimum(q - robot.q_min, robot.q_max - q).min(axis=1)
    score = np.minimum(margin, np.deg2rad(30.0)) - 0.1 * np.abs(q[:, 3:]).sum(axis=1)
    return q[int(np.argmax(score))]
