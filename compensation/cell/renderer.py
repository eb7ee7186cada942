"""The reference cell's renderer: the tool camera's images of the tag boards, and the
detector's accuracy against the projected truth.

Rendering (``render_image``) is ray casting, not rasterisation: every (sub)pixel's ray is
undistorted once per camera (cached, iterated to 1e-12 px), intersected with each board's
plane through the board's homography (``cv2.perspectiveTransform``) and looked up in the
board's printed texture with ``cv2.remap`` (bilinear). Each pixel averages
``supersample`` x ``supersample`` rays (a box filter, the pixel's area). The texture comes
from a power-of-two pyramid, band-limited by a one-texel Gaussian, whose level is picked
per 128 x 128 pixel tile so that a texel is no larger than a sub-sample's footprint (no
aliasing, no blur beyond the pixel; isotropic, so tags seen beyond ~60 degrees from
their normal are blurred along their foreshortened edges, as mip-mapping does). Only the
region of interest of each board is ray cast: the bounding box of its projected outline,
clipped to the part in front of the camera. Then additive Gaussian noise of
``noise_sigma`` grey levels and rounding to 8 bits. The scene is lit evenly: paper white,
ink black and the background grey are ``RenderSettings``. The image is the instant at its
timestamp (no motion blur: global shutter, short exposure).

Measured (benchmarks/results/cell.txt): 12 ms a 1280 x 1024 frame with two boards
on one core, 12x faster than Drake's RenderEngineVtk at the same size (which has no lens
distortion and puts pixel centres at +0.5 px); tag corners found by ``detect_tags`` lie
0.02 px rms from the projected truth, without bias, from 0.3 to 1.0 m.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, fields

import cv2
import numpy as np

from robots.transforms import invert_transform
from compensation.vision.camera import CameraModel, CornerBias, detect_tags, project

_FRONT_EPS = 1e-4  # m: a board point closer than this to the camera plane forces the masked path


@dataclass(frozen=True)
class RenderSettings:
    """Scene photometry and sampling of the renderer (grey levels before noise)."""

    background: float = 110.0        # the cell behind the boards
    paper: float = 215.0             # white of the boards (below 255: noise is not clipped)
    ink: float = 30.0                # black of the tags
    supersample: int = 2             # rays per pixel side (box filter over the pixel)
    psf_sigma_px: float = 0.0        # optional Gaussian lens blur, pixels
    max_texels_per_quantum: int = 64  # finest texture level (texels per tag cell)
    texture_blur_texels: float = 1.0  # Gaussian band limit of each texture level (anti-aliasing)


_DEFAULT_TEXTURES: dict[RenderSettings, TextureCache] = {}


@functools.lru_cache(maxsize=4)
def _rays(camera: CameraModel, s: int) -> np.ndarray:
    """(s*H, s*W, 2) float32 normalised undistorted coordinates of every sub-pixel centre."""
    u = (np.arange(s * camera.width) + 0.5) / s - 0.5
    v = (np.arange(s * camera.height) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)
    n = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, None, crit)
    return n.reshape(s * camera.height, s * camera.width, 2).astype(np.float32)


class TextureCache:
    """Texture pyramids of boards (level c: c texels per texture quantum, c a power of 2),
    keyed by the board's printed geometry, already mapped to grey levels (ink, paper)."""

    def __init__(self, settings: RenderSettings | None = None):
        self.settings = settings or RenderSettings()
        self._stacks: dict[tuple, dict[int, np.ndarray]] = {}

    @staticmethod
    def key(board) -> tuple:
        return (type(board).__name__,) + tuple(
            (f.name, getattr(board, f.name)) for f in fields(board) if f.name not in ("T_world_board", "name"))

    def _finish(self, level: np.ndarray, sigma: float) -> np.ndarray:
        if sigma > 0:
            paper = float(self.settings.paper)
            pad = int(np.ceil(4 * sigma))  # the sheet continues as paper beyond its edge
            level = cv2.GaussianBlur(cv2.copyMakeBorder(level, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=paper),
                                     (0, 0), sigma)[pad:-pad, pad:-pad]
        return np.clip(np.rint(level), 0, 255).astype(np.uint8)

    def level(self, board, c: int) -> np.ndarray:
        k = self.key(board)
        stack = self._stacks.get(k)
        if stack is None:
            cmax = self.settings.max_texels_per_quantum
            img = board.texture(cmax).astype(np.float32)
            st = self.settings
            img = (st.ink + (st.paper - st.ink) * img / 255.0)
            sigma = self.settings.texture_blur_texels
            stack = {cmax: self._finish(img, sigma)}
            level, f = img, cmax
            while f > 1:  # exact box filter halving: every printed edge is on a texel boundary
                level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
                f //= 2
                stack[f] = self._finish(level, sigma)
            self._stacks[k] = stack
        return stack[c]


