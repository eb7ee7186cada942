"""From a job to a timed joint trajectory: Cartesian paths, transits, time parameterisation.

Three steps, each a function of its own:

1. Cartesian path -> joint path with the robot's (nominal) model: the configuration
   (arm front/back, elbow, wrist sign; see :func:`arm_configuration`) is chosen once, at the
   job's first point (from ``seed_deg`` or a set of candidate seeds), and kept: every LIN
   move is densified (``path_step_mm`` / ``path_step_deg``) and solved point by point by
   ``robots.kinematics.inverse_kinematics`` seeded with the previous solution, without
   restarts; a joint that jumps more than ``max_joint_step_deg`` between neighbours, a
   point that does not converge or a change of configuration is a planning error naming
   the job row.
2. Transit between machining segments: a straight joint move if Drake's collision
   checker finds it free, else OMPL's RRTConnect in the joint box with the checker as the
   state validity checker (OMPL's RNG seeded first), then OMPL's path simplification;
   every edge of the result is checked again with ``CheckEdgeCollisionFree``.
3. Time: every run of the path between two rests (a change of speed, a corner, a dwell,
   a transit edge) is time-parameterised by Drake's Toppra along a cubic spline through
   the dense joint path, within the joints' velocity and acceleration limits (times
   ``speed``) and, on LIN moves, the programmed tool speed (AddFrameTranslationalSpeedLimit
   of the tool frame). Each run starts and ends at rest.

Collision models (:class:`CollisionModel`): transits use the full tool; LIN moves of a
segment (approach, cutting, retract) use the tool shortened by its capsule radius plus
the job's ``tool_allowance`` (plus the hole depth when drilling), because the cutting end
of the tool is meant to be in the stock. The cell is frozen at the scale of the robot
with its full tool so that both models see the same table and fixture.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from robots.description import Robot
from robots.kinematics import inverse_kinematics, link_frames, tool_pose
from robots.transforms import make_transform, matrix_to_rotvec, rotvec_to_matrix

from trajectories.jobs import Job, JobTargets, job_robot, job_targets

KINDS = ("approach", "machining", "transit")
CORNER_DEG = 10.0  # a LIN path turning more than this between moves stops (rests) at the corner


class PlanningError(ValueError):
    """A job that cannot be planned: the message names the job rows and the reason."""


@dataclass
class PlanOptions:
    speed: float = 1.0  # fraction of the joints' velocity and acceleration limits
    max_joint_step_deg: float = 5.0  # between neighbouring points of a LIN move: more is a branch change
    path_step_mm: float = 2.0  # densification of LIN moves for IK, collision checks and timing
    path_step_deg: float = 1.0
    clearance_mm: float = 0.0  # padding of the transit collision checks
    planning_time_s: float = 10.0  # OMPL budget per transit
    simplify_time_s: float = 1.0
    seed: int = 0  # OMPL's random generator
    edge_step_deg: float = 0.25  # collision checker's step along edges
    cell: object = "reference_cell"
    start_deg: list | None = None  # a rest configuration to start from (and return to)
    collision: bool = True


# --------------------------------------------------------------------------- configurations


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


# --------------------------------------------------------------------------- collision models


def frozen_cell(robot: Robot, cell):
    """The cell scaled for this robot, as a Cell that does not scale again (so a robot with
    another tool, whose reach differs, stands in exactly the same cell)."""
    from robots.plant import cell_frame, load_cell  # noqa: PLC0415

    c = load_cell(cell)
    if c is None:
        return None
    _, s = cell_frame(robot, c)
    floor = None if c.floor is None else {**c.floor, "top_z": c.floor["top_z"] * s, "size": c.floor["size"] * s,
                                          "thickness": c.floor["thickness"] * s}
    pedestal = None if c.pedestal is None else {**c.pedestal, "radius": c.pedestal["radius"] * s}
    objects = [{**o, "size": o["size"] * s, "xyz": o["xyz"] * s} for o in c.objects]
    return dataclasses.replace(c, scale="none", floor=floor, pedestal=pedestal, objects=objects)


def tool_capsule_radius(robot: Robot) -> float:
    """Radius of the tool's collision capsule in robots.plant's URDF (0.35 x the last link's)."""
    from robots.plant import default_link_radii  # noqa: PLC0415
    return 0.35 * float(default_link_radii(robot)[-1])


def cutting_robot(robot: Robot, allowance: float) -> Robot:
    """The robot for collision checks of cutting moves: the same links (radii fixed), the
    tool's capsule ending ``allowance`` plus its radius short of the tool point."""
    from robots.plant import default_link_radii  # noqa: PLC0415
    radii = default_link_radii(robot)
    t = robot.tool[:3, 3]
    L = float(np.linalg.norm(t))
    keep = L - tool_capsule_radius(robot) - allowance
    tool = robot.tool.copy()
    tool[:3, 3] = t * (keep / L) if keep > 1e-4 and L > 0 else 0.0
    return robot.replace(tool=tool, link_radius=np.asarray(radii, dtype=float))


_CHECKERS: dict = {}


class CollisionModel:
    """Drake's SceneGraphCollisionChecker of a robot in a cell, in controller angles."""

    def __init__(self, robot: Robot, cell="reference_cell", *, allowance: float | None = None,
                 padding: float = 0.0, edge_step: float = np.deg2rad(0.25), frozen=None):
        from robots.plant import collision_checker, default_link_radii, robot_urdf  # noqa: PLC0415
        self.robot = robot
        check_robot = cutting_robot(robot, allowance) if allowance is not None else \
            robot.replace(link_radius=np.asarray(default_link_radii(robot), dtype=float))
        self.cell = frozen if frozen is not None else frozen_cell(robot, cell)
        key = (robot_urdf(check_robot), repr(self.cell), padding, edge_step)
        if key not in _CHECKERS:
            if len(_CHECKERS) > 8:
                _CHECKERS.pop(next(iter(_CHECKERS)))
            _CHECKERS[key] = collision_checker(check_robot, self.cell, edge_step_size=edge_step, padding=padding)
        self.checker = _CHECKERS[key]
        self.check_robot = check_robot

    def positions(self, q):
        return np.asarray(self.robot.model_angles(np.asarray(q, dtype=float)), dtype=float)

    def free(self, q) -> bool:
        return bool(self.checker.CheckConfigCollisionFree(self.positions(q)))

    def free_many(self, Q) -> np.ndarray:
        Q = np.atleast_2d(Q)
        return np.array([self.free(q) for q in Q], dtype=bool)

    def collides(self, Q) -> np.ndarray:
        """(N,) True where the configuration collides: the correction's collision_check."""
        return ~self.free_many(Q)

    def edge_free(self, qa, qb) -> bool:
        return bool(self.checker.CheckEdgeCollisionFree(self.positions(qa), self.positions(qb)))


# --------------------------------------------------------------------------- Cartesian paths


def interpolate_poses(Ta: np.ndarray, Tb: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses on the LIN move from Ta to Tb at fractions s (k,): position linear, rotation slerp."""
    s = np.asarray(s, dtype=float)
    rv = matrix_to_rotvec(Tb[:3, :3] @ Ta[:3, :3].T)
    R = rotvec_to_matrix(s[:, None] * rv[None]) @ Ta[:3, :3]
    return make_transform(R, Ta[:3, 3] + s[:, None] * (Tb[:3, 3] - Ta[:3, 3]))


def lin_fractions(Ta: np.ndarray, Tb: np.ndarray, step_m: float, step_rad: float) -> np.ndarray:
    """Fractions (k,) in (0, 1] that cut a LIN move into pieces of at most step_m and step_rad."""
    d = float(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]))
    a = float(np.linalg.norm(matrix_to_rotvec(Tb[:3, :3] @ Ta[:3, :3].T)))
    k = max(1, int(np.ceil(max(d / step_m, a / step_rad))))
    return np.arange(1, k + 1) / k


def solve_sequence(robot: Robot, poses: np.ndarray, q_start: np.ndarray, *, max_joint_step: float,
                   tolerance: float = 1e-7) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Joint solutions (k, n) of poses solved in order, each seeded with the previous one.

    Returns q, ok (k,) and per point the reason it failed ('' when ok)."""
    q = np.empty((len(poses), robot.n_joints))
    ok = np.ones(len(poses), dtype=bool)
    why = [""] * len(poses)
    prev = np.asarray(q_start, dtype=float)
    for k, T in enumerate(poses):
        res = inverse_kinematics(robot, T[None], prev, position_tolerance=tolerance, orientation_tolerance=1e-6,
                                 restarts=0, max_iterations=60)
        q[k] = res.q[0]
        jump = float(np.max(np.abs(res.q[0] - prev)))
        if not res.success[0]:
            ok[k] = False
            why[k] = ("outside the joint limits" if not robot.within_limits(res.q)[0]
                      else f"unreachable (IK error {res.position_error[0] * 1e3:.3f} mm, "
                           f"{np.rad2deg(res.orientation_error[0]):.3f} deg)")
        elif jump > max_joint_step:
            ok[k] = False
            j = int(np.argmax(np.abs(res.q[0] - prev)))
            why[k] = (f"joint {j + 1} jumps {np.rad2deg(jump):.1f} deg between neighbouring points "
                      "(a singularity or a change of configuration on the way)")
        prev = res.q[0]
    return q, ok, why


def candidate_seeds(robot: Robot) -> np.ndarray:
    """Seeds that cover the usual arm configurations (elbow up, wrist either way, front)."""
    seeds = []
    for q2 in (-30, -60, -90, -120):
        for q3 in (60, 90, 120, 30):
            for q5 in (45, -45, 90):
                seeds.append([0, q2, q3, 0, q5, 0] + [0] * (robot.n_joints - 6))
    return np.clip(np.deg2rad(np.array(seeds, dtype=float))[:, :robot.n_joints], robot.q_min, robot.q_max)


def _from_candidate_seeds(robot: Robot, poses: np.ndarray):
    """IK of each pose (N, 4, 4) from every candidate seed, axis 1 turned towards the pose, in
    one batch (each pose-seed pair converges on its own): an IKResult of N x S rows, pose-major."""
    seeds = candidate_seeds(robot)
    N, S = len(poses), len(seeds)
    p = np.linalg.solve(robot.base, np.concatenate([poses[:, :3, 3], np.ones((N, 1))], axis=1).T)[:3]
    a1 = np.clip(np.arctan2(p[1], p[0]) * np.sign(robot.joint_map[0, 0]), robot.q_min[0], robot.q_max[0])
    seeds = np.broadcast_to(seeds, (N, S, robot.n_joints)).copy()
    seeds[:, :, 0] = a1[:, None]
    return inverse_kinematics(robot, np.repeat(poses, S, axis=0), seeds.reshape(N * S, -1), restarts=0,
                              position_tolerance=1e-7, max_iterations=200)


def reachable_from_candidate_seeds(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """(N,) bool: the pose is reached from one of the candidate seeds, as choose_configuration
    finds it (its test, batched over the poses)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    if len(poses) == 0:
        return np.zeros(0, dtype=bool)
    return _from_candidate_seeds(robot, poses).success.reshape(len(poses), -1).any(axis=1)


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


# --------------------------------------------------------------------------- transits (OMPL)


@dataclass
class Transit:
    path: np.ndarray  # (k, n) controller angles, start and goal included
    planner: str  # "direct" or "RRTConnect"
    planning_time_s: float = 0.0
    simplify_time_s: float = 0.0
    edges_checked: int = 0


def plan_transit(model: CollisionModel, q_from: np.ndarray, q_to: np.ndarray, options: PlanOptions,
                 where: str = "transit") -> Transit:
    """A collision-free joint path from q_from to q_to (both must be free)."""
    robot = model.robot
    for name, q in (("start", q_from), ("goal", q_to)):
        if not model.free(q):
            raise PlanningError(f"{where}: the {name} configuration collides with the cell "
                                "(approach or retract distance too small for the tool?)")
    if model.edge_free(q_from, q_to):
        return Transit(path=np.vstack([q_from, q_to]), planner="direct", edges_checked=1)
    from ompl import base as ob, geometric as og, util as ou  # noqa: PLC0415

    n = robot.n_joints
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # setSeed complains once sampling has started; the seed still applies
    ou.RNG.setSeed(int(options.seed) + 1)
    try:
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(robot.q_min[i]))
            bounds.setHigh(i, float(robot.q_max[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)

        def valid(state) -> bool:
            return model.free([state[i] for i in range(n)])

        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        extent = float(np.linalg.norm(robot.q_max - robot.q_min))
        si.setStateValidityCheckingResolution(min(0.05, np.deg2rad(options.edge_step_deg) / extent))
        start, goal = space.allocState(), space.allocState()
        for i in range(n):
            start[i] = float(q_from[i])
            goal[i] = float(q_to[i])
        ss.setStartAndGoalStates(start, goal)
        ss.setPlanner(og.RRTConnect(si))
        for _attempt in range(3):
            t0 = time.perf_counter()
            solved = ss.solve(options.planning_time_s)
            t_plan = time.perf_counter() - t0
            if not (solved and ss.haveExactSolutionPath()):
                raise PlanningError(f"{where}: OMPL RRTConnect found no collision-free path in "
                                    f"{options.planning_time_s:g} s")
            t0 = time.perf_counter()
            ss.simplifySolution(options.simplify_time_s)
            t_simp = time.perf_counter() - t0
            p = ss.getSolutionPath()
            path = np.array([[p.getState(k)[i] for i in range(n)] for k in range(p.getStateCount())])
            path[0], path[-1] = q_from, q_to
            bad = [k for k in range(len(path) - 1) if not model.edge_free(path[k], path[k + 1])]
            if not bad:
                return Transit(path=path, planner="RRTConnect", planning_time_s=t_plan, simplify_time_s=t_simp,
                               edges_checked=len(path) - 1)
            ss.clear()
            si.setStateValidityCheckingResolution(si.getStateValidityCheckingResolution() / 4)
        raise PlanningError(f"{where}: OMPL's path kept failing Drake's edge checks")
    finally:
        ou.setLogLevel(level)


# --------------------------------------------------------------------------- time parameterisation


@dataclass
class Run:
    """A piece of the path between two rests, with its time law."""

    q: np.ndarray  # (k, n) dense joint path
    s: np.ndarray  # (k,) path parameter at the dense points
    kind: str
    speed: float | None  # tool speed limit (m/s) or None (joint limits only)
    t0: float = 0.0
    duration: float = 0.0
    knot_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # path parameter of the rows it carries
    knot_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    _path: object = None
    _s_of_t: object = None
    _controller: object = None  # plant positions -> controller angles

    def sample(self, t: np.ndarray) -> np.ndarray:
        """Joint positions (len(t), n) at absolute times t within the run."""
        tt = np.clip(np.asarray(t, float) - self.t0, 0.0, self.duration)
        if self._path is None:
            return np.repeat(self.q[:1], len(tt), axis=0)
        s = self._s_of_t.vector_values(list(tt + self._s_of_t.start_time()))[0]
        return self._controller(np.asarray(self._path.vector_values(list(s))).T)


def _timed_run(run: Run, robot: Robot, plant, tool_frame, options: PlanOptions) -> Run:
    from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra  # noqa: PLC0415
    from pydrake.trajectories import PiecewisePolynomial  # noqa: PLC0415

    qp = robot.model_angles(run.q)  # plant positions
    if len(run.q) < 2 or np.max(np.abs(np.diff(qp, axis=0))) < 1e-12:
        run.duration = 0.0
        run.knot_t = np.zeros_like(run.knot_s)
        return run
    if len(run.q) == 2:
        path = PiecewisePolynomial.FirstOrderHold(run.s, qp.T)
    else:
        d0 = (qp[1] - qp[0]) / (run.s[1] - run.s[0])
        d1 = (qp[-1] - qp[-2]) / (run.s[-1] - run.s[-2])
        path = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(run.s, qp.T, d0[:, None], d1[:, None])
    grid_options = CalcGridPointsOptions()
    count = int(np.clip(2 * len(run.s), 24, 300))
    grid_options.max_seg_length = max((run.s[-1] - run.s[0]) / count, 1e-6)
    grid_options.min_points = count
    grid_options.max_iter = 200
    gridpoints = Toppra.CalcGridPoints(path, grid_options)
    toppra = Toppra(path, plant, gridpoints)
    vmax = np.abs(robot.joint_map) @ (options.speed * np.asarray(robot.max_velocity, dtype=float))
    amax = np.abs(robot.joint_map) @ (options.speed * np.asarray(robot.max_acceleration, dtype=float))
    toppra.AddJointVelocityLimit(-vmax, vmax)
    toppra.AddJointAccelerationLimit(-amax, amax)
    if run.speed is not None and np.isfinite(run.speed):
        toppra.AddFrameTranslationalSpeedLimit(tool_frame, float(run.speed))
    s_traj = toppra.SolvePathParameterization()
    if s_traj is None:
        raise PlanningError(f"Toppra found no time law for a {run.kind} move (limits infeasible)")
    run._path, run._s_of_t = path, s_traj
    run._controller = robot.controller_angles
    run.duration = float(s_traj.end_time() - s_traj.start_time())
    # times of the carried rows: invert the monotonic s(t)
    tt = np.linspace(s_traj.start_time(), s_traj.end_time(), 2001)
    ss = s_traj.vector_values(list(tt))[0]
    ss = np.maximum.accumulate(ss)
    run.knot_t = np.interp(run.knot_s, ss, tt - tt[0])
    return run


# --------------------------------------------------------------------------- the plan


@dataclass
class Plan:
    robot: Robot  # the robot as planned (with the job's tool)
    job: Job
    targets: JobTargets
    q_targets: np.ndarray  # (M, n) joint solution of every job row
    q: np.ndarray  # (K, n) knots of the trajectory, in order
    t: np.ndarray  # (K,) s
    segment: np.ndarray  # (K,)
    kind: np.ndarray  # (K,) approach | machining | transit: the move that arrives at the knot
    label: np.ndarray  # (K,)
    target_row: np.ndarray  # (K,) index into targets, -1 for transit via points
    speed: np.ndarray  # (K,) m/s of the LIN move arriving at the knot (nan for joint moves)
    runs: list[Run] = field(default_factory=list)
    transits: list[Transit] = field(default_factory=list)
    configuration: str = ""
    dense_q: np.ndarray | None = None  # (D, n) the dense joint path (all runs)
    dense_kind: np.ndarray | None = None

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def frame(self) -> pd.DataFrame:
        """trajectory.csv: t_s, q*_deg, segment, kind, label, speed_mm_s, target."""
        df = pd.DataFrame({"t_s": self.t})
        for i in range(self.q.shape[1]):
            df[f"q{i + 1}_deg"] = np.rad2deg(self.q[:, i])
        df["segment"] = self.segment
        df["kind"] = self.kind
        df["label"] = self.label
        df["speed_mm_s"] = np.where(np.isfinite(self.speed), self.speed * 1e3, 0.0)
        df["target"] = self.target_row
        return df

    def sample(self, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(t, q) sampled every dt over the whole trajectory (rests included)."""
        ts, qs = [], []
        for run in self.runs:
            if run.duration <= 0:
                continue
            t = np.r_[np.arange(run.t0, run.t0 + run.duration, dt), run.t0 + run.duration]
            ts.append(t)
            qs.append(run.sample(t))
        if not ts:
            return np.zeros(1), self.q[:1]
        return np.concatenate(ts), np.vstack(qs)


def targets_frame(targets: JobTargets) -> pd.DataFrame:
    """targets.csv: the job's programmed world poses, with segment, kind, role, label."""
    from robots.io import poses_frame  # noqa: PLC0415
    df = poses_frame(targets.poses)
    df["segment"] = targets.segment
    df["kind"] = targets.kind
    df["role"] = targets.role
    df["label"] = targets.label
    df["speed_mm_s"] = np.where(np.isfinite(targets.speed), targets.speed * 1e3, 0.0)
    df["dwell_s"] = targets.dwell
    return df


def cutting_allowance(job: Job) -> float:
    return job.tool_allowance + (job.params.get("depth", 0.0) if job.kind == "drilling" else 0.0)


def plan_job(robot: Robot, job: Job, options: PlanOptions | None = None, *, apply_job_tool: bool = True,
             progress=None) -> Plan:
    """Plan a job on a robot: joint path of every LIN move, transits, time law.

    robot: the controller's (nominal) model; with apply_job_tool the job's tool replaces
    the robot's (``compensate plan``); the correction passes the calibrated model's
    registered nominal and keeps its tool.
    """
    options = options or PlanOptions()
    say = progress or (lambda _m: None)
    r = job_robot(job, robot) if apply_job_tool else robot
    targets = job_targets(job, r, options.cell)
    frozen = frozen_cell(r, options.cell)
    transit_model = cutting_model = None
    if options.collision:
        transit_model = CollisionModel(r, frozen=frozen, padding=options.clearance_mm * 1e-3,
                                       edge_step=np.deg2rad(options.edge_step_deg))
        cutting_model = CollisionModel(r, frozen=frozen, allowance=cutting_allowance(job),
                                       edge_step=np.deg2rad(options.edge_step_deg))
    config, q_targets, dense_segments = _joint_path(r, job, targets, options, cutting_model, say)
    start = None if options.start_deg is None else np.deg2rad(np.asarray(options.start_deg, dtype=float))
    transits = _transits(targets, q_targets, start, transit_model, options)
    if transits:
        say(f"transits: {len(transits)} ({sum(t.planner != 'direct' for t in transits)} planned with OMPL RRTConnect)")
    runs, knots = _runs_and_knots(targets, q_targets, dense_segments, transits, start)

    from robots.plant import build_plant  # noqa: PLC0415
    rp = build_plant(r, frozen)
    times = _time_law(runs, knots, targets, r, rp, options)
    say(f"time law: {len(runs)} runs, {times[-1]:.1f} s")
    return Plan(
        robot=r, job=job, targets=targets, q_targets=q_targets,
        q=np.array([k[2] for k in knots]), t=times, segment=np.array([k[3] for k in knots], dtype=object),
        kind=np.array([k[4] for k in knots], dtype=object), label=np.array([k[5] for k in knots], dtype=object),
        target_row=np.array([k[6] for k in knots], dtype=int), speed=np.array([k[7] for k in knots], dtype=float),
        runs=runs, transits=transits, configuration=config.describe(0),
        dense_q=np.vstack([run.q for run in runs]) if runs else q_targets,
        dense_kind=np.concatenate([[run.kind] * len(run.q) for run in runs]) if runs else None)


def _joint_path(r: Robot, job: Job, targets, options: PlanOptions, cutting_model, say):
    """(arm configuration, q at every job row (M, n), per segment its LIN moves as (row a,
    row b, dense q)): the configuration chosen once at the first point and kept; every
    problem of the job (unreachable, another configuration, a cut into the cell) raised at
    once with its rows."""
    spec = job.for_robot(r.name)
    step_m, step_rad = options.path_step_mm * 1e-3, np.deg2rad(options.path_step_deg)
    max_jump = np.deg2rad(options.max_joint_step_deg)
    q_first = choose_configuration(r, targets.poses[0], spec.seed)
    config = arm_configuration(r, q_first[None])
    wanted = config.key(0)
    say(f"configuration: {config.describe(0)} (q = {np.round(np.rad2deg(q_first), 1).tolist()} deg)")

    M = len(targets)
    q_targets = np.empty((M, r.n_joints))
    problems: list[str] = []
    dense_segments = []  # per segment: list of (row a, row b, dense q (k, n))
    prev = q_first
    for rows in targets.segments():
        first = rows[0]
        q0, ok0, why0 = solve_sequence(r, targets.poses[first:first + 1], prev, max_joint_step=np.inf)
        if not ok0[0] or arm_configuration(r, q0).key(0) != wanted:
            # the previous segment's end is far: restart from the first point's solution
            q0, ok0, why0 = solve_sequence(r, targets.poses[first:first + 1], q_first, max_joint_step=np.inf)
        if not ok0[0]:
            problems.append(f"row {first + 2} ({targets.label[first]}): {why0[0]}")
            prev = q0[0]
            q_targets[first] = q0[0]
            dense_segments.append([])
            continue
        if arm_configuration(r, q0).key(0) != wanted:
            problems.append(f"row {first + 2} ({targets.label[first]}): needs another arm configuration "
                            f"({arm_configuration(r, q0).describe(0)}) than the job's ({config.describe(0)})")
        q_targets[first] = q0[0]
        moves = []
        for a, b in zip(rows[:-1], rows[1:]):
            Ta, Tb = targets.poses[a], targets.poses[b]
            s = lin_fractions(Ta, Tb, step_m, step_rad)
            poses = interpolate_poses(Ta, Tb, s)
            qd, ok, why = solve_sequence(r, poses, q_targets[a], max_joint_step=max_jump)
            if not ok.all():
                k = int(np.nonzero(~ok)[0][0])
                problems.append(f"row {b + 2} ({targets.label[b]}): on the LIN move from row {a + 2}: {why[k]}")
            q_targets[b] = qd[-1]
            if cutting_model is not None:
                hits = np.nonzero(cutting_model.collides(qd))[0]
                if hits.size:
                    problems.append(f"row {b + 2} ({targets.label[b]}): the LIN move from row {a + 2} "
                                    f"collides with the cell ({hits.size} of {len(qd)} points)")
            moves.append((a, b, np.vstack([q_targets[a][None], qd])))
        dense_segments.append(moves)
        prev = q_targets[rows[-1]]
    if problems:
        raise PlanningError(f"{job.path}: {len(problems)} problem(s): " + "; ".join(problems[:6])
                            + (" ..." if len(problems) > 6 else ""))
    say(f"joint path: {M} job rows solved, configuration kept")
    return config, q_targets, dense_segments


def _transits(targets, q_targets: np.ndarray, start, transit_model, options: PlanOptions) -> list[Transit]:
    """The moves between segments (and from / back to the start configuration): OMPL
    RRTConnect with Drake's collision checks, or direct without a collision model."""
    seg_rows = targets.segments()
    legs = []  # (from q, to q, name)
    if start is not None:
        legs.append((start, q_targets[seg_rows[0][0]], f"transit to {targets.segment[seg_rows[0][0]]}"))
    for i in range(1, len(seg_rows)):
        legs.append((q_targets[seg_rows[i - 1][-1]], q_targets[seg_rows[i][0]], f"transit to {targets.segment[seg_rows[i][0]]}"))
    if start is not None:
        legs.append((q_targets[seg_rows[-1][-1]], start, "transit to the start configuration"))
    return [Transit(path=np.vstack([qa, qb]), planner="direct") if transit_model is None
            else plan_transit(transit_model, qa, qb, options, where=name) for qa, qb, name in legs]


def _runs_and_knots(targets, q_targets: np.ndarray, dense_segments, transits: list[Transit], start):
    """(runs, knots): the path cut into runs that are timed each on their own (transit
    legs; LIN moves grouped until a speed change, a corner or a dwell), and the knots
    (run index, s, q, segment, kind, label, target row, speed) the plan reports."""
    runs: list[Run] = []
    knots = []

    def add_transit(tr: Transit, seg: str):
        for k in range(len(tr.path) - 1):
            qa, qb = tr.path[k], tr.path[k + 1]
            run = Run(q=np.vstack([qa, qb]), s=np.array([0.0, max(np.linalg.norm(qb - qa), 1e-9)]),
                      kind="transit", speed=None)
            runs.append(run)
            knots.append((len(runs) - 1, run.s[-1], qb, seg, "transit", "via" if k < len(tr.path) - 2 else "", -1, np.nan))

    seg_rows = targets.segments()
    ti = 0
    if start is not None:
        knots.append((-1, 0.0, start, targets.segment[seg_rows[0][0]], "transit", "start", -1, np.nan))
    for si, rows in enumerate(seg_rows):
        seg = targets.segment[rows[0]]
        if si > 0 or start is not None:
            add_transit(transits[ti], seg)
            ti += 1
            # the transit ends at the approach point: label it
            knots[-1] = knots[-1][:5] + (str(targets.label[rows[0]]), int(rows[0]), np.nan)
        else:
            knots.append((-1, 0.0, q_targets[rows[0]], seg, "transit", str(targets.label[rows[0]]), int(rows[0]), np.nan))
        current = None
        for a, b, qd in dense_segments[si]:
            Ta, Tb = targets.poses[a], targets.poses[b]
            direction = Tb[:3, 3] - Ta[:3, 3]
            direction = direction / max(np.linalg.norm(direction), 1e-12)
            kind = "machining" if targets.role[b] in ("machining", "stop") else "approach"
            speed = float(targets.speed[b])
            corner = True
            if current is not None:
                same = abs(current["speed"] - speed) < 1e-9 and current["kind"] == kind
                smooth = float(np.dot(current["dir"], direction)) > np.cos(np.deg2rad(CORNER_DEG))
                corner = not (same and smooth and targets.dwell[a] == 0)
            if corner:
                s_run = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(qd, axis=0), axis=1))]
                runs.append(Run(q=qd, s=s_run, kind=kind, speed=speed))
                current = {"speed": speed, "kind": kind, "dir": direction}
            else:
                run = runs[-1]
                extra = np.cumsum(np.linalg.norm(np.diff(qd, axis=0), axis=1)) + run.s[-1]
                run.q = np.vstack([run.q, qd[1:]])
                run.s = np.r_[run.s, extra]
                current["dir"] = direction
            knots.append((len(runs) - 1, runs[-1].s[-1], q_targets[b], seg, kind, str(targets.label[b]), int(b), speed))
    if start is not None:
        add_transit(transits[ti], "return")
    return runs, knots


