"""What one calibration works on, shared by its steps (compensation.calibration.pipeline): the rows and
their sigma, the requested layers and frames, the starting and nominal models, the parameters kept
by the structural identifiability analysis (``params_for`` a layer combination), and whether the rows
support a combination (``refusal``: enough distinct poses, no parameter the rows cannot separate)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compensation.calibration.identification import Identifiability, data_identifiability
from compensation.calibration.model import (REDUCTION_ORDER, CalibrationError, ModelState, Param, _torques,
                                            candidate_parameters, pose_rows, same_values)
from compensation.calibration.options import CalibrationOptions, combo_name
from compensation.calibration.validation import pose_summary
from compensation.io.measurements import Measurements  # the one measurements table (rows of q and p)
from robots.description import Robot


@dataclass
class CalibrationProblem:
    robot: Robot  # the description (or calibrated model) being calibrated
    data: Measurements
    options: CalibrationOptions
    sigma: np.ndarray  # (N,) 1-sigma per axis of each row's position, m
    notes: list[str]
    n_poses: int  # distinct poses in data
    repeats: int  # rows that repeat a pose with the same target
    frames: tuple[str, ...]  # frames to fit: base, tool
    requested: tuple[str, ...]  # layers to consider (LAYERS order)
    explicit: bool  # the layers were asked for (--terms, --only): refuse rather than reduce
    start: ModelState | None = None  # the starting model, frames from the closed form
    nominal: ModelState | None = None  # the description's own model (the parameter table's reference)
    six: bool = False  # the rows' orientations enter the fit
    fixed_frames: list[dict] = field(default_factory=list)  # frame parameters the poses cannot separate
    candidates: list[Param] = field(default_factory=list)
    structural: Identifiability | None = None
    keep: set[str] = field(default_factory=set)  # parameter names kept (structural rank, physical checks)
    tilt_only: list[int] = field(default_factory=list)  # joints whose compliance only the base's tilt shows
    # the rows the support is judged on (all rows, then the rows left after rejecting outliers)
    check_data: Measurements | None = None
    check_sigma: np.ndarray | None = None
    check_poses: int = 0
    support_cache: dict[tuple, str | None] = field(default_factory=dict)
    check_rows: np.ndarray | None = None  # (N,) bool: the rows of check_data (None: all)
    # (the starting model, a copy of its values, the column of each kept parameter by name, tau, residuals,
    # Jacobian) of every row at the starting model
    _start_rows: tuple | None = None

    def __post_init__(self):
        self.check_data, self.check_sigma, self.check_poses = self.data, self.sigma, self.n_poses

    @property
    def fit_kw(self) -> dict:
        o = self.options
        return dict(loss=o.loss, loss_scale=o.loss_scale, outlier_threshold=o.outlier_threshold,
                    max_iterations=o.max_iterations)

    def params_for(self, layers) -> list[Param]:
        return [p for p in candidate_parameters(self.start.robot, self.data.target_names, tuple(layers), self.frames,
                                                self.six, self.data.n_stations) if p.name in self.keep]

    def judge_support_on(self, rows: np.ndarray):
        """Judge the support of combinations on these rows (bool (N,)) from now on."""
        self.check_data = self.data.subset(rows)
        self.check_sigma = self.sigma[rows]
        self.check_rows = np.asarray(rows, dtype=bool)
        self.check_poses = int(len(np.unique(self.check_data.pose_ids())))
        self.support_cache.clear()

    def start_rows(self, params: list[Param], state: ModelState | None = None) -> tuple | None:
        """(tau, residuals (N, m), Jacobian (N, m, P)) of every row at the starting model for params (pose_rows;
        tau: the gravity torques, or None where params and the model do not need them): one evaluation for every
        kept parameter, made once, its columns for each combination (every combination's fit and support check
        starts there); None when a parameter is not among them, or when state (a start for a combination's fit)
        is not the starting model with the same terms."""
        start = self.start
        if state is not None and not same_values(state, start):
            return None
        if self._start_rows is None or self._start_rows[0] is not start or not same_values(self._start_rows[1], start):
            ps = self.params_for(self.requested)
            tau = _torques(start, self.data.q, True)
            e, J = pose_rows(start, self.data, ps, tau)
            self._start_rows = (start, start.copy(), {p.name: c for c, p in enumerate(ps)}, tau, e, J)
        names, tau, e, J = self._start_rows[2:]
        cols = [names.get(p.name) for p in params]
        if None in cols:
            return None
        need_tau = any(p.group == "compliance" for p in params) or bool(np.any(start.terms.compliance))
        return (tau if need_tau else None), e, np.ascontiguousarray(J[:, :, cols])

    def refusal(self, layers) -> str | None:
        """None if the data identifies this combination, else why not."""
        if layers in self.support_cache:
            return self.support_cache[layers]
        ps = self.params_for(layers)
        why = None
        cd, npo, o = self.check_data, self.check_poses, self.options
        if npo < len(ps):
            why = (f"{npo} distinct poses for the {len(ps)} parameters of {combo_name(layers)}: need at least "
                   f"{len(ps)} poses" + (f" ({self.repeats} of the {len(self.data)} rows repeat a pose)"
                                         if self.repeats else ""))
        else:
            rows = self.start_rows(ps)
            J = None if rows is None else rows[2] if self.check_rows is None else rows[2][self.check_rows]
            ident, lost = data_identifiability(self.start, cd, ps, self.check_sigma, o.rank_tolerance, self.robot,
                                               o.priors, jacobian=J)
            if lost:
                reasons = "; ".join(d["reason"] for d in ident.dropped[:3])
                why = (f"the {npo} poses identify only {ident.rank} of the {len(ps)} parameters of "
                       f"{combo_name(layers)} (the model's structural rank); they cannot separate "
                       f"{', '.join(ps[j].name for j in lost[:6])} ({reasons}): too few or too similar poses, "
                       f"{pose_summary(cd)}")
        self.support_cache[layers] = why
        return why

    def reduced(self, full: tuple[str, ...], context: str = "", error_prefix: str = "") -> tuple[str, ...]:
        """The layers of full the rows support: layers let go in REDUCTION_ORDER, each with a note, while the
        rest is not supported; CalibrationError when even the smallest is not."""
        reduced = full
        for layer in REDUCTION_ORDER:
            if layer in reduced and self.refusal(reduced):
                self.notes.append(f"layer {layer} not considered{context}: {self.refusal(reduced)}")
                reduced = tuple(x for x in reduced if x != layer)
        if self.refusal(reduced):
            raise CalibrationError(error_prefix + self.refusal(reduced))
        return reduced

