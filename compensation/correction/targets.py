"""Joint-space correction of targets: the command that puts a calibrated model's tool on a target.

For each target pose the nominal model's IK gives the command the user has today; the
calibrated model (geometry, compliance, gear, backlash: every term it carries) is then
inverted from there (compensation.correction.solve), and the nominal-model pose of the
corrected command is the "virtual target" for controllers that only take Cartesian targets.
Every row carries its checks (compensation.correction.checks); the caller decides what to
refuse. Backlash states come from the caller or from the row order
(compensation.correction.backlash).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robots.description import Robot
from robots.ik import _pose_residual
from robots.kernels import tool_poses
from robots.kinematics import geometric_jacobian

from compensation.correction.backlash import approach_states, states_in_order
from compensation.correction.checks import CorrectionLimits, RowChecks, refusals, unreachable_rows
from compensation.correction.models import CalibratedModel
from compensation.correction.solve import _scaled, _smallest_singular_values, _solve_calibrated, _step_matrix, \
    smallest_singular_values, solve_calibrated, solve_nominal

ROT_TOLERANCE = 1e-6  # rad, of every solve


@dataclass
class Correction:
    q_nominal: np.ndarray  # (N, n) controller angles the nominal model commands
    q_corrected: np.ndarray  # (N, n) controller angles that put the calibrated model on target
    virtual_target: np.ndarray  # (N, 4, 4) nominal-model pose of q_corrected
    reached: np.ndarray  # (N,) both IK solves converged
    residual_m: np.ndarray  # (N,) calibrated-model position error left at q_corrected
    limit_margin_rad: np.ndarray  # (N,) smallest distance to a joint limit (negative: outside)
    singular_value: np.ndarray  # (N,) smallest singular value of the scaled Jacobian (dimensionless)
    position_correction_m: np.ndarray  # (N,) |virtual target - target|
    joint_correction_rad: np.ndarray  # (N,) max |q_corrected - q_nominal|
    in_collision: np.ndarray  # (N,) bool (False where no collision checker was given)
    problems: list[list[str]] = field(default_factory=list)  # per row, the reasons it is refused
    unreachable: np.ndarray | None = None  # (N,) the nominal model cannot reach the target at all

    @property
    def ok(self) -> np.ndarray:
        return np.array([not p for p in self.problems], dtype=bool)

    def __len__(self) -> int:
        return self.q_corrected.shape[0]


def correct_targets(model: Robot, nominal: Robot, targets: np.ndarray, seeds: np.ndarray, *,
                    limits: CorrectionLimits | None = None, collision_check=None,
                    orientation: bool = True, tolerance_m: float = 1e-7,
                    approach_direction: np.ndarray | None = None, q_nominal: np.ndarray | None = None,
                    target: str | None = None, reference: bool = False) -> Correction:
    """Corrected joint commands for world target poses (N, 4, 4), from seeds (N, n) or (n,).

    nominal: the controller's model in the same world frame (see controller_model).
    collision_check: optional callable q (N, n) -> (N,) bool, True where the arm collides
    (it sees the commanded angles on the nominal model, as the controller will run them).
    approach_direction: for a model with backlash, (N, n) backlash states per joint (+1/-1:
    the sign of its last motion before the target, or the play operator's state), or
    "sequence": the rows are run in order (backlash_sequence of the commands); None:
    backlash is not compensated.
    q_nominal: nominal solutions already known (a plan); skips the nominal solve.
    orientation: False corrects the position only (the tool axis as the nominal command has it).
    reference: the calibrated solve with the full trigonometry in every evaluation and LAPACK's
    inverses (compensation.correction.solve), the path the fast one is checked against: the
    same numbers to rounding, 2-3x slower.
    """
    limits = limits or CorrectionLimits()
    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    N = targets.shape[0]
    q_nom, nom_ok, nom_pos = _nominal_solution(nominal, targets, seeds, q_nominal, tolerance_m, orientation)
    cal = CalibratedModel(model, target)
    direction, sequence = approach_states(cal.backlash, approach_direction, q_nom[_last_runnable_rows(nom_ok)])
    tau_nom, J_nom = cal._torques_and_jacobian(q_nom, compiled=not reference)
    P = _step_matrix(cal, J_nom, orientation, reference)  # with orientation, also the inverses the singular values use
    q_cor, res_pos, res_rot, conv = _solve_calibrated(cal, targets, q_nom, P, direction=direction,
                                                      tolerance=tolerance_m, rot_tolerance=ROT_TOLERANCE,
                                                      orientation=orientation, tau_start=tau_nom, reference=reference)
    _finish_slow_rows(cal, targets, q_cor, res_pos, res_rot, np.nonzero(~conv & nom_ok)[0], direction,
                      tolerance_m, orientation, reference)
    if sequence and direction is not None:
        reached = nom_ok & _on_target(res_pos, res_rot, tolerance_m, orientation)
        direction, again = _resolve_in_order(cal, targets, q_cor, res_pos, res_rot, conv, P, direction,
                                             reached, tolerance_m, orientation, reference)
        _finish_slow_rows(cal, targets, q_cor, res_pos, res_rot, again[~conv[again]], direction,
                          tolerance_m, orientation, reference)
    cor_ok = _on_target(res_pos, res_rot, tolerance_m, orientation)
    virtual = tool_poses(nominal, q_cor)  # robots.kinematics.tool_pose compiled (to 1 ulp)
    collides = np.zeros(N, dtype=bool) if collision_check is None else np.asarray(collision_check(q_cor), dtype=bool)
    checks = RowChecks(q_nominal=q_nom, nominal_ok=nom_ok, nominal_error_m=nom_pos, corrected_ok=cor_ok,
                       residual_m=res_pos, limit_gap_rad=np.minimum(q_cor - model.q_min, model.q_max - q_cor),
                       singular_value=_singular_values(model, J_nom, P, orientation),
                       position_correction_m=np.linalg.norm(virtual[:, :3, 3] - targets[:, :3, 3], axis=1),
                       joint_correction_rad=np.abs(q_cor - q_nom).max(axis=1), in_collision=collides)
    unreachable, seed_only = unreachable_rows(nominal, targets, checks)
    problems = refusals(nominal, checks, limits, unreachable, seed_only)
    return Correction(q_nominal=q_nom, q_corrected=q_cor, virtual_target=virtual,
                      reached=nom_ok & cor_ok, residual_m=res_pos, limit_margin_rad=checks.limit_gap_rad.min(axis=1),
                      singular_value=checks.singular_value, position_correction_m=checks.position_correction_m,
                      joint_correction_rad=checks.joint_correction_rad, in_collision=collides, problems=problems,
                      unreachable=unreachable)


def _nominal_solution(nominal: Robot, targets: np.ndarray, seeds: np.ndarray, q_nominal: np.ndarray | None,
                      tolerance_m: float, orientation: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nominal commands (N, n), whether they are good (N,) and their position errors (N,):
    solved from the seeds, or checked where the caller knows them (a plan)."""
    if q_nominal is None:
        q_nom, nom_ok, nom_pos, _ = solve_nominal(nominal, targets, seeds, tolerance=tolerance_m,
                                                  rot_tolerance=ROT_TOLERANCE if orientation else np.inf)
        return q_nom, nom_ok, nom_pos
    q_nom = np.array(q_nominal, dtype=float).reshape(targets.shape[0], nominal.n_joints)
    T = tool_poses(nominal, q_nom)
    nom_pos = np.linalg.norm(targets[:, :3, 3] - T[:, :3, 3], axis=1)
    nom_rot = np.linalg.norm(_pose_residual(targets, T)[:, 3:], axis=1)
    nom_ok = (nom_pos < 1e-6) & ((nom_rot < 1e-5) | (not orientation)) & nominal.within_limits(q_nom)
    return q_nom, nom_ok, nom_pos


def _on_target(res_pos: np.ndarray, res_rot: np.ndarray, tolerance_m: float, orientation: bool) -> np.ndarray:
    """Rows (N,) whose corrected command puts the calibrated model on its target."""
    return (res_pos < 10 * tolerance_m) & ((res_rot < 10 * ROT_TOLERANCE) | (not orientation))


def _last_runnable_rows(runnable: np.ndarray) -> np.ndarray:
    """Row indices (N,): each row itself where it can be run, else the last such row before it
    (row 0 when none is)."""
    return np.maximum.accumulate(np.where(runnable, np.arange(runnable.size), 0))


def _resolve_in_order(cal: CalibratedModel, targets: np.ndarray, q_cor: np.ndarray, res_pos: np.ndarray,
                      res_rot: np.ndarray, conv: np.ndarray, P: np.ndarray, direction: np.ndarray,
                      reached: np.ndarray, tolerance_m: float, orientation: bool,
                      reference: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The backlash states of the corrected commands run in order (those of the nominal
    commands gave them), and the rows whose states they change solved again, in place;
    returns the states and the rows solved again. The other rows keep their solution: the
    same states, the same answer. A row not reached (refused: its solve diverged, next to a
    singularity, or its target is beyond the arm) is never run, so the play carries on from
    the last reached row before it; its command would otherwise set the next rows' states."""
    states = states_in_order(q_cor[_last_runnable_rows(reached)], cal.backlash)
    rows = np.nonzero((states != direction).any(axis=1))[0]
    if rows.size:
        q2, p2, r2, c2 = _solve_calibrated(cal, targets[rows], q_cor[rows], P[..., rows], direction=states[rows],
                                           tolerance=tolerance_m, rot_tolerance=ROT_TOLERANCE,
                                           orientation=orientation, reference=reference)
        q_cor[rows], res_pos[rows], res_rot[rows], conv[rows] = q2, p2, r2, c2
    return states, rows


def _finish_slow_rows(cal: CalibratedModel, targets: np.ndarray, q_cor: np.ndarray, res_pos: np.ndarray,
                      res_rot: np.ndarray, slow: np.ndarray, direction: np.ndarray | None, tolerance_m: float,
                      orientation: bool, reference: bool = False) -> None:
    """The rows far from their nominal solution (a large error), in place: Newton with
    fresh Jacobians, four rounds at most."""
    for _ in range(4):
        if slow.size == 0:
            break
        d = None if direction is None else direction[slow]
        tau = cal.torques(q_cor[slow])
        J = geometric_jacobian(cal.rigid, cal.rigid_angles(q_cor[slow], tau, d))
        q2, p2, r2, c2 = solve_calibrated(cal, targets[slow], q_cor[slow], J, direction=d, tolerance=tolerance_m,
                                          rot_tolerance=ROT_TOLERANCE, orientation=orientation, iterations=4,
                                          reference=reference, tau_start=tau)
        q_cor[slow], res_pos[slow], res_rot[slow] = q2, p2, r2
        slow = slow[~c2]


def _singular_values(model: Robot, J_nom: np.ndarray, P: np.ndarray, orientation: bool) -> np.ndarray:
    """Smallest singular values (N,) of the scaled Jacobian at the corrected commands: J_nom,
    within 1e-3 rad of them (the singular values differ by 1e-3 relative)."""
    if orientation and J_nom.shape[1] == J_nom.shape[2]:
        return _smallest_singular_values(P)  # P = Js^-1 (structure of arrays), Js the scaled J_nom
    Js = _scaled(J_nom, max(model.reach(), 1e-3))
    if Js.shape[1] == Js.shape[2]:
        return smallest_singular_values(Js)
    return np.linalg.svd(Js, compute_uv=False)[:, -1]
