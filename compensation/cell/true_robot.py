"""The "true" robot of the reference cell: a nominal description plus a seeded draw of
every error source of REFERENCE_CELL.md.

What is drawn (defaults of :class:`ErrorSources`, each switchable off):

=========================  ===================================================================
DH lengths (a, d)          N(0, 0.3 mm) on every joint
DH angles (alpha, theta)   N(0, 0.03 deg) on every joint (theta = joint zero offset)
Hayati beta                N(0, 0.02 deg) on each joint whose axis is parallel to the next
                           joint's axis (found from the nominal geometry: standard DH puts
                           beta on joint i when alpha_i ~ 0 or 180 deg, modified DH on joint
                           i + 1; joint 2 of a KUKA arm in standard DH)
base frame                 the robot in the world (tracker) frame: a uniformly random full
                           rotation (``base_rotation: full``; ``upright`` draws a random yaw
                           and a tilt up to ``base_tilt_max_deg``) and a position that puts
                           the tracker ``base_distance_m`` from the base (default: reach
                           + 1 m to reach + 3 m), in front of the robot and
                           ``tracker_elevation_deg`` above its mounting plane (so a robot
                           mounted anyhow still faces the tracker)
tool / target offset       nominal tool point plus a uniform draw inside a 5 mm ball, and a
                           rotation up to 0.5 deg about a random axis; every extra target
                           point gets its own 5 mm draw
joint compliance           per joint ``compliance_deg_per_kNm`` x U(0.7, 1.3); deflection =
                           compliance x gravity torque of links and payload (error_model).
                           The nominal figures are chosen so that the KR 210 R2700 with its
                           210 kg payload deflects 0.2 to 1.5 mm at the tool over its
                           workspace (tests/test_true_robot.py measures it). They are
                           effective values: the A2 gravity counterbalance of a real KR 210
                           takes a large part of the joint-2 gravity torque, which the rigid
                           gravity model here does not subtract, so the effective joint-2
                           compliance is lower than the 1e-7 rad/(N m) class of a bare gear.
gear transmission error    per joint 1st + 2nd harmonic of the model joint angle, total
                           amplitude A ~ U(0.3, 1) x 1 arcmin split between the two harmonics,
                           random phases: |error| <= 1 arcmin
backlash                   dead band of width 0.005 deg on joints 1-3: at rest the joint sits
                           half a band behind the direction it last moved
                           (actual = commanded - direction x width / 2); the band is taken
                           up smoothly over 3 x its travel (see :func:`backlash_state`)
repeatability              per visit a fresh tool displacement, N(0, sigma) per world axis
                           with 3 sigma = the robot's repeatability_mm
=========================  ===================================================================

Compliance, gear and backlash use :class:`robots.error_model.ErrorTerms`, so a calibrated
model in the robot YAML schema can represent the deterministic part of the truth exactly;
:meth:`TrueRobot.to_truth_dict` writes it as such (``truth.yaml`` loads with load_robot
and ``predict_poses`` reproduces :meth:`TrueRobot.deterministic_tool_pose`, and with the
directions each joint last moved, :meth:`TrueRobot.tool_pose` at those directions).
Repeatability is not in the schema; it is recorded under ``calibration.truth``, with the
backlash's play-operator description.
"""
from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field

import numpy as np

from robots.description import Robot, robot_to_dict
from robots.error_model import ARCSEC, ErrorTerms, effective_angles, error_terms_of, with_error_terms
from robots.kinematics import link_frames
from robots.transforms import invert_transform, make_transform, quaternion_wxyz_to_matrix, rotvec_to_matrix

ARCMIN = 60.0 * ARCSEC
# Effective joint compliance, deg per kN m (1 deg/kNm = 1.745e-5 rad/(N m)). See the module
# docstring: these give 0.2-1.5 mm at the tool of the KR 210 R2700 with its payload.
DEFAULT_COMPLIANCE_DEG_PER_KNM = (0.003, 0.003, 0.004, 0.025, 0.025, 0.04)


