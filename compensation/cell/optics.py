"""What the realistic cell's renderer draws (issue 13, docs/realistic_cell.md): the imaging
(Optics), the true lens beyond the estimator's model (TrueCamera, true_lens), the boards as
printed and mounted (PrintedBoard), and the undistorted ray of every (sub)pixel of a camera."""
from __future__ import annotations

import dataclasses

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from compensation.vision.boards import TagBoard
from compensation.vision.camera import CameraModel


@dataclass(frozen=True)
class Optics:
    """The realistic cell's imaging (issue 13; docs/realistic_cell.md), every effect off by default.

    defocus: thin lens of focal length fx x pixel_pitch at f_number, focused at focus_m; a
    point at depth z is spread over a blur circle of diameter c = f^2 / N |1/z - 1/focus|,
    rendered as a Gaussian of sigma = c / 2 (the circle's radius) added in quadrature to
    blur_floor_px (diffraction and aberrations at focus). With the defaults the blur is
    0.35 px at 0.49 m and 0.73 px at 0.35 and 0.8 m.
    exposure_s: the frame integrates the scene over the exposure (centred on the frame's
    time) when the caller gives the poses along it; one sample per motion_sample_px of image
    motion, at most max_motion_samples (with 4 or more, each sample is one ray per pixel).
    vignetting_corner: relative loss at the image corners, cos^4 law of the field angle scaled
    to it; gradient: a linear illumination ramp, relative change across the image diagonal,
    along gradient_angle_deg.
    sensor: shot noise (Poisson, as a Gaussian of variance = signal) + read noise on a sensor
    of full_well_e electrons (a render grey level g is g / 255 x full well), an adc_bits ADC,
    and 8-bit output (the top 8 bits); otherwise the camera's additive Gaussian noise_sigma.
    readout_s: a rolling shutter read top row first: row v is exposed around t + (v / H)
    readout_s, t the frame's time (0: a global shutter). A moving frame is rendered at one time
    per rolling_sample_px of image motion over the readout (at most max_rolling_bands) and its
    rows blended linearly between those renders.
    focal_drift_px, principal_drift_px: the true camera warms up over the run: fx and fy grow by
    focal_drift_px and the principal point moves by principal_drift_px (along a seeded
    direction) linearly from the run's start to its end (``drifting_camera``), in steps of
    drift_step_px."""

    defocus: bool = False
    f_number: float = 4.0
    focus_m: float = 0.487           # harmonic middle of 0.35-0.8 m: equal blur at both ends
    pixel_pitch_um: float = 5.3
    blur_floor_px: float = 0.35
    exposure_s: float = 0.0
    motion_sample_px: float = 0.5
    max_motion_samples: int = 12
    vignetting_corner: float = 0.0
    gradient: float = 0.0
    gradient_angle_deg: float = 30.0
    sensor: bool = False
    full_well_e: float = 10000.0
    read_noise_e: float = 3.0
    adc_bits: int = 10
    readout_s: float = 0.0
    rolling_sample_px: float = 1.0
    max_rolling_bands: int = 8
    focal_drift_px: float = 0.0
    principal_drift_px: float = 0.0
    drift_step_px: float = 0.01

    def blur_sigma_px(self, fx: float, depth) -> np.ndarray:
        """Defocus sigma (px) at depths (m) for a camera of focal length fx px."""
        z = np.maximum(np.asarray(depth, dtype=float), 1e-3)
        f = fx * self.pixel_pitch_um * 1e-6
        c = f * f / self.f_number * np.abs(1.0 / z - 1.0 / self.focus_m)   # blur circle diameter, m
        return np.sqrt(self.blur_floor_px ** 2 + (0.5 * c / (self.pixel_pitch_um * 1e-6)) ** 2)

    @classmethod
    def realistic(cls) -> "Optics":
        """Every effect on at its REFERENCE_CELL.md size, the camera's warm-up drift included (0.3 px
        in fx, fy and in the principal point over a run; the fusion estimates it,
        docs/realistic_cell.md); ``cell: {optics: {focal_drift_px: 0, principal_drift_px: 0}}``
        switches the drift off."""
        return cls(defocus=True, exposure_s=2e-3, vignetting_corner=0.30, gradient=0.10, sensor=True,
                   readout_s=15e-3, focal_drift_px=0.3, principal_drift_px=0.3)

    @property
    def drifts(self) -> bool:
        return bool(self.focal_drift_px or self.principal_drift_px)


