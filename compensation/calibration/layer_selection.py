"""The calibration's layer selection: which layers (and how strong a prior) the held-out data supports.

Layers are judged on random folds and on spatially blocked folds (k-means regions of the joint
space, compensation.estimation.selection.spatial_blocks) by fits without each fold
(``CrossValidator``), kept only when they lower the held-out error by more than one standard error,
and never in place of a nominal model that predicts better (``select_layers``, with the one backward
elimination of compensation.estimation.selection); the extension layers (EXTENSION_LAYERS) are
judged first. How hard poorly identified parameters are pulled to nominal is chosen the same way
(``choose_prior_strength``), and a GP residual layer over the joint angles is kept when it lowers
the held-out error (``select_residual_gp``). A layer vetoed after the selection (a fitted value no
structure can have) has the others judged again without it (``reselect_without``).

Every fold of a combination is refitted from its all-rows fit with one shared linearisation (the
torques, residuals and Jacobian of every row there; compensation.calibration.fitting's chord
Gauss-Newton): a fold's optimum is a small step away.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from compensation.calibration.fitting import Fit, Linearisation, fit
from compensation.calibration.identification import error_statistics
from compensation.calibration.model import (EXTENSION_LAYERS, LAYERS, ModelState, Param, _torques, initial_frames,
                                            pose_rows, predict, same_values)
from compensation.calibration.options import CalibrationOptions, combo_name, say
from compensation.estimation.selection import (backward_elimination, group_folds, heldout_score, significantly_better,
                                               spatial_blocks)
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from robots.priors import DEFAULT_PRIORS, ParameterPriors

if TYPE_CHECKING:
    from compensation.calibration.problem import CalibrationProblem


# a fold's fit starts at the all-rows optimum (its frames too: the prior weighs against the scatter of the rows at
# the start, which a model with other frames inflates) and stops once a step would gain less than this fraction of
# the cost: its held-out errors then differ from the converged ones by a few parts per million
FOLD_TOLERANCE = 1e-6


class CrossValidator:
    """Held-out errors of layer combinations; folds are whole poses, seeded, computed on demand.

    Two kinds of folds: random (k-fold) and spatially blocked (k regions of the joint space,
    spatial_blocks), so a layer is judged on interpolation and on extrapolation to a region its
    fit did not see."""

    def __init__(self, start: ModelState, data: Measurements, sigma: np.ndarray, options: CalibrationOptions,
                 reject: np.ndarray, frames: tuple[str, ...]):
        self.data, self.sigma, self.options, self.reject = data, sigma, options, reject
        self.start, self.frames = start, frames
        ids = data.pose_ids()
        first = np.unique(ids, return_index=True)[1]
        block_of_pose = spatial_blocks(start.robot, data.q[first], options.folds, options.seed)
        self.splits = {"random": group_folds(ids, options.folds, options.seed)}
        if options.blocked_folds:
            self.splits["blocked"] = block_of_pose[ids]
        self.starts: dict[tuple, ModelState] = {}  # each fold's closed-form frames (a start without warm), on demand
        self.cache: dict[tuple, dict] = {}
        self.states: dict[tuple, ModelState] = {}

    def fold_start(self, kind: str, k: int) -> ModelState:
        """The starting model of fold k of this kind without a warm start: its training rows' closed-form frames."""
        if (kind, k) not in self.starts:
            train = self.splits[kind] != k
            self.starts[kind, k] = initial_frames(self.start, self.data.subset(train), self.sigma[train],
                                                  fit_base="base" in self.frames, fit_targets="tool" in self.frames)
        return self.starts[kind, k]

    def heldout(self, combo: tuple, params: list[Param], prior: np.ndarray | None = None,
                warm: ModelState | None = None, warm_rows: tuple | None = None) -> dict:
        """Held-out position error (N,) m of every row per kind of fold, each predicted by the fit without its fold.

        warm: the same model fitted to all rows; every fold's fit starts from it and shares its linearisation
        (the torques, residuals and Jacobian of every row at warm, evaluated once): a fold's Gauss-Newton
        steps keep that Jacobian and re-evaluate the residuals (its optimum is a small step away, where
        the Jacobian differs by that step's size). Without warm, each fold starts from its own closed-form
        frames and re-linearises at every step. warm_rows: (tau, residuals, Jacobian) of every row at warm for
        params, when its fit evaluated them last (Fit.final_rows): that linearisation, not evaluated again."""
        key = (combo, None if prior is None else tuple(np.round(prior, 12)))
        if key in self.cache:
            return self.cache[key]
        o, data = self.options, self.data
        off = [layer for layer in LAYERS if layer not in combo]
        shared = None
        if warm is not None:
            s0 = warm.copy()
            zero_layers(s0, off)
            if warm_rows is not None and same_values(s0, warm):
                shared = (s0, Linearisation(*warm_rows))
            else:
                need_tau = any(p.group == "compliance" for p in params) or bool(np.any(s0.terms.compliance))
                tau = _torques(s0, data.q, need_tau)
                shared = (s0, Linearisation(tau, *pose_rows(s0, data, params, tau)))
        result = {}
        for kind, fold in self.splits.items():
            out = np.full(len(data), np.nan)
            for k in range(o.folds):
                test, train = fold == k, fold != k
                kw = dict(loss=o.loss, loss_scale=o.loss_scale, outlier_threshold=o.outlier_threshold,
                          max_iterations=o.max_iterations, prior=prior, robust=False, tolerance=FOLD_TOLERANCE,
                          final_jacobian=False, covariance=False)
                # the rows were judged on all data (reject): a fold refits the others by least squares
                if shared is not None:
                    # every row evaluated, the test rows left out of the fit (excluded): each trial carries its own
                    # torques, so the fit's residuals of its test rows are their held-out errors at its optimum
                    f = fit(shared[0], data, params, self.sigma, exclude=self.reject | test,
                            linearisation=shared[1], **kw)
                    out[test] = np.linalg.norm(f.residuals[test], axis=1)
                else:
                    s0 = self.fold_start(kind, k).copy()
                    zero_layers(s0, off)
                    f = fit(s0, data.subset(train), params, self.sigma[train], exclude=self.reject[train], **kw)
                    out[test] = np.linalg.norm(data.p[test] - predict(f.state, data.subset(test)), axis=1)
                self.states[key, kind, k] = f.state
            result[kind] = out
        self.cache[key] = result
        return result

    def residual_layer(self, combo: tuple, prior: np.ndarray | None, fit_layer, apply_layer) -> dict:
        """Held-out errors (per kind of fold) of the fold fits of combo with a residual layer on top:
        fit_layer(q, residuals, sigma) on each fold's training rows, apply_layer(layer, q) -> (M, 3) on its test rows."""
        key = (combo, None if prior is None else tuple(np.round(prior, 12)))
        data, result = self.data, {}
        for kind, fold in self.splits.items():
            out = np.full(len(data), np.nan)
            for k in range(self.options.folds):
                test, train = fold == k, fold != k
                state = self.states[key, kind, k]
                use = train & ~self.reject
                R = state.robot.base[:3, :3]  # the layer works in the robot's base frame
                layer = fit_layer(data.q[use], (data.p[use] - predict(state, data.subset(use))) @ R, self.sigma[use])
                pred = predict(state, data.subset(test)) + apply_layer(layer, data.q[test]) @ R.T
                out[test] = np.linalg.norm(data.p[test] - pred, axis=1)
            result[kind] = out
        return result