class ErrorSourcesError(ValueError):
    """An error-source specification that cannot be used; the message names the field."""


@dataclass
class ErrorSources:
    """Switches and sizes of the true robot's error sources (REFERENCE_CELL.md defaults)."""

    dh_lengths: bool = True
    dh_length_sigma_mm: float = 0.3
    dh_angles: bool = True
    dh_angle_sigma_deg: float = 0.03
    hayati_beta: bool = True
    beta_sigma_deg: float = 0.02
    base: bool = True
    base_rotation: str = "full"  # full | upright
    base_tilt_max_deg: float = 1.0  # upright only
    base_distance_m: tuple[float, float] | None = None  # tracker distance from the base origin;
    # None: from reach + 1 m to reach + 3 m (Robot.reach(), the sum of link lengths)
    tracker_elevation_deg: tuple[float, float] = (0.0, 30.0)  # above the mounting plane
    tool: bool = True
    tool_offset_max_mm: float = 5.0
    tool_angle_max_deg: float = 0.5
    compliance: bool = True
    compliance_deg_per_kNm: tuple[float, ...] = DEFAULT_COMPLIANCE_DEG_PER_KNM
    compliance_spread: float = 0.3  # relative half-width of the uniform draw around nominal
    gear: bool = True
    gear_amplitude_max_arcmin: float = 1.0
    backlash: bool = True
    backlash_deg: float = 0.005
    backlash_joints: tuple[int, ...] = (1, 2, 3)  # 1-based
    repeatability: bool = True
    repeatability_mm: float | None = None  # 3 sigma; None: the robot's data-sheet figure
    # beyond the fitted family (issue 13; off here, on in the realistic cell's scenarios)
    gear_high: bool = False          # gear harmonics of orders 3-5 (the model fits 1 and 2)
    gear_high_arcmin: tuple[float, float] = (0.1, 0.3)  # total amplitude per joint, uniform in [lo, hi]
    bending: bool = False            # link bending under the arm's own weight
    bending_mm: tuple[float, float] = (0.05, 0.2)  # largest tool-point sag over the workspace, uniform
    thermal: bool = False            # links grow with temperature during the run
    thermal_um_per_m_K: float = 12.0  # steel
    thermal_delta_K: float = 1.0     # warm-up over a run (linear in time)

    SWITCHES = ("dh_lengths", "dh_angles", "hayati_beta", "base", "tool", "compliance", "gear",
                "backlash", "repeatability", "gear_high", "bending", "thermal")
    BEYOND_MODEL = ("gear_high", "bending", "thermal")

    @classmethod
    def none(cls) -> "ErrorSources":
        """Every source switched off: the true robot is the nominal one."""
        return cls(**{k: False for k in cls.SWITCHES})

    def only(self, *names: str) -> "ErrorSources":
        """These sources on (with this object's sizes), every other one off."""
        for name in names:
            if name not in self.SWITCHES:
                raise ErrorSourcesError(f"unknown error source '{name}' (known: {', '.join(self.SWITCHES)})")
        return dataclasses.replace(self, **{k: (k in names) for k in self.SWITCHES})

    def replace(self, **changes) -> "ErrorSources":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict | None, origin: str = "error sources") -> "ErrorSources":
        """Defaults overridden by ``data``; a wrong key or value raises naming ``origin.key``."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ErrorSourcesError(f"{origin}: expected a mapping of error-source switches and sizes")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        default = cls()
        kwargs = {}
        for key, value in data.items():
            where = f"{origin}.{key}"
            if key not in fields:
                raise ErrorSourcesError(f"{where}: unknown error-source field (known: {', '.join(fields)})")
            ref = getattr(default, key)
            if isinstance(ref, bool):
                if not isinstance(value, bool):
                    raise ErrorSourcesError(f"{where}: expected true or false, got {value!r}")
            elif key == "base_rotation":
                if value not in ("full", "upright"):
                    raise ErrorSourcesError(f"{where}: expected 'full' or 'upright', got {value!r}")
            elif key == "base_distance_m" and value is None:
                pass
            elif key == "repeatability_mm":
                if value is not None and (not _is_number(value) or value < 0):
                    raise ErrorSourcesError(f"{where}: expected a non-negative number or null, got {value!r}")
            elif isinstance(ref, tuple):
                if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
                    raise ErrorSourcesError(f"{where}: expected a list of numbers, got {value!r}")
                if key in ("base_distance_m", "tracker_elevation_deg", "gear_high_arcmin", "bending_mm") and (
                        len(value) != 2 or value[0] > value[1]):
                    raise ErrorSourcesError(f"{where}: expected [low, high], got {value!r}")
                if key == "backlash_joints":
                    value = tuple(int(v) for v in value)
                    if any(v < 1 for v in value):
                        raise ErrorSourcesError(f"{where}: joints are numbered from 1")
                elif any(v < 0 for v in value) and key != "tracker_elevation_deg":
                    raise ErrorSourcesError(f"{where}: values must not be negative")
                value = tuple(float(v) for v in value) if key != "backlash_joints" else value
            else:
                if not _is_number(value) or value < 0:
                    raise ErrorSourcesError(f"{where}: expected a non-negative number, got {value!r}")
                value = float(value)
            kwargs[key] = value
        return cls(**kwargs)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """An independent generator per (seed, purpose): equal seeds of different purposes do not correlate."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(stream.encode())])