def drifting_camera(camera, optics: Optics, run_s: float, angle_rad: float):
    """camera_at(t): the true camera at time t (s from the run's start) of a run of run_s
    seconds: fx, fy + focal_drift_px t / run_s, the principal point + principal_drift_px t / run_s
    along angle_rad; quantised to optics.drift_step_px (the renderer's rays are cached per
    camera). A CameraModel or a TrueCamera (its model drifts)."""
    base = camera.model if isinstance(camera, TrueCamera) else camera
    step = max(float(optics.drift_step_px), 1e-6)
    n_max = max(abs(optics.focal_drift_px), abs(optics.principal_drift_px)) / step

    def camera_at(t: float):
        s = float(np.clip(t / max(run_s, 1e-9), 0.0, 1.0))
        k = round(s * n_max) / n_max if n_max > 0 else 0.0
        df, dp = optics.focal_drift_px * k, optics.principal_drift_px * k
        m = dataclasses.replace(base, fx=base.fx + df, fy=base.fy + df, cx=base.cx + dp * np.cos(angle_rad),
                                cy=base.cy + dp * np.sin(angle_rad))
        return dataclasses.replace(camera, model=m) if isinstance(camera, TrueCamera) else m

    return camera_at


@dataclass(frozen=True)
class TrueCamera:
    """The cell's true camera: a CameraModel plus lens terms beyond the radial-tangential
    model (k3 and OpenCV's thin-prism s1..s4). Quacks like a CameraModel for the renderer and
    ``project`` (K, dist with 12 coefficients, width, height)."""

    model: CameraModel
    k3: float = 0.0
    s1: float = 0.0
    s2: float = 0.0
    s3: float = 0.0
    s4: float = 0.0

    def __getattr__(self, name):
        if name.startswith("__") or name == "model":
            raise AttributeError(name)
        return getattr(self.model, name)

    @property
    def K(self) -> np.ndarray:
        return self.model.K

    @property
    def dist(self) -> np.ndarray:
        m = self.model
        return np.array([m.k1, m.k2, m.p1, m.p2, m.k3 + self.k3, 0.0, 0.0, 0.0, self.s1, self.s2, self.s3, self.s4])

    def extra_px(self, uv: np.ndarray) -> np.ndarray:
        """Displacement (..., 2) px of the extra terms at pixels uv of the model's lens."""
        from compensation.vision.camera import undistort_pixels  # noqa: PLC0415
        xy = undistort_pixels(self.model, np.asarray(uv, dtype=float))
        P = np.concatenate([xy.reshape(-1, 2), np.ones((xy.size // 2, 1))], axis=1)
        px, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(xy.shape) - np.asarray(uv, dtype=float)


def true_lens(camera: CameraModel, corner_px: float, rng: np.random.Generator) -> TrueCamera:
    """A true lens with a random k3 and thin-prism s1, s3 scaled so that the terms move the
    image corners by at most corner_px pixels."""
    if corner_px <= 0:
        return TrueCamera(camera)
    u = np.array([np.sign(rng.normal()) or 1.0, *rng.normal(scale=0.5, size=2)])
    unit = TrueCamera(camera, k3=1e-3 * u[0], s1=1e-4 * u[1], s3=1e-4 * u[2])
    W, H = camera.width - 1, camera.height - 1
    corners = np.array([[0, 0], [W, 0], [W, H], [0, H], [W / 2, 0], [0, H / 2]], float)
    worst = np.linalg.norm(unit.extra_px(corners), axis=1).max()
    f = corner_px / max(worst, 1e-12)
    return TrueCamera(camera, k3=unit.k3 * f, s1=unit.s1 * f, s3=unit.s3 * f)


@dataclass
class PrintedBoard(TagBoard):
    """A tag board as printed and mounted: its tags are ``scale`` times the drawn size
    (the fields here are the printed sizes) and the sheet bows smoothly: the surface sits
    ``bow`` (m, + into the board, away from the camera) off its corners' plane at the
    centre, paraboloid h = bow (1 - rho^2 / rho_corner^2) over the sheet."""

    bow: float = 0.0
    scale: float = 1.0

    @classmethod
    def from_board(cls, board: TagBoard, scale: float = 1.0, bow: float = 0.0) -> "PrintedBoard":
        return cls(cols=board.cols, rows=board.rows, tag_size=board.tag_size * scale, spacing=board.spacing * scale,
                   margin=board.margin * scale, first_id=board.first_id, T_world_board=board.T_world_board.copy(),
                   name=board.name, bow=float(bow), scale=float(scale))

    def surface_height(self, x, y) -> np.ndarray:
        x0, y0, x1, y1 = self.extent_board()
        xc, yc = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        rho2 = 0.25 * ((x1 - x0) ** 2 + (y1 - y0) ** 2)
        return self.bow * (1.0 - ((np.asarray(x) - xc) ** 2 + (np.asarray(y) - yc) ** 2) / rho2)

    def corners_board(self) -> np.ndarray:
        P = super().corners_board()
        if self.bow:
            P[..., 2] = self.surface_height(P[..., 0], P[..., 1])
        return P


@functools.lru_cache(maxsize=4)
def pixel_rays(camera: CameraModel, s: int) -> np.ndarray:
    """(s*H, s*W, 2) float32 normalised undistorted coordinates of every sub-pixel centre."""
    u = (np.arange(s * camera.width) + 0.5) / s - 0.5
    v = (np.arange(s * camera.height) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)
    n = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, None, crit)
    return n.reshape(s * camera.height, s * camera.width, 2).astype(np.float32)


