"""The program's decision variables: which robot parameters camera poses can identify.

The candidates are the calibration layers of compensation.calibration (FUSION_LAYERS: geometric DH
deviations with Hayati beta, joint compliance under gravity, gear harmonics of orders 1-2 and
3-4, backlash) and the base (the board -> robot base transform), never the tool point (the camera
does not see it), then the nuisances (hand-eye, time offset, free boards, focal; the drift and
the boards' print scale are added by compensation.fusion.calibration). The same identifiability analysis as the
tracker calibration (compensation.calibration.identification.analyse_identifiability: pivoted QR
with "absorbed by" explanations) runs twice: on random configurations (what camera poses can
separate at all) and on the observed configurations weighted by their noise (what these data
separate). ``information_blocks`` gives the pose planner (compensation.fusion.board_poses) the
same Jacobian rows.
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.priors import DEFAULT_PRIORS, ParameterPriors

from compensation.calibration.identification import analyse_identifiability
from compensation.calibration.model import FUSION_LAYERS as LAYERS  # the fusion's candidate layers
from compensation.calibration.model import Param, candidate_parameters
from compensation.fusion.model import FusionState, camera_pose_jacobian, model_state, nuisance_parameters, prior_sigma
from compensation.fusion.observations import PoseObservations
from compensation.fusion.solve import FusionProblem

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


def structural_camera_identifiability(robot: Robot, T_flange_cam: np.ndarray, params: list[Param],
                                      tolerance: float = 1e-6, n_samples: int = 120, seed: int = 7):
    """Which of params camera poses separate on random configurations (their 6-row Jacobian through
    compensation.calibration.identification.analyse_identifiability: pivoted QR, absorbed-by)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min, robot.q_max, size=(n_samples, robot.n_joints))
    direction = rng.choice([-1.0, 1.0], size=q.shape)
    state = FusionState(model_state(robot), T_flange_cam.copy(), 0.0, np.zeros((0, 4, 4)))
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
    state = FusionState(model_state(robot), T_flange_cam.copy(), 0.0, np.zeros((0, 4, 4)))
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
