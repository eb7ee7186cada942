"""The program and its solver: the residuals, priors and bounds of the camera calibration
(``FusionProblem``) and the robust Gauss-Newton / Levenberg-Marquardt that solves them
(``solve_program``).

Costs: every camera observation's pose residual (compensation.fusion.model.pose_residual),
weighted by its covariance plus what the model cannot know (the floors of
compensation.fusion.observations.PoseObservations), with a robust (Huber) loss on its
Mahalanobis norm over the robust scale of its kind (stops, moving frames) and outlier
rejection; priors from the nominal model and data-sheet-style sizes (robots.priors).
Constraints: the parameters' physical bounds.

Solve: every linearised step is the same pydrake MathematicalProgram with its quadratic cost
and bounding box updated (``Binding.evaluator().UpdateCoefficients / set_bounds``), solved by
Clarabel (or OSQP, SNOPT, IPOPT); the damping is compensation.estimation.damped.damped_step.
Parameter standard deviations come from the inverse information matrix scaled by the variance
factor.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np
import scipy.linalg

from robots.priors import DEFAULT_PRIORS, ParameterPriors
from robots.transforms import matrix_to_rotvec, rotvec_to_matrix

from compensation.calibration.model import Param
from compensation.estimation.damped import damped_step
from compensation.estimation.robust import huber_weight, robust_scale
from compensation.fusion.model import (FusionState, apply_fusion_step, backlash_widths, camera_pose_jacobian,
                                       camera_poses, parameter_bounds, pose_residual, prior_sigma, rotate_covariance)
from compensation.fusion.observations import FusionError, JointTrajectory, PoseObservations


class FusionProblem:
    """The residuals of the program, their analytic Jacobians, priors and bounds.

    obs: the camera observations; traj: the encoder stream (for the moving frames).
    params: the decision variables (robot Params of compensation.calibration.identification, then the
    nuisances of nuisance_parameters); start: the nominal state the priors refer to.
    """

    def __init__(self, obs: PoseObservations, traj: JointTrajectory | None, params: list[Param],
                 start: FusionState, priors: ParameterPriors = DEFAULT_PRIORS):
        self.obs, self.traj, self.params, self.start = obs, traj, params, start
        self.sigma_prior = np.array([start.drift_model.prior_px if p.group == "drift" else prior_sigma(p, priors)
                                     for p in params])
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
        drift = state.drift_model is not None and bool(np.any(state.drift_px()))
        scaled = state.board_scale is not None and bool(np.any(state.board_scale))
        if state.focal == 0.0 and not drift and not scaled:
            return Tb @ obs.T_board_cam
        T = obs.T_board_cam.copy()
        if scaled:  # a board printed (1 + s) times its drawn size: PnP on the drawn corners puts the camera at
            # 1 / (1 + s) of its true position in the board's frame (the projection of (1 + s) X from t equals
            # that of X from t / (1 + s)); the poses in the world itself (board -1) have no board
            k = np.where(obs.board >= 0, 1.0 + state.board_scale[np.clip(obs.board, 0, None)], 1.0)
            T[:, :3, 3] *= k[:, None]
        if state.focal == 0.0 and not drift:
            return Tb @ T
        # a focal length off by -focal (relative) puts every board that much too far or near along the
        # optical axis: the board origin's depth t_z (camera frame) becomes t_z (1 + focal)
        scale = np.full(len(T), state.focal)
        if drift:  # the warm-up drift at each stamp: fx = fy grown by d_f s px, the principal point moved
            # by (d_cx, d_cy) s px, s the fraction of the run; a principal point moved by du px reads as
            # the camera turned by du / fx about its centre: w_cam = s (-d_cy, d_cx, 0) / fx
            m = state.drift_model
            d = state.drift_px() * m.fraction(obs.t)[:, None] / m.focal_px
            scale = scale + d[:, 0]
        z_axis = T[:, :3, 2].copy()
        t_z = -np.einsum("ni,ni->n", z_axis, T[:, :3, 3])
        T[:, :3, 3] -= (scale * t_z)[:, None] * z_axis
        if drift:
            T[:, :3, :3] = T[:, :3, :3] @ rotvec_to_matrix(np.stack([-d[:, 2], d[:, 1], np.zeros(len(T))], axis=1))
        return Tb @ T

    def information(self, state: FusionState) -> np.ndarray:
        """(N, 6, 6) inverse covariance of each residual in the world frame (measurement + floor)."""
        obs = self.obs
        Tb = np.where((obs.board >= 0)[:, None, None], state.boards[np.clip(obs.board, 0, None)], np.eye(4))
        cov = rotate_covariance(obs.cov, Tb[:, :3, :3])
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
            if p.group == "drift":  # the drift's columns: the focal's depth and the camera's turn, times s / fx
                m = self.start.drift_model
                s = m.fraction(obs.t) / m.focal_px
                if p.index == 0:
                    T_bc = obs.T_board_cam
                    t_z = -np.einsum("ni,ni->n", T_bc[:, :3, 2], T_bc[:, :3, 3])
                    J[:, :3, c] = (s * t_z)[:, None] * T_meas[:, :3, 2]
                else:  # r_rot = rotvec(R_pred R_meas^T), R_meas <- R_meas exp(w_cam): dr = -R_meas dw_cam
                    J[:, 3:, c] = (-1.0 if p.index == 1 else 1.0) * s[:, None] * T_meas[:, :3, 2 - p.index]
                continue
            if p.group == "board_scale":  # p_meas = o_board + R_board (1 + s) t_board_cam: d p_meas / d s =
                # (p_meas - o_board) / (1 + s); r = pred - meas
                rows = obs.board == p.index
                if rows.any():
                    lever = T_meas[rows, :3, 3] - state.boards[p.index][:3, 3]
                    J[rows, :3, c] = -lever / (1.0 + state.scales()[p.index])
                continue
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
            elif p.group == "gear_high":
                dev[c] = s.model.terms.gear_high.flat[p.index] - s0.model.terms.gear_high.flat[p.index]
            elif p.group == "backlash":
                dev[c] = backlash_widths(s.model)[p.index] - backlash_widths(s0.model)[p.index]
            elif p.group == "handeye":
                dev[c] = he[p.index]
            elif p.group == "time":
                dev[c] = s.time_offset - s0.time_offset
            elif p.group == "focal":
                dev[c] = s.focal - s0.focal
            elif p.group == "drift":
                dev[c] = s.drift_px()[p.index] - s0.drift_px()[p.index]
            elif p.group == "board_scale":
                dev[c] = s.scales()[p.index] - s0.scales()[p.index]
            elif p.group == "board":
                j, k = divmod(p.index, 6)
                Tb, Tb0 = s.boards[j], s0.boards[j]
                dev[c] = (Tb[k, 3] - Tb0[k, 3]) if k < 3 else matrix_to_rotvec(Tb[:3, :3] @ Tb0[:3, :3].T)[k - 3]
        return dev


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


def mahalanobis(r: np.ndarray, W: np.ndarray) -> np.ndarray:
    """(N,) norm of each residual (N, 6) in the metric of its information W (N, 6, 6)."""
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


class _RobustIterations:
    """The damped Gauss-Newton iterations of solve_program on one problem: the priors' weights,
    the bounds, the robust scale of each kind of observation and the Drake QP of every step."""

    def __init__(self, problem: FusionProblem, solver: str, huber: float):
        self.problem, self.huber = problem, huber
        self.params = problem.params
        self.P = len(self.params)
        self.N = len(problem.obs)
        self.step_prog = _DrakeStep(self.params, solver)
        sig = problem.sigma_prior
        has_prior = np.isfinite(sig)
        self.wp = np.where(has_prior, 1.0 / np.where(has_prior, sig, 1.0) ** 2, 0.0)
        self.lo_b, self.hi_b = problem.bounds[:, 0], problem.bounds[:, 1]
        self.groups = [g for g in (~problem.obs.moving, problem.obs.moving) if g.any()]
        self.iterations = 0

    def scale_by_kind(self, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Per observation: the robust sigma multiplier of its kind (stops, moving frames), which
        carry different floors."""
        out = np.ones(self.N)
        for g in self.groups:
            m = g & mask
            out[g] = robust_scale(d[m], 6) if m.any() else 1.0
        return out

    def cost(self, r: np.ndarray, W: np.ndarray, w: np.ndarray, dev: np.ndarray) -> float:
        return float(np.sum(w * np.einsum("ni,nij,nj->n", r, W, r)) + np.sum(self.wp * dev ** 2))

    def weights(self, r: np.ndarray, W: np.ndarray, active: np.ndarray, robust_on: bool) -> np.ndarray:
        """IRLS weights: Huber on each observation's Mahalanobis norm over its kind's robust scale."""
        d = mahalanobis(r, W)
        if robust_on:
            z = d / self.scale_by_kind(d, active)
            w = huber_weight(z, self.huber)
        else:
            w = np.ones(self.N)
        return np.where(active, w, 0.0)

    def run(self, state: FusionState, active: np.ndarray, robust_on: bool, iterations: int):
        """Levenberg-Marquardt from state on the active observations: (state, r, J, W)."""
        problem, params, P = self.problem, self.params, self.P
        lam = 1e-4
        W = problem.information(state)
        r, J = problem.evaluate(state)
        prev = np.inf
        for _ in range(iterations):
            self.iterations += 1
            w = self.weights(r, W, active, robust_on)
            dev = problem.prior(state)
            # normal equations of the whitened, weighted residuals (J^T W J is (P, P): cheap)
            WJ = np.einsum("nij,njp->nip", W, J)
            H = np.einsum("n,nip,niq->pq", w, J, WJ) + np.diag(self.wp)
            g = -np.einsum("n,nip,ni->p", w, WJ, r) - self.wp * dev
            cost = self.cost(r, W, w, dev)
            cn = np.sqrt(np.maximum(np.diag(H), 1e-300))
            Hs = H / np.outer(cn, cn)
            gs = g / cn
            lo, hi = (self.lo_b - dev) * cn, (self.hi_b - dev) * cn

            def try_step(xs):
                trial = apply_fusion_step(state, params, xs / cn)
                r_t, _ = problem.evaluate(trial, jacobian=False)
                return trial, self.cost(r_t, W, w, problem.prior(trial))

            # the damped step is the bounded QP of _DrakeStep on the scaled system (unit diagonal)
            xs, accepted, lam = damped_step(
                lambda lam: self.step_prog.solve(Hs + lam * np.eye(P), gs, np.minimum(lo, 0.0), np.maximum(hi, 0.0)),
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


def _covariance(J: np.ndarray, W: np.ndarray, d: np.ndarray, inlier: np.ndarray, wp: np.ndarray):
    """(covariance (P, P) scaled by the variance factor when above 1, variance factor, data
    information Hd) of the inliers' normal equations with the priors."""
    P = J.shape[2]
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
    return max(vf, 1.0) * cov_s / np.outer(cn, cn), vf, Hd


def solve_program(problem: FusionProblem, state: FusionState, *, max_iterations: int = 30, robust: bool = True,
                  huber: float = 4.0, outlier_threshold: float = 6.0, solver: str = "clarabel",
                  exclude: np.ndarray | None = None, progress: Callable[[str], None] | None = None) -> SolveResult:
    """Robust Levenberg-Marquardt on the program: IRLS (Huber on each observation's Mahalanobis
    norm over the robust scale), then observations above outlier_threshold robust sigmas are
    rejected and the inliers refitted; each step is the Drake QP of _DrakeStep with the
    parameter bounds. Returns the state, residuals, outliers and the covariance."""
    started = time.perf_counter()
    lm = _RobustIterations(problem, solver, huber)
    N = lm.N
    exclude = np.zeros(N, bool) if exclude is None else exclude.copy()
    active = ~exclude
    if robust:
        state, r, J, W = lm.run(state, active, True, max_iterations)
    outliers = np.zeros(N, bool)
    for _ in range(4):
        mask = active & ~outliers
        state, r, J, W = lm.run(state, mask, False, max_iterations)
        if not robust:
            break
        d = mahalanobis(r, W)
        new = (d / lm.scale_by_kind(d, mask) > outlier_threshold) & active
        if np.array_equal(new, outliers):
            break
        outliers = new
    inlier = active & ~outliers
    d = mahalanobis(r, W)
    cov, vf, Hd = _covariance(J, W, d, inlier, lm.wp)
    scale = lm.scale_by_kind(d, inlier)
    dev = problem.prior(state)
    return SolveResult(state, problem.params, r, d / scale, outliers, cov, vf, lm.iterations,
                       time.perf_counter() - started, lm.step_prog.name,
                       lm.cost(r, W, inlier.astype(float), dev), Hd)
