"""Camera + IMU calibration of the robot, no tracker: one Drake MathematicalProgram (issue 6).

The program
-----------
Decision variables (a local chart around the current estimate, so that every rotation
stays a rotation by construction: rotation-vector perturbations composed onto the
current frames after each step):

- the robot's error parameters, the calibration layers of compensation.calibration.identification
  (geometric DH deviations with Hayati beta, joint compliance under gravity, gear
  harmonics, backlash), after the same identifiability analysis (pivoted QR with "absorbed
  by" explanations, compensation.calibration.identification.analyse_identifiability);
- the board (world) -> robot base transform (6);
- the camera -> flange transform, the hand-eye (6): translation along the flange axes,
  rotation about the camera axes;
- the encoder -> camera time offset (1): a camera stamp is the true (encoder) time plus
  the offset;
- optionally the pose of every board but the first (6 each), when the boards' layout is
  not surveyed.

Costs:

- camera pose residuals: the pose of the camera relative to a board, measured from the
  tag corners of the frames, against the model's pose T_board_world T_world_base F(q)
  T_flange_cam. At a stop the corners of each tag are averaged over the dwell's frames
  (a tag whose corners leave its median, or an id seen in few of the frames, is dropped:
  a misread tag), then one PnP per board in view (compensation.vision.handeye.board_pose,
  tags that miss the fit rejected) gives the pose and its covariance from the corner
  noise (the frame-to-frame scatter over the dwell, averaged) with a systematic floor
  (averaging frames does not remove the static part of the detector's error), which is
  estimated from the stops: the board fits' residual scale less the averaged scatter
  (``FrontendSettings.corner_floor_px`` sets it instead). While moving, single frames at
  10 Hz, at the encoders' interpolated angles q(t_stamp - offset): they observe the time offset (the pose moves
  with the joint velocity). For fixed intrinsics and rigid boards the per-board pose and
  its covariance carry, to first order, all the corners' information (the boards' poses
  are decision variables of their own when free), at a hundredth of the rows. Each
  residual is weighted by its covariance plus what the model cannot know (the robot's
  repeatability at the stops, a motion floor while moving), with a robust (Huber) loss
  and outlier rejection, each kind on its own robust scale. The same residual takes
  stop-averaged VIO poses (compensation.vio, world = the boards' frame) instead;
- priors from the nominal model and data-sheet-style sizes (robots.priors.ParameterPriors,
  shared with the tracker calibration; ``FusionOptions.priors`` overrides them: DH
  tolerances, reducer data sheets, the camera mount drawing, the clock offset, a board
  survey).

Constraints: the parameters stay within physical bounds (bounding boxes: compliance and
backlash not negative, DH deviations within a few data-sheet sigmas, the time offset within
+-50 ms).

Solve: Gauss-Newton / Levenberg-Marquardt on the program's costs with analytic Jacobians
(robots.kinematics.identification_jacobian chained through the hand-eye, the base and the
boards). Every linearised step is the same MathematicalProgram with its quadratic cost and
bounding box updated (``Binding.evaluator().UpdateCoefficients / set_bounds``), solved by
Clarabel (or OSQP, SNOPT, IPOPT) through pydrake. Parameter standard deviations come from
the inverse information matrix scaled by the variance factor.

The IMU levels the boards' frame: the accelerometer at the stops (the camera poses give
its attitude in the board frame) measures gravity, so the gravity torques of the
compliance model use the true vertical, whatever the orientation of the board frame.

Everything here takes arrays and dataclasses; the log is read by ``inputs_from_log`` at the
edge, files are written by compensation/commands/fuse.py.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np
import scipy.linalg

from robots.description import Robot, with_nominal
from robots.error_model import ARCSEC, gravity_torques
from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.kinematics import geometric_jacobian, identification_jacobian, link_frames
from robots.transforms import invert_transform, matrix_to_rotvec, parent_frame_covariance, rotvec_to_matrix
from trajectories.stops import find_stops as stops_of_stream

from compensation.vision.corner_noise import static_floor
from compensation.calibration.identification import analyse_identifiability, calibrated_robot, error_statistics
from compensation.calibration.model import (DEG, ModelState, Param, apply_step, candidate_parameters, initial_state,
                                            model_parameter_columns)
from compensation.calibration.model import CORE_LAYERS as LAYERS  # the fusion's layers (no extensions)
from compensation.io.measurements import Measurements
from compensation.estimation.damped import damped_step
from compensation.estimation.robust import huber_weight, robust_scale
from compensation.estimation.selection import backward_elimination, group_folds

# physical bounds on the deviations from nominal (bounding-box constraints)
BOUNDS = {
    "length": (-3e-3, 3e-3), "angle": (-0.5 * DEG, 0.5 * DEG), "beta": (-0.5 * DEG, 0.5 * DEG),
    "compliance": (0.0, 1e-5), "gear": (-5 * 60 * ARCSEC, 5 * 60 * ARCSEC), "backlash": (0.0, 0.05 * DEG),
    "time": (-0.05, 0.05), "handeye_length": (-0.05, 0.05),
}


class FusionError(ValueError):
    """Input the fusion cannot use; the message gives the numbers."""


# --------------------------------------------------------------------------- observations


@dataclass
class PoseObservations:
    """Measured camera poses relative to a board, each at known joint angles.

    t: (N,) camera stamps, s (the log's clock; the true time is t - time_offset).
    board: (N,) index of the board the pose is relative to (-1: the world frame itself).
    T_board_cam: (N, 4, 4). cov: (N, 6, 6) covariance of [position (board frame), rotation
    vector of a left perturbation (board frame)]. stop: (N,) index of the stop (-1: a frame
    taken while moving). q: (N, n) encoder angles (stops; for moving frames they are
    re-interpolated at t - time_offset). direction: (N, n) sign each joint last moved.
    n_frames: frames averaged into each observation. floor: (N, 6) per-axis sigma added for
    what the model does not explain (repeatability at the stops, dynamics while moving).
    """

    t: np.ndarray
    board: np.ndarray
    T_board_cam: np.ndarray
    cov: np.ndarray
    stop: np.ndarray
    q: np.ndarray
    direction: np.ndarray
    n_frames: np.ndarray | None = None
    floor: np.ndarray | None = None
    labels: list | None = None

    def __post_init__(self):
        N = len(self.t)
        self.t = np.asarray(self.t, dtype=float)
        self.board = np.asarray(self.board, dtype=int)
        self.stop = np.asarray(self.stop, dtype=int)
        self.q = np.atleast_2d(np.asarray(self.q, dtype=float)).reshape(N, -1)
        self.direction = np.asarray(self.direction, dtype=float).reshape(self.q.shape)
        if self.n_frames is None:
            self.n_frames = np.ones(N, dtype=int)
        if self.floor is None:
            self.floor = np.zeros((N, 6))
        if self.labels is None:
            self.labels = [f"obs{i}" for i in range(N)]

    def __len__(self) -> int:
        return len(self.t)

    @property
    def moving(self) -> np.ndarray:
        return self.stop < 0

    def subset(self, index) -> "PoseObservations":
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.nonzero(index)[0]
        return PoseObservations(self.t[index], self.board[index], self.T_board_cam[index], self.cov[index],
                                self.stop[index], self.q[index], self.direction[index], self.n_frames[index],
                                self.floor[index], [self.labels[i] for i in index])

    @classmethod
    def concatenate(cls, items: list["PoseObservations"]) -> "PoseObservations":
        items = [x for x in items if len(x)]
        if not items:
            raise FusionError("no camera observations")
        return cls(*[np.concatenate([getattr(x, f) for x in items]) for f in
                     ("t", "board", "T_board_cam", "cov", "stop", "q", "direction", "n_frames", "floor")],
                   labels=sum((x.labels for x in items), []))


class JointTrajectory:
    """The encoder stream as a function of time: cubic interpolation of angles, velocities,
    and the sign each joint last moved (for backlash), on the encoders' (true) clock."""

    def __init__(self, t: np.ndarray, q: np.ndarray, still_counts: float = 1.5, resolution: float = 6e-6):
        from scipy.interpolate import CubicSpline  # noqa: PLC0415
        self.t = np.asarray(t, dtype=float)
        self.q = np.asarray(q, dtype=float)
        self.spline = CubicSpline(self.t, self.q, axis=0)
        dq = np.diff(self.q, axis=0)
        step = np.where(np.abs(dq) > still_counts * resolution, np.sign(dq), 0.0)
        last = np.ones_like(self.q)
        current = np.ones(self.q.shape[1])
        for k in range(1, len(self.q)):
            current = np.where(step[k - 1] != 0, step[k - 1], current)
            last[k] = current
        self.last_direction = last

    def at(self, t) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, dtype=float), self.t[0], self.t[-1])
        return self.spline(t), self.spline(t, 1)

    def direction_at(self, t) -> np.ndarray:
        k = np.clip(np.searchsorted(self.t, np.asarray(t, dtype=float), side="right") - 1, 0, len(self.t) - 1)
        return self.last_direction[k]


# --------------------------------------------------------------------------- state and parameters


@dataclass
class FusionState:
    """The estimate: the robot model (its base = board world -> robot base, in the levelled
    board frame), the hand-eye, the time offset and the boards' poses."""

    model: ModelState
    T_flange_cam: np.ndarray
    time_offset: float
    boards: np.ndarray  # (B, 4, 4) T_world_board
    focal: float = 0.0  # relative depth correction of the camera's board poses (FusionOptions.estimate_focal)

    def copy(self) -> "FusionState":
        return FusionState(self.model.copy(), self.T_flange_cam.copy(), float(self.time_offset), self.boards.copy(),
                           float(self.focal))


def nuisance_parameters(n_boards: int, free_boards=()) -> list[Param]:
    """The hand-eye, the time offset and the free boards as Params (groups handeye, time, board)."""
    out = []
    for k, a in enumerate(("tx", "ty", "tz", "rx", "ry", "rz")):
        out.append(Param(f"handeye_{a}", "handeye", "frames", k, "length" if k < 3 else "angle", 1e6))
    out.append(Param("time_offset", "time", "time", 0, "time", 1e6))
    for j in free_boards:
        for k, a in enumerate(("tx", "ty", "tz", "rx", "ry", "rz")):
            out.append(Param(f"board{j}_{a}", "board", "boards", 6 * j + k, "length" if k < 3 else "angle", 1e6))
    return out


def prior_sigma(p: Param, priors: ParameterPriors = DEFAULT_PRIORS) -> float:
    """The a-priori 1-sigma of a decision variable (robots.priors; inf: no prior)."""
    if p.group == "joint":
        return priors.beta if p.name.startswith("beta") else priors.of_kind(p.kind)
    if p.group in ("compliance", "gear", "backlash"):
        return priors.of_kind(p.group)
    if p.group == "handeye":
        return priors.handeye_length if p.kind == "length" else priors.handeye_angle
    if p.group == "time":
        return priors.time
    if p.group == "board":
        return priors.board_length if p.kind == "length" else priors.board_angle
    if p.group == "focal":
        return priors.focal
    return np.inf  # the base: no prior (anywhere in the board frame)


def parameter_bounds(p: Param) -> tuple[float, float]:
    if p.group == "joint":
        return BOUNDS["beta" if p.name.startswith("beta") else p.kind]
    if p.group in ("compliance", "gear", "backlash", "time"):
        return BOUNDS[p.group]
    if p.group == "handeye" and p.kind == "length":
        return BOUNDS["handeye_length"]
    return (-np.inf, np.inf)


