"""The fusion's state and measurement model: what the program estimates and how it predicts a
camera pose.

The state (``FusionState``): the robot model (compensation.calibration.model.ModelState, its base
the levelled board frame -> robot base), the hand-eye T_flange_cam, the encoder -> camera time
offset, the boards' poses and a relative focal (depth) correction. The decision variables are
compensation.calibration.model.Param rows: the robot's calibration layers and base, then the
nuisances of ``nuisance_parameters`` (groups handeye, time, board, focal) and the camera's warm-up drift
(``drift_parameters``, group drift: fx = fy and the principal point linear in time over the run, px;
``CameraDrift`` says how it enters the measured poses, compensation.fusion.solve.FusionProblem) and each board's print
scale (``board_scale_parameters``, group board_scale: a board printed 1 + s times its drawn size puts the camera's
PnP position in its frame at 1 / (1 + s) of the true one). They live in a local
chart around the current estimate: ``apply_fusion_step`` composes rotation-vector perturbations
onto the current frames, so every rotation stays a rotation. Each has a prior (``prior_sigma``:
robots.priors.ParameterPriors, shared with the tracker calibration; FusionOptions.priors
overrides them: DH tolerances, reducer data sheets, the camera mount drawing, the clock offset,
a board survey) and physical bounds (``parameter_bounds``: compliance and backlash not negative,
DH deviations within a few data-sheet sigmas, the time offset within +-50 ms).

The model: ``camera_poses`` / ``camera_pose_jacobian`` give the model's camera poses in the world
T_world_base F(q) T_flange_cam and their analytic Jacobian (robots.kinematics.
identification_jacobian chained through the hand-eye; the time offset through the joint
velocity); ``pose_residual`` is the program's residual [p_pred - p_meas, rotvec(R_pred R_meas^T)].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.description import Robot
from robots.error_model import ARCSEC, gravity_torques
from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.kinematics import geometric_jacobian, identification_jacobian, link_frames
from robots.transforms import invert_transform, matrix_to_rotvec, rotvec_to_matrix

from compensation.calibration.model import DEG, ModelState, Param, apply_step, initial_state, model_parameter_columns
from compensation.io.measurements import Measurements

# physical bounds on the deviations from nominal (bounding-box constraints)
BOUNDS = {
    "length": (-3e-3, 3e-3), "angle": (-0.5 * DEG, 0.5 * DEG), "beta": (-0.5 * DEG, 0.5 * DEG),
    "compliance": (0.0, 1e-5), "gear": (-5 * 60 * ARCSEC, 5 * 60 * ARCSEC), "backlash": (0.0, 0.05 * DEG),
    "time": (-0.05, 0.05), "handeye_length": (-0.05, 0.05), "board_scale": (-0.01, 0.01),
}

NUISANCE_GROUPS = ("handeye", "time", "board", "focal", "drift", "board_scale")  # the decision variables that are not
# the robot's


@dataclass
class FusionState:
    """The estimate: the robot model (its base = board world -> robot base, in the levelled
    board frame), the hand-eye, the time offset and the boards' poses."""

    model: ModelState
    T_flange_cam: np.ndarray
    time_offset: float
    boards: np.ndarray  # (B, 4, 4) T_world_board
    focal: float = 0.0  # relative depth correction of the camera's board poses (FusionOptions.estimate_focal)
    drift: np.ndarray | None = None  # (3,) px over the run: focal length (fx = fy), cx, cy (layer "drift")
    drift_model: "CameraDrift | None" = None  # how the drift enters (None: no drift in this program)
    board_scale: np.ndarray | None = None  # (B,) each board's print scale - 1 (layer "board_scale"; None: as drawn)

    def copy(self) -> "FusionState":
        return FusionState(self.model.copy(), self.T_flange_cam.copy(), float(self.time_offset), self.boards.copy(),
                           float(self.focal), None if self.drift is None else self.drift.copy(), self.drift_model,
                           None if self.board_scale is None else self.board_scale.copy())

    def drift_px(self) -> np.ndarray:
        return np.zeros(3) if self.drift is None else self.drift

    def scales(self) -> np.ndarray:
        """(B,) each board's print scale - 1 (zeros: the boards as drawn)."""
        return np.zeros(len(self.boards)) if self.board_scale is None else self.board_scale