def parallel_axis_joints(robot: Robot, tolerance_deg: float = 1.0) -> list[int]:
    """0-based indices of the joints that carry a Hayati beta: those whose axis is
    parallel to the next joint's (standard DH), or to the previous joint's (modified DH,
    where the parameters relating axes i-1 and i sit on joint i)."""
    tol = np.deg2rad(tolerance_deg)
    folded = np.abs(np.mod(robot.alpha + np.pi / 2, np.pi) - np.pi / 2)  # 0 when alpha ~ 0 or pi
    n = robot.n_joints
    if robot.convention == "dh":
        return [i for i in range(n - 1) if folded[i] < tol]
    return [i for i in range(1, n) if folded[i] < tol]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniformly distributed over SO(3) (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    return quaternion_wxyz_to_matrix(q / np.linalg.norm(q))


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniform in a ball."""
    return _random_unit(rng) * radius * rng.uniform() ** (1.0 / 3.0)


def _small_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    return rotvec_to_matrix(_random_unit(rng) * rng.uniform(0.0, max_angle))


def place_base(rng: np.random.Generator, sources: ErrorSources, reach: float = 1.0) -> np.ndarray:
    """World -> base transform: random rotation, and a position that puts the tracker (the
    world origin) in front of the robot at the drawn distance and elevation."""
    if sources.base_rotation == "full":
        R = random_rotation(rng)
    else:
        yaw = rng.uniform(-np.pi, np.pi)
        tilt_axis = np.r_[rng.normal(size=2), 0.0]
        tilt_axis /= np.linalg.norm(tilt_axis)
        tilt = rotvec_to_matrix(tilt_axis * np.deg2rad(rng.uniform(0.0, sources.base_tilt_max_deg)))
        R = tilt @ rotvec_to_matrix(np.array([0.0, 0.0, yaw]))
    low, high = sources.base_distance_m or (reach + 1.0, reach + 3.0)
    distance = rng.uniform(low, high)
    azimuth = rng.uniform(-np.pi, np.pi)
    elevation = np.deg2rad(rng.uniform(*sources.tracker_elevation_deg))
    u = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    # tracker at the world origin sits at distance * u in the base frame: p_base = -R u d
    return make_transform(R, -R @ u * distance)


@dataclass
class BeyondModel:
    """True-robot errors outside the family the calibrations fit (issue 13): applied by
    :meth:`TrueRobot.tool_pose`, recorded in ``truth.yaml`` under ``calibration.truth.beyond_model``
    (no calibrated model can represent them).

    - gear harmonics of orders ``orders`` (3, 4, 5): joint error sum_k a_k cos(k theta) + b_k sin(k theta),
      (n, K, 2) rad, on the model joint angle theta, like the fitted 1st and 2nd harmonics;
    - link bending: each long link (more than 0.3 m between its frames) sags as a cantilever under
      the weight it carries: its far end drops by ``bending_sag[k] x`` the component of gravity's unit
      vector across the link, and tilts by 4/3 of that over the link's length (a uniformly loaded
      cantilever's end slope); the sags are scaled so that the largest tool-point displacement over
      256 random poses is the drawn size;
    - thermal growth: every link length (DH a, d, and so the flange's position in the base frame)
      grows by ``thermal_coeff x dT(t)``, dT rising linearly from 0 to ``thermal_delta_K`` over
      the run (``run_s``, set by the cell's run; without it no growth)."""

    orders: tuple = (3, 4, 5)
    gear_high: np.ndarray | None = None     # (n, K, 2) rad
    bending_sag: np.ndarray | None = None   # (n,) m
    bending_max_mm: float = 0.0
    thermal_coeff: float = 0.0              # 1/K
    thermal_delta_K: float = 0.0
    run_s: float | None = None

    def delta_T(self, t) -> np.ndarray | None:
        if self.thermal_coeff == 0.0 or self.run_s is None or t is None:
            return None
        return self.thermal_delta_K * np.clip(np.asarray(t, dtype=float) / max(self.run_s, 1e-9), 0.0, 1.0)

    def to_dict(self) -> dict:
        out = {}
        if self.gear_high is not None:
            amp = np.hypot(self.gear_high[..., 0], self.gear_high[..., 1])
            out["gear_high"] = {"orders": [int(k) for k in self.orders],
                                "amplitude_arcmin": (amp / ARCMIN).round(5).tolist(),
                                "cos_sin_rad": self.gear_high.tolist()}
        if self.bending_sag is not None:
            out["bending"] = {"sag_mm_per_link": (self.bending_sag * 1e3).round(6).tolist(),
                              "largest_tool_displacement_mm": float(self.bending_max_mm)}
        if self.thermal_coeff:
            out["thermal"] = {"um_per_m_K": self.thermal_coeff * 1e6, "delta_K_over_run": self.thermal_delta_K,
                              "run_s": self.run_s, "profile": "linear from 0 at the run's start"}
        return out


def _bend_frames(frames: np.ndarray, sag: np.ndarray) -> np.ndarray:
    """Link frames (N, n+1, 4, 4) with each link k (frame k-1 -> frame k) bent by sag[k-1] (m)."""
    from robots.error_model import GRAVITY  # noqa: PLC0415
    g = GRAVITY / np.linalg.norm(GRAVITY)
    N, m = frames.shape[:2]
    out = frames.copy()
    for k in range(1, m):
        A = invert_transform(frames[:, k - 1]) @ frames[:, k]  # the unbent local transform
        if sag[k - 1] == 0.0:
            out[:, k] = out[:, k - 1] @ A
            continue
        d = frames[:, k, :3, 3] - frames[:, k - 1, :3, 3]
        L = np.linalg.norm(d, axis=1, keepdims=True)
        ell = d / np.maximum(L, 1e-12)
        gp = g[None] - (ell @ g)[:, None] * ell             # gravity across the link (world)
        delta = sag[k - 1] * gp                              # sag of the far end (world)
        w = (4.0 / 3.0) * np.cross(ell, delta) / np.maximum(L, 1e-12)  # end slope (world rotation vector)
        R = frames[:, k, :3, :3]
        B = np.zeros((N, 4, 4))
        B[:, 3, 3] = 1.0
        Rw = rotvec_to_matrix(w)
        B[:, :3, :3] = np.swapaxes(R, 1, 2) @ Rw @ R
        B[:, :3, 3] = np.einsum("nji,nj->ni", R, delta)
        out[:, k] = out[:, k - 1] @ A @ B
    return out


@dataclass
class TrueRobot:
    """The truth of a cell: perturbed geometry + error terms (in ``robot``; backlash among
    them) and repeatability. ``robot`` is a plain Robot in the identified-extras format."""

    nominal: Robot
    robot: Robot
    terms: ErrorTerms  # compliance, gear, targets and backlash (robots.error_model)
    repeatability_sigma: float  # m, 1 sigma per world axis of the per-visit displacement
    seed: int
    sources: ErrorSources = field(default_factory=ErrorSources)
    beyond: BeyondModel = field(default_factory=BeyondModel)

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    @property
    def target_names(self) -> list[str]:
        return list(self.terms.targets)

    @property
    def backlash(self) -> np.ndarray:
        """(n,) dead-band width per controller axis, rad (``terms.backlash``)."""
        return self.terms.backlash

    def actual_angles(self, q: np.ndarray, last_direction: np.ndarray | None = None) -> np.ndarray:
        """Controller angles the rigid kinematics see: compliance, gear and backlash applied.

        ``last_direction`` holds +1/-1 per joint (the sign of its last motion); values in
        between (the play operator's state, see :func:`backlash_state`) take up part of the
        band (robots.error_model.backlash_offset); None: no backlash offset.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = effective_angles(self.robot, self.terms, q, last_direction)
        if self.beyond.gear_high is not None:
            theta = self.robot.model_angles(q)
            k = np.asarray(self.beyond.orders, dtype=float)
            a = self.beyond.gear_high
            delta = (np.cos(theta[..., None] * k) * a[None, :, :, 0] + np.sin(theta[..., None] * k) * a[None, :, :, 1]).sum(-1)
            out = out + self.robot.controller_angles(delta)
        return out

    def deterministic_tool_pose(self, q: np.ndarray, target: str | None = None) -> np.ndarray:
        """Tool pose without backlash and repeatability: what ``truth.yaml`` predicts."""
        return self.tool_pose(q, None, None, target=target)

    def draw_displacements(self, n_visits: int, rng: np.random.Generator) -> np.ndarray:
        """Per-visit world tool displacements (n_visits, 3), m."""
        return rng.normal(scale=self.repeatability_sigma, size=(n_visits, 3))

    def tool_pose(self, q: np.ndarray, last_direction: np.ndarray | None = None,
                  rng: np.random.Generator | None = None, *, target: str | None = None,
                  displacement: np.ndarray | None = None, t=None) -> np.ndarray:
        """True world pose of the tool (or of a named target point), (N, 4, 4).

        q: commanded controller angles (N, n). last_direction: (N, n) signs of each joint's
        last motion, for backlash (None: no backlash offset). rng: draws a fresh
        repeatability displacement per row (None: none); ``displacement`` (N, 3) gives it
        instead (several targets seen at one visit share it). t: times (N,) s from the run's
        start, for the thermal growth (None: none).
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        frames = link_frames(self.robot, self.actual_angles(q, last_direction))
        if self.beyond.bending_sag is not None:
            frames = _bend_frames(frames, self.beyond.bending_sag)
        dT = self.beyond.delta_T(t)
        if dT is not None:  # every link length scales: the flange's position in the base frame scales
            base = self.robot.base
            F = invert_transform(base) @ frames[:, -1]
            F[:, :3, 3] *= (1.0 + self.beyond.thermal_coeff * np.broadcast_to(dT, (q.shape[0],)))[:, None]
            frames = frames.copy()
            frames[:, -1] = base @ F
        if target is None:
            T = frames[:, -1] @ self.robot.tool
        else:
            if target not in self.terms.targets:
                raise KeyError(f"unknown target '{target}' (true robot has: {', '.join(self.terms.targets) or 'none'})")
            offset = np.eye(4)
            offset[:3, 3] = self.terms.targets[target]
            T = frames[:, -1] @ offset
        if displacement is None and rng is not None and self.repeatability_sigma > 0:
            displacement = self.draw_displacements(q.shape[0], rng)
        if displacement is not None:
            T = T.copy()
            T[:, :3, 3] += np.broadcast_to(displacement, (q.shape[0], 3))
        return T

    def tool_position(self, q, last_direction=None, rng=None, *, target=None, displacement=None, t=None) -> np.ndarray:
        return self.tool_pose(q, last_direction, rng, target=target, displacement=displacement, t=t)[:, :3, 3]

    def to_truth_dict(self) -> dict:
        """The true description in the robot YAML schema (mm, deg; loadable by load_robot),
        with backlash, repeatability and the draw's provenance under ``calibration.truth``."""
        out = robot_to_dict(self.robot)
        base_from_world = invert_transform(self.robot.base)
        out.setdefault("calibration", {})
        out["calibration"] = {
            **(out["calibration"] if isinstance(out["calibration"], dict) else {}),
            "truth": {
                "kind": "simulated true robot of the reference cell",
                "nominal": self.nominal.name,
                "nominal_path": self.nominal.path,
                "seed": int(self.seed),
                "sources": self.sources.to_dict(),
                "backlash": {
                    "model": "dead band: at rest a joint sits width/2 behind the direction it last moved",
                    "unit": "deg", "width": [float(v) for v in np.rad2deg(self.backlash)],
                },
                "repeatability": {
                    "model": "per-visit tool displacement, normal per world axis",
                    "sigma_mm": float(self.repeatability_sigma * 1e3),
                    "three_sigma_mm": float(3 * self.repeatability_sigma * 1e3),
                },
                "tracker_in_base_mm": [float(v) for v in base_from_world[:3, 3] * 1e3],
                "beyond_model": self.beyond.to_dict(),
                "not_in_model": "beyond_model (if any) and repeatability are not part of the model above; "
                                "its backlash (top-level key) "
                                "applies only given the direction each joint last moved",
            },
        }
        return out


def draw_true_robot(nominal: Robot, seed: int, sources: ErrorSources | None = None) -> TrueRobot:
    """Seeded draw of the true robot of a cell from a nominal description.

    The nominal's tool is the nominal tool point (the tracker reflector); its ``targets``
    extras, if any, are extra nominal target points. Every draw uses its own random stream
    so switching one source off leaves the others' values unchanged.
    """
    sources = sources or ErrorSources()
    n = nominal.n_joints
    nominal_terms = error_terms_of(nominal)

    def rng(name):
        return stream_rng(seed, f"true_robot/{name}")

    a, d = nominal.a.copy(), nominal.d.copy()
    alpha, theta, beta = nominal.alpha.copy(), nominal.theta_offset.copy(), nominal.beta.copy()
    if sources.dh_lengths:
        g = rng("dh_lengths")
        a += g.normal(scale=sources.dh_length_sigma_mm * 1e-3, size=n)
        d += g.normal(scale=sources.dh_length_sigma_mm * 1e-3, size=n)
    if sources.dh_angles:
        g = rng("dh_angles")
        alpha += g.normal(scale=np.deg2rad(sources.dh_angle_sigma_deg), size=n)
        theta += g.normal(scale=np.deg2rad(sources.dh_angle_sigma_deg), size=n)
    if sources.hayati_beta:
        g = rng("hayati_beta")
        draws = g.normal(scale=np.deg2rad(sources.beta_sigma_deg), size=n)
        for i in parallel_axis_joints(nominal):
            beta[i] += draws[i]

    base = nominal.base.copy()
    if sources.base:
        base = place_base(rng("base"), sources, nominal.reach())

    tool = nominal.tool.copy()
    targets = {k: np.asarray(v, float).copy() for k, v in nominal_terms.targets.items()}
    if sources.tool:
        g = rng("tool")
        tool[:3, 3] += _ball(g, sources.tool_offset_max_mm * 1e-3)
        tool[:3, :3] = tool[:3, :3] @ _small_rotation(g, np.deg2rad(sources.tool_angle_max_deg))
        for name in sorted(targets):
            targets[name] = targets[name] + _ball(g, sources.tool_offset_max_mm * 1e-3)

    terms = ErrorTerms(compliance=nominal_terms.compliance.copy(), gear=nominal_terms.gear.copy(), targets=targets)
    if sources.compliance:
        g = rng("compliance")
        values = np.asarray(sources.compliance_deg_per_kNm, dtype=float)
        values = np.resize(values, n) if values.size else np.zeros(n)
        spread = g.uniform(1.0 - sources.compliance_spread, 1.0 + sources.compliance_spread, size=n)
        terms.compliance = np.deg2rad(values * spread) * 1e-3
    if sources.gear:
        g = rng("gear")
        amplitude = g.uniform(0.3, 1.0, size=n) * sources.gear_amplitude_max_arcmin * ARCMIN
        share = g.uniform(0.3, 0.9, size=n)
        phase = g.uniform(-np.pi, np.pi, size=(n, 2))
        a1, a2 = amplitude * share, amplitude * (1.0 - share)
        terms.gear = np.stack([a1 * np.cos(phase[:, 0]), a1 * np.sin(phase[:, 0]),
                               a2 * np.cos(phase[:, 1]), a2 * np.sin(phase[:, 1])], axis=1)

    terms.backlash = np.zeros(n)
    if sources.backlash:
        for j in sources.backlash_joints:
            if j <= n:
                terms.backlash[j - 1] = np.deg2rad(sources.backlash_deg)

    sigma = 0.0
    if sources.repeatability:
        rep = nominal.repeatability_mm if sources.repeatability_mm is None else sources.repeatability_mm
        sigma = rep * 1e-3 / 3.0

    robot = nominal.replace(a=a, d=d, alpha=alpha, theta_offset=theta, beta=beta, base=base)
    robot = with_tool(robot, tool)
    robot = with_error_terms(robot, terms)
    robot.path = f"<true robot of {nominal.name}, seed {seed}>"
    true = TrueRobot(nominal=nominal, robot=robot, terms=terms, repeatability_sigma=sigma, seed=int(seed),
                     sources=sources)
    true.beyond = _draw_beyond(true, sources, rng)
    return true


def _draw_beyond(true: TrueRobot, sources: ErrorSources, rng) -> BeyondModel:
    n = true.n_joints
    out = BeyondModel()
    if sources.gear_high:
        g = rng("gear_high")
        K = len(out.orders)
        amplitude = g.uniform(*sources.gear_high_arcmin, size=n) * ARCMIN
        share = g.dirichlet(np.ones(K), size=n)                  # split between the orders
        phase = g.uniform(-np.pi, np.pi, size=(n, K))
        a = amplitude[:, None] * share
        out.gear_high = np.stack([a * np.cos(phase), a * np.sin(phase)], axis=-1)
    if sources.bending:
        g = rng("bending")
        size = g.uniform(*sources.bending_mm) * 1e-3
        q = g.uniform(true.robot.q_min, true.robot.q_max, size=(256, n))
        frames = link_frames(true.robot, q)
        lengths = np.linalg.norm(frames[0, 1:, :3, 3] - frames[0, :-1, :3, 3], axis=1)
        unit = np.where(lengths > 0.3, (lengths / max(lengths.max(), 1e-9)) ** 3, 0.0)  # a cantilever's L^3
        if np.any(unit):
            p0 = (frames[:, -1] @ true.robot.tool)[:, :3, 3]
            p1 = (_bend_frames(frames, unit * 1e-3)[:, -1] @ true.robot.tool)[:, :3, 3]
            worst = np.linalg.norm(p1 - p0, axis=1).max()
            out.bending_sag = unit * 1e-3 * size / max(worst, 1e-12)
            out.bending_max_mm = size * 1e3
    if sources.thermal:
        out.thermal_coeff = sources.thermal_um_per_m_K * 1e-6
        out.thermal_delta_K = sources.thermal_delta_K
    return out


def with_tool(robot: Robot, tool: np.ndarray) -> Robot:
    """The robot with another tool frame, the payload staying where it is on the flange
    (its centre of mass is given in the tool frame, so it is re-expressed)."""
    com_flange = robot.tool[:3, :3] @ robot.payload_com + robot.tool[:3, 3]
    tool = np.asarray(tool, dtype=float)
    com = tool[:3, :3].T @ (com_flange - tool[:3, 3])
    return robot.replace(tool=tool.copy(), payload_com=com)