def final_rows_for(f: Fit, params: list[Param]) -> tuple | None:
    """The fit's last evaluation at its state (Fit.final_rows) when it was of these parameters, else None."""
    same = [p.name for p in f.params] == [p.name for p in params]
    return f.final_rows if same else None


PRIOR_GROUPS = ("joint", "gear", "gear_high", "backlash")  # pulled to nominal; frames free, compliance and thermal physical


def prior_for(params: list[Param], strength: float | None, priors: ParameterPriors = DEFAULT_PRIORS
              ) -> np.ndarray | None:
    """(P,) prior 1-sigma of each parameter's deviation from nominal: strength x its a-priori size
    (robots.priors) for the groups in PRIOR_GROUPS, none (inf) for the others; None without priors."""
    if strength is None:
        return None
    return np.array([strength * priors.of_kind(p.kind) if p.group in PRIOR_GROUPS else np.inf for p in params])


def zero_layers(state: ModelState, layers):
    """Switch layers off in a state (their values to zero)."""
    for layer in layers:
        if layer == "compliance":
            state.terms.compliance[:] = 0.0
        elif layer == "gear":
            state.terms.gear[:] = 0.0
        elif layer == "gear_high":
            state.terms.gear_high[:] = 0.0
        elif layer == "backlash":
            state.terms.backlash[:] = 0.0
        elif layer == "thermal":
            state.terms.cte = 0.0


