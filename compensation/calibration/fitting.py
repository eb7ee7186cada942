"""The calibration's fit: robust weighted Levenberg-Marquardt with analytic Jacobians, the outlier
loop, and the covariance of the inlier fit.

`fit`: Gauss-Newton / Levenberg-Marquardt steps (compensation.estimation.damped) with the
analytic Jacobian (compensation.calibration.model.pose_rows), weighted by each row's own standard
deviations where the table has them (x_std_mm ...), else by the tracker's error model
(compensation.calibration.noise), IRLS with a Huber (or Cauchy) loss on each point's normalised
residual (compensation.estimation.robust); then rows above `outlier_threshold` robust sigmas are
rejected and listed, and the covariance s^2 (J^T W J)^-1 of the inlier fit gives the parameter
standard deviations. With `high_breakdown` it starts from a least-trimmed-squares fit of the frames
(`_trimmed_start`) against 25-40 % gross errors.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from compensation.calibration.identification import Identifiability
from compensation.calibration.model import ModelState, Param, _torques, apply_step, pose_rows
from compensation.calibration.noise import orientation_sigma
from compensation.estimation.damped import LAMBDA_MIN, damped_step
from compensation.estimation.robust import robust_scale, robust_weight
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)


@dataclass
class Fit:
    state: ModelState
    params: list[Param]
    residuals: np.ndarray  # (N, 3) measured - predicted, m
    weights: np.ndarray  # (N,) final weights (1/sigma^2 for inliers, 0 for rejected rows)
    outliers: np.ndarray  # (N,) bool
    normalised: np.ndarray  # (N,) residual norm / (sigma * robust scale)
    covariance: np.ndarray  # (P, P) in the units of the parameters (m, rad, rad/(N m))
    variance_factor: float
    iterations: int
    jacobian_evaluations: int
    identifiability: Identifiability | None = None
    orientation_residuals: np.ndarray | None = None  # (N, 3) rad, world rotation vectors, for 6-DoF rows
    orientation_scale: float = 1.0  # the orientation sigma's multiplier found by variance-component estimation
    # (tau, residuals (N, m), Jacobian) of every row at state, as the fit evaluated them last (None when its last
    # evaluation was not at state: a frozen Jacobian, or final_jacobian False): a Linearisation there
    final_rows: tuple | None = None

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def _robust_scale(u: np.ndarray, mask: np.ndarray, dof: int = 3) -> float:
    """Per-axis robust sigma multiplier from the normalised residual norms (chi_dof under the model)."""
    return robust_scale(u, dof, mask)


class _Whitening:
    """Rows divided by their sigma: positions by sigma (per axis), orientations (6-DoF rows) by their own
    sigma times the orientation block's multiplier k, found by variance-component estimation (balance)."""

    def __init__(self, sigma: np.ndarray, sigma_r: np.ndarray | None):
        self.sigma, self.sigma_r, self.k = sigma, sigma_r, 1.0

    def residuals(self, e: np.ndarray) -> np.ndarray:
        if self.sigma_r is None:
            return e / self.sigma[:, None]
        return np.concatenate([e[:, :3] / self.sigma[:, None], e[:, 3:] / (self.sigma_r[:, None] * self.k)], axis=1)

    def jacobian(self, J: np.ndarray) -> np.ndarray:
        if self.sigma_r is None:
            return J / self.sigma[:, None, None]
        return np.concatenate([J[:, :3] / self.sigma[:, None, None],
                               J[:, 3:] / (self.sigma_r[:, None, None] * self.k)], axis=1)

    def balance(self, e: np.ndarray, mask: np.ndarray):
        """Re-estimate the orientation block's scale from the current residuals of the rows in mask."""
        if self.sigma_r is None or not np.any(mask):
            return
        sp = np.median(np.linalg.norm(e[mask, :3], axis=1) / self.sigma[mask])
        sr = np.median(np.linalg.norm(e[mask, 3:], axis=1) / self.sigma_r[mask])
        if sp > 0 and sr > 0:
            self.k = float(sr / sp)