def _default_textures(settings: RenderSettings) -> TextureCache:
    if settings not in _DEFAULT_TEXTURES:
        _DEFAULT_TEXTURES[settings] = TextureCache(settings)
    return _DEFAULT_TEXTURES[settings]


def _outline(board, n: int = 16) -> np.ndarray:
    x0, y0, x1, y1 = board.extent_board()
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0)])
    ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t])
    return np.stack([xs, ys, np.zeros_like(xs)], axis=1)


@dataclass
class _BoardView:
    board: object
    M: np.ndarray          # 3x3: normalised camera coords (x, y, 1) -> texel coords (homogeneous)
    roi: tuple[int, int, int, int]  # u0, v0, u1, v1 (pixels, exclusive end)
    masked: bool           # some of the board is behind the camera: mask rays per pixel
    level: int             # texels per quantum of M (the finest level)
    depth: float
    n_board: np.ndarray = field(default=None)  # row of R_board_cam giving the ray's z in the board frame


def _clip_near(poly: np.ndarray, zmin: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a closed polygon (N, 3) (camera frame) to z >= zmin."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= zmin, b[2] >= zmin
        if ina:
            out.append(a)
        if ina != inb:
            t = (zmin - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _densify(poly: np.ndarray, n: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None, None]
    nxt = np.roll(poly, -1, axis=0)
    return (poly[None] + t * (nxt - poly)[None]).transpose(1, 0, 2).reshape(-1, 3)


def _plan(camera: CameraModel, T_world_cam: np.ndarray, board, settings: RenderSettings) -> _BoardView | None:
    T_board_cam = invert_transform(board.T_world_board) @ T_world_cam
    R, o = T_board_cam[:3, :3], T_board_cam[:3, 3]
    if o[2] >= 0.0:
        return None  # the camera is behind (or in) the board's plane: the printed side is away
    outline = _outline(board)
    T_cam_board = invert_transform(T_board_cam)
    P = outline @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]   # camera frame
    z = P[:, 2]
    if np.all(z <= _FRONT_EPS):
        return None
    W, H = camera.width, camera.height
    masked = bool(np.any(z <= _FRONT_EPS))
    if masked:  # part of the board is behind the camera: the part in front bounds the image region
        P = _densify(_clip_near(P, _FRONT_EPS), 16)
        outline = P @ T_board_cam[:3, :3].T + T_board_cam[:3, 3]  # back to the board frame
    px, _ = project(camera, T_board_cam, outline)
    px = np.clip(np.nan_to_num(px, nan=0.0, posinf=1e7, neginf=-1e7), -1e7, 1e7)
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - 2
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + 3
    roi = (int(max(u0, 0)), int(max(v0, 0)), int(min(u1, W)), int(min(v1, H)))
    if roi[0] >= roi[2] or roi[1] >= roi[3]:
        return None
    depth = float(np.mean(P[:, 2]) if masked else np.mean(z))
    # texel coordinates at the finest level; render_clean picks the level tile by tile
    ppm = settings.max_texels_per_quantum / board.texture_quantum
    x0, y0 = board.extent_board()[:2]
    # board point of a camera ray r = (x, y, 1): o + lambda R r with (o + lambda R r)_z = 0
    Hm = np.array([o[0] * R[2] - o[2] * R[0], o[1] * R[2] - o[2] * R[1], R[2]])
    A = np.array([[ppm, 0.0, -x0 * ppm - 0.5], [0.0, ppm, -y0 * ppm - 0.5], [0.0, 0.0, 1.0]])
    return _BoardView(board, A @ Hm, roi, masked, settings.max_texels_per_quantum, depth, R[2].copy())


_TILE = 256  # sub-samples (128 px at 2 x 2): the texture level is chosen per tile


def _tile_levels(maps: np.ndarray, cmax: int, tile: int = _TILE) -> np.ndarray:
    """Texture level (texels per quantum) of each tile of a map in finest-level texels:
    the coarsest level whose texel is no larger than the largest sub-sample footprint seen
    at the tile's corners and centre (max singular value of the map's Jacobian)."""
    h, w = maps.shape[:2]
    ny, nx = -(-h // tile), -(-w // tile)
    if h < 2 or w < 2:
        return np.full((ny, nx), cmax, int)
    ry = np.clip((np.arange(2 * ny + 1) * tile) // 2, 0, h - 2)
    rx = np.clip((np.arange(2 * nx + 1) * tile) // 2, 0, w - 2)
    P = maps[ry][:, rx].astype(float)
    du = maps[ry][:, rx + 1] - P
    dv = maps[ry + 1][:, rx] - P
    ok = (P > -1e5).all(-1) & (P + du > -1e5).all(-1) & (P + dv > -1e5).all(-1)
    a = (du ** 2).sum(-1) + (dv ** 2).sum(-1)
    det = du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0]
    f = np.sqrt(0.5 * (a + np.sqrt(np.maximum(a * a - 4.0 * det * det, 0.0))))
    f = np.where(ok & np.isfinite(f), f, 0.0)
    F = np.zeros((ny, nx))
    for dy in range(3):
        for dx in range(3):
            F = np.maximum(F, f[dy:dy + 2 * ny:2, dx:dx + 2 * nx:2])
    k = np.floor(np.log2(np.maximum(F, 1.0))).astype(int)
    return np.maximum(cmax >> np.minimum(k, 30), 1)


def _remap_level(stack_level: np.ndarray, maps: np.ndarray, c: int, cmax: int, dst: np.ndarray) -> None:
    if c != cmax:  # texel coordinates at level c: (x + 0.5) c / cmax - 0.5
        maps = maps * np.float32(c / cmax) + np.float32(0.5 * c / cmax - 0.5)
    cv2.remap(stack_level, maps, None, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_TRANSPARENT)


def _merge_rois(views: list[_BoardView]) -> list[tuple[tuple[int, int, int, int], list[_BoardView]]]:
    groups = [(v.roi, [v]) for v in views]
    merged = True
    while merged:
        merged = False
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                a, b = groups[i][0], groups[j][0]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    roi = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    groups[i] = (roi, groups[i][1] + groups[j][1])
                    del groups[j]
                    merged = True
                    break
            if merged:
                break
    return groups


def render_clean(camera: CameraModel, T_world_cam: np.ndarray, boards, textures: TextureCache | None = None,
                 settings: RenderSettings | None = None) -> np.ndarray:
    """The noise-free image (float32 grey levels, H x W) of the boards seen from T_world_cam."""
    settings = settings or (textures.settings if textures is not None else RenderSettings())
    textures = textures or _default_textures(settings)
    s = int(settings.supersample)
    T_world_cam = np.asarray(T_world_cam, dtype=float)
    img = np.full((camera.height, camera.width), settings.background, np.float32)
    views = [v for v in (_plan(camera, T_world_cam, b, settings) for b in boards) if v is not None]
    if not views:
        return img
    rays = _rays(camera, s)
    bg = int(round(settings.background))
    for (u0, v0, u1, v1), group in _merge_rois(views):
        sub = np.full((s * (v1 - v0), s * (u1 - u0)), bg, np.uint8)
        for view in sorted(group, key=lambda v: -v.depth):  # far to near: nearer boards occlude
            bu0, bv0, bu1, bv1 = view.roi
            r = rays[s * bv0:s * bv1, s * bu0:s * bu1]
            maps = cv2.perspectiveTransform(r, view.M)
            if view.masked:  # rays meeting the plane behind the camera see nothing of it
                den = cv2.transform(r, view.n_board.reshape(1, 3))
                np.copyto(maps, np.float32(-1e6), where=(den <= 0)[..., None])
            cmax = view.level
            levels = _tile_levels(maps, cmax)
            ys, xs = slice(s * (bv0 - v0), s * (bv1 - v0)), slice(s * (bu0 - u0), s * (bu1 - u0))
            dst = np.ascontiguousarray(sub[ys, xs])
            if (levels == levels.flat[0]).all():
                _remap_level(textures.level(view.board, int(levels.flat[0])), maps, int(levels.flat[0]), cmax, dst)
            else:
                for (iy, ix), c in np.ndenumerate(levels):
                    ty, tx = slice(iy * _TILE, (iy + 1) * _TILE), slice(ix * _TILE, (ix + 1) * _TILE)
                    part = np.ascontiguousarray(dst[ty, tx])
                    _remap_level(textures.level(view.board, int(c)), np.ascontiguousarray(maps[ty, tx]), int(c), cmax, part)
                    dst[ty, tx] = part
            sub[ys, xs] = dst
        patch = sub.astype(np.float32)
        if s > 1:
            patch = cv2.resize(patch, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
        img[v0:v1, u0:u1] = patch
    if settings.psf_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), settings.psf_sigma_px)
    return img


def add_noise(camera: CameraModel, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Additive Gaussian noise (camera.noise_sigma grey levels), rounded and clipped to uint8.

    The noise comes from OpenCV's generator seeded from ``rng`` (3 ms per frame against 13 ms
    for numpy's), so a seeded rng gives the same images."""
    if camera.noise_sigma <= 0:
        return cv2.add(clean, 0.0, dtype=cv2.CV_8U)
    noise = np.empty(clean.shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    cv2.randn(noise, 0.0, float(camera.noise_sigma))
    return cv2.add(clean, noise, dtype=cv2.CV_8U)


def render_image(camera: CameraModel, T_world_cam: np.ndarray, boards, rng: np.random.Generator,
                 textures: TextureCache | None = None, settings: RenderSettings | None = None) -> np.ndarray:
    """An 8-bit (H, W) camera image of the boards seen from T_world_cam, with image noise."""
    return add_noise(camera, render_clean(camera, T_world_cam, boards, textures, settings), rng)


def render_frames(camera: CameraModel, T_world_cams, boards, rng: np.random.Generator,
                  textures: TextureCache | None = None, settings: RenderSettings | None = None):
    """Generator of rendered images, one per camera pose: stream it to a log writer."""
    textures = textures or _default_textures(settings or RenderSettings())
    for T in T_world_cams:
        yield render_image(camera, T, boards, rng, textures, settings)


def truth_corners(camera: CameraModel, T_world_cam: np.ndarray, boards) -> dict[int, np.ndarray]:
    """Projected true corners {tag id: (4, 2)} of every tag with all corners in front."""
    out = {}
    for b in boards:
        if not hasattr(b, "corners_by_id"):
            continue
        for i, P in b.corners_by_id().items():
            px, front = project(camera, T_world_cam, P)
            if front.all():
                out[i] = px
    return out


def corner_errors(detections: dict[int, np.ndarray], truth: dict[int, np.ndarray]):
    """(ids, detected - true (n, 4, 2), outward unit vectors (n, 4, 2)) for detected tags
    that have a truth; an id without truth is a false detection and is left out."""
    ids = sorted(i for i in detections if i in truth)
    if not ids:
        return np.zeros(0, int), np.zeros((0, 4, 2)), np.zeros((0, 4, 2))
    det = np.stack([detections[i] for i in ids])
    tru = np.stack([truth[i] for i in ids])
    u = det - det.mean(axis=1, keepdims=True)
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    return np.array(ids), det - tru, u


def fit_corner_bias(errors: np.ndarray, outward: np.ndarray) -> CornerBias:
    """Least-squares CornerBias (offset and outward shift) of corner errors (n, 4, 2)."""
    e = errors.reshape(-1, 2)
    u = outward.reshape(-1, 2)
    A = np.zeros((2 * len(e), 3))
    A[0::2, 0] = 1.0
    A[1::2, 1] = 1.0
    A[:, 2] = u.reshape(-1)
    x, *_ = np.linalg.lstsq(A, e.reshape(-1), rcond=None)
    return CornerBias((float(x[0]), float(x[1])), float(x[2]))


def measure_corner_bias(camera: CameraModel, boards, T_world_cams, rng: np.random.Generator,
                        refine: str = "edges", textures: TextureCache | None = None,
                        settings: RenderSettings | None = None) -> tuple[CornerBias, dict]:
    """Render the boards from each pose, detect with ``refine`` (uncorrected), and fit the
    refiner's bias against the projected truth. Returns (bias, statistics in px)."""
    errs, outs, n_truth, n_found, false = [], [], 0, 0, 0
    for T in T_world_cams:
        img = render_image(camera, T, boards, rng, textures, settings)
        truth = truth_corners(camera, T, boards)
        inside = {i: c for i, c in truth.items()
                  if (c[:, 0] >= 0).all() and (c[:, 0] <= camera.width - 1).all()
                  and (c[:, 1] >= 0).all() and (c[:, 1] <= camera.height - 1).all()}
        det = detect_tags(camera, img, refine)
        _, e, u = corner_errors(det, truth)
        errs.append(e)
        outs.append(u)
        n_truth += len(inside)
        n_found += sum(1 for i in det if i in inside)
        false += sum(1 for i in det if i not in truth)
    e, u = np.concatenate(errs), np.concatenate(outs)
    if len(e) == 0:
        raise ValueError("measure_corner_bias: no tag was detected")
    bias = fit_corner_bias(e, u)
    after = (e - np.asarray(bias.offset_px) - bias.outward_px * u).reshape(-1, 2)
    raw = e.reshape(-1, 2)
    norm = np.linalg.norm(after, axis=1)
    stats = {
        "refine": refine, "frames": len(errs), "tags": int(len(e)), "detected_fraction": n_found / max(n_truth, 1),
        "false_detections": false,
        "raw_mean_px": raw.mean(axis=0).tolist(), "raw_rms_px": float(np.sqrt((raw ** 2).sum(1).mean())),
        "offset_px": list(bias.offset_px), "outward_px": bias.outward_px,
        "mean_px": after.mean(axis=0).tolist(), "mean_abs_px": float(norm.mean()),
        "rms_px": float(np.sqrt((norm ** 2).mean())), "p95_px": float(np.percentile(norm, 95)),
        "max_px": float(norm.max()),
    }
    return bias, stats