def choose_prior_strength(problem: CalibrationProblem, cv: CrossValidator, full: tuple, fit_full: Fit,
                          reject: np.ndarray) -> tuple[float | None, dict]:
    """How hard poorly identified parameters are pulled to their nominal values: chosen by the held-out
    error of the richest model (none, or PRIOR_SCALE times a strength); the strongest prior whose held-out
    error is within one standard error of the best one. Returns (strength, held-out RMS mm per strength)."""
    options = problem.options
    prior_scores, prior_rows = {}, {}
    for strength in ((None,) + tuple(options.prior_strengths) if options.prior_strength == "auto"
                     else (options.prior_strength,)):
        ps = problem.params_for(full)
        helds = cv.heldout(full, ps, prior_for(ps, strength, options.priors), warm=fit_full.state,
                           warm_rows=final_rows_for(fit_full, ps))
        prior_scores[strength] = heldout_score(helds, reject) * 1e3
        prior_rows[strength] = np.concatenate([v[~reject] for v in helds.values()])
        say(options, f"priors {'none' if strength is None else f'{strength:g} x a-priori sizes'}: held-out RMS "
                     f"{prior_scores[strength]:.4f} mm ({combo_name(full)})")
    best = min(prior_scores, key=prior_scores.get)
    prior_strength = best
    for strength in reversed(list(prior_scores)):
        if strength == best or not significantly_better(prior_rows[best], prior_rows[strength]):
            prior_strength = strength
            break
    return prior_strength, prior_scores


@dataclass
class Selection:
    """The outcome of the layer selection, and the fits and folds it made (reused by the final fit)."""

    chosen: tuple[str, ...]
    prior_strength: float | None = None
    prior_scores: dict = field(default_factory=dict)
    layer_rows: dict[tuple, dict] = field(default_factory=dict)  # per combination scored: its report row
    fits: dict[tuple, Fit] = field(default_factory=dict)  # all-rows fits of the combinations scored
    cv: CrossValidator | None = None
    selected: bool = False  # whether layers were selected at all (folds >= 2, layers to choose from)
    scores: "_LayerScores | None" = None  # the held-out scores, for a selection again without a vetoed layer
    full: tuple[str, ...] = ()  # the combination the selection started from


class _LayerScores:
    """Held-out scores of layer combinations (each a fit on all rows, then its fold fits from there),
    and the one-standard-error rule that says whether a layer pays its way."""

    def __init__(self, problem: CalibrationProblem, sel: Selection, reject: np.ndarray):
        self.problem, self.sel, self.reject = problem, sel, reject
        self.held_rows: dict[tuple, np.ndarray] = {}
        self.held_kinds: dict[tuple, dict] = {}

    def evaluate(self, combo) -> float:
        sel, problem, reject = self.sel, self.problem, self.reject
        options = problem.options
        if combo in sel.layer_rows:
            return sel.layer_rows[combo]["score_mm"]
        ps = problem.params_for(combo)
        say(options, f"cross-validating {combo_name(combo)} ({len(ps)} parameters, {options.folds} folds"
                     + (", random and spatially blocked)" if options.blocked_folds else ")"))
        if combo not in sel.fits:
            s0 = problem.start.copy()
            zero_layers(s0, [x for x in LAYERS if x not in combo])
            sel.fits[combo] = fit(s0, problem.data, ps, problem.sigma, exclude=reject,
                                  prior=prior_for(ps, sel.prior_strength, options.priors),
                                  start_rows=problem.start_rows(ps, s0), **problem.fit_kw)
        f = sel.fits[combo]
        helds = sel.cv.heldout(combo, ps, prior_for(ps, sel.prior_strength, options.priors), warm=f.state,
                               warm_rows=final_rows_for(f, ps))
        held = helds["random"]
        inl = ~(f.outliers | reject)
        sel.layer_rows[combo] = {
            "layers": list(combo), "name": combo_name(combo), "n_parameters": len(ps),
            "training": error_statistics(np.linalg.norm(f.residuals[inl], axis=1)),
            "heldout": error_statistics(held[~reject]), "variance_factor": f.variance_factor,
            "score_mm": heldout_score(helds, reject) * 1e3,
        }
        if "blocked" in helds:
            sel.layer_rows[combo]["heldout_blocked"] = error_statistics(helds["blocked"][~reject])
        self.held_rows[combo] = np.concatenate([v[~reject] for v in helds.values()])
        self.held_kinds[combo] = {kind: v[~reject] for kind, v in helds.items()}
        return sel.layer_rows[combo]["score_mm"]

    def keeps(self, current, smaller, extensions) -> bool:
        # keep the layer only if it lowers the held-out error by more than one standard error of the
        # paired difference (the one-standard-error rule): a layer that helps by noise is left out; an
        # extension must do so on each kind of fold on its own (random and blocked: the pooled rows hold
        # every row twice, which makes the pooled standard error too small)
        if extensions:
            return all(significantly_better(self.held_kinds[current][k], self.held_kinds[smaller][k])
                       for k in self.held_kinds[current])
        return significantly_better(self.held_rows[current], self.held_rows[smaller])


