"""What a real cell adds (issue 13; docs/realistic_cell.md): the scenario's ``cell`` section.

A scenario without it is the ideal cell (the renderer's intrinsics and board layout in the
log, perfect boards, ideal optics, the robot drawn from the fitted family): unit tests use
it. ``cell: {preset: realistic}`` switches every effect on at its default size; each key
overrides one::

    cell:
      preset: realistic          # ideal (default) | realistic
      intrinsics: calibrated     # truth | calibrated: the log's intrinsics come from a ChArUco
                                 # calibration (compensation.vision.intrinsics) of rendered views
      calibration_views: 30      # ChArUco views of that calibration (0.35-0.8 m, up to 45 deg)
      survey: {mode: survey, position_mm: 0.5, angle_deg: 0.05}
                                 # the boards' layout in the log: survey (true poses + a seeded
                                 # error, 1 sigma per axis), exact (the truth), none (no layout:
                                 # identity poses, boards_layout: none)
      print_scale_sigma: 0.0005  # true board scale 1 + N(0, sigma), per board (the log: as drawn)
      bow_mm: 0.1                # each true board bows by this at its centre (seeded sign)
      lens_extra_px: 0.3         # true lens: k3 + thin prism moving the image corners this much
      optics: {...}              # compensation.cell.optics.Optics fields (realistic: Optics.realistic(),
                                 # with a 15 ms rolling-shutter readout and the camera's warm-up drift,
                                 # 0.3 px over the run: {focal_drift_px: 0, principal_drift_px: 0} drops it)
      robot: true                # realistic: errors.sources gear_high, bending, thermal default on

Draws: the cell's truth (survey errors, print scales, bows, lens) from the errors seed, the
calibration images from the run's seed, every stream separate (true_robot.stream_rng).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from robots.transforms import rotvec_to_matrix

PRESETS = ("ideal", "realistic")
KEYS = ("preset", "intrinsics", "calibration_views", "survey", "print_scale_sigma", "bow_mm", "lens_extra_px",
        "optics", "robot")
SURVEY_MODES = ("survey", "exact", "none")


class RealismError(ValueError):
    pass


@dataclass
class CellRealism:
    preset: str = "ideal"
    intrinsics: str = "truth"
    calibration_views: int = 30
    survey_mode: str = "exact"
    survey_position_mm: float = 0.5
    survey_angle_deg: float = 0.05
    print_scale_sigma: float = 0.0
    bow_mm: float = 0.0
    lens_extra_px: float = 0.0
    optics: dict = field(default_factory=dict)  # Optics overrides (on top of the preset's)
    robot: bool = False

    def optics_model(self):
        from compensation.cell.optics import Optics  # noqa: PLC0415
        base = Optics.realistic() if self.preset == "realistic" else Optics()
        return dataclasses.replace(base, **self.optics)

    def to_dict(self) -> dict:
        return {"preset": self.preset, "intrinsics": self.intrinsics, "calibration_views": self.calibration_views,
                "survey": {"mode": self.survey_mode, "position_mm": self.survey_position_mm,
                           "angle_deg": self.survey_angle_deg},
                "print_scale_sigma": self.print_scale_sigma, "bow_mm": self.bow_mm,
                "lens_extra_px": self.lens_extra_px, "optics": self.optics_written(), "robot": self.robot}

    def optics_written(self) -> dict:
        """The imaging as a scenario writes it: every field of the resolved Optics that differs from
        the ideal cell's or from the preset's, so a written scenario says what was drawn (and reads
        back the same), and a run made before a preset changed is not taken for one of the new preset."""
        from compensation.cell.optics import Optics  # noqa: PLC0415
        resolved, ideal = self.optics_model(), Optics()
        base = Optics.realistic() if self.preset == "realistic" else ideal
        return {f.name: getattr(resolved, f.name) for f in dataclasses.fields(Optics)
                if getattr(resolved, f.name) != getattr(ideal, f.name) or getattr(resolved, f.name) != getattr(base, f.name)}

    @classmethod
    def from_dict(cls, data, where: str = "cell") -> "CellRealism":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise RealismError(f"{where}: expected a mapping ({', '.join(KEYS)})")
        for k in data:
            if k not in KEYS:
                raise RealismError(f"{where}.{k}: unknown key (allowed: {', '.join(KEYS)})")
        preset = data.get("preset", "ideal")
        if preset not in PRESETS:
            raise RealismError(f"{where}.preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
        real = preset == "realistic"
        out = cls(preset=preset, intrinsics="calibrated" if real else "truth",
                  survey_mode="survey" if real else "exact", print_scale_sigma=5e-4 if real else 0.0,
                  bow_mm=0.1 if real else 0.0, lens_extra_px=0.3 if real else 0.0, robot=real)
        if "intrinsics" in data:
            if data["intrinsics"] not in ("truth", "calibrated"):
                raise RealismError(f"{where}.intrinsics: expected truth or calibrated, got {data['intrinsics']!r}")
            out.intrinsics = data["intrinsics"]
        if "calibration_views" in data:
            v = data["calibration_views"]
            if isinstance(v, bool) or not isinstance(v, int) or v < 4:
                raise RealismError(f"{where}.calibration_views: expected a whole number >= 4, got {v!r}")
            out.calibration_views = v
        if "survey" in data:
            s = data["survey"]
            if not isinstance(s, dict) or set(s) - {"mode", "position_mm", "angle_deg"}:
                raise RealismError(f"{where}.survey: expected {{mode: survey|exact|none, position_mm, angle_deg}}")
            if s.get("mode", "survey") not in SURVEY_MODES:
                raise RealismError(f"{where}.survey.mode: expected one of {', '.join(SURVEY_MODES)}")
            out.survey_mode = s.get("mode", "survey")
            out.survey_position_mm = _number(s.get("position_mm", out.survey_position_mm), f"{where}.survey.position_mm")
            out.survey_angle_deg = _number(s.get("angle_deg", out.survey_angle_deg), f"{where}.survey.angle_deg")
        for key in ("print_scale_sigma", "bow_mm", "lens_extra_px"):
            if key in data:
                setattr(out, key, _number(data[key], f"{where}.{key}"))
        if "optics" in data:
            o = data["optics"] or {}
            from compensation.cell.optics import Optics  # noqa: PLC0415
            names = {f.name for f in dataclasses.fields(Optics)}
            if not isinstance(o, dict) or set(o) - names:
                raise RealismError(f"{where}.optics: expected a mapping of {', '.join(sorted(names))}")
            out.optics = dict(o)
            try:
                out.optics_model()
            except (TypeError, ValueError) as exc:
                raise RealismError(f"{where}.optics: {exc}") from None
            base = Optics.realistic() if real else Optics()  # keep only what overrides the preset (a written
            out.optics = {k: v for k, v in out.optics.items() if getattr(base, k) != v}  # scenario reads back equal)
        if "robot" in data:
            if not isinstance(data["robot"], bool):
                raise RealismError(f"{where}.robot: expected true or false")
            out.robot = data["robot"]
        return out


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
        raise RealismError(f"{where}: expected a non-negative number, got {v!r}")
    return float(v)


# ------------------------------------------------------------------------------------ the cell's truth


def true_boards(boards_world: list, realism: CellRealism, rng: np.random.Generator) -> tuple[list, list[dict]]:
    """The boards as printed and mounted (compensation.cell.optics.PrintedBoard), and their truth."""
    from compensation.cell.optics import PrintedBoard  # noqa: PLC0415
    from compensation.vision.boards import TagBoard  # noqa: PLC0415
    out, truth = [], []
    for b in boards_world:
        scale = 1.0 + rng.normal() * realism.print_scale_sigma
        bow = (1.0 if rng.uniform() < 0.5 else -1.0) * realism.bow_mm * 1e-3
        if isinstance(b, TagBoard) and (realism.print_scale_sigma or realism.bow_mm):
            out.append(PrintedBoard.from_board(b, scale, bow))
            truth.append({"name": b.name, "print_scale": float(scale), "bow_mm": float(bow * 1e3),
                          "printed_tag_size_mm": float(b.tag_size * scale * 1e3)})
        else:
            out.append(b)
    return out, truth


def surveyed_boards(boards_world: list, realism: CellRealism, rng: np.random.Generator) -> tuple[list, list[dict]]:
    """The boards the log states: drawn sizes, poses from the survey (or exact, or none)."""
    import copy  # noqa: PLC0415
    out, truth = [], []
    for b in boards_world:
        b = copy.deepcopy(b)
        dp = rng.normal(size=3) * realism.survey_position_mm * 1e-3
        dw = rng.normal(size=3) * np.deg2rad(realism.survey_angle_deg)
        if realism.survey_mode == "survey":
            T = b.T_world_board.copy()
            T[:3, 3] += dp
            T[:3, :3] = rotvec_to_matrix(dw) @ T[:3, :3]
            truth.append({"name": b.name, "error_mm": (dp * 1e3).tolist(), "error_deg": np.rad2deg(dw).tolist()})
            b.T_world_board = T
        elif realism.survey_mode == "none":
            b.T_world_board = np.eye(4)
        out.append(b)
    return out, truth


def calibration_poses(camera, target, n: int, rng: np.random.Generator, depth=(0.35, 0.8),
                      tilt_deg: float = 45.0) -> np.ndarray:
    """T_cam_board (n, 4, 4) of a ChArUco target held in front of the camera: its centre on
    the ray of a uniformly drawn pixel at a uniform depth, tilted up to tilt_deg about a
    random in-plane axis, any roll."""
    from compensation.vision.camera import undistort_pixels  # noqa: PLC0415
    from robots.transforms import make_transform  # noqa: PLC0415
    x0, y0, x1, y1 = target.extent_board()
    centre = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0])
    out = []
    for _ in range(n):
        uv = rng.uniform([0.1 * camera.width, 0.1 * camera.height], [0.9 * camera.width, 0.9 * camera.height])
        xy = undistort_pixels(camera, uv[None])[0]
        P = np.r_[xy, 1.0] * rng.uniform(*depth)
        a = rng.uniform(-np.pi, np.pi)
        axis = np.array([np.cos(a), np.sin(a), 0.0])
        R = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(0.0, tilt_deg))) @ rotvec_to_matrix(
            np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
        out.append(make_transform(R, P - R @ centre))
    return np.array(out)



def calibrate_in_cell(true_camera, model_camera, optics, n_views: int, rng: np.random.Generator, progress=None):
    """The product's ChArUco calibration (compensation.vision.intrinsics) of rendered views of
    a 9 x 7 ChArUco target (30 mm squares) seen by the cell's true camera through its optics.
    Returns the IntrinsicsResult (values, std, rms)."""
    from compensation.cell.renderer import render_image  # noqa: PLC0415
    from compensation.vision.boards import CharucoTarget  # noqa: PLC0415
    from compensation.vision.intrinsics import CalibrationViews, board_points, calibrate_intrinsics, detect_charuco  # noqa: PLC0415
    target = CharucoTarget()
    P = board_points(target)
    views = CalibrationViews()
    poses = calibration_poses(model_camera, target, 3 * n_views, rng)
    for k, T_cam_board in enumerate(poses):
        if len(views) >= n_views:
            break
        target.T_world_board = T_cam_board
        img = render_image(true_camera, np.eye(4), [target], rng, optics=optics)
        ids, px = detect_charuco(img, target)
        views.add(P[ids], px, k, ids)
    if progress:
        progress(f"intrinsics: {len(views)} ChArUco views, {views.n_points} corners")
    return calibrate_intrinsics(views, (model_camera.width, model_camera.height))