def _time_law(runs: list[Run], knots, targets, r: Robot, rp, options: PlanOptions) -> np.ndarray:
    """Times every run (Toppra, within the joint and tool limits) and returns the time of
    every knot; a row's dwell follows the run that arrives at it."""
    for i, run in enumerate(runs):
        run.knot_s = np.array([k[1] for k in knots if k[0] == i])
    for run in runs:
        _timed_run(run, r, rp.plant, rp.tool_frame, options)
    K = len(knots)
    times = np.zeros(K)
    first_row = knots[0][6]
    cursor = float(targets.dwell[first_row]) if first_row >= 0 else 0.0
    for i, run in enumerate(runs):
        run.t0 = cursor
        members = [k for k in range(K) if knots[k][0] == i]
        for j, k in enumerate(members):
            times[k] = run.t0 + (run.knot_t[j] if j < run.knot_t.size else run.duration)
        cursor += run.duration
        if members and knots[members[-1]][6] >= 0:
            cursor += float(targets.dwell[knots[members[-1]][6]])
    return times


def check_limits(plan: Plan, dt: float = 0.002) -> dict:
    """Largest joint velocity and acceleration along the timed runs, as fractions of the
    robot's limits (finite differences of the sampled trajectory, run by run)."""
    r = plan.robot
    v_max = a_max = 0.0
    for run in plan.runs:
        if run.duration < 3 * dt:
            continue
        t = np.arange(run.t0, run.t0 + run.duration, dt)
        q = run.sample(t)
        v = np.diff(q, axis=0) / dt
        a = np.diff(v, axis=0) / dt
        v_max = max(v_max, float(np.max(np.abs(v) / r.max_velocity)))
        a_max = max(a_max, float(np.max(np.abs(a) / r.max_acceleration)))
    return {"velocity": v_max, "acceleration": a_max}