class Linearisation:
    """The torques (or None), residuals and Jacobian of a fit's rows at its starting state (pose_rows), shared by
    several fits from that state (cross-validation folds: fit(linearisation=...)), and what they compute from it
    once: the whitened Jacobian and the Gram matrix of all its rows."""

    def __init__(self, tau: np.ndarray | None, residuals: np.ndarray, jacobian: np.ndarray):
        self.tau, self.residuals, self.jacobian = tau, residuals, jacobian
        self._whitened: tuple | None = None  # (sigma, Jw, Jw^T Jw) for position rows

    def whitened(self, white: "_Whitening") -> tuple[np.ndarray, np.ndarray | None]:
        """(Jw, its Gram matrix over all rows) under white's sigma; with orientation rows (whose scale each fit
        balances on its own) the whitened Jacobian alone, and None."""
        if white.sigma_r is not None:
            return white.jacobian(self.jacobian), None
        if self._whitened is None or self._whitened[0] is not white.sigma:
            Jw = white.jacobian(self.jacobian)
            A = Jw.reshape(-1, Jw.shape[-1])
            self._whitened = (white.sigma, Jw, A.T @ A)
        return self._whitened[1], self._whitened[2]


class _DampedSolver:
    """The damped Gauss-Newton iterations of one fit (its rows, parameters, weights, prior and counters).

    With a linearisation given (the torques, residuals and Jacobian at the starting state, evaluated once
    for several fits), the Jacobian is kept for every step (chord Gauss-Newton): each step re-evaluates
    the residuals only. That is what a cross-validation fold's refit from the all-rows optimum needs: its
    own optimum is a small step away, where the Jacobian differs from the start's by that step's size;
    the fit stops when the model's next step would gain less than the tolerance (not evaluating it)."""

    def __init__(self, data: Measurements, params: list[Param], white: _Whitening, D: np.ndarray, dof: int, *,
                 loss: str, loss_scale: float, tolerance: float, final_jacobian: bool, need_tau: bool,
                 start: ModelState | None = None, linearisation: "Linearisation | None" = None,
                 start_rows: tuple | None = None):
        self.data, self.params, self.white, self.D, self.dof = data, params, white, D, dof
        self.loss, self.loss_scale, self.tolerance, self.final_jacobian = loss, loss_scale, tolerance, final_jacobian
        self.need_tau = need_tau
        self.iterations = self.jacobians = 0
        self.lam: float | None = None  # the damping the last solve ended with
        self._last: tuple | None = None  # (state, e, J) of the last evaluation
        self.frozen = linearisation is not None
        self.linearisation = linearisation
        self._tau: tuple | None = None  # (state, its torques): the last ones computed
        if linearisation is not None:
            self._last, self._tau = (start, linearisation.residuals, linearisation.jacobian), (start, linearisation.tau)
        elif start_rows is not None:  # the first evaluation, made elsewhere (counted as this fit's)
            tau0, e0, J0 = start_rows
            self._last, self._tau, self.jacobians = (start, e0, J0), (start, tau0), 1

    def torques(self, state: ModelState):
        """The gravity torques at state (None when not needed); the last ones again when state is theirs (the next
        stage of the fit starts where the last one ended)."""
        if self._tau is None or self._tau[0] is not state:
            self._tau = (state, _torques(state, self.data.q, self.need_tau))
        return self._tau[1]

    def final_rows(self, state: ModelState) -> tuple | None:
        """(tau, residuals, Jacobian) of the last evaluation when it was made at state with its own Jacobian."""
        if self.frozen or self._last is None or self._last[0] is not state or self._tau is None or \
                self._tau[0] is not state:
            return None
        return self._tau[1], self._last[1], self._last[2]

    def whitened(self, J: np.ndarray):
        """The whitened Jacobian of J and, for the linearisation's own Jacobian, the Gram matrix of all its rows
        (Linearisation.whitened: computed once for the fits that share it), else None."""
        if self.linearisation is not None and J is self.linearisation.jacobian:
            return self.linearisation.whitened(self.white)
        return self.white.jacobian(J), None

    def rows(self, state: ModelState, tau):
        """Residuals and Jacobian at state; the last ones again when state is the state they were evaluated at
        (the next stage of the fit starts where the last one ended: its torques are the same too); with a
        frozen Jacobian, the residuals at state and the linearisation's Jacobian."""
        if self._last is not None and self._last[0] is state:
            return self._last[1], self._last[2]
        if self.frozen:
            e = pose_rows(state, self.data, self.params, tau, jacobian=False)[0]
            self._last = (state, e, self._last[2])
            return e, self._last[2]
        self.jacobians += 1
        e, J = pose_rows(state, self.data, self.params, tau)
        self._last = (state, e, J)
        return e, J

    def solve(self, state: ModelState, active: np.ndarray, robust_on: bool, iterations: int, deviation: np.ndarray):
        """Iterate from state on the rows in active (IRLS weights when robust_on): (state, e, J, deviation).

        Past 80 lines: one LM iteration whose closures (solve_damped, try_step) share its normal equations,
        gradient, cost and the steps already solved; split, every piece would pass them all.

        Each iteration re-weights the rows by the loss of their normalised residual norms, takes one damped
        step on the column-scaled weighted normal equations (Marquardt damping, the prior on the deviation
        from the start), and stops when the step is tiny or the cost stops falling (IRLS: by 1e-4 of it; it
        seeds the least-squares stage, whose optimum does not depend on it: parameters move by 1e-6 std)."""
        data, params, white, N = self.data, self.params, self.white, len(self.data)
        tau = self.torques(state)
        # the damping starts small when the Jacobian is frozen at a nearby optimum (a fold's refit: the problem is that
        # quadratic, whose Gauss-Newton step lands on its optimum); a later stage at the one the last ended with
        lam = LAMBDA_MIN if self.frozen and not robust_on else (self.lam if self.lam is not None else 1e-6)
        e, J = self.rows(state, tau)
        white.balance(e, active)
        r = white.residuals(e)
        Jw, gram_all = self.whitened(J)  # gram_all: the Gram matrix of all rows of Jw, when known
        gram = None  # (Jw, w, cn, H): the scaled normal equations, kept while the Jacobian and weights stay
        # the prior weighs against the data's actual scatter (robust variance factor), not the instrument's sigma
        Ds = self.D * (_robust_scale(np.linalg.norm(r, axis=1), active, self.dof) ** 2 if np.any(self.D) else 1.0)
        previous_cost = np.inf
        for _ in range(iterations):
            self.iterations += 1
            u = np.linalg.norm(r, axis=1)
            w = robust_weight(u / _robust_scale(u, active, self.dof), self.loss, self.loss_scale) if robust_on \
                else np.ones(N)
            w[~active] = 0.0
            if gram is None or gram[0] is not Jw or not np.array_equal(gram[1], w):
                gram = (Jw, w) + _scaled_normal_matrix(Jw, w, Ds, gram_all)
            cn, H = gram[2:]
            b = (np.sqrt(w)[:, None] * r).reshape(-1)  # A^T b with A the weighted rows, sqrt(w) Jw (not formed):
            g = (Jw.reshape(b.size, -1).T @ (np.sqrt(w).repeat(r.shape[1]) * b) - Ds * deviation) / cn
            cost = float(b @ b) + float(np.sum(Ds * deviation ** 2))

            solved = {}  # the step of each damping tried in this iteration (H and g stay): a frozen fit's
            # convergence check below and its first damped step solve the same system, once

            def solve_damped(lam):  # Marquardt: the damping scales with the diagonal
                # LAPACK's Cholesky solve itself (what scipy.linalg.solve(assume_a="pos") runs, bitwise the same
                # step, without its checks: a tenth of the cost at these sizes); None when not positive definite
                if lam not in solved:
                    _, step, info = scipy.linalg.lapack.dposv(H + lam * np.diag(np.diag(H) + 1e-12), g)
                    solved[lam] = step if info == 0 and np.all(np.isfinite(step)) else None
                return solved[lam]

            def try_step(step_s):
                trial = apply_step(state, params, step_s / cn)
                # a frozen Jacobian's trial has its own torques: accepted, its residuals are the next step's
                tau_trial = _torques(trial, data.q, True) if self.frozen and tau is not None else tau
                e_trial = pose_rows(trial, data, params, tau_trial, jacobian=False)[0]
                dev_trial = deviation + step_s / cn
                cost_trial = float(np.sum(w * np.sum(white.residuals(e_trial) ** 2, axis=1))) + \
                    float(np.sum(Ds * dev_trial ** 2))
                return trial, cost_trial, e_trial, dev_trial, tau_trial

            if self.frozen and not robust_on:
                # the model is the one iterated on: when its next step would gain less than the tolerance, the
                # fit has converged without evaluating that step
                step_s = solve_damped(lam)
                if step_s is not None and float(step_s @ (2.0 * g - H @ step_s)) < self.tolerance * cost:
                    break
            step_s, accepted, lam = damped_step(solve_damped, try_step, cost, lam, tries=12, raise_floor=1e-6)
            if step_s is None:
                break
            state, cost_trial, e_trial, deviation, tau_trial = accepted
            converged = np.max(np.abs(step_s)) < 1e-4 or \
                (not robust_on and cost - cost_trial < self.tolerance * cost) or \
                (robust_on and abs(previous_cost - cost_trial) < 1e-4 * cost_trial)
            previous_cost = cost_trial
            if converged and not self.final_jacobian:  # the caller wants the state alone: no Jacobian at the end
                e = e_trial
                break
            if self.frozen:  # the trial's residuals, with its own torques
                tau, self._last = tau_trial, (state, e_trial, J)
            elif tau is not None:  # the torques follow the geometry and base (gravity direction)
                tau = _torques(state, data.q, True)
            self._tau = (state, tau)  # (None stays None: no torques needed, or no masses)
            J_before = J
            e, J = self.rows(state, tau)
            r = white.residuals(e)
            if J is not J_before:
                Jw, gram_all = white.jacobian(J), None
            if converged:
                break
        self.lam = min(lam, 1e-6)  # never above the default start (a stage that ended on rejected steps)
        return state, e, J, deviation