def select_layers(problem: CalibrationProblem, full: tuple[str, ...], fit_full: Fit, reject: np.ndarray) -> Selection:
    """The layers of full kept by k-fold cross-validation (random and blocked folds), with the prior strength.

    Backward elimination: drop the layer whose removal lowers the held-out error most, until none does; the
    extensions (EXTENSION_LAYERS: higher gear harmonics, thermal growth) are judged first, each on top of
    everything else, and once they have shown their worth the other layers are judged as before. The
    nominal model (frames only) and plain DH calibration are scored too: never worse than nominal."""
    options = problem.options
    sel = Selection(chosen=full, selected=True)
    sel.cv = CrossValidator(problem.start, problem.data, problem.sigma, options, reject, problem.frames)
    sel.fits = {full: fit_full}
    sel.prior_strength, sel.prior_scores = choose_prior_strength(problem, sel.cv, full, fit_full, reject)
    if sel.prior_strength is not None:
        sel.fits = {}
    sel.scores, sel.full = _LayerScores(problem, sel, reject), full
    sel.chosen = _eliminate(problem, sel, full)
    return sel


def reselect_without(problem: CalibrationProblem, sel: Selection, layer: str) -> tuple[str, ...]:
    """The layers kept when layer may not be (vetoed after the selection: a fit no structure can have): the
    backward elimination again, from the combination without it, on the same folds, prior and scores."""
    sel.chosen = _eliminate(problem, sel, tuple(x for x in sel.full if x != layer))
    return sel.chosen


def _eliminate(problem: CalibrationProblem, sel: Selection, full: tuple[str, ...]) -> tuple[str, ...]:
    """Backward elimination from full (select_layers), never worse than the nominal model."""
    options, scores = problem.options, sel.scores
    chosen = backward_elimination(full, scores.evaluate, scores.keeps,
                                  admissible=lambda combo: problem.refusal(combo) is None, first=EXTENSION_LAYERS)
    for baseline in ((), ("geometry",)):  # what the user has today, and plain DH calibration
        if baseline not in sel.layer_rows and (not baseline or "geometry" in problem.requested) and \
                problem.refusal(baseline) is None:
            scores.evaluate(baseline)
    rows = sel.layer_rows
    # never worse than nominal on its own cross-validation: the frames-only model is the floor
    if () in rows and chosen != () and rows[()]["score_mm"] < rows[chosen]["score_mm"]:
        warning = (f"the calibrated layers ({combo_name(chosen)}) predict held-out poses worse than the nominal "
                   f"model (held-out RMS {rows[chosen]['score_mm']:.4f} mm against "
                   f"{rows[()]['score_mm']:.4f} mm): kept the nominal model with its frames fitted")
        problem.notes.append("warning: " + warning)
        say(options, "warning: " + warning)
        chosen = ()
    summary_line = ", ".join(f"{r['name']} {r['heldout']['rms_mm']:.4f}"
                             + (f"/{r['heldout_blocked']['rms_mm']:.4f}" if "heldout_blocked" in r else "")
                             for r in rows.values())
    say(options, f"held-out RMS (mm{', random/blocked folds' if options.blocked_folds else ''}): "
                 f"{summary_line}; kept: {combo_name(chosen)}")
    return chosen


