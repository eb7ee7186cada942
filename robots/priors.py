"""A-priori sizes (1 sigma) of a robot's error parameters and of the nuisances around it.

One home for the figures both calibrations use: the tracker calibration
(compensation.calibration: they scale its observability index, its "poorly determined"
flags and the pose planner's information) and the camera + IMU fusion (compensation.fusion.model.prior_sigma:
its priors, and the board-view planner's information). They are data-sheet-style figures
of an industrial arm, not measurements of our simulated cell; a user who knows better (the
manufacturer's tolerances of a robot, a reducer's data sheet, a survey's report) passes
their own ``ParameterPriors``:

- DH lengths a, d: 0.3 mm, twists and joint zeros: 0.03 deg, Hayati beta of parallel axes:
  0.02 deg (machining and assembly tolerances of industrial arms; the errors identified on
  real arms in the literature are tenths of a millimetre and hundredths of a degree);
- joint compliance: 1e-6 rad/(N m), a weak prior (published joint stiffnesses of
  industrial arms are 1e5 to 1e7 N m/rad, so compliances 1e-7 to 1e-5 rad/(N m));
- gear transmission error: 30 arcsec for each harmonic term (cycloidal and harmonic-drive
  reducer data sheets: angular transmission error at most about 1 arcmin);
- backlash (lost motion): 0.005 deg (reducer data sheets: lost motion below 1 arcmin);
- thermal expansion of the arm's lengths: 25e-6 /K (aluminium 23e-6, steel 12e-6 /K);
- the camera mount: 5 mm and 1 deg (what a mount drawing leaves unknown);
- the camera clock offset: 5 ms (unsynchronised camera, IMU and encoder streams);
- a board survey: 1 mm and 0.1 deg per board;
- a printed board's scale: 0.1 % (printers and plotters scale a sheet by a few tenths of a
  millimetre over 300 mm; OpenCV's and Kalibr's calibration guides tell users to measure the
  printed target for this reason).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

DEG = np.pi / 180.0
ARCSEC = DEG / 3600.0

# the kinds of parameter the calibrations name (Param.kind) and the fields they read
ROBOT_KINDS = ("length", "angle", "compliance", "gear", "backlash", "thermal")


@dataclass(frozen=True)
class ParameterPriors:
    """1-sigma a-priori sizes, SI units (m, rad, rad/(N m), s). See the module's text."""

    length: float = 0.3e-3            # DH a, d
    angle: float = 0.03 * DEG         # DH alpha, theta offset
    beta: float = 0.02 * DEG          # Hayati beta (parallel axes)
    compliance: float = 1e-6          # rad/(N m)
    gear: float = 30 * ARCSEC         # each harmonic term
    backlash: float = 0.005 * DEG     # dead band width
    thermal: float = 25e-6            # 1/K, expansion coefficient of the arm's lengths
    handeye_length: float = 5e-3      # camera mount
    handeye_angle: float = 1.0 * DEG
    time: float = 5e-3                # camera clock offset
    board_length: float = 1e-3        # board survey
    board_angle: float = 0.1 * DEG
    board_scale: float = 1e-3         # a printed board's scale (relative)
    focal: float = 1e-3               # relative focal length of a ChArUco calibration (its stated std is 0.02-0.03 %)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"priors: {f.name} must be a positive number, got {v!r}")

    def of_kind(self, kind: str) -> float:
        """The size of a robot parameter kind (length, angle, compliance, gear, backlash, thermal)."""
        if kind not in ROBOT_KINDS:
            raise ValueError(f"priors: unknown parameter kind {kind!r} (one of {ROBOT_KINDS})")
        return float(getattr(self, kind))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> ParameterPriors:
        """Defaults with the given fields replaced (SI units); unknown keys are refused."""
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"priors: unknown keys {sorted(unknown)} (known: {sorted(names)})")
        return replace(cls(), **{k: float(v) for k, v in d.items()})


DEFAULT_PRIORS = ParameterPriors()
