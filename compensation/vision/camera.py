"""The tool camera: a global-shutter pinhole with radial-tangential distortion, and
OpenCV's AprilTag detector with an edge-fit corner refiner.

Conventions
- Camera frame: OpenCV's (x right, y down, z along the optical axis). ``T_world_cam``
  maps camera coordinates to world coordinates.
- Pixels: OpenCV's ``projectPoints`` convention, the centre of pixel (row 0, column 0) is
  at (0.0, 0.0). The renderer integrates each pixel over [u - 0.5, u + 0.5] x [v - 0.5,
  v + 0.5] around that centre, so a rendered corner sits exactly where ``project`` puts it.
- Distortion: OpenCV's (k1, k2, p1, p2, k3), EuRoC's "radial-tangential".

Timestamps: the camera-IMU time offset is the caller's business: an image exposed at
true time t is logged with stamp t + t_offset (see ``compensation.io.euroc``), the
simulated cell's renderer (``compensation.cell.renderer``) only needs the pose at the true time.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from robots.transforms import invert_transform, make_transform

from compensation.vision.boards import dictionary

# ------------------------------------------------------------------------------------
# camera model


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion, rate and image noise of the tool camera (reference cell)."""

    width: int = 1280
    height: int = 1024
    fx: float = 1100.0
    fy: float = 1100.0
    cx: float = 639.5                # image centre, pixel-centre-at-0 convention
    cy: float = 511.5
    k1: float = -0.28
    k2: float = 0.07
    p1: float = 1e-4
    p2: float = 1e-4
    k3: float = 0.0
    rate_hz: float = 100.0
    noise_sigma: float = 2.0         # grey levels, additive Gaussian on the 8-bit image
    shutter: str = "global"

    def __post_init__(self):
        if self.width < 8 or self.height < 8 or self.fx <= 0 or self.fy <= 0:
            raise ValueError("camera: width, height >= 8 and positive focal lengths are required")
        if self.shutter != "global":
            raise ValueError(f"camera: shutter '{self.shutter}' is not modelled (only 'global')")
        if self.rate_hz <= 0 or self.noise_sigma < 0:
            raise ValueError("camera: rate_hz must be positive and noise_sigma >= 0")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def resolution(self) -> tuple[int, int]:
        return (self.width, self.height)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"camera: unknown keys {sorted(unknown)}")
        return cls(**d)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` whose optical axis points at ``target``, with
    image 'up' (-y) as close to ``up`` as possible (OpenCV camera axes)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def project(camera: CameraModel, T_world_cam: np.ndarray, points_world: np.ndarray):
    """Pixels of world points (..., 3) -> ((..., 2) pixels, (...,) in_front).

    Uses cv2.projectPoints; pixels of points with z_cam <= 0 are meaningless (in_front False).
    """
    P = np.asarray(points_world, dtype=float)
    flat = P.reshape(-1, 3)
    T_cw = invert_transform(np.asarray(T_world_cam, dtype=float))
    z = flat @ T_cw[2, :3] + T_cw[2, 3]
    if flat.shape[0] == 0:
        return np.zeros(P.shape[:-1] + (2,)), np.zeros(P.shape[:-1], bool)
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    px, _ = cv2.projectPoints(flat.reshape(-1, 1, 3), rvec, T_cw[:3, 3].copy(), camera.K, camera.dist)
    return px.reshape(P.shape[:-1] + (2,)), (z > 0).reshape(P.shape[:-1])


# ------------------------------------------------------------------------------------




# ------------------------------------------------------------------------------------
# detection

REFINERS = ("edges", "cornersubpix", "subpix", "apriltag", "contour", "none")
_OPENCV_REFINE = {
    "edges": cv2.aruco.CORNER_REFINE_NONE,  # aruco finds the quads, then our edge fit
    "cornersubpix": cv2.aruco.CORNER_REFINE_NONE,  # aruco's quads, then cv2.cornerSubPix in a window sized to the border
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}


@dataclass(frozen=True)
class CornerBias:
    """Systematic corner error of a refiner, detected minus true pixel position: a constant
    ``offset_px`` plus ``outward_px`` along the unit vector from the tag's centre to the
    corner (negative: the refiner pulls corners inward, shrinking the tag)."""

    offset_px: tuple[float, float] = (0.0, 0.0)
    outward_px: float = 0.0

    def correct(self, corners: np.ndarray) -> np.ndarray:
        c = np.asarray(corners, dtype=float)
        u = c - c.mean(axis=-2, keepdims=True)
        u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
        return c - np.asarray(self.offset_px) - self.outward_px * u


# OpenCV's quads (refine "none") follow the contour of the thresholded tag, which runs
# through the centres of its outermost dark pixels: half a pixel inside the tag's edge. The
# edge refiner starts its profiles from the quad's corners moved outward by that half pixel
# (a geometric convention of the contour, not a measurement; the refiner converges from
# anywhere within its profile half width of 1.2-3.5 px, so the exact seed hardly matters).
CONTOUR_HALF_PIXEL = 0.5
_EDGE_SEED = CornerBias((0.0, 0.0), -CONTOUR_HALF_PIXEL)


def detector_parameters(refine: str = "edges", border_bits: int = 1, thresholds: str = "one") -> cv2.aruco.DetectorParameters:
    """DetectorParameters tuned for 1280 x 1024 frames at 100 Hz.

    One adaptive-threshold pass instead of three (window 13 px: tag cells are 4-20 px
    here); the OpenCV sub-pixel refiner with a window relative to the tag; the AprilTag
    refiner with quad decimation 2 and a little quad blur (its default costs 0.35-0.5 s a
    frame on noisy images, issue 5). border_bits: the tags' black border in cells (1 as
    OpenCV prints them, 2 for Kalibr's AprilGrid). thresholds "all": OpenCV's three
    adaptive-threshold windows (3, 13, 23 px), which find more tags on small, blurred real
    images (on the yac-mocap images 10-40 % more than the one 13 px window)."""
    if refine not in REFINERS:
        raise ValueError(f"refine must be one of {REFINERS}, got '{refine}'")
    if thresholds not in ("one", "all"):
        raise ValueError(f"thresholds must be 'one' or 'all', got '{thresholds}'")
    p = cv2.aruco.DetectorParameters()
    p.markerBorderBits = int(border_bits)
    if thresholds == "one":
        p.adaptiveThreshWinSizeMin = 13
        p.adaptiveThreshWinSizeMax = 13
        p.adaptiveThreshWinSizeStep = 10
    p.cornerRefinementMethod = _OPENCV_REFINE[refine]
    p.cornerRefinementWinSize = 5
    p.relativeCornerRefinmentWinSize = 0.3
    p.cornerRefinementMaxIterations = 30
    p.cornerRefinementMinAccuracy = 0.05
    p.aprilTagQuadDecimate = 2.0
    p.aprilTagQuadSigma = 0.8
    return p


@functools.lru_cache(maxsize=16)
def _detector(refine: str, border_bits: int = 1, thresholds: str = "one") -> cv2.aruco.ArucoDetector:
    return cv2.aruco.ArucoDetector(dictionary(), detector_parameters(refine, border_bits, thresholds))


def distort_normalized(camera: CameraModel, xy: np.ndarray) -> np.ndarray:
    """Pixels of normalised (undistorted) image coordinates (..., 2), rad-tan model."""
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (camera.k1 + r2 * (camera.k2 + r2 * camera.k3))
    xd = x * radial + 2.0 * camera.p1 * x * y + camera.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + camera.p1 * (r2 + 2.0 * y * y) + 2.0 * camera.p2 * x * y
    return np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=-1)


def distortion_jacobian(camera: CameraModel, z: np.ndarray) -> np.ndarray:
    """d pixel / d z (..., 2, 2) of the radial-tangential model at normalised points z (..., 2)."""
    return _distort_and_jacobian(camera, z)[1]


def _distort_and_jacobian(camera: CameraModel, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (..., 2) of normalised points z (..., 2) and d pixel / d z (..., 2, 2), sharing the terms."""
    x, y = z[..., 0], z[..., 1]
    k1, k2, k3, p1, p2 = camera.k1, camera.k2, camera.k3, camera.p1, camera.p2
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr2 = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))     # 2 d radial / d r2
    px = np.empty(z.shape)
    px[..., 0] = camera.fx * (x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)) + camera.cx
    px[..., 1] = camera.fy * (y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy) + camera.cy
    J = np.empty(z.shape[:-1] + (2, 2))
    off = xy * dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 0, 0] = camera.fx * (radial + xx * dr2 + 2.0 * p1 * y + 6.0 * p2 * x)
    J[..., 0, 1] = camera.fx * off
    J[..., 1, 0] = camera.fy * off
    J[..., 1, 1] = camera.fy * (radial + yy * dr2 + 6.0 * p1 * y + 2.0 * p2 * x)
    return px, J


def _newton_step(x: np.ndarray, residual: np.ndarray, J: np.ndarray) -> np.ndarray:
    """x - J^-1 residual for (..., 2) points and (..., 2, 2) Jacobians (closed-form 2 x 2)."""
    a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = a * d - b * c
    out = np.empty(x.shape)
    out[..., 0] = x[..., 0] - (d * residual[..., 0] - b * residual[..., 1]) / det
    out[..., 1] = x[..., 1] - (a * residual[..., 1] - c * residual[..., 0]) / det
    return out


def _undistort_near(camera: CameraModel, px: np.ndarray, guess: np.ndarray, iterations: int = 3,
                    at_guess: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Normalised coordinates of pixels px (..., 2) by Newton's method from a nearby guess
    (a few pixels off: converges to ~1e-12 in 2-3 steps; much cheaper than undistortPoints).
    at_guess: the guess's (pixels, Jacobian) when the caller has them (saves the first evaluation)."""
    x = np.asarray(guess, dtype=float)
    for k in range(iterations):
        p, J = at_guess if (k == 0 and at_guess is not None) else _distort_and_jacobian(camera, x)
        x = _newton_step(x, p - px, J)
    return x


def undistort_pixels(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    """Normalised undistorted coordinates of pixels (..., 2), iterated to convergence."""
    px = np.asarray(px, dtype=float)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)
    n = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.K, camera.dist, None, None, None, crit)
    return n.reshape(px.shape)


_EDGE_SAMPLES = 32      # profiles per tag side
_PROFILE_POINTS = 21    # samples per profile
_MIN_CONTRAST = 25.0    # grey levels between the inside and the outside of an edge


def _fit_lines_xy(x: np.ndarray, y: np.ndarray, w: np.ndarray):
    """Weighted total-least-squares lines through the points (x, y) (..., M) with weights w:
    unit normal (nx, ny) and offset (...,) with nx x + ny y = offset (closed-form 2 x 2
    eigenvector)."""
    sw = np.maximum(w.sum(-1), 1e-12)
    mx = (w * x).sum(-1) / sw
    my = (w * y).sum(-1) / sw
    dx, dy = x - mx[..., None], y - my[..., None]
    wdx = w * dx
    sxx, syy, sxy = (wdx * dx).sum(-1), (w * dy * dy).sum(-1), (wdx * dy).sum(-1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)       # direction of the line
    nx, ny = -np.sin(theta), np.cos(theta)
    return nx, ny, nx * mx + ny * my


def _edge_fit_once(camera: CameraModel, img: np.ndarray, out: np.ndarray, border_bits: int = 1,
                   origin: tuple[int, int] = (0, 0)):
    """One pass of the edge fit from corners ``out`` (n, 4, 2): (new corners, good, moved px).
    img: the image, or the part of it whose pixel (0, 0) is the image's ``origin`` (x, y)
    (profiles reaching beyond it are left out, as beyond the image's border)."""
    H, W = img.shape[:2]
    ox, oy = origin
    cn = undistort_pixels(camera, out)                        # (n, 4, 2) normalised
    side = np.linalg.norm(np.roll(out, -1, axis=1) - out, axis=-1)  # (n, 4) px
    # cell size across side i: the neighbouring sides' length / (6 + 2 border) (perspective-aware)
    cell = 0.5 * (np.roll(side, 1, axis=1) + np.roll(side, -1, axis=1)) / (6.0 + 2.0 * border_bits)   # (n, 4)
    # profile half width: inside, the black border is border_bits cells wide; stay ~1.2 px
    # (the blur) short of the data bits beyond it
    border = border_bits * cell
    hw = np.clip(np.minimum(0.6 * border, border - 1.2), 1.2, 3.5)            # (n, 4) px
    skip = np.clip(np.maximum(np.roll(cell, 1, axis=1), 2.0 + hw) / np.maximum(side, 1e-9), 0.0, 0.4)
    f = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
    t = skip[..., None] + (1.0 - 2.0 * skip[..., None]) * f   # (n, 4, M)
    a, b = cn, np.roll(cn, -1, axis=1)
    pn = a[:, :, None, :] + t[..., None] * (b - a)[:, :, None, :]      # (n, 4, M, 2)
    p, Jp = _distort_and_jacobian(camera, pn)                           # (n, 4, M, 2), (n, 4, M, 2, 2)
    d = (b - a)[:, :, None, :]
    tang = Jp[..., 0] * d[..., 0, None] + Jp[..., 1] * d[..., 1, None]   # the side's direction in pixels
    tang /= np.maximum(np.linalg.norm(tang, axis=-1, keepdims=True), 1e-12)
    normal = np.stack([tang[..., 1], -tang[..., 0]], axis=-1)
    centre = out.mean(axis=1)[:, None, None, :]
    flip = ((p - centre) * normal).sum(-1) < 0
    normal[flip] *= -1.0                                                # outward
    s = (np.linspace(-1.0, 1.0, _PROFILE_POINTS, dtype=np.float32)[None, None, None, :]
         * hw[:, :, None, None].astype(np.float32))
    p32, n32 = p.astype(np.float32), normal.astype(np.float32)
    qx = p32[..., 0, None] + s * n32[..., 0, None]                    # (n, 4, M, P)
    qy = p32[..., 1, None] + s * n32[..., 1, None]
    ends = [(qx[..., k], qy[..., k]) for k in (0, -1)]                 # a profile is a segment
    inside = np.logical_and.reduce([(x >= ox) & (x <= ox + W - 1) & (y >= oy) & (y <= oy + H - 1) for x, y in ends])
    if ox or oy:
        qx, qy = qx - np.float32(ox), qy - np.float32(oy)
    prof = cv2.remap(img, qx.reshape(-1, _PROFILE_POINTS), qy.reshape(-1, _PROFILE_POINTS), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(qx.shape)
    dark = 0.5 * (prof[..., 0] + prof[..., 1])
    bright = 0.5 * (prof[..., -1] + prof[..., -2])
    contrast = bright - dark
    step = (2.0 * hw / (_PROFILE_POINTS - 1))[:, :, None]
    # the trapezoid rule over the profile, less the dark level: sum - half the ends - (P - 1) dark
    integral = (prof.sum(-1) - 0.5 * (prof[..., 0] + prof[..., -1]) - (_PROFILE_POINTS - 1) * dark) * step
    e = hw[:, :, None] - integral / np.where(contrast > 0, contrast, 1.0)
    valid = inside & (contrast > _MIN_CONTRAST) & (np.abs(e) < hw[:, :, None])
    edge_px = p + e[..., None] * normal
    edge_n = _undistort_near(camera, edge_px, pn, iterations=2, at_guess=(p, Jp))   # ~1e-10 px after 2
    w = valid.astype(float)
    ex, ey = np.ascontiguousarray(edge_n[..., 0]), np.ascontiguousarray(edge_n[..., 1])
    for _rep in range(2):  # fit, drop outliers (> 3.5 robust sigma), refit
        nx, ny, off = _fit_lines_xy(ex, ey, w)
        r = ex * nx[..., None] + ey * ny[..., None] - off[..., None]
        scale = np.sqrt((w * r * r).sum(-1) / np.maximum(w.sum(-1), 1))[..., None]
        w = (valid & (np.abs(r) <= 3.5 * np.maximum(scale, 1e-7))).astype(float)
    nx, ny, off = _fit_lines_xy(ex, ey, w)
    good = (w.sum(-1) >= 6).all(-1)
    # corner i = side i-1 x side i: n1 . x = o1 and n . x = off (Cramer's rule)
    ax, ay, o1 = np.roll(nx, 1, axis=1), np.roll(ny, 1, axis=1), np.roll(off, 1, axis=1)
    det = ax * ny - ay * nx
    good &= (np.abs(det) > 1e-6).all(-1)
    det = np.where(good[:, None], det, 1.0)
    xn = np.stack([(o1 * ny - ay * off) / det, (ax * off - o1 * nx) / det], axis=-1)
    xn[~good] = cn[~good]
    new = distort_normalized(camera, xn)
    moved = np.linalg.norm(new - out, axis=-1).max(-1)
    good &= moved < np.maximum(2.0, hw.max(axis=1) + 1.0)
    return new, good, moved


def refine_corners_edges(camera: CameraModel, image: np.ndarray, corners: np.ndarray,
                         iterations: int = 3, tol_px: float = 0.8, border_bits: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Corners (n, 4, 2) refined by fitting the tags' four outer edges.

    Each side is sampled by intensity profiles across the edge; the sub-pixel edge position
    of a profile is where the integrated intensity says the step is (unbiased for any
    symmetric blur); the edge points are undistorted, a straight line is fitted to each side
    in normalised coordinates (robust to outliers), neighbouring lines are intersected and
    the corner is distorted back to pixels. A tag whose corners moved more than tol_px is
    fitted again from its new corners (the profiles were off-centre), up to ``iterations``
    passes. border_bits: the tags' black border in cells (the profiles stay inside it).
    Returns (corners, ok): ok is False for tags whose sides could not be fitted
    (their input corners are returned)."""
    corners = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    n = corners.shape[0]
    ok = np.ones(n, bool)
    if n == 0:
        return corners, ok
    # the part of the image the profiles can reach, in float (not the whole frame): the tags'
    # bounding box plus what every pass may move a corner (hw + 1 <= 4.5 px) and a profile's reach
    H, W = image.shape[:2]
    margin = iterations * 4.5 + 3.5 + 2.0
    lo = np.clip(np.floor(corners.reshape(-1, 2).min(axis=0) - margin), 0, [W, H]).astype(int)
    hi = np.clip(np.ceil(corners.reshape(-1, 2).max(axis=0) + margin) + 1, 0, [W, H]).astype(int)
    img = image[lo[1]:hi[1], lo[0]:hi[0]].astype(np.float32)
    origin = (int(lo[0]), int(lo[1]))
    out = corners.copy()
    active = np.arange(n)
    for _ in range(iterations):
        new, good, moved = _edge_fit_once(camera, img, out[active], border_bits, origin)
        out[active[good]] = new[good]
        ok[active[~good]] = False
        active = active[good & (moved > tol_px)]
        if active.size == 0:
            break
    out[~ok] = corners[~ok]
    return out, ok


def _corner_subpix(image: np.ndarray, corners: np.ndarray, border_bits: int) -> np.ndarray:
    """cv2.cornerSubPix on tag corners (n, 4, 2) with a half window of 0.6 x the black border's
    width in pixels (2-10 px): it stays out of the data bits and the neighbouring tags."""
    if len(corners) == 0:
        return corners
    side = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=-1).mean(axis=1)  # (n,)
    win = np.clip(np.round(0.6 * border_bits * side / (6.0 + 2.0 * border_bits)), 2, 10).astype(int)
    out = corners.copy()
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for w in np.unique(win):
        k = win == w
        px = np.ascontiguousarray(corners[k].reshape(-1, 1, 2), dtype=np.float32)
        out[k] = cv2.cornerSubPix(image, px, (int(w), int(w)), (-1, -1), crit).reshape(-1, 4, 2)
    return out


def detect_tags(camera: CameraModel, image: np.ndarray, refine: str = "edges",
                bias: CornerBias | None = None, border_bits: int = 1, thresholds: str = "one") -> dict[int, np.ndarray]:
    """AprilTag 36h11 tags in an 8-bit image: {tag id: (4, 2) corners in pixels}, aruco order.

    refine: "edges" (default: aruco quads, then ``refine_corners_edges``; a tag whose four
    sides cannot all be fitted is left out), "cornersubpix" (aruco's quads, then
    cv2.cornerSubPix in a window sized to the tag's border), or one of OpenCV's refiners "subpix",
    "apriltag", "contour", "none". No bias correction is applied by default: OpenCV's
    refiners are biased by a few tenths of a pixel (each its own way), and a bias measured
    on one camera's images is not another's. ``bias``: a CornerBias the user measured for
    this camera and refiner (e.g. against a calibration target), removed from every corner.
    Tuned DetectorParameters: ``detector_parameters`` (border_bits, thresholds: see there). A
    repeated id (two tags of the same id in view) is ambiguous and left out."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError("detect_tags needs a single-channel uint8 image")
    corners, ids, _ = _detector(refine, int(border_bits), thresholds).detectMarkers(image)
    if ids is None or len(ids) == 0:
        return {}
    return quads_to_corners(camera, image, ids.ravel().astype(int), np.asarray(corners, dtype=float).reshape(-1, 4, 2),
                            refine, bias, border_bits)


def aruco_detector(refine: str = "edges", border_bits: int = 1, thresholds: str = "one") -> cv2.aruco.ArucoDetector:
    """The (cached) OpenCV detector ``detect_tags`` runs: its quad search and decoding."""
    return _detector(refine, int(border_bits), thresholds)


def quads_to_corners(camera: CameraModel, image: np.ndarray, ids: np.ndarray, quads: np.ndarray, refine: str = "edges",
                     bias: CornerBias | None = None, border_bits: int = 1) -> dict[int, np.ndarray]:
    """``detect_tags`` after the quad search: OpenCV's quads (n, 4, 2) of tags ``ids`` (n,)
    in ``image`` refined (edges, cornersubpix), bias-corrected, repeated ids left out."""
    c = np.asarray(quads, dtype=float).reshape(-1, 4, 2)
    ids = np.asarray(ids, dtype=int).ravel()
    if len(ids) == 0:
        return {}
    if refine == "edges":  # tags whose sides cannot be fitted (cut by the image border, occluded) are dropped
        c, ok = refine_corners_edges(camera, image, _EDGE_SEED.correct(c), border_bits=int(border_bits))
        ids, c = ids[ok], c[ok]
    elif refine == "cornersubpix":
        c = _corner_subpix(image, c, border_bits)
    if bias is not None:
        c = bias.correct(c)
    out: dict[int, np.ndarray] = {}
    for i, cc in zip(ids, c):
        if i in out:  # the same id twice: ambiguous, keep neither
            out[i] = None
        else:
            out[i] = cc
    return {i: cc for i, cc in out.items() if cc is not None}


# ------------------------------------------------------------------------------------
# detection accuracy against the renderer's truth