def _scaled_normal_matrix(Jw: np.ndarray, w: np.ndarray, Ds: np.ndarray, gram_all: np.ndarray | None = None):
    """(cn, H) of whitened rows Jw (N, m, P) weighted by w (N,): the column norms cn of the weighted rows A
    (N m, P), and the normal matrix with the prior Ds scaled to unit columns, (A^T A + Ds) / (cn cn^T) (the
    norms from its diagonal: one product over the rows, not three passes). gram_all: A^T A of all rows at
    weight 1, when known (a cross-validation fold's rows are all rows but a fifth): A^T A from it and the rows
    whose weight is not 1, when they are fewer than half."""
    P = Jw.shape[-1]
    changed = np.nonzero(w != 1.0)[0]
    if gram_all is not None and 2 * len(changed) < len(w):
        Jc = Jw[changed].reshape(-1, P)
        G = gram_all + (Jc * np.repeat(w[changed] - 1.0, Jw.shape[1])[:, None]).T @ Jc
    else:
        A = (np.sqrt(w)[:, None, None] * Jw).reshape(-1, P)
        G = A.T @ A
    cn = np.sqrt(np.diag(G))
    cn[cn == 0] = 1.0
    return cn, (G + np.diag(Ds)) / np.outer(cn, cn)


def fit(state: ModelState, data: Measurements, params: list[Param], sigma: np.ndarray, *,
        loss: str = "huber", loss_scale: float = 3.0, outlier_threshold: float = 5.0,
        max_iterations: int = 60, exclude: np.ndarray | None = None, robust: bool = True,
        prior: np.ndarray | None = None, high_breakdown: bool = False, tolerance: float = 1e-9,
        final_jacobian: bool = True, linearisation: Linearisation | None = None, covariance: bool = True,
        start_rows: tuple | None = None) -> Fit:
    """Robust weighted Levenberg-Marquardt with analytic Jacobians, then an inlier fit with covariance.

    Rows are positions (sigma per axis) and, where measured, orientations (their own sigma,
    orientation_sigma); the two blocks are balanced by variance-component estimation (each
    block's robust scale of its normalised residuals), so neither dominates by a wrong sigma.
    high_breakdown: first a least-trimmed-squares start (C-steps: fit the half of the rows
    that fits best, re-pick that half, until it is stable) from which rows far out (above
    outlier_threshold robust sigmas of the trimmed fit) are set aside before the robust stage.
    Stage 1 (robust): IRLS, each iteration re-weights every point by the loss of its
    normalised residual norm |e_i| / (sigma_i s), s the robust (median) scale, and takes one
    damped Gauss-Newton step on the column-scaled weighted normal equations. Stage 2: rows
    above outlier_threshold robust sigmas are rejected, the rest refitted with weights
    1/sigma^2 until the rejected set is stable; the covariance is s^2 (J^T W J + prior)^-1 of that fit.
    tolerance: the least-squares stage stops when a step lowers the cost by less than this fraction.
    final_jacobian: False when only the fitted state is wanted (a fold's fit): the Jacobian is not
    evaluated again at the last step, so the covariance is that of the step before (residuals are the last).
    linearisation: a Linearisation (the torques, residuals and Jacobian of data's rows at state), made once for
    several fits from the same state (cross-validation folds): the fit keeps that Jacobian for every step
    (chord Gauss-Newton, see _DampedSolver). covariance: False when the covariance
    is not wanted (NaN then: a fold's fit). start_rows: (tau, residuals, Jacobian) of data's rows at state
    (pose_rows), already evaluated: the fit's first evaluation (CalibrationProblem.start_rows).
    exclude: rows known to be bad (not used; reported as outliers). prior: (P,) 1-sigma of each
    parameter's deviation from its starting value (np.inf: none); poorly identified parameters
    stay near their start instead of wandering.
    """
    N = len(data)
    P = len(params)
    exclude = np.zeros(N, dtype=bool) if exclude is None else exclude.copy()
    need_tau = any(p.group == "compliance" for p in params) or bool(np.any(state.terms.compliance))
    white = _Whitening(sigma, orientation_sigma(data))
    dof = 6 if white.sigma_r is not None else 3
    D = np.zeros(P) if prior is None else np.where(np.isfinite(prior), 1.0 / np.maximum(prior, 1e-300) ** 2, 0.0)
    solver = _DampedSolver(data, params, white, D, dof, loss=loss, loss_scale=loss_scale, tolerance=tolerance,
                           final_jacobian=final_jacobian, need_tau=need_tau, start=state, linearisation=linearisation,
                           start_rows=start_rows)
    deviation = np.zeros(P)  # parameters minus their starting values, in the step chart

    active = ~exclude
    if robust and loss != "linear" and high_breakdown:
        state, far = _trimmed_start(state, data, params, sigma, active, outlier_threshold, max_iterations)
        active = active & ~far
    if robust and loss != "linear":
        state, e, J, deviation = solver.solve(state, active, True, max_iterations, deviation)
    outliers = np.zeros(N, dtype=bool)
    base_active = ~exclude
    for it in range(4):
        mask = (active if it == 0 else base_active) & ~outliers
        state, e, J, deviation = solver.solve(state, mask, False, max_iterations, deviation)
        if not robust:
            break
        # gross errors are judged on the positions (what is measured to 0.01 mm and predicted): an
        # orientation block of a model that is somewhat worse there would otherwise cost whole rows
        u = np.linalg.norm(e[:, :3], axis=1) / sigma
        # every row not excluded by the caller is judged against the refined model (rows set aside by
        # the trimmed start come back when they fit it)
        new = (u / _robust_scale(u, mask, 3) > outlier_threshold) & base_active
        if np.array_equal(new, outliers) and it > 0:
            break
        outliers = new
    inlier = base_active & ~outliers
    if covariance:
        cov, variance_factor = _inlier_covariance(white.jacobian(J), white.residuals(e), inlier, D)
    else:
        cov, variance_factor = np.full((P, P), np.nan), np.nan
    u = np.linalg.norm(e[:, :3], axis=1) / sigma
    z = u / _robust_scale(u, inlier, 3)
    w = np.where(inlier, 1.0, 0.0)
    out = Fit(state, params, e[:, :3], w / sigma ** 2, outliers | exclude, z, cov, variance_factor,
              solver.iterations, solver.jacobians, final_rows=solver.final_rows(state))
    if white.sigma_r is not None:
        out.orientation_residuals = e[:, 3:]
        out.orientation_scale = white.k
    return out