@dataclass(frozen=True)
class CameraDrift:
    """The camera's warm-up drift as the program sees it (issue 13): the focal length (fx and fy
    together) and the principal point move linearly with time over the run, by ``FusionState.drift``
    px from ``t0`` to ``t1`` (the run's first and last camera stamps). focal_px: the camera's fx,
    which turns pixels into a relative depth scale and a rotation of the camera about its centre;
    prior_px: the a-priori 1-sigma of each drift over a run (FusionOptions.drift_prior_px)."""

    focal_px: float
    t0: float
    t1: float
    prior_px: float

    def fraction(self, t: np.ndarray) -> np.ndarray:
        """(N,) how far through the run each stamp is (0 at t0, 1 at t1)."""
        return (np.asarray(t, dtype=float) - self.t0) / max(self.t1 - self.t0, 1e-9)


def drift_parameters() -> list[Param]:
    """The drift layer's decision variables (group drift): px over the run of fx = fy, cx, cy."""
    return [Param(f"drift_{a}", "drift", "drift", k, "drift", 1e6) for k, a in enumerate(("focal", "cx", "cy"))]


def board_scale_parameters(n_boards: int) -> list[Param]:
    """The print-scale layer's decision variables (group board_scale): each board's scale - 1, the first's too
    (the metric scale then rests on the robot's nominal geometry and its priors)."""
    return [Param(f"board{j}_scale", "board_scale", "boards", j, "scale", 1e6) for j in range(n_boards)]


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
    if p.group == "gear_high":  # each higher harmonic term: the reducer data sheet's size, as orders 1 and 2
        return priors.gear
    if p.group == "handeye":
        return priors.handeye_length if p.kind == "length" else priors.handeye_angle
    if p.group == "time":
        return priors.time
    if p.group == "board":
        return priors.board_length if p.kind == "length" else priors.board_angle
    if p.group == "focal":
        return priors.focal
    if p.group == "board_scale":
        return priors.board_scale
    return np.inf  # the base: no prior (anywhere in the board frame)


def parameter_bounds(p: Param) -> tuple[float, float]:
    if p.group == "joint":
        return BOUNDS["beta" if p.name.startswith("beta") else p.kind]
    if p.group in ("compliance", "gear", "backlash", "time"):
        return BOUNDS[p.group]
    if p.group == "gear_high":
        return BOUNDS["gear"]
    if p.group == "board_scale":
        return BOUNDS["board_scale"]
    if p.group == "handeye" and p.kind == "length":
        return BOUNDS["handeye_length"]
    return (-np.inf, np.inf)


def apply_fusion_step(state: FusionState, params: list[Param], step: np.ndarray) -> FusionState:
    """The state with a step of the local chart applied (rotations composed, so they stay rotations)."""
    out = state.copy()
    robot_idx = [k for k, p in enumerate(params) if p.group not in NUISANCE_GROUPS]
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
        elif p.group == "drift":
            out.drift = out.drift_px().copy()
            out.drift[p.index] += d
        elif p.group == "board_scale":
            out.board_scale = out.scales().copy()
            out.board_scale[p.index] += d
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


def model_state(robot: Robot) -> ModelState:
    """The calibration's model state of a description (its geometry and error terms, tool point as is)."""
    n = robot.n_joints
    return initial_state(robot, Measurements(np.zeros((1, n)), np.zeros((1, 3))))


def backlash_widths(model: ModelState) -> np.ndarray:
    """The backlash widths (n,) of a calibration model state, rad."""
    b = getattr(model.terms, "backlash", None)
    if b is None:
        b = getattr(model, "backlash", None)
    return np.zeros(model.robot.n_joints) if b is None else b


def _effective(model: ModelState, q: np.ndarray, direction: np.ndarray, need_tau: bool, high: bool = False):
    """(effective angles, gear basis (high: with the higher harmonics' columns), gravity torques or None)."""
    tau = gravity_torques(model.robot, q) if need_tau and (model.robot.has_masses or model.robot.payload_mass > 0) \
        else None
    data = Measurements(q, np.zeros((len(q), 3)), direction=direction)
    q_eff, basis = model.effective_angles(data, tau, high=high)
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
    q_eff, basis, tau = _effective(model, q, direction, need, high=any(p.group == "gear_high" for p in params))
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


def rotate_covariance(cov: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Covariance of [p, theta] given in a frame rotated by R (N, 3, 3) into the world."""
    B = np.zeros((len(R), 6, 6))
    B[:, :3, :3] = R
    B[:, 3:, 3:] = R
    return B @ cov @ np.swapaxes(B, 1, 2)


def tool_point_errors(state: FusionState, T_pred: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """Position error (N,) m of the model's tool point implied by predicted vs measured camera poses."""
    M = invert_transform(state.T_flange_cam) @ state.model.robot.tool
    return np.linalg.norm((T_pred @ M)[:, :3, 3] - (T_meas @ M)[:, :3, 3], axis=1)