def trajectory_problems(robot: Robot, q: np.ndarray, t: np.ndarray | None = None,
                        lin: np.ndarray | None = None, tolerance: float = 1e-3) -> list[tuple[int, str]]:
    """What a controller must not be given, row by row of joint commands (N, n) in rad:
    angles outside the robot's limits; with times t (N,), a joint faster than its
    max_velocity on average between consecutive rows (a timed move is at least that fast
    somewhere); with lin (N,) True where the row is reached by a LIN move, a change of arm
    configuration (front/back, elbow, wrist flip: the KUKA Status, the ABB cfx) within the
    LIN move, which the controller cannot interpolate. Returns (row index, reason) pairs."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out: list[tuple[int, str]] = []
    low = q < robot.q_min - 1e-9
    high = q > robot.q_max + 1e-9
    for k in np.nonzero(np.any(low | high, axis=1))[0]:
        j = int(np.nonzero(low[k] | high[k])[0][0])
        bound = robot.q_min[j] if low[k, j] else robot.q_max[j]
        out.append((int(k), f"A{j + 1} = {np.rad2deg(q[k, j]):.4f} deg is outside its limits "
                            f"{np.rad2deg(robot.q_min[j]):g}..{np.rad2deg(robot.q_max[j]):g} deg "
                            f"(by {abs(np.rad2deg(q[k, j] - bound)):.4f} deg)"))
    if t is not None and len(q) > 1:
        dt = np.diff(np.asarray(t, dtype=float))
        rate = np.abs(np.diff(q, axis=0)) / np.where(dt > 0, dt, np.nan)[:, None]
        ratio = rate / robot.max_velocity
        for k in np.nonzero(~(dt > 0))[0]:
            out.append((int(k + 1), f"time t_s does not increase from the previous row ({t[k]:g} -> {t[k + 1]:g} s)"))
        for k in np.nonzero(np.nan_to_num(ratio, nan=0.0).max(axis=1) > 1.0 + tolerance)[0]:
            j = int(np.argmax(ratio[k]))
            out.append((int(k + 1), f"A{j + 1} moves {np.rad2deg(rate[k, j]):.2f} deg/s from the previous row, above "
                                    f"its max_velocity {np.rad2deg(robot.max_velocity[j]):g} deg/s"))
    if lin is not None and len(q) > 1 and robot.n_joints >= 5:
        c = arm_configuration(robot, q)
        names = (("front", "the wrist point changes side of axis 1"), ("elbow_up", "the elbow flips"),
                 ("wrist_positive", "the wrist flips (A5 changes sign: through the wrist singularity)"))
        for k in np.nonzero(np.asarray(lin, dtype=bool)[1:])[0] + 1:
            for attr, why in names:
                if getattr(c, attr)[k] != getattr(c, attr)[k - 1]:
                    out.append((int(k), f"LIN move changes the arm configuration from the previous row: {why}"))
                    break
    return sorted(out, key=lambda r: r[0])


def tool_path(plan: Plan) -> np.ndarray:
    """World tool positions (D, 3) along the dense joint path (for pictures)."""
    return tool_pose(plan.robot, plan.dense_q)[:, :3, 3]


def write_plan_picture(plan: Plan, path, cell="reference_cell") -> str:
    """plan.png: the robot in the cell at a representative pose (Drake's renderer, or
    matplotlib's line drawing), beside a 3-D plot of the tool path coloured by kind."""
    import tempfile  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg", force=False)
    import matplotlib.image as mpimg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    from robots.plant import render_png  # noqa: PLC0415

    machining = np.nonzero(plan.kind == "machining")[0]
    k = int(machining[len(machining) // 2]) if machining.size else len(plan.q) // 2
    frozen = frozen_cell(plan.robot, cell)
    with tempfile.TemporaryDirectory() as tmp:
        png = Path(tmp) / "pose.png"
        backend = render_png(plan.robot, plan.q[k], png, frozen, width=640, height=480)
        image = mpimg.imread(png)
    fig = Figure(figsize=(13, 5.2), dpi=100)
    ax0 = fig.add_subplot(1, 2, 1)
    ax0.imshow(image)
    ax0.set_axis_off()
    ax0.set_title(f"{plan.robot.name}: {plan.label[k] or plan.kind[k]} ({backend})", fontsize=9)
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    p = tool_path(plan) * 1e3
    kinds = plan.dense_kind if plan.dense_kind is not None else np.full(len(p), "machining")
    colours = {"transit": "0.6", "approach": "tab:blue", "machining": "tab:red"}
    for kind in KINDS:
        sel = kinds == kind
        if sel.any():
            ax.scatter(p[sel, 0], p[sel, 1], p[sel, 2], s=2, color=colours[kind], label=kind)
    tp = plan.targets.poses[:, :3, 3] * 1e3
    ax.scatter(tp[:, 0], tp[:, 1], tp[:, 2], s=8, color="k", marker="x", label="job points")
    span = np.maximum(np.ptp(np.vstack([p, tp]), axis=0), 1.0)
    ax.set_box_aspect(tuple(np.maximum(span / span.max(), 0.15)))
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"job {plan.job.name}: tool path, {plan.duration:.1f} s", fontsize=9)
    from robots.plant import _write_png_atomic  # noqa: PLC0415
    _write_png_atomic(Path(path), lambda pth: fig.savefig(pth, format="png"))
    return backend