def apply_fusion_step(state: FusionState, params: list[Param], step: np.ndarray) -> FusionState:
    """The state with a step of the local chart applied (rotations composed, so they stay rotations)."""
    out = state.copy()
    robot_idx = [k for k, p in enumerate(params) if p.group not in ("handeye", "time", "board", "focal")]
    if robot_idx:
        out.model = apply_step(state.model, [params[k] for k in robot_idx], step[robot_idx])
    X = out.T_flange_cam
    for p, d in zip(params, step):
        if p.group == "handeye":
            if p.index < 3:
                X[p.index, 3] += d
        elif p.group == "time":
            out.time_offset += d
        elif p.group == "focal":
            out.focal += d
    rot = np.zeros(3)
    for p, d in zip(params, step):
        if p.group == "handeye" and p.index >= 3:
            rot[p.index - 3] += d
    if np.any(rot):
        X[:3, :3] = X[:3, :3] @ rotvec_to_matrix(rot)
    boards = {}
    for p, d in zip(params, step):
        if p.group == "board":
            j, k = divmod(p.index, 6)
            boards.setdefault(j, np.zeros(6))[k] += d
    for j, d in boards.items():
        T = out.boards[j]
        T[:3, 3] += d[:3]
        T[:3, :3] = rotvec_to_matrix(d[3:]) @ T[:3, :3]
    return out


# --------------------------------------------------------------------------- the measurement model


def _effective(model: ModelState, q: np.ndarray, direction: np.ndarray, need_tau: bool):
    tau = gravity_torques(model.robot, q) if need_tau and (model.robot.has_masses or model.robot.payload_mass > 0) \
        else None
    data = Measurements(q, np.zeros((len(q), 3)), direction=direction)
    q_eff, basis = model.effective_angles(data, tau)
    return q_eff, basis, tau