def _inlier_covariance(Jw: np.ndarray, r: np.ndarray, inlier: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, float]:
    """The covariance s^2 (J^T W J + prior)^-1 (P, P) of the whitened rows Jw (N, m, P), r (N, m) of the
    inliers, and the variance factor s^2 (their weighted residual sum of squares over its degrees of freedom)."""
    P = Jw.shape[-1]
    w = np.where(inlier, 1.0, 0.0)
    b = (np.sqrt(w)[:, None] * r).reshape(-1)
    dof_fit = max(r.shape[1] * int(inlier.sum()) - P, 1)
    variance_factor = float(b @ b) / dof_fit
    cn, H = _scaled_normal_matrix(Jw, w, D * variance_factor)
    try:
        cov_s = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov_s = np.linalg.pinv(H)
    return variance_factor * cov_s / np.outer(cn, cn), variance_factor


def _trimmed_start(state, data, params, sigma, active, threshold, max_iterations):
    """High-breakdown start: least trimmed squares (Rousseeuw's C-steps) of the frames alone.

    The base and tool frames (params of layer "frames") are fitted to the h = (N + p + 1) / 2
    active rows that fit the current (nominal) model best, p the rows that many frame
    parameters need; the h best rows of that fit are re-picked until the set stops changing.
    The trimmed set's robust scale then marks rows far out (above threshold sigmas), which the
    robust refinement leaves aside; the final outlier test judges every row again against the
    refined model, so a good row set aside here comes back. With up to half the rows bad, the
    half that fits is the good one as long as the model's own error is smaller than the gross
    errors, which is the case for a nominal model against shifted or mis-measured rows.
    Returns the state with its frames fitted, and the rows set aside."""
    frames = [p for p in params if p.layer == "frames"]
    idx = np.nonzero(active)[0]
    n_act = len(idx)
    p_rows = -(-len(frames) // 3)
    h = min(n_act, max((n_act + p_rows + 1) // 2, p_rows + 1))
    e = pose_rows(state, data, [], None, jacobian=False)[0]
    u = np.linalg.norm(e[:, :3], axis=1) / sigma  # positions: their sigma is known
    chosen = idx[np.argsort(u[idx])[:h]]
    for _ in range(8):
        if frames:
            keep = np.zeros(len(data), dtype=bool)
            keep[chosen] = True
            state = fit(state, data, frames, sigma, loss="linear", robust=False, exclude=~keep,
                        max_iterations=max_iterations, final_jacobian=False, covariance=False).state
        e = pose_rows(state, data, [], None, jacobian=False)[0]
        u = np.linalg.norm(e[:, :3], axis=1) / sigma  # positions: their sigma is known
        new = idx[np.argsort(u[idx])[:h]]
        if set(new.tolist()) == set(chosen.tolist()) or not frames:
            break
        chosen = new
    # the trimmed set holds the smallest fraction h / N of the norms: its median estimates the
    # (h / 2N)-quantile of the chi distribution, which makes the scale consistent for all rows
    scale = _consistent_scale(u[chosen], h / max(n_act, 1), 3)
    far = (u / scale > threshold) & active
    return state, far


def _consistent_scale(u_trimmed: np.ndarray, fraction: float, dof: int) -> float:
    """Robust sigma multiplier from the smallest `fraction` of chi_dof-distributed norms: their median
    estimates the fraction/2-quantile of chi_dof."""
    from scipy.special import gammaincinv  # noqa: PLC0415  (scipy.stats costs 2.5 s to import)
    q = float(np.sqrt(2.0 * gammaincinv(dof / 2.0, min(max(fraction, 0.05), 1.0) / 2.0)))  # chi_dof quantile
    return max(float(np.median(u_trimmed)) / q, 1e-9)