def select_residual_gp(problem: CalibrationProblem, sel: Selection, chosen: tuple[str, ...], final: Fit,
                       reject: np.ndarray):
    """A Gaussian-process residual layer over the joint angles on top of the chosen layers, kept only when it
    lowers the held-out error: (the GP or None, its report, the dropped-list entries)."""
    from compensation.calibration.residual_gp import fit_residual_gp, gp_hyperparameters, gp_posterior  # noqa: PLC0415
    options, data, sigma, cv = problem.options, problem.data, problem.sigma, sel.cv
    prior_c = prior_for(problem.params_for(chosen), sel.prior_strength, options.priors)
    key = (chosen, None if prior_c is None else tuple(np.round(prior_c, 12)))
    if key not in cv.cache:
        cv.heldout(chosen, problem.params_for(chosen), prior_c)
    without = cv.cache[key]
    seed = options.seed
    inl = ~final.outliers
    R = final.state.robot.base[:3, :3]
    e_base = (data.p[inl] - predict(final.state, data.subset(inl))) @ R  # residuals in the base frame
    b = np.concatenate([v[~reject] for v in without.values()])
    gp_report = {"kept": None, "heldout_without": {k: error_statistics(v[~reject]) for k, v in without.items()},
                 "kernels": {}}
    best_kernel, best_rows, residual_gp = None, b, None
    for kernel in options.gp_kernels:
        say(options, f"cross-validating a GP residual layer ({kernel} kernel) on {combo_name(chosen)}")
        # hyperparameters from all rows (seeded restarts), re-optimised in each fold from there
        hyper = gp_hyperparameters(data.q[inl], e_base, sigma[inl], seed=seed, kernel=kernel)
        if float(np.max(hyper.signal)) <= hyper.noise:  # no structure above the noise: nothing to validate
            gp_report["kernels"][kernel] = {"admissible": False, "signal_mm": [float(v) for v in
                                            np.atleast_1d(hyper.signal) * 1e3], "noise_mm": hyper.noise * 1e3}
            say(options, f"GP residual layer ({kernel}): its signal is below its noise, not kept")
            continue
        full_gp = gp_posterior(data.q[inl], e_base, hyper)
        with_gp = cv.residual_layer(chosen, prior_c, lambda q, e, sg, g0=full_gp: fit_residual_gp(
            q, e, sg, seed=seed, start=g0), lambda g, q: g.predict(q))
        a = np.concatenate([v[~reject] for v in with_gp.values()])
        # kept when it found structure (its signal above its noise), lowers the pooled held-out error by
        # more than one standard error, and makes neither kind of fold (random, blocked) worse
        ok = float(np.max(full_gp.signal)) > full_gp.noise and significantly_better(a, b) and all(
            np.sqrt(np.mean(with_gp[k][~reject] ** 2)) <= np.sqrt(np.mean(without[k][~reject] ** 2))
            for k in with_gp)
        gp_report["kernels"][kernel] = {
            "heldout_with": {k: error_statistics(v[~reject]) for k, v in with_gp.items()}, "admissible": bool(ok),
            "length_deg": [float(v) for v in np.rad2deg(full_gp.length)],
            "signal_mm": [float(v) for v in np.atleast_1d(full_gp.signal) * 1e3],
            "noise_mm": full_gp.noise * 1e3}
        say(options, f"GP residual layer ({kernel}): held-out RMS " + ", ".join(
            f"{k} {np.sqrt(np.mean(with_gp[k][~reject] ** 2)) * 1e3:.4f} (without "
            f"{np.sqrt(np.mean(without[k][~reject] ** 2)) * 1e3:.4f})" for k in with_gp) + " mm")
        if ok and (best_kernel is None or significantly_better(a, best_rows) or
                   np.mean(a ** 2) < np.mean(best_rows ** 2)):
            best_kernel, best_rows, residual_gp = kernel, a, full_gp
    gp_report["kept"] = best_kernel
    say(options, f"GP residual layer: {'kept, ' + best_kernel + ' kernel' if best_kernel else 'not kept'}")
    gp_dropped = []
    if best_kernel is None:
        gp_dropped.append({"name": "residual_gp", "absorbed_by": [], "coefficients": [], "kind": "layer",
                           "reason": "GP residual layer not kept: it did not lower the held-out error"})
    return residual_gp, gp_report, gp_dropped