def camera_poses(state: FusionState, q: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Model camera poses in the world (levelled board frame), (N, 4, 4)."""
    need = bool(np.any(state.model.terms.compliance))
    q_eff, _, _ = _effective(state.model, q, direction, need)
    return link_frames(state.model.robot, q_eff)[:, -1] @ state.T_flange_cam


def camera_pose_jacobian(state: FusionState, q: np.ndarray, direction: np.ndarray, params: list[Param],
                         qdot: np.ndarray | None = None):
    """Model camera poses (N, 4, 4) and the derivative of [position, world rotation vector]
    w.r.t. the robot, hand-eye and time-offset params (N, 6, P); board params get zero columns
    (their derivative belongs to the measurement side, see FusionProblem)."""
    model = state.model
    robot = model.robot
    n = robot.n_joints
    need = any(p.group == "compliance" for p in params) or bool(np.any(model.terms.compliance))
    q_eff, basis, tau = _effective(model, q, direction, need)
    cam_robot = robot.replace(tool=state.T_flange_cam)
    J_chart = identification_jacobian(cam_robot, q_eff)
    T = link_frames(robot, q_eff)[:, -1] @ state.T_flange_cam
    J = model_parameter_columns(J_chart, params, robot, tau, basis, direction)
    for c, p in enumerate(params):
        if p.group == "handeye":
            J[:, :, c] = J_chart[:, :, 5 * n + 6 + p.index]
        elif p.group == "time" and qdot is not None:
            # q(t_stamp - offset): the pose moves back along the joint velocity
            Jg = geometric_jacobian(cam_robot, q_eff)
            J[:, :, c] = -np.einsum("nij,nj->ni", Jg, qdot)
    return T, J


def pose_residual(T_pred: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """[p_pred - p_meas, rotvec(R_pred R_meas^T)] (N, 6), world frame."""
    r = np.empty((len(T_pred), 6))
    r[:, :3] = T_pred[:, :3, 3] - T_meas[:, :3, 3]
    r[:, 3:] = matrix_to_rotvec(T_pred[:, :3, :3] @ np.swapaxes(T_meas[:, :3, :3], 1, 2))
    return r


def _rotate_cov(cov: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Covariance of [p, theta] given in a frame rotated by R (N, 3, 3) into the world."""
    B = np.zeros((len(R), 6, 6))
    B[:, :3, :3] = R
    B[:, 3:, 3:] = R
    return B @ cov @ np.swapaxes(B, 1, 2)


class FusionProblem:
    """The residuals of the program, their analytic Jacobians, priors and bounds.

    obs: the camera observations; traj: the encoder stream (for the moving frames).
    params: the decision variables (robot Params of compensation.calibration.identification, then the
    nuisances of nuisance_parameters); start: the nominal state the priors refer to.
    """

    def __init__(self, obs: PoseObservations, traj: JointTrajectory | None, params: list[Param],
                 start: FusionState, priors: ParameterPriors = DEFAULT_PRIORS):
        self.obs, self.traj, self.params, self.start = obs, traj, params, start
        self.sigma_prior = np.array([prior_sigma(p, priors) for p in params])
        self.bounds = np.array([parameter_bounds(p) for p in params]).reshape(-1, 2)
        self.has_time = any(p.group == "time" for p in params)

    def joint_angles(self, state: FusionState):
        """(q, qdot or None, direction) of every observation at the state's time offset."""
        obs = self.obs
        q = obs.q.copy()
        qdot = np.zeros_like(q)
        direction = obs.direction.copy()
        m = obs.moving
        if self.traj is not None and m.any():
            q[m], qdot[m] = self.traj.at(obs.t[m] - state.time_offset)
            direction[m] = self.traj.direction_at(obs.t[m] - state.time_offset)
        return q, qdot, direction

    def measured_world(self, state: FusionState) -> np.ndarray:
        """The measured camera poses in the world through the (current) board poses, (N, 4, 4)."""
        obs = self.obs
        Tb = np.where((obs.board >= 0)[:, None, None], state.boards[np.clip(obs.board, 0, None)], np.eye(4))
        if state.focal == 0.0:
            return Tb @ obs.T_board_cam
        # a focal length off by -focal (relative) puts every board that much too far or near along the
        # optical axis: the board origin's depth t_z (camera frame) becomes t_z (1 + focal)
        T = obs.T_board_cam.copy()
        z_axis = T[:, :3, 2]
        t_z = -np.einsum("ni,ni->n", z_axis, T[:, :3, 3])
        T[:, :3, 3] -= (state.focal * t_z)[:, None] * z_axis
        return Tb @ T

    def information(self, state: FusionState) -> np.ndarray:
        """(N, 6, 6) inverse covariance of each residual in the world frame (measurement + floor)."""
        obs = self.obs
        Tb = np.where((obs.board >= 0)[:, None, None], state.boards[np.clip(obs.board, 0, None)], np.eye(4))
        cov = _rotate_cov(obs.cov, Tb[:, :3, :3])
        cov = cov + np.einsum("ni,ij->nij", obs.floor ** 2, np.eye(6))
        return np.linalg.inv(cov)

    def evaluate(self, state: FusionState, jacobian: bool = True):
        """Residuals (N, 6) and Jacobian (N, 6, P) (or None)."""
        q, qdot, direction = self.joint_angles(state)
        T_meas = self.measured_world(state)
        if not jacobian:
            T_pred = camera_poses(state, q, direction)
            return pose_residual(T_pred, T_meas), None
        T_pred, J = camera_pose_jacobian(state, q, direction, self.params, qdot if self.has_time else None)
        r = pose_residual(T_pred, T_meas)
        obs = self.obs
        for c, p in enumerate(self.params):
            if p.group == "focal":  # d p_meas / d focal = -t_z x the camera's axis (world); r = pred - meas
                z_axis = T_meas[:, :3, 2]
                T_bc = obs.T_board_cam
                t_z = -np.einsum("ni,ni->n", T_bc[:, :3, 2], T_bc[:, :3, 3])
                J[:, :3, c] = t_z[:, None] * z_axis
                continue
            if p.group != "board":
                continue
            j, k = divmod(p.index, 6)
            rows = obs.board == j
            if not rows.any():
                continue
            # measured pose moves with its board: p_meas += t + w x (p_meas - o_board), R_meas <- exp(w) R_meas
            if k < 3:
                J[rows, k, c] = -1.0
            else:
                w = np.zeros(3)
                w[k - 3] = 1.0
                lever = T_meas[rows, :3, 3] - state.boards[j][:3, 3]
                J[rows, :3, c] = -np.cross(w, lever)
                J[rows, 3 + k - 3, c] = -1.0
        return r, J

    def prior(self, state: FusionState) -> np.ndarray:
        """Deviation of every parameter from the nominal, in the chart's units (P,)."""
        dev = np.zeros(len(self.params))
        s, s0 = state, self.start
        r, r0 = s.model.robot, s0.model.robot
        n = r.n_joints
        he = np.concatenate([s.T_flange_cam[:3, 3] - s0.T_flange_cam[:3, 3],
                             matrix_to_rotvec(s0.T_flange_cam[:3, :3].T @ s.T_flange_cam[:3, :3])])
        from robots.kinematics import JOINT_PARAMETERS  # noqa: PLC0415
        for c, p in enumerate(self.params):
            if p.group == "joint":
                i, j = divmod(p.index, 5)
                attr = JOINT_PARAMETERS[j]
                dev[c] = getattr(r, attr)[i] - getattr(r0, attr)[i]
            elif p.group == "base":
                k = p.index - 5 * n
                dev[c] = (r.base[k, 3] - r0.base[k, 3]) if k < 3 else \
                    matrix_to_rotvec(r.base[:3, :3] @ r0.base[:3, :3].T)[k - 3]
            elif p.group == "compliance":
                dev[c] = s.model.terms.compliance[p.index] - s0.model.terms.compliance[p.index]
            elif p.group == "gear":
                dev[c] = s.model.terms.gear.flat[p.index] - s0.model.terms.gear.flat[p.index]
            elif p.group == "backlash":
                dev[c] = backlash_widths(s.model)[p.index] - backlash_widths(s0.model)[p.index]
            elif p.group == "handeye":
                dev[c] = he[p.index]
            elif p.group == "time":
                dev[c] = s.time_offset - s0.time_offset
            elif p.group == "focal":
                dev[c] = s.focal - s0.focal
            elif p.group == "board":
                j, k = divmod(p.index, 6)
                Tb, Tb0 = s.boards[j], s0.boards[j]
                dev[c] = (Tb[k, 3] - Tb0[k, 3]) if k < 3 else matrix_to_rotvec(Tb[:3, :3] @ Tb0[:3, :3].T)[k - 3]
        return dev


# --------------------------------------------------------------------------- the solver


@dataclass
class SolveResult:
    state: FusionState
    params: list[Param]
    residuals: np.ndarray  # (N, 6) model - measured, world frame
    normalised: np.ndarray  # (N,) Mahalanobis norm / robust scale
    outliers: np.ndarray  # (N,) bool
    covariance: np.ndarray  # (P, P)
    variance_factor: float
    iterations: int
    seconds: float
    solver: str
    cost: float
    information: np.ndarray | None = None  # (P, P) data information (whitened J^T J, unit variance)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def _mahalanobis(r: np.ndarray, W: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, W, r), 0.0))


class _DrakeStep:
    """The linearised program: one MathematicalProgram whose quadratic cost and bounding box
    are updated at every Gauss-Newton iteration (variables: the scaled step)."""

    def __init__(self, params: list[Param], solver: str = "clarabel"):
        from pydrake.solvers import ClarabelSolver, IpoptSolver, MathematicalProgram, OsqpSolver, \
            SnoptSolver  # noqa: PLC0415
        P = len(params)
        self.prog = MathematicalProgram()
        self.x = np.concatenate([self.prog.NewContinuousVariables(1, p.name) for p in params])
        self.cost = self.prog.AddQuadraticCost(np.eye(P), np.zeros(P), self.x, is_convex=True)
        self.box = self.prog.AddBoundingBoxConstraint(np.full(P, -np.inf), np.full(P, np.inf), self.x)
        choices = {"clarabel": ClarabelSolver, "osqp": OsqpSolver, "snopt": SnoptSolver, "ipopt": IpoptSolver}
        if solver not in choices:
            raise FusionError(f"solver must be one of {', '.join(choices)}")
        order = [solver] + [s for s in ("clarabel", "osqp", "ipopt", "snopt") if s != solver]
        self.solver = None
        for name in order:
            s = choices[name]()
            if s.available() and s.enabled():
                self.solver, self.name = s, s.solver_id().name()
                break
        if self.solver is None:
            raise FusionError("no Drake QP solver available (Clarabel, OSQP, IPOPT, SNOPT)")

    def solve(self, H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
        """argmin 1/2 x^T H x - g^T x subject to lo <= x <= hi.

        The program is posed in y = x / s with s the size of the unconstrained step, so the
        solver sees numbers of order one whatever the weights (an interior-point method loses
        its way on a step of 1e6 next to a bound of 1e8)."""
        try:
            x_free = scipy.linalg.solve(H, g, assume_a="pos")
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError, ValueError):
            x_free = np.linalg.lstsq(H, g, rcond=None)[0]
        s = max(float(np.max(np.abs(x_free))), 1e-12)
        self.cost.evaluator().UpdateCoefficients(H, -g / s)
        self.box.evaluator().set_bounds(np.maximum(lo / s, -1e3), np.minimum(hi / s, 1e3))
        result = self.solver.Solve(self.prog)
        if not result.is_success():
            return None
        return s * np.asarray(result.GetSolution(self.x), dtype=float)


def solve_program(problem: FusionProblem, state: FusionState, *, max_iterations: int = 30, robust: bool = True,
                  huber: float = 4.0, outlier_threshold: float = 6.0, solver: str = "clarabel",
                  exclude: np.ndarray | None = None, progress: Callable[[str], None] | None = None) -> SolveResult:
    """Robust Levenberg-Marquardt on the program: IRLS (Huber on each observation's Mahalanobis
    norm over the robust scale), then observations above outlier_threshold robust sigmas are
    rejected and the inliers refitted; each step is the Drake QP of _DrakeStep with the
    parameter bounds. Returns the state, residuals, outliers and the covariance."""
    started = time.perf_counter()
    params = problem.params
    P = len(params)
    N = len(problem.obs)
    step_prog = _DrakeStep(params, solver)
    sig = problem.sigma_prior
    has_prior = np.isfinite(sig)
    wp = np.where(has_prior, 1.0 / np.where(has_prior, sig, 1.0) ** 2, 0.0)
    lo_b, hi_b = problem.bounds[:, 0], problem.bounds[:, 1]
    exclude = np.zeros(N, bool) if exclude is None else exclude.copy()
    counters = {"iterations": 0}

    groups = [g for g in (~problem.obs.moving, problem.obs.moving) if g.any()]

    def scale_by_kind(d, mask):
        """Per observation: the robust sigma multiplier of its kind (stops, moving frames), which
        carry different floors."""
        out = np.ones(N)
        for g in groups:
            m = g & mask
            out[g] = robust_scale(d[m], 6) if m.any() else 1.0
        return out

    def cost_of(r, W, w, dev):
        return float(np.sum(w * np.einsum("ni,nij,nj->n", r, W, r)) + np.sum(wp * dev ** 2))

    def run(state, active, robust_on, iterations):
        lam = 1e-4
        W = problem.information(state)
        r, J = problem.evaluate(state)
        prev = np.inf
        for _ in range(iterations):
            counters["iterations"] += 1
            d = _mahalanobis(r, W)
            if robust_on:
                z = d / scale_by_kind(d, active)
                w = huber_weight(z, huber)
            else:
                w = np.ones(N)
            w = np.where(active, w, 0.0)
            dev = problem.prior(state)
            # normal equations of the whitened, weighted residuals (J^T W J is (P, P): cheap)
            WJ = np.einsum("nij,njp->nip", W, J)
            H = np.einsum("n,nip,niq->pq", w, J, WJ) + np.diag(wp)
            g = -np.einsum("n,nip,ni->p", w, WJ, r) - wp * dev
            cost = cost_of(r, W, w, dev)
            cn = np.sqrt(np.maximum(np.diag(H), 1e-300))
            Hs = H / np.outer(cn, cn)
            gs = g / cn
            lo, hi = (lo_b - dev) * cn, (hi_b - dev) * cn

            def try_step(xs):
                trial = apply_fusion_step(state, params, xs / cn)
                r_t, _ = problem.evaluate(trial, jacobian=False)
                return trial, cost_of(r_t, W, w, problem.prior(trial))

            # the damped step is the bounded QP of _DrakeStep on the scaled system (unit diagonal)
            xs, accepted, lam = damped_step(
                lambda lam: step_prog.solve(Hs + lam * np.eye(P), gs, np.minimum(lo, 0.0), np.maximum(hi, 0.0)),
                try_step, cost, lam, tries=10)
            if xs is None:
                break
            state, cost_t = accepted
            W = problem.information(state)
            r, J = problem.evaluate(state)
            small = np.max(np.abs(xs)) < 1e-6
            if small or abs(prev - cost_t) < 1e-10 * max(cost_t, 1e-300):
                break
            prev = cost_t
        return state, r, J, W

    active = ~exclude
    if robust:
        state, r, J, W = run(state, active, True, max_iterations)
    outliers = np.zeros(N, bool)
    for _ in range(4):
        mask = active & ~outliers
        state, r, J, W = run(state, mask, False, max_iterations)
        if not robust:
            break
        d = _mahalanobis(r, W)
        new = (d / scale_by_kind(d, mask) > outlier_threshold) & active
        if np.array_equal(new, outliers):
            break
        outliers = new
    inlier = active & ~outliers
    d = _mahalanobis(r, W)
    WJ = np.einsum("nij,njp->nip", W, J)
    Hd = np.einsum("nip,niq->pq", J[inlier], WJ[inlier])
    H = Hd + np.diag(wp)
    dof = max(6 * int(inlier.sum()) - P, 1)
    vf = float(np.sum(d[inlier] ** 2)) / dof
    cn = np.sqrt(np.maximum(np.diag(H), 1e-300))
    try:
        cov_s = np.linalg.inv(H / np.outer(cn, cn))
    except np.linalg.LinAlgError:
        cov_s = np.linalg.pinv(H / np.outer(cn, cn))
    cov = max(vf, 1.0) * cov_s / np.outer(cn, cn)
    scale = scale_by_kind(d, inlier)
    dev = problem.prior(state)
    return SolveResult(state, params, r, d / scale, outliers, cov, vf, counters["iterations"],
                       time.perf_counter() - started, step_prog.name,
                       cost_of(r, W, inlier.astype(float), dev), Hd)


# --------------------------------------------------------------------------- parameters and identifiability

STOP_SIGMA = (20e-6, 2e-5)  # typical stop pose noise for the structural analysis: 20 um, 20 urad


def _typical_weights(n: int) -> np.ndarray:
    w = np.empty((n, 6))
    w[:, :3] = 1.0 / STOP_SIGMA[0]
    w[:, 3:] = 1.0 / STOP_SIGMA[1]
    return w


def robot_candidates(robot: Robot, layers: tuple[str, ...]) -> list[Param]:
    """The robot's parameters the camera could identify: the calibration layers and the base (the
    board -> base transform); no tool point (the camera does not see it)."""
    layers = tuple(x for x in LAYERS if x in layers)
    if "compliance" in layers and not (robot.has_masses or robot.payload_mass > 0):
        layers = tuple(x for x in layers if x != "compliance")
    return candidate_parameters(robot, ("tool",), layers, frames=("base",))


def _model_state(robot: Robot) -> ModelState:
    """The calibration's model state of a description (its geometry and error terms, tool point as is)."""
    n = robot.n_joints
    return initial_state(robot, Measurements(np.zeros((1, n)), np.zeros((1, 3))))


def backlash_widths(model: ModelState) -> np.ndarray:
    """The backlash widths (n,) of a calibration model state, rad."""
    b = getattr(model.terms, "backlash", None)
    if b is None:
        b = getattr(model, "backlash", None)
    return np.zeros(model.robot.n_joints) if b is None else b


def structural_camera_identifiability(robot: Robot, T_flange_cam: np.ndarray, params: list[Param],
                                      tolerance: float = 1e-6, n_samples: int = 120, seed: int = 7):
    """Which of params camera poses separate on random configurations (their 6-row Jacobian through
    compensation.calibration.identification.analyse_identifiability: pivoted QR, absorbed-by)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min, robot.q_max, size=(n_samples, robot.n_joints))
    direction = rng.choice([-1.0, 1.0], size=q.shape)
    state = FusionState(_model_state(robot), T_flange_cam.copy(), 0.0, np.zeros((0, 4, 4)))
    _, J = camera_pose_jacobian(state, q, direction, params)
    A = (J * _typical_weights(n_samples)[:, :, None]).reshape(-1, len(params))
    return analyse_identifiability(A, params, tolerance, n_samples, robot)


def information_blocks(robot: Robot, T_flange_cam: np.ndarray, q: np.ndarray, layers: tuple[str, ...],
                       priors: ParameterPriors = DEFAULT_PRIORS):
    """Weighted, prior-scaled camera-pose Jacobian blocks (m, 6, P) of the structurally identifiable
    robot and hand-eye parameters at configurations q (the pose planner's information)."""
    cands = robot_candidates(robot, layers) + nuisance_parameters(0)[:6]
    struct = structural_camera_identifiability(robot, T_flange_cam, cands)
    params = [cands[j] for j in struct.kept]
    state = FusionState(_model_state(robot), T_flange_cam.copy(), 0.0, np.zeros((0, 4, 4)))
    direction = np.ones_like(q)
    _, J = camera_pose_jacobian(state, q, direction, params)
    scales = np.array([prior_sigma(p, priors) if np.isfinite(prior_sigma(p, priors)) else 1e-3 for p in params])
    return J * scales * _typical_weights(len(q))[:, :, None], params


def camera_parameters(state: FusionState, obs: PoseObservations, layers: tuple[str, ...], free_boards=(),
                      estimate_time: bool = True, tolerance: float = 1e-6, priors: ParameterPriors = DEFAULT_PRIORS,
                      focal: bool = False) -> tuple[list[Param], list[dict], object]:
    """The program's decision variables for these layers: the structurally identifiable robot
    parameters (random configurations, the current base so gravity loads the joints as in the
    cell), then the hand-eye, the time offset (when moving frames observe it) and the free
    boards. Returns (params, dropped (name, absorbed_by, reason), identifiability of the data)."""
    robot = state.model.robot
    cands = robot_candidates(robot, layers) + nuisance_parameters(len(state.boards))[:6]
    struct = structural_camera_identifiability(robot, state.T_flange_cam, cands, tolerance)
    params = [cands[j] for j in struct.kept]
    dropped = [{**d, "kind": "structural"} for d in struct.dropped]
    # the data: the same analysis at the observed configurations, weighted by their noise
    problem = FusionProblem(obs, None, params, state)
    r, J = problem.evaluate(state)
    W = problem.information(state)
    L = np.linalg.cholesky(W)
    A = np.einsum("nji,njp->nip", L, J).reshape(-1, len(params))  # L^T J: whitened rows
    ident = analyse_identifiability(A, params, tolerance, len(np.unique(obs.stop[obs.stop >= 0])) or len(obs), robot,
                                    priors)
    lost = [params[j] for j in range(len(params)) if j not in ident.kept]
    for d in ident.dropped:
        dropped.append({**d, "kind": "data", "reason": d["reason"] + " (these poses cannot separate it)"})
    params = [p for p in params if p not in lost]
    if estimate_time:
        params += [p for p in nuisance_parameters(len(state.boards)) if p.group == "time"]
    params += [p for p in nuisance_parameters(len(state.boards), free_boards) if p.group == "board"]
    if focal:  # issue 13: the calibration's focal length refined, under its prior
        params.append(Param("focal_scale", "focal", "frames", 0, "focal", 1e6))
    return params, dropped, ident


def closed_form_frames(robot: Robot, obs: PoseObservations, boards: np.ndarray,
                       T_flange_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """First guesses of the hand-eye X and the board -> base transform Z from the stops:
    compensation.vision.handeye (OpenCV's hand-eye and robot-world solvers, refined by least
    squares) on the nominal flange poses; with X given, Z alone (mean of B X^-1 A^-1)."""
    from compensation.vision.handeye import calibrate_hand_eye, flange_poses, mean_pose  # noqa: PLC0415
    stops = obs.stop >= 0
    if stops.sum() < 3:
        raise FusionError(f"{int(stops.sum())} stop observations: at least 3 (better 30+) are needed")
    sub = obs.subset(stops)
    Tb = np.where((sub.board >= 0)[:, None, None], boards[np.clip(sub.board, 0, None)], np.eye(4))
    B = Tb @ sub.T_board_cam
    A = flange_poses(robot, sub.q)
    if T_flange_cam is None:
        he = calibrate_hand_eye(A, B, sigma_flange=(2e-4, 5e-4))
        X = he.T_flange_cam
        method = f"compensation.vision.handeye ({he.method} first guess, refined)"
    else:
        X, method = T_flange_cam.copy(), "given"
    Z = mean_pose(B @ invert_transform(X) @ invert_transform(A))
    return X, Z, method


def tool_point_errors(state: FusionState, T_pred: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """Position error (N,) m of the model's tool point implied by predicted vs measured camera poses."""
    M = invert_transform(state.T_flange_cam) @ state.model.robot.tool
    return np.linalg.norm((T_pred @ M)[:, :3, 3] - (T_meas @ M)[:, :3, 3], axis=1)


# --------------------------------------------------------------------------- the calibration


@dataclass
class FusionOptions:
    layers: tuple[str, ...] | None = None  # None: every layer; k-fold validation drops what does not help
    folds: int = 5
    seed: int = 0
    free_boards: bool = False  # estimate every board's pose but the first (with the survey prior)
    estimate_focal: bool = False  # refine the camera's focal length (relative, prior: priors.focal)
    estimate_time: bool | None = None  # None: when frames taken while moving are given
    solver: str = "clarabel"
    max_iterations: int = 30
    huber: float = 4.0
    outlier_threshold: float = 6.0
    camera_floor: tuple[float, float] = (2e-6, 5e-6)  # m, rad: systematic camera error per stop pose
    motion_floor: tuple[float, float] = (2e-4, 1e-4)  # m, rad: what the static model misses while moving
    # (backlash being taken up, the encoders' interpolation): the moving frames then observe the time
    # offset (0.5 m/s x 10 us = 5 um) without outweighing the stops on the robot's parameters
    T_flange_cam: np.ndarray | None = None  # hand-eye first guess (None: compensation.vision.handeye)
    rank_tolerance: float = 1e-6
    priors: ParameterPriors = DEFAULT_PRIORS  # a-priori sizes (robots.priors: data-sheet-style defaults)
    progress: Callable[[str], None] | None = None


def _say(options: FusionOptions, text: str):
    if options.progress:
        options.progress(text)


def set_floors(robot: Robot, obs: PoseObservations, options: FusionOptions) -> PoseObservations:
    """The per-axis sigma each observation gets beyond its camera covariance: at the stops the
    camera's systematic floor and the robot's repeatability (data sheet, 3 sigma), while moving
    the motion floor."""
    rep = robot.repeatability_mm * 1e-3 / 3.0
    floor = np.empty((len(obs), 6))
    floor[:, :3] = np.hypot(options.camera_floor[0], rep)
    floor[:, 3:] = options.camera_floor[1]
    m = obs.moving
    floor[m, :3] = np.hypot(floor[m, :3], options.motion_floor[0])
    floor[m, 3:] = np.hypot(floor[m, 3:], options.motion_floor[1])
    out = obs.subset(np.arange(len(obs)))
    out.floor = floor
    return out


@dataclass
class CameraCalibration:
    """The result of calibrate_from_camera: the state, the final solve and the report pieces."""

    state: FusionState
    solve: SolveResult
    params: list[Param]
    layers: tuple[str, ...]
    dropped: list[dict]
    identifiability: object
    layer_report: list[dict]
    start: FusionState
    obs: PoseObservations
    notes: list[str]
    seconds: float
    init_method: str
    options: FusionOptions | None = None


def _zero(state: FusionState, layers) -> FusionState:
    out = state.copy()
    t = out.model.terms
    if "compliance" not in layers:
        t.compliance[:] = 0.0
    if "gear" not in layers:
        t.gear[:] = 0.0
    if "backlash" not in layers and getattr(t, "backlash", None) is not None:
        t.backlash[:] = 0.0
    return out


def calibrate_from_camera(robot: Robot, obs: PoseObservations, traj: JointTrajectory | None, boards: np.ndarray,
                          options: FusionOptions | None = None) -> CameraCalibration:
    """The whole camera calibration on observations: first guesses, identifiability, robust
    solve of the program, k-fold selection of the layers over the stops, final solve."""
    options = options or FusionOptions()
    started = time.perf_counter()
    notes: list[str] = []
    obs = set_floors(robot, obs, options)
    boards = np.asarray(boards, dtype=float).reshape(-1, 4, 4)
    n_stops = len(np.unique(obs.stop[obs.stop >= 0]))
    X0, Z0, init_method = closed_form_frames(robot, obs, boards, options.T_flange_cam)
    model0 = _model_state(robot.replace(base=Z0))
    start = FusionState(_zero(FusionState(model0, X0, 0.0, boards), ()).model, X0, 0.0, boards.copy())
    moving = int(obs.moving.sum())
    estimate_time = options.estimate_time if options.estimate_time is not None else True
    if estimate_time and (moving == 0 or traj is None):
        notes.append("time offset: unobservable from stop data (no frames taken while the robot moves): fixed at 0; "
                     "at the stops the camera and the encoders agree whatever the offset")
        estimate_time = False
    elif options.estimate_time is False:
        notes.append("time offset: not estimated (fixed at 0 on request)")
    free = tuple(range(1, len(boards))) if options.free_boards else ()
    requested = LAYERS if options.layers is None else tuple(x for x in LAYERS if x in options.layers)
    if "compliance" in requested and not (robot.has_masses or robot.payload_mass > 0):
        requested = tuple(x for x in requested if x != "compliance")
        notes.append("compliance layer not considered: the description has no link masses or payload")
    _say(options, f"{len(obs)} camera observations ({n_stops} stops, {moving} moving frames), {len(boards)} boards; "
                  f"hand-eye and board -> base first guesses: {init_method}")

    def params_for(layers):
        return camera_parameters(start, obs, layers, free, estimate_time, options.rank_tolerance, options.priors,
                                 focal=options.estimate_focal)

    kw = dict(max_iterations=options.max_iterations, huber=options.huber,
              outlier_threshold=options.outlier_threshold, solver=options.solver)
    params, dropped, ident = params_for(requested)
    n_robot = sum(p.group not in ("handeye", "time", "board", "focal") for p in params)
    _say(options, f"program: {len(params)} decision variables ({n_robot} "
                  f"robot, {sum(p.group == 'handeye' for p in params)} hand-eye, {int(estimate_time)} time offset, "
                  f"{6 * len(free)} board); rank {ident.rank}, condition {ident.condition_number:.3g}")
    full = solve_program(FusionProblem(obs, traj, params, start, options.priors), start, **kw)
    _say(options, f"solved {', '.join(requested)}: {full.iterations} iterations, {full.seconds:.2f} s ({full.solver}), "
                  f"{int(full.outliers.sum())} outliers, variance factor {full.variance_factor:.3g}")
    reject = full.outliers.copy()
    layer_report = []
    chosen, final = requested, full
    stops = np.unique(obs.stop[obs.stop >= 0])
    if options.folds >= 2 and len(requested) > 1 and len(stops) >= 2 * options.folds:
        fold = group_folds(obs.stop, options.folds, options.seed)  # whole stops; moving frames -1
        cache: dict = {}

        # the stops alone (the time offset, which only the moves see, stays at the full solve's value)
        at_stop = obs.stop >= 0
        obs_s, fold_s, reject_s = obs.subset(at_stop), fold[at_stop], reject[at_stop]

        def heldout(layers):
            if layers in cache:
                return cache[layers]
            ps = [p for p in params_for(layers)[0] if p.group != "time"]
            s0 = _zero(full.state, layers)
            err = np.full(len(obs_s), np.nan)
            for k in range(options.folds):
                test = fold_s == k
                pr = FusionProblem(obs_s, None, ps, start, options.priors)
                res = solve_program(pr, s0, exclude=test | reject_s, **kw)
                T_pred = camera_poses(res.state, obs_s.q[test], obs_s.direction[test])
                T_meas = pr.measured_world(res.state)[test]
                err[test] = tool_point_errors(res.state, T_pred, T_meas)
            keep = ~reject_s
            cache[layers] = (error_statistics(err[keep]), len(ps))
            return cache[layers]

        def score(layers):
            return heldout(layers)[0]["rms_mm"]

        # backward elimination; geometry is always kept, and so is the last layer; a layer stays when
        # removing it raises the held-out RMS at all
        chosen = backward_elimination(
            requested, score, lambda current, smaller, _: score(smaller) > score(current),
            admissible=lambda layers: len(layers) >= 1 and ("geometry" in layers or "geometry" not in requested))
        for layers, (stats, n_par) in cache.items():
            layer_report.append({"layers": list(layers), "n_parameters": n_par, "heldout_stops": stats,
                                 "kept": layers == chosen})
        _say(options, "held-out stops (k-fold), tool-point RMS (mm): " +
             ", ".join(f"{'+'.join(r['layers'])} {r['heldout_stops']['rms_mm']:.4f}" for r in layer_report) +
             f"; kept {'+'.join(chosen)}")
    if chosen != requested:
        params, dropped, ident = params_for(chosen)
        final = solve_program(FusionProblem(obs, traj, params, start, options.priors), _zero(full.state, chosen), **kw)
        for x in requested:
            if x not in chosen:
                dropped.append({"name": x, "absorbed_by": [], "coefficients": [], "kind": "layer",
                                "reason": f"layer {x} not kept: it did not lower the held-out error over the stops"})
    seconds = time.perf_counter() - started
    return CameraCalibration(final.state, final, params, chosen, dropped, ident, layer_report, start, obs, notes,
                             seconds, init_method, options)


# --------------------------------------------------------------------------- from a camera + IMU + joints log


@dataclass
class FrontendSettings:
    """How the log's frames become observations."""

    refine: str = "edges"  # compensation.vision.camera.detect_tags refiner (the edge fit, unbiased)
    frames_per_stop: int = 20  # frames averaged at each stop (spread over the dwell)
    motion_rate_hz: float = 10.0  # frames used while moving (for the time offset)
    min_stop_s: float = 0.25  # encoders still for at least this long: a stop
    stop_margin_s: float = 0.03  # frames this close to a stop's ends are left out (camera offset <= 5 ms)
    min_tags: int = 4  # tags of a board in a frame for its pose
    tag_outlier_px: float = 1.0  # a tag whose corners miss the board's fit by more (RMS): rejected
    corner_floor_px: float | None = None  # systematic corner error of a static view, px per axis: averaging
    # frames does not remove it. None: estimated from the stops (compensation.vision.corner_noise.static_floor:
    # the board fits' residual scale less the averaged frame-to-frame scatter)
    min_tags_moving: int = 12  # tags of a board in a single moving frame for its pose
    workers: int = 2


@dataclass
class FusionInputs:
    """What the fusion reads from a log (arrays, no files): the camera, the boards (log frame),
    the encoder stream, per-frame detections of the selected frames, the IMU."""

    camera: object  # compensation.vision.camera.CameraModel
    boards: list  # compensation.vision.boards.TagBoard, poses in the log's (world) frame
    T_imu_cam: np.ndarray
    t_joints: np.ndarray  # (M,) s, encoder clock (the log's t0)
    q_joints: np.ndarray  # (M, n) encoder angles
    t_frames: np.ndarray  # (F,) s, camera stamps of every frame of the log
    detections: dict  # frame index -> {tag id: (4, 2) px} of the frames that were detected
    imu_t: np.ndarray | None = None
    imu_accel: np.ndarray | None = None
    imu_gyro: np.ndarray | None = None
    t0_ns: int = 0
    root: str = ""
    detection_seconds: float = 0.0
    stops: np.ndarray | None = None  # (S, 2) still intervals of the encoders, s
    stop_frames: dict | None = None  # stop index -> frame indices detected for it
    moving_frames: np.ndarray | None = None  # frame indices detected while moving
    unreadable: list = dataclasses.field(default_factory=list)  # [{frame, file, reason}] frames skipped (corrupt...)
    converted: list = dataclasses.field(default_factory=list)  # [{frame, file, kind}] colour / 16-bit frames made grey

    def selection(self, settings: "FrontendSettings"):
        """(stops, stop frames, moving frames): the selection made when the frames were detected,
        or a fresh one from the settings."""
        if self.stops is not None and self.stop_frames is not None and self.moving_frames is not None:
            return self.stops, self.stop_frames, self.moving_frames
        stops = find_stops(self.t_joints, self.q_joints, settings.min_stop_s)
        per_stop, moving = select_frames(self.t_frames, stops, settings)
        return stops, per_stop, moving


def find_stops(t: np.ndarray, q: np.ndarray, min_stop_s: float = 0.25, counts: float = 1.5,
               resolution: float = 6e-6) -> np.ndarray:
    """(S, 2) start and end times of the intervals where no joint moves (the encoders hold
    within `counts` counts) for at least min_stop_s: trajectories.stops.find_stops with the
    encoders' tolerance."""
    return stops_of_stream(t, q, counts * resolution, min_stop_s)


def select_frames(t_frames: np.ndarray, stops: np.ndarray, settings: FrontendSettings) -> tuple[dict, np.ndarray]:
    """({stop index: frame indices}, moving frame indices) to detect."""
    per_stop = {}
    in_stop = np.zeros(len(t_frames), bool)
    for s, (a, b) in enumerate(stops):
        idx = np.nonzero((t_frames >= a + settings.stop_margin_s) & (t_frames <= b - settings.stop_margin_s))[0]
        in_stop[(t_frames >= a - settings.stop_margin_s) & (t_frames <= b + settings.stop_margin_s)] = True
        if len(idx) > settings.frames_per_stop:
            idx = idx[np.unique(np.linspace(0, len(idx) - 1, settings.frames_per_stop).round().astype(int))]
        if len(idx):
            per_stop[s] = idx
    moving = np.nonzero(~in_stop)[0]
    if len(moving) and settings.motion_rate_hz > 0:
        step = max(1, int(round(1.0 / (settings.motion_rate_hz * np.median(np.diff(t_frames)))))) \
            if len(t_frames) > 1 else 1
        moving = moving[::step]
    else:
        moving = moving[:0]
    return per_stop, moving


def _detect(log, frames: np.ndarray, settings: FrontendSettings, cache_dir=None, progress=None
            ) -> tuple[dict, float, dict]:
    """Detections {frame: {tag: corners}} of the chosen frames, by the VIO's front end
    (compensation.vision.frontend.detect_log: one detection pipeline, its cache of the whole
    log used when it is there), the frames it could not read left out; and its statistics."""
    from compensation.vision.frontend import FrontendOptions, detect_log  # noqa: PLC0415
    started = time.perf_counter()
    det, stats = detect_log(log, FrontendOptions(refine=settings.refine, workers=settings.workers), cache_dir,
                            progress, frames=frames, cache_name="fusion_detections.npz")
    skipped = set(stats.get("unreadable_frames", []))
    return ({int(k): det[int(k)] for k in frames if int(k) not in skipped},
            0.0 if stats.get("cached") else time.perf_counter() - started, stats)


def inputs_from_log(log_dir, settings: FrontendSettings | None = None, cache_dir=None,
                    progress: Callable[[str], None] | None = None, detect: bool = True) -> FusionInputs:
    """Read a EuRoC log with its joints stream and detect the tags of the frames the fusion uses
    (detect=False: no detection, for camera poses from the VIO)."""
    from compensation.io.euroc import read_euroc  # noqa: PLC0415
    settings = settings or FrontendSettings()
    log = read_euroc(log_dir, check_images=False)
    if log.joints is None:
        raise FusionError(f"{log.root}: the log has no joints stream (joints/data.csv): the fusion needs the encoders")
    boards = log.boards
    if not boards:
        raise FusionError(f"{log.root}: cam0/sensor.yaml lists no boards: the fusion needs the boards' layout")
    t_j = log.time_s(log.joints.stamp_ns)
    stops = find_stops(t_j, log.joints.q, settings.min_stop_s)
    t_f = log.cam_times_s
    per_stop, moving = select_frames(t_f, stops, settings)
    frames = np.unique(np.concatenate([np.concatenate(list(per_stop.values())) if per_stop else np.zeros(0, int),
                                       moving])).astype(int)
    if progress:
        progress(f"log: {len(t_f)} frames, {len(stops)} stops in the encoder stream; detecting {len(frames)} frames "
                 f"({sum(len(v) for v in per_stop.values())} at the stops, {len(moving)} while moving)")
    det, seconds, stats = _detect(log, frames, settings, cache_dir, progress) if detect else ({}, 0.0, {})
    skipped = stats.get("unreadable", [])
    if skipped:  # skipped frames leave the selection: a stop averages the frames it has
        bad = {u["frame"] for u in skipped}
        per_stop = {s: v[~np.isin(v, list(bad))] for s, v in per_stop.items()}
        per_stop = {s: v for s, v in per_stop.items() if len(v)}
        moving = moving[~np.isin(moving, list(bad))]
    return FusionInputs(log.camera, boards, log.T_imu_cam, t_j, log.joints.q, t_f, det,
                        log.imu.t, log.imu.accel, log.imu.gyro, log.t0_ns, str(log.root), seconds,
                        stops, per_stop, moving, skipped, stats.get("converted", []))


def _board_at_origin(board):
    b = dataclasses.replace(board)
    b.T_world_board = np.eye(4)
    return b


def robust_board_pose(camera, detections: dict, board, min_tags: int, outlier_px: float,
                      sigma_px: float | None = None):
    """(T_board_cam, cov (this module's convention), tags used, tags rejected, rms px) by PnP on
    the board's detected tags (compensation.vision.handeye.board_pose), dropping tags whose corners
    miss the fit (a wrongly identified tag) and refitting; None with fewer than min_tags tags."""
    from compensation.vision.camera import project  # noqa: PLC0415
    from compensation.vision.handeye import board_pose  # noqa: PLC0415
    b0 = _board_at_origin(board)
    corners = b0.corners_by_id("world")
    dets = {i: c for i, c in detections.items() if int(i) in corners}
    rejected = []
    for _ in range(3):
        if len(dets) < min_tags:
            return None
        bp = board_pose(camera, dets, [b0], sigma_px=sigma_px, min_tags=min_tags)
        if bp is None:
            return None
        ids = sorted(dets)
        P = np.stack([corners[int(i)] for i in ids])
        px, _ = project(camera, bp.T_world_cam, P.reshape(-1, 3))
        err = np.sqrt(np.mean(np.sum((px.reshape(-1, 4, 2) - np.stack([dets[i] for i in ids])) ** 2, axis=2), axis=1))
        limit = max(outlier_px, 8.0 * float(np.median(err)))
        bad = [i for i, e in zip(ids, err) if e > limit]
        if not bad:
            return bp.T_world_cam, parent_frame_covariance(bp.T_world_cam, bp.cov), len(ids), rejected, bp.rms_px
        rejected += bad
        dets = {i: c for i, c in dets.items() if i not in bad}
    return None


def _average_corners(frames: list[dict], ids_on_board: set, outlier_px: float):
    """Mean corners of every tag seen in at least half the frames of a stop (frames whose corners
    sit more than outlier_px from the tag's median are left out first) and the pooled per-corner
    scatter (px, one frame)."""
    by_tag: dict[int, list] = {}
    for d in frames:
        for i, c in d.items():
            if int(i) in ids_on_board:
                by_tag.setdefault(int(i), []).append(np.asarray(c, dtype=float))
    out, resid, dropped = {}, [], 0
    for i, cs in by_tag.items():
        if len(cs) < max(1, len(frames) // 2):
            continue  # a tag in few of the dwell's frames (at the image border; or a misread id, harmless here)
        C = np.stack(cs)
        med = np.median(C, axis=0)
        good = np.sqrt(np.mean(np.sum((C - med) ** 2, axis=2), axis=1)) <= outlier_px
        dropped += int((~good).sum())
        if good.sum() < max(1, len(frames) // 2):
            continue
        C = C[good]
        out[i] = C.mean(axis=0)
        if len(C) > 1:
            resid.append((C - out[i]).reshape(-1, 2) * np.sqrt(len(C) / (len(C) - 1)))
    scatter = float(np.sqrt(np.mean(np.concatenate(resid) ** 2))) if resid else np.nan
    return out, scatter, dropped


@dataclass
class FrontendReport:
    stop_intervals: list
    stops: int
    stops_used: int
    stop_frames: int
    moving_frames: int
    moving_used: int
    tags_rejected: int
    frames_rejected_at_stops: int
    stops_without_boards: list
    corner_scatter_px: float
    no_tag_stretches: list
    detection_seconds: float
    corner_floor_px: float = float("nan")
    corner_floor_source: str = ""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def observations_from_inputs(inputs: FusionInputs, settings: FrontendSettings | None = None
                             ) -> tuple[PoseObservations, JointTrajectory, FrontendReport]:
    """Stop-averaged board poses (one per stop and board in view) and single-frame board poses
    while moving, from the detections; the encoder trajectory; a report of what was rejected."""
    settings = settings or FrontendSettings()
    traj = JointTrajectory(inputs.t_joints, inputs.q_joints)
    stops, per_stop, moving = inputs.selection(settings)
    rows = {k: [] for k in ("t", "board", "T", "cov", "stop", "q", "direction", "n", "label")}
    board_ids = [set(int(i) for i in b.ids) for b in inputs.boards]
    tags_rejected = frames_rejected = 0
    without, scatters = [], []
    stop_fits = []  # (row, per-axis residual scale, averaged scatter): covariances scaled once the floor is known
    for s, frames in per_stop.items():
        a, b = stops[s]
        dets = [inputs.detections.get(int(k), {}) for k in frames]
        q_stop = np.median(inputs.q_joints[(inputs.t_joints >= a) & (inputs.t_joints <= b)], axis=0)
        t_mid = 0.5 * (a + b)
        used = False
        for j, board in enumerate(inputs.boards):
            mean, scatter, dropped = _average_corners(dets, board_ids[j], settings.tag_outlier_px)
            frames_rejected += dropped
            if len(mean) < settings.min_tags:
                continue
            n_f = len(frames)
            fit = robust_board_pose(inputs.camera, mean, board, settings.min_tags, settings.tag_outlier_px, 1.0)
            if fit is None:
                continue
            T, cov, n_tags, rejected, rms = fit          # cov: per unit corner sigma
            tags_rejected += len(rejected)
            if np.isfinite(scatter):
                scatters.append(scatter)
            m = 8 * n_tags                               # residuals of the fit (4 corners x 2 axes a tag)
            resid_sigma = rms * np.sqrt(m / 2.0 / max(m - 6, 1))   # per axis, the pose's 6 dof taken out
            stop_fits.append((len(rows["t"]), resid_sigma, scatter / np.sqrt(n_f) if np.isfinite(scatter) else np.nan))
            rows["t"].append(t_mid), rows["board"].append(j), rows["T"].append(T), rows["cov"].append(cov)
            rows["stop"].append(s), rows["q"].append(q_stop), rows["direction"].append(traj.direction_at(t_mid))
            rows["n"].append(n_f), rows["label"].append(f"stop {s} board {board.name} ({n_tags} tags, {n_f} frames)")
            used = True
        if not used:
            without.append(int(s))
    for s in range(len(stops)):
        if s not in per_stop:
            without.append(int(s))
    if settings.corner_floor_px is not None:
        floor, floor_source = float(settings.corner_floor_px), "option"
    elif stop_fits:
        floor = static_floor(np.array([f[1] for f in stop_fits]), np.array([f[2] for f in stop_fits]))
        floor_source = f"estimated from {len(stop_fits)} stop-averaged board fits"
    else:
        floor, floor_source = 0.0, "none (no stop to estimate it from)"
    for row, resid_sigma, averaged in stop_fits:
        sigma = float(np.hypot(averaged, floor)) if np.isfinite(averaged) else max(resid_sigma, floor)
        rows["cov"][row] = rows["cov"][row] * sigma ** 2
    moving_used = 0
    for k in moving:
        det = inputs.detections.get(int(k), {})
        t = float(inputs.t_frames[k])
        for j, board in enumerate(inputs.boards):
            fit = robust_board_pose(inputs.camera, det, board, settings.min_tags_moving, settings.tag_outlier_px)
            if fit is None:
                continue
            T, cov, n_tags, rejected, rms = fit
            tags_rejected += len(rejected)
            # single frame: the corner noise plus the static floor (the residual RMS alone can be lucky)
            cov = cov * max(1.0, (np.hypot(rms, floor) / max(rms, 1e-9)) ** 2)
            q, _ = traj.at(t)
            rows["t"].append(t), rows["board"].append(j), rows["T"].append(T), rows["cov"].append(cov)
            rows["stop"].append(-1), rows["q"].append(q), rows["direction"].append(traj.direction_at(t))
            rows["n"].append(1), rows["label"].append(f"frame {int(k)} board {board.name} ({n_tags} tags, moving)")
            moving_used += 1
    if not rows["t"]:
        raise FusionError("no frame of the log shows a board with enough tags: nothing to calibrate from")
    obs = PoseObservations(np.array(rows["t"]), np.array(rows["board"]), np.stack(rows["T"]), np.stack(rows["cov"]),
                           np.array(rows["stop"]), np.stack(rows["q"]), np.stack(rows["direction"]),
                           np.array(rows["n"]), labels=rows["label"])
    # stretches of one second or more in which no detected frame shows a tag (occlusion, lighting,
    # or the camera turned away from the boards while moving)
    stretches = []
    detected = sorted(inputs.detections)
    run = []
    for k in detected + [None]:
        if k is not None and not inputs.detections[k]:
            run.append(k)
            continue
        if run and inputs.t_frames[run[-1]] - inputs.t_frames[run[0]] >= 1.0:
            stretches.append({"from_s": float(inputs.t_frames[run[0]]), "to_s": float(inputs.t_frames[run[-1]]),
                              "frames_checked": len(run)})
        run = []
    report = FrontendReport(stops.tolist(), len(stops), len(np.unique(obs.stop[obs.stop >= 0])),
                            int(sum(len(v) for v in per_stop.values())),
                            int(len(moving)), moving_used, tags_rejected, frames_rejected, sorted(set(without)),
                            float(np.median(scatters)) if scatters else float("nan"), stretches,
                            inputs.detection_seconds, floor, floor_source)
    return obs, traj, report


def observations_from_vio(vio, inputs: FusionInputs, settings: FrontendSettings | None = None
                          ) -> tuple[PoseObservations, JointTrajectory, FrontendReport]:
    """The program's camera observations from a VIO result (compensation.vio.estimator.run_vio:
    camera poses in the boards' (world) frame with covariances, one per frame of the log): the
    supported poses averaged over each stop (their covariance is the frames' mean one: the
    estimator's poses at a stop share its errors, averaging does not shrink them), and the moving
    frames at settings.motion_rate_hz. Times are the VIO's state times (IMU clock), so the time
    offset the program estimates is what is left between the VIO's clock and the encoders'."""
    from compensation.vision.handeye import mean_pose  # noqa: PLC0415
    settings = settings or FrontendSettings()
    traj = JointTrajectory(inputs.t_joints, inputs.q_joints)
    stops = find_stops(inputs.t_joints, inputs.q_joints, settings.min_stop_s)
    T = np.asarray(vio.T_world_cam, dtype=float)
    t = np.asarray(vio.t_s, dtype=float)
    ok = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1) & np.isfinite(t)
    if hasattr(vio, "supported"):
        ok &= np.asarray(vio.supported, dtype=bool)
    cov = np.asarray(vio.cov_pose, dtype=float)
    rows = {k: [] for k in ("t", "T", "cov", "stop", "q", "direction", "n", "label")}
    in_stop = np.zeros(len(t), bool)
    without = []
    for s_, (a, b) in enumerate(stops):
        m = ok & (t >= a + settings.stop_margin_s) & (t <= b - settings.stop_margin_s)
        in_stop |= np.isfinite(t) & (t >= a - settings.stop_margin_s) & (t <= b + settings.stop_margin_s)
        if m.sum() < 3:
            without.append(int(s_))
            continue
        t_mid = 0.5 * (a + b)
        rows["t"].append(t_mid), rows["T"].append(mean_pose(T[m])), rows["cov"].append(cov[m].mean(axis=0))
        rows["stop"].append(s_)
        rows["q"].append(np.median(inputs.q_joints[(inputs.t_joints >= a) & (inputs.t_joints <= b)], axis=0))
        rows["direction"].append(traj.direction_at(t_mid)), rows["n"].append(int(m.sum()))
        rows["label"].append(f"stop {s_} VIO ({int(m.sum())} frames)")
    moving = np.nonzero(ok & ~in_stop)[0]
    if len(moving) and settings.motion_rate_hz > 0:
        step = max(1, int(round(1.0 / (settings.motion_rate_hz * np.median(np.diff(inputs.t_frames))))))
        moving = moving[::step]
    else:
        moving = moving[:0]
    for k in moving:
        q, _ = traj.at(t[k])
        rows["t"].append(t[k]), rows["T"].append(T[k]), rows["cov"].append(cov[k]), rows["stop"].append(-1)
        rows["q"].append(q), rows["direction"].append(traj.direction_at(t[k])), rows["n"].append(1)
        rows["label"].append(f"frame {int(k)} VIO (moving)")
    if not rows["t"]:
        raise FusionError("the VIO result has no supported pose at the stops: nothing to calibrate from")
    n = len(rows["t"])
    obs = PoseObservations(np.array(rows["t"]), np.full(n, -1), np.stack(rows["T"]), np.stack(rows["cov"]),
                           np.array(rows["stop"]), np.stack(rows["q"]), np.stack(rows["direction"]),
                           np.array(rows["n"]), labels=rows["label"])
    report = FrontendReport(stops.tolist(), len(stops), len(np.unique(obs.stop[obs.stop >= 0])),
                            int(ok.sum()), int(len(moving)), int(len(moving)), 0, 0, without, float("nan"), [],
                            inputs.detection_seconds)
    return obs, traj, report


# --------------------------------------------------------------------------- IMU: the vertical


@dataclass
class Levelling:
    """Gravity in the boards' frame from the accelerometer at the stops."""

    up: np.ndarray  # (3,) unit vector "up" in the log's board frame
    R_level: np.ndarray  # rotation of the log's frame into the levelled frame (up -> +z)
    accel_bias: np.ndarray  # (3,) IMU frame, m/s^2
    tilt_deg: float  # angle between the log frame's z and the vertical
    std_deg: float
    residual_rms: float  # m/s^2
    rejected_stops: list
    n_stops: int
    note: str = ""
    bias_jump: dict | None = None  # {"at_s", "step_m_s2"} when the accelerometer's bias jumped

    def as_dict(self) -> dict:
        return {"up_in_board_frame": self.up.tolist(), "tilt_of_board_frame_deg": self.tilt_deg,
                "tilt_std_deg": self.std_deg, "accel_bias_m_s2": self.accel_bias.tolist(),
                "bias_model": "constant + linear drift over the run" + (" + a step" if self.bias_jump else ""),
                "bias_jump": self.bias_jump, "residual_rms_m_s2": self.residual_rms, "stops": self.n_stops,
                "rejected_stops": self.rejected_stops, "note": self.note}


def _rotation_onto_z(u: np.ndarray) -> np.ndarray:
    u = u / np.linalg.norm(u)
    axis = np.cross(u, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(u[2])
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return rotvec_to_matrix(axis / s * np.arctan2(s, c))


def level_from_imu(inputs: FusionInputs, obs: PoseObservations, stop_ranges: np.ndarray, gravity: float = 9.81,
                   threshold: float = 6.0) -> Levelling | None:
    """The vertical in the boards' frame and the accelerometer bias, by robust linear least squares
    over the stops: a_k = R_imu_world,k (g up) + b, the IMU attitude from the stop's camera pose and
    the camera-IMU extrinsic. Stops whose residual exceeds `threshold` robust sigmas (a bias jump, a
    bump) are rejected and listed."""
    if inputs.imu_t is None or inputs.imu_accel is None or len(inputs.imu_t) == 0:
        return None
    stops = obs.stop >= 0
    if stops.sum() < 3:
        return None
    sub = obs.subset(stops)
    # one attitude per stop (the first board in view), the mean accelerometer over the stop
    first = {}
    for i, s in enumerate(sub.stop):
        first.setdefault(int(s), i)
    idx = np.array(list(first.values()))
    boards = np.stack([b.T_world_board for b in inputs.boards])
    T_wc = boards[sub.board[idx]] @ sub.T_board_cam[idx]
    R_wi = T_wc[:, :3, :3] @ invert_transform(inputs.T_imu_cam)[:3, :3]
    a_mean, keep = [], []
    for n, i in enumerate(idx):
        s_ = int(sub.stop[i])
        a, b = stop_ranges[s_] if s_ < len(stop_ranges) else (sub.t[i] - 0.1, sub.t[i] + 0.1)
        m = (inputs.imu_t >= a + 0.05) & (inputs.imu_t <= b - 0.05)
        if m.sum() >= 5:
            a_mean.append(inputs.imu_accel[m].mean(axis=0))
            keep.append(n)
    if len(keep) < 3:
        return None
    a_mean = np.array(a_mean)
    R = R_wi[keep]
    stop_ids = [int(sub.stop[idx[n]]) for n in keep]
    t_stop = np.array([float(np.mean(stop_ranges[s])) if s < len(stop_ranges) else 0.0 for s in stop_ids])
    order = np.argsort(t_stop)
    R, a_mean, t_stop = R[order], a_mean[order], t_stop[order]
    stop_ids = [stop_ids[k] for k in order]
    m = len(t_stop)
    tau = (t_stop - t_stop.mean()) / max(np.ptp(t_stop), 1.0)

    def design(split: int | None):
        """a_k = R_k^T v + b + tau_k b' (+ [k >= split] jump): linear in (v, b, b', jump)."""
        cols = [np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), tau[:, None, None] * np.eye(3)]
        if split is not None:
            cols.append((np.arange(m) >= split)[:, None, None] * np.eye(3))
        return np.concatenate(cols, axis=2).reshape(-1, 3 * len(cols))

    y = a_mean.reshape(-1)

    def robust_fit(A):
        w = np.ones(m)
        for _ in range(10):
            sw = np.repeat(np.sqrt(w), 3)
            x, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
            e = np.linalg.norm((A @ x - y).reshape(-1, 3), axis=1)
            scale = robust_scale(e, 3, floor=1e-6)  # accelerometer residuals: 3-vectors
            w_new = huber_weight(e, 3.0 * scale)
            if np.allclose(w_new, w):
                break
            w = w_new
        bad = e / scale > threshold
        sw = np.repeat((~bad).astype(float), 3)
        x, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
        e = np.linalg.norm((A @ x - y).reshape(-1, 3), axis=1)
        return x, e, bad, sw

    x, e, bad, sw = robust_fit(design(None))
    jump = None
    note = ""
    if m >= 10:
        # a bias jump: the split of the stops (in time) that explains the accelerometer best
        rss0 = float(np.sum(np.where(bad, 0.0, e) ** 2))
        best = None
        for k in range(3, m - 2):
            A = design(k)
            xk, *_ = np.linalg.lstsq(A, y, rcond=None)
            rss = float(np.sum((A @ xk - y) ** 2))
            if best is None or rss < best[0]:
                best = (rss, k, xk)
        rss1, k, xk = best
        sigma1 = np.sqrt(rss1 / max(3 * m - 12, 1))
        step = xk[9:12]
        if rss1 < 0.25 * rss0 and np.linalg.norm(step) > 8.0 * sigma1:
            x, e, bad, sw = robust_fit(design(k))
            jump = {"at_s": float(0.5 * (t_stop[k - 1] + t_stop[k])), "step_m_s2": [float(v) for v in step]}
            note = (f"accelerometer bias jump of {np.linalg.norm(step):.3f} m/s^2 between the stops at "
                    f"{t_stop[k - 1]:.1f} s and {t_stop[k]:.1f} s: modelled as a step")
    good = ~bad
    A = design(None if jump is None else k)
    v, bias = x[:3], x[3:6]
    up = v / np.linalg.norm(v)
    dof = max(3 * int(good.sum()) - A.shape[1], 1)
    s2 = float(np.sum(e[good] ** 2) / dof)
    cov = s2 * np.linalg.pinv((A * sw[:, None]).T @ (A * sw[:, None]))[:3, :3] / np.linalg.norm(v) ** 2
    std = float(np.degrees(np.sqrt(max(np.trace(cov) - up @ cov @ up, 0.0))))
    if abs(np.linalg.norm(v) - gravity) > 0.05 * gravity:
        note = (note + "; " if note else "") + \
            f"gravity magnitude {np.linalg.norm(v):.3f} m/s^2 is off {gravity} (accelerometer scale?)"
    rejected = [stop_ids[n] for n in np.nonzero(bad)[0]]
    return Levelling(up, _rotation_onto_z(up), bias, float(np.degrees(np.arccos(np.clip(up[2], -1, 1)))), std,
                     float(np.sqrt(np.mean(e[good] ** 2))), rejected, int(good.sum()), note, jump)


# --------------------------------------------------------------------------- the fused trajectory


def fuse_poses(T_a: np.ndarray, cov_a: np.ndarray, T_b: np.ndarray, cov_b: np.ndarray):
    """Information-weighted combination of two estimates of the same poses (N, 4, 4) with their
    covariances (N, 6, 6) of [position, world rotation vector]: (T, cov)."""
    d = pose_residual(T_b, T_a)  # b relative to a, world frame
    Wa, Wb = np.linalg.inv(cov_a), np.linalg.inv(cov_b)
    cov = np.linalg.inv(Wa + Wb)
    delta = np.einsum("nij,njk,nk->ni", cov, Wb, d)
    T = T_a.copy()
    T[:, :3, 3] += delta[:, :3]
    T[:, :3, :3] = rotvec_to_matrix(delta[:, 3:]) @ T_a[:, :3, :3]
    return T, cov


def model_pose_covariance(calib: CameraCalibration, q: np.ndarray,
                          direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The calibrated model's camera poses (N, 4, 4) and their covariance (N, 6, 6): the parameters'
    covariance propagated, plus what the model cannot know (the visit's repeatability and the
    camera floor of the stops, scaled up when the stops' residuals say they are larger)."""
    params = [p for p in calib.params if p.group not in ("board", "time")]
    keep = [k for k, p in enumerate(calib.params) if p.group not in ("board", "time")]
    T, J = camera_pose_jacobian(calib.state, q, direction, params)
    C = calib.solve.covariance[np.ix_(keep, keep)]
    cov = np.einsum("nip,pq,njq->nij", J, C, J)
    obs, s = calib.obs, calib.solve
    at_stop = (obs.stop >= 0) & ~s.outliers
    if at_stop.any():
        W = FusionProblem(obs.subset(at_stop), None, [], calib.state).information(calib.state)
        d = _mahalanobis(s.residuals[at_stop], W)
        vf = float(np.sum(d ** 2) / max(6 * at_stop.sum() - len(calib.params), 1))
        floor = obs.floor[at_stop][0] * np.sqrt(max(vf, 1.0))
    else:
        floor = obs.floor[0]
    return T, cov + np.diag(floor ** 2)[None]


@dataclass
class FusedTrajectory:
    t: np.ndarray  # (N,) s on the encoder / IMU clock (camera stamp - time offset), from the log's t0
    T_cam_fused: np.ndarray
    cov_fused: np.ndarray
    T_cam_model: np.ndarray
    cov_model: np.ndarray
    T_cam_camera: np.ndarray  # NaN where the camera has no pose
    cov_camera: np.ndarray
    has_camera: np.ndarray
    camera_source: str
    T_tool_fused: np.ndarray
    gated: np.ndarray | None = None  # camera poses left out (far off the model)
    camera_scale: dict | None = None  # factor on the camera's covariance from the consistency check


def fused_trajectory(calib: CameraCalibration, inputs: FusionInputs, traj: JointTrajectory, stop_ranges: np.ndarray,
                     R_level: np.ndarray, vio=None) -> FusedTrajectory:
    """The fused camera (and tool) pose at every frame of the run, in the log's board frame: the
    calibrated model's prediction from the encoders combined with the camera's own pose by their
    covariances. The camera's pose: the VIO's (a compensation.vio VioResult, world = the boards'
    frame, when given), else the boards' PnP (the stop average over the dwell at the stops, single
    frames while moving)."""
    state = calib.state
    L = np.eye(4)
    L[:3, :3] = R_level
    L_inv = invert_transform(L)
    t_stamp = np.asarray(inputs.t_frames, dtype=float)
    t = t_stamp - state.time_offset
    N = len(t)
    q, _ = traj.at(t)
    direction = traj.direction_at(t)
    moving = np.ones(N, bool)
    for a, b in stop_ranges:
        moving &= ~((t >= a) & (t <= b))
    T_m, cov_m = model_pose_covariance(calib, q, direction)
    T_c = np.full((N, 4, 4), np.nan)
    cov_c = np.full((N, 6, 6), np.nan)
    if vio is not None:  # the VIO's arrays follow the log's frames
        source = "VIO (compensation.vio.estimator.run_vio)"
        Tv = np.asarray(vio.T_world_cam, dtype=float)
        ok = np.all(np.isfinite(Tv.reshape(len(Tv), -1)), axis=1)
        if hasattr(vio, "supported"):
            ok &= np.asarray(vio.supported, dtype=bool)
        if len(Tv) != N:
            raise FusionError(f"the VIO result has {len(Tv)} frames, the log {N}")
        T_c[ok] = L @ Tv[ok]
        cov_c[ok] = _rotate_cov(np.asarray(vio.cov_pose, dtype=float)[ok],
                                np.broadcast_to(R_level, (int(ok.sum()), 3, 3)))
    else:
        source = "board PnP (the stop average over the dwell at the stops, single frames while moving)"
        obs = calib.obs
        Tw = FusionProblem(obs, None, [], state).measured_world(state)
        # the camera's own uncertainty and its systematic floor (not the repeatability: the camera
        # sees where the tool really is at this visit; that is the model's missing part)
        Tb = np.where((obs.board >= 0)[:, None, None], state.boards[np.clip(obs.board, 0, None)], np.eye(4))
        cf = calib.options.camera_floor if calib.options is not None else (0.0, 0.0)
        cov_w = _rotate_cov(obs.cov, Tb[:, :3, :3]) + np.diag([cf[0] ** 2] * 3 + [cf[1] ** 2] * 3)
        for i in range(len(obs)):
            if obs.stop[i] >= 0:
                a, b = stop_ranges[obs.stop[i]]
                sel = np.nonzero((t >= a) & (t <= b))[0]
            else:
                sel = np.array([int(np.argmin(np.abs(t_stamp - obs.t[i])))])
            for j in sel:
                if np.isnan(T_c[j, 0, 0]):
                    T_c[j], cov_c[j] = Tw[i], cov_w[i]
                else:  # several boards in view: combine them
                    Tj, cj = fuse_poses(T_c[j][None], cov_c[j][None], Tw[i][None], cov_w[i][None])
                    T_c[j], cov_c[j] = Tj[0], cj[0]
    has = ~np.isnan(T_c[:, 0, 0])
    # consistency of the two inputs, stops and moving frames apart: where the camera's poses scatter
    # about the model more than the two covariances say, the camera's covariance is scaled up (the
    # model's comes from the calibration and is kept); never down, because on the calibration run's
    # own stops the model was fitted to these very poses and agrees with them too well. A camera pose
    # far off the model (6 sigmas) is not used: the model alone stands there.
    gated = np.zeros(N, bool)
    scales = {}
    for name, part in (("stops", ~moving), ("moving", moving)):
        m = has & part
        if m.sum() < 5:
            continue
        d = _mahalanobis(pose_residual(T_c[m], T_m[m]), np.linalg.inv(cov_c[m] + cov_m[m]))
        k = robust_scale(d, 6, floor=1.0)
        cov_c[m] *= k * k
        scales[name] = k
        bad = np.zeros(N, bool)
        bad[np.nonzero(m)[0]] = d / k > 6.0
        gated |= bad
    use = has & ~gated
    T_f, cov_f = T_m.copy(), cov_m.copy()
    if use.any():
        T_f[use], cov_f[use] = fuse_poses(T_m[use], cov_m[use], T_c[use], cov_c[use])
    R_back = np.broadcast_to(R_level.T, (N, 3, 3))
    T_c_log = np.full_like(T_c, np.nan)
    cov_c_log = np.full_like(cov_c, np.nan)
    if has.any():
        T_c_log[has] = L_inv @ T_c[has]
        cov_c_log[has] = _rotate_cov(cov_c[has], R_back[has])
    M = invert_transform(state.T_flange_cam) @ state.model.robot.tool
    T_f_log = L_inv @ T_f
    return FusedTrajectory(t, T_f_log, _rotate_cov(cov_f, R_back), L_inv @ T_m, _rotate_cov(cov_m, R_back),
                           T_c_log, cov_c_log, has, source, T_f_log @ M, gated, scales)


# --------------------------------------------------------------------------- the whole fusion


@dataclass
class FusionResult:
    robot: Robot  # the calibrated model (model.yaml)
    calibration: CameraCalibration
    levelling: Levelling | None
    frontend: FrontendReport
    trajectory: FusedTrajectory | None
    faults: list
    summary: dict
    R_level: np.ndarray

    def residual_table(self) -> dict:
        """Columns of residuals.csv: one row per camera observation (model - measured camera pose)."""
        s, obs = self.calibration.solve, self.calibration.obs
        r = s.residuals
        return {"observation": obs.labels, "stop": obs.stop, "board": obs.board, "t_s": obs.t,
                "dx_mm": r[:, 0] * 1e3, "dy_mm": r[:, 1] * 1e3, "dz_mm": r[:, 2] * 1e3,
                "drx_arcsec": r[:, 3] / ARCSEC, "dry_arcsec": r[:, 4] / ARCSEC, "drz_arcsec": r[:, 5] / ARCSEC,
                "position_mm": np.linalg.norm(r[:, :3], axis=1) * 1e3, "normalised": s.normalised,
                "outlier": s.outliers.astype(int)}


class _FitView:
    """What compensation.calibration.identification.parameter_table reads of a fit."""

    def __init__(self, state: ModelState, params: list[Param], std: np.ndarray):
        self.state, self.params, self.std = state, params, std


def _pose_dict(T: np.ndarray) -> dict:
    from robots.transforms import transform_to_xyz_rpy  # noqa: PLC0415
    xyz, rpy = transform_to_xyz_rpy(T)
    return {"xyz_mm": [float(v) for v in xyz * 1e3], "rpy_deg": [float(v) for v in np.degrees(rpy)]}


def nuisance_report(calib: CameraCalibration) -> dict:
    """The hand-eye, the board -> base transform, the time offset and the boards, with their std."""
    s = calib.solve
    std = dict(zip([p.name for p in calib.params], s.std))
    state = calib.state
    n = state.model.robot.n_joints
    out = {
        "T_flange_cam": {**_pose_dict(state.T_flange_cam),
                         "std_mm": [1e3 * std.get(f"handeye_t{a}", np.nan) for a in "xyz"],
                         "std_arcsec": [std.get(f"handeye_r{a}", np.nan) / ARCSEC for a in "xyz"],
                         "chart": "translation along the flange axes; rotation about the camera axes"},
        "T_world_base": {**_pose_dict(state.model.robot.base),
                         "std_mm": [1e3 * std.get(f"base_t{a}", np.nan) for a in "xyz"],
                         "std_arcsec": [std.get(f"base_r{a}", np.nan) / ARCSEC for a in "xyz"],
                         "frame": "the boards' frame levelled by the IMU (z up)",
                         "chart": "translation along, rotation about the world axes (through the base origin)"},
        "time_offset": {"value_ms": state.time_offset * 1e3,
                        "std_ms": std["time_offset"] * 1e3 if "time_offset" in std else None,
                        "estimated": "time_offset" in std,
                        "convention": "camera stamp = encoder (IMU) time + offset"},
    }
    boards = {}
    for j in range(1, len(state.boards)):
        if f"board{j}_tx" in std:
            boards[str(j)] = {**_pose_dict(state.boards[j]),
                              "shift_mm": [float(v) for v in
                                           (state.boards[j][:3, 3] - calib.start.boards[j][:3, 3]) * 1e3],
                              "std_mm": [1e3 * std[f"board{j}_t{a}"] for a in "xyz"],
                              "std_arcsec": [std[f"board{j}_r{a}"] / ARCSEC for a in "xyz"]}
    if boards:
        out["boards"] = boards
    if "focal_scale" in std:
        out["focal_scale"] = {"value": float(state.focal), "std": float(std["focal_scale"]),
                              "meaning": "relative correction of the camera's board distances (depth x (1 + value)): "
                                         "the calibration's focal-length error seen by the robot's geometry"}
    del n
    return out


def fuse(robot: Robot, inputs: FusionInputs, options: FusionOptions | None = None,
         settings: FrontendSettings | None = None, vio=None, trajectory: bool = True,
         camera: str = "boards") -> FusionResult:
    """Camera + IMU + encoders -> a calibrated robot model, its nuisances and the fused trajectory.

    camera: where the program's camera poses come from: "boards" (the tags' corners of the
    frames, per-board PnP, averaged at the stops: the default) or "vio" (the VIO's poses, averaged
    at the stops). vio: a VIO result; with it the fused trajectory combines the model with the
    VIO's poses."""
    from compensation.calibration.identification import parameter_table  # noqa: PLC0415
    options = options or FusionOptions()
    settings = settings or FrontendSettings()
    say = options.progress or (lambda _m: None)
    t0 = time.perf_counter()
    if camera == "vio":
        if vio is None:
            raise FusionError("camera='vio' needs a VIO result (compensation.vio.estimator.run_vio)")
        obs, traj, report = observations_from_vio(vio, inputs, settings)
    elif camera == "boards":
        obs, traj, report = observations_from_inputs(inputs, settings)
    else:
        raise FusionError(f"camera must be boards or vio, got {camera!r}")
    stop_ranges = np.array(report.stop_intervals).reshape(-1, 2)
    t_front = time.perf_counter() - t0
    say(f"front end: {report.stops_used} of {report.stops} stops with a board in view, {report.moving_used} moving "
        f"frame poses; {report.tags_rejected} tags rejected; corner scatter {report.corner_scatter_px:.3f} px "
        f"({t_front:.1f} s)")
    lev = level_from_imu(inputs, obs, stop_ranges)
    R_level = lev.R_level if lev is not None else np.eye(3)
    if lev is not None:
        say(f"IMU: the boards' frame is tilted {lev.tilt_deg:.4f} deg from the vertical (std {lev.std_deg:.4f}); "
            f"accelerometer bias {np.round(lev.accel_bias, 4).tolist()} m/s^2")
    L = np.eye(4)
    L[:3, :3] = R_level
    boards = np.stack([L @ b.T_world_board for b in inputs.boards])
    obs_l = obs
    if (obs.board < 0).any():  # poses in the world frame itself (VIO) move with the levelling
        obs_l = obs.subset(np.arange(len(obs)))
        w = obs_l.board < 0
        obs_l.T_board_cam[w] = L @ obs_l.T_board_cam[w]
        obs_l.cov[w] = _rotate_cov(obs_l.cov[w], np.broadcast_to(R_level, (int(w.sum()), 3, 3)))
    t1 = time.perf_counter()
    calib = calibrate_from_camera(robot, obs_l, traj, boards, options)
    solve_seconds = time.perf_counter() - t1
    say(f"solve: {solve_seconds:.1f} s")
    fused = fused_trajectory(calib, inputs, traj, stop_ranges, R_level, vio) if trajectory else None

    # the model
    state = calib.state
    dummy = Measurements(np.zeros((1, robot.n_joints)), np.zeros((1, 3)))
    model = calibrated_robot(state.model, dummy, calib.layers)
    nuis = nuisance_report(calib)
    model.hand_eye = state.T_flange_cam.copy()  # its own key of the schema (robots.description.hand_eye_of)
    model.extras["calibration"] = {
        "method": "camera + IMU fusion (compensate fuse)", "terms": list(calib.layers),
        "frame": "base in the boards' frame levelled by the IMU; register it to a tracker with "
                 "`compensate calibrate --model model.yaml --measurements M.csv --only base,tool` (10 poses)",
        "tool": "the description's tool point (the camera does not see it)",
        "camera": {"hand_eye": "the model's hand_eye key", "time_offset_ms": float(state.time_offset * 1e3),
                   "time_offset_convention": "camera stamp = encoder (IMU) time + offset"},
        "stops": int(report.stops_used),
        "date": __import__("datetime").datetime.now().isoformat(timespec="seconds"),
    }
    with_nominal(model, robot)

    # faults and notes
    faults = []
    if inputs.unreadable:
        u = inputs.unreadable
        faults.append({"kind": "unreadable frames skipped (missing, empty, truncated or corrupt images)",
                       "count": len(u), "first": f"{u[0]['file']}: {u[0]['reason']}",
                       "frames": [int(x["frame"]) for x in u[:50]]})
    if inputs.converted:
        c = inputs.converted
        faults.append({"kind": f"{c[0]['kind']} frames converted to 8-bit grey", "count": len(c),
                       "first": c[0]["file"]})
    for s in report.stops_without_boards:
        a, b = stop_ranges[s]
        faults.append({"kind": "stop without a board in view", "stop": int(s), "from_s": float(a), "to_s": float(b)})
    for st in report.no_tag_stretches:
        over = [int(s) for s, (a, b) in enumerate(stop_ranges) if a <= st["to_s"] and b >= st["from_s"]]
        if over:  # while moving, the camera may just look away from the boards
            faults.append({"kind": "frames without any tag at a stop", **st, "stops": over})
    if report.tags_rejected:
        faults.append({"kind": "tags rejected (corners off the board's fit: a wrongly identified tag?)",
                       "count": int(report.tags_rejected)})
    if report.frames_rejected_at_stops:
        faults.append({"kind": "tag views rejected at the stops (corners off the tag's median over the dwell: a "
                               "wrongly identified tag?)", "count": int(report.frames_rejected_at_stops)})
    for i in np.nonzero(calib.solve.outliers & (calib.obs.stop >= 0))[0]:
        faults.append({"kind": "stop observation rejected by the program (robust sigmas above the threshold)",
                       "observation": calib.obs.labels[i], "normalised": float(calib.solve.normalised[i])})
    n_mov = int((calib.solve.outliers & (calib.obs.stop < 0)).sum())
    if n_mov:
        faults.append({"kind": "moving-frame observations rejected by the program (robust sigmas above the threshold)",
                       "count": n_mov, "of": int((calib.obs.stop < 0).sum())})
    if lev is not None and lev.bias_jump is not None:
        faults.append({"kind": "accelerometer bias jump (levelling models it as a step)", **lev.bias_jump})
    if lev is not None and lev.rejected_stops:
        t_rej = [float(np.mean(stop_ranges[s])) for s in lev.rejected_stops]
        faults.append({"kind": "accelerometer off the gravity fit at some stops (IMU bias jump?)",
                       "stops": lev.rejected_stops, "from_s": min(t_rej), "to_s": max(t_rej)})
    if vio is not None and hasattr(vio, "flag_bits"):
        bits = np.asarray(vio.flag_bits)
        if np.any(bits):
            faults.append({"kind": "VIO flags", "frames_flagged": int(np.count_nonzero(bits))})

    robot_rows = [k for k, p in enumerate(calib.params) if p.group not in ("handeye", "time", "board", "focal")]
    fit_view = _FitView(state.model, [calib.params[k] for k in robot_rows], calib.solve.std[robot_rows])
    parameters = parameter_table(fit_view, calib.start.model)
    inl = ~calib.solve.outliers
    r = calib.solve.residuals
    stop_rows = inl & (calib.obs.stop >= 0)
    mov_rows = inl & (calib.obs.stop < 0)
    T_pred = camera_poses(state, *FusionProblem(calib.obs, traj, [], state).joint_angles(state)[::2])
    T_meas = FusionProblem(calib.obs, traj, [], state).measured_world(state)
    tool_err = tool_point_errors(state, T_pred, T_meas)
    ident = calib.identifiability
    summary = {
        "robot": robot.name,
        "log": inputs.root,
        "run": {"duration_s": float(inputs.t_joints[-1] - inputs.t_joints[0]),
                "duration_min": float(inputs.t_joints[-1] - inputs.t_joints[0]) / 60.0,
                "stops": int(report.stops), "stops_used": int(report.stops_used),
                "frames": int(len(inputs.t_frames)), "frames_detected": int(len(inputs.detections)),
                "moving_frame_poses": int(report.moving_used)},
        "terms": {"requested": list(options.layers or LAYERS), "kept": list(calib.layers)},
        "layers": calib.layer_report,
        "parameters": parameters,
        "nuisances": nuis,
        "dropped": calib.dropped,
        "identifiability": {"n_parameters": len(calib.params), "rank": ident.rank,
                            "condition_number": ident.condition_number, "observability_O1": ident.observability},
        "residuals": {
            "stops_position": error_statistics(np.linalg.norm(r[stop_rows, :3], axis=1)),
            "stops_rotation_arcsec_rms": float(np.sqrt(np.mean(np.sum(r[stop_rows, 3:] ** 2, axis=1))) / ARCSEC)
            if stop_rows.any() else None,
            "stops_tool_point": error_statistics(tool_err[stop_rows]),
            "moving_position": error_statistics(np.linalg.norm(r[mov_rows, :3], axis=1)),
            "variance_factor": calib.solve.variance_factor,
        },
        "levelling": lev.as_dict() if lev is not None else None,
        "frontend": report.as_dict(),
        "camera_observations": "VIO poses (compensation.vio), stop averages and moving frames" if camera == "vio"
        else "per-board PnP of the tags' corners (compensation.vision.handeye.board_pose), corners averaged over "
             "each dwell, single frames while moving",
        "solver": {"program": "pydrake MathematicalProgram: the linearised costs (QuadraticCost) and the parameter "
                              "bounds (BoundingBoxConstraint), updated at every Gauss-Newton/LM iteration",
                   "qp_solver": calib.solve.solver, "iterations": calib.solve.iterations,
                   "solve_seconds": solve_seconds, "final_solve_seconds": calib.solve.seconds,
                   "frontend_seconds": t_front, "detection_seconds": inputs.detection_seconds},
        "faults": faults,
        "notes": calib.notes + ([lev.note] if lev is not None and lev.note else []),
    }
    return FusionResult(model, calib, lev, report, fused, faults, summary, R_level)
