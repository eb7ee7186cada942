"""The visual front end: AprilTag detections of every frame turned into corner observations.

Per frame, ``camera.detect_tags`` (the edge-fit refiner; no bias correction unless the
user gives a CornerBias measured for the camera) gives {tag id: (4, 2) corners}. Tag identity is the data
association: corner c of tag i is the same physical point in every frame. Tags of the
log's known boards have known corners in the world (board) frame; any other tag is an
unknown landmark, one 3-D point per corner, which the estimator initialises and estimates.

An observation holds the tag id, the corner index (aruco order 0..3), the pixel, the
undistorted normalised coordinates z (cv2.undistortPoints iterated to convergence), the
distortion Jacobian D = d(pixel)/d(z) at z (so the estimator weighs the normalised-plane
residual exactly like a pixel one) and, for known tags, the world point. The image
velocity of a corner (normalised units / s, for the time-offset term) is filled in by the
estimator from the body's motion (``camera_residual.predicted_image_velocity``).

Detection dominates the cost (10-25 ms a frame); it is excluded from the estimator's
real-time budget, runs in a process pool over frames (joblib, ``workers``) and can be
cached in a file (``detections.npz``) so re-runs skip it.
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from compensation.vision.camera import CameraModel, CornerBias, detect_tags, undistort_pixels

CACHE_NAME = "detections.npz"
_CACHE_VERSION = 2   # 2: the edge refiner's seed is the contour's half pixel, no cell-measured bias


@dataclass(frozen=True)
class FrontendOptions:
    refine: str = "edges"            # camera.detect_tags refiner
    corner_bias: CornerBias | None = None   # a bias the user measured for this camera and refiner (None: none)
    workers: int = 2                 # processes for detection (1: in this process)
    chunk: int = 32                  # frames per job


@dataclass
class FrameObservations:
    """The corner observations of one frame (n corners, sorted by tag id then corner)."""

    tag: np.ndarray        # (n,) int
    corner: np.ndarray     # (n,) int 0..3
    px: np.ndarray         # (n, 2) pixels (bias-corrected)
    z: np.ndarray          # (n, 2) normalised undistorted coordinates
    D: np.ndarray          # (n, 2, 2) d pixel / d z at z
    known: np.ndarray      # (n,) bool: the corner of a tag on a known board
    P_w: np.ndarray        # (n, 3) world point of known corners (NaN for unknown)
    vel: np.ndarray        # (n, 2) image velocity of z, 1/s (set by the estimator; 0 until then)

    @property
    def n(self) -> int:
        return len(self.tag)

    @property
    def tags(self) -> np.ndarray:
        return np.unique(self.tag)

    @property
    def n_known_tags(self) -> int:
        return int(np.unique(self.tag[self.known]).size)

    def keys(self) -> np.ndarray:
        """Corner keys tag * 4 + corner (the data association)."""
        return self.tag * 4 + self.corner

    def subset(self, mask: np.ndarray) -> "FrameObservations":
        return FrameObservations(self.tag[mask], self.corner[mask], self.px[mask], self.z[mask], self.D[mask],
                                 self.known[mask], self.P_w[mask], self.vel[mask])

    @classmethod
    def empty(cls) -> "FrameObservations":
        return cls(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                   np.zeros(0, bool), np.zeros((0, 3)), np.zeros((0, 2)))


# ------------------------------------------------------------------------------------
# geometry


def distortion_jacobian(camera: CameraModel, z: np.ndarray) -> np.ndarray:
    """d pixel / d z (..., 2, 2) of the radial-tangential model at normalised points z (..., 2)."""
    x, y = z[..., 0], z[..., 1]
    r2 = x * x + y * y
    k1, k2, k3, p1, p2 = camera.k1, camera.k2, camera.k3, camera.p1, camera.p2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)                 # d radial / d r2
    J = np.empty(z.shape[:-1] + (2, 2))
    J[..., 0, 0] = camera.fx * (radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x)
    J[..., 0, 1] = camera.fx * (2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y)
    J[..., 1, 0] = camera.fy * (2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y)
    J[..., 1, 1] = camera.fy * (radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x)
    return J


def board_corners(boards) -> dict[int, np.ndarray]:
    """{tag id: (4, 3) world corners} of every tag on the known boards (AprilTag grids)."""
    out: dict[int, np.ndarray] = {}
    for b in boards:
        if hasattr(b, "corners_by_id"):
            out.update(b.corners_by_id("world"))
    return out


def observations(camera: CameraModel, detections: dict[int, np.ndarray], known: dict[int, np.ndarray]
                 ) -> FrameObservations:
    """The observations of one frame's detections {tag id: (4, 2) px}; ``known`` maps the
    ids of the known boards' tags to their (4, 3) world corners."""
    if not detections:
        return FrameObservations.empty()
    ids = np.array(sorted(detections), dtype=int)
    px = np.stack([np.asarray(detections[i], dtype=float).reshape(4, 2) for i in ids]).reshape(-1, 2)
    tag = np.repeat(ids, 4)
    corner = np.tile(np.arange(4), len(ids))
    z = undistort_pixels(camera, px)
    D = distortion_jacobian(camera, z)
    is_known = np.array([i in known for i in tag], dtype=bool)
    P_w = np.full((len(tag), 3), np.nan)
    if is_known.any():
        P_w[is_known] = np.stack([known[i] for i in ids if i in known]).reshape(-1, 3)
    return FrameObservations(tag, corner, px, z, D, is_known, P_w, np.zeros((len(tag), 2)))


# ------------------------------------------------------------------------------------
# detection over a log


def _detect_chunk(camera: CameraModel, paths: list[str], refine: str, corner_bias: CornerBias | None):
    import cv2  # noqa: PLC0415
    cv2.setNumThreads(1)
    out = []
    for p in paths:
        img = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        if img is None:
            out.append(None)
            continue
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        out.append(detect_tags(camera, img, refine=refine, bias=corner_bias))
    return out


def _cache_key(log, options: FrontendOptions) -> str:
    h = hashlib.sha1()
    h.update(np.asarray(log.cam_stamps_ns, dtype=np.int64).tobytes())
    h.update(repr(log.camera).encode())
    h.update(f"{options.refine}/{options.corner_bias}/{_CACHE_VERSION}".encode())
    for p in log.image_paths:
        h.update(str(Path(p).name).encode())
    return h.hexdigest()


def save_detections(path: str | Path, detections: list[dict], key: str = "") -> None:
    """Detections of a log, one dict per frame, to an .npz file (written atomically)."""
    frame, tag, corners = [], [], []
    for k, d in enumerate(detections):
        for i, c in (d or {}).items():
            frame.append(k)
            tag.append(int(i))
            corners.append(np.asarray(c, dtype=float).reshape(4, 2))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, frame=np.array(frame, dtype=np.int64), tag=np.array(tag, dtype=np.int64),
                        corners=np.array(corners, dtype=float).reshape(-1, 4, 2),
                        n_frames=np.int64(len(detections)), key=np.array(key))
    os.replace(tmp, path)


def load_detections(path: str | Path, key: str | None = None) -> list[dict] | None:
    """Detections saved by ``save_detections``; None if the file is missing, unreadable or
    was made for another log or detector (key mismatch)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            if key is not None and str(f["key"]) != key:
                return None
            n = int(f["n_frames"])
            out: list[dict] = [{} for _ in range(n)]
            for k, i, c in zip(f["frame"], f["tag"], f["corners"]):
                out[int(k)][int(i)] = c
    except (OSError, KeyError, ValueError):
        return None
    return out


def detect_log(log, options: FrontendOptions | None = None, cache_dir: str | Path | None = None,
               progress: Callable[[str], None] | None = None) -> tuple[list[dict], dict]:
    """Detect the tags of every frame of a EuRoC log: (one {tag id: (4, 2) px} per frame,
    statistics {seconds, seconds_per_frame (wall), workers, cached}). With ``cache_dir``, the
    detections are read from / written to cache_dir/detections.npz."""
    options = options or FrontendOptions()
    say = progress or (lambda _m: None)
    key = _cache_key(log, options)
    cache = Path(cache_dir) / CACHE_NAME if cache_dir is not None else None
    if cache is not None:
        hit = load_detections(cache, key)
        if hit is not None and len(hit) == len(log.image_paths):
            say(f"detection: {len(hit)} frames from the cache {cache}")
            return hit, {"seconds": 0.0, "seconds_per_frame": float("nan"), "workers": 0, "cached": True}
    paths = [str(p) for p in log.image_paths]
    n = len(paths)
    start = time.perf_counter()
    chunks = [paths[i:i + options.chunk] for i in range(0, n, options.chunk)]
    results: list = []
    workers = max(1, int(options.workers))
    if workers > 1 and len(chunks) > 1:
        from joblib import Parallel, delayed  # noqa: PLC0415
        par = Parallel(n_jobs=workers, backend="loky", return_as="generator")
        done = 0
        for part in par(delayed(_detect_chunk)(log.camera, c, options.refine, options.corner_bias) for c in chunks):
            results.extend(part)
            done += len(part)
            if len(chunks) >= 10 and (done // options.chunk) % max(1, len(chunks) // 10) == 0:
                say(f"  detection: {done}/{n} frames ({done / (time.perf_counter() - start):.0f} frames/s)")
    else:
        for c in chunks:
            results.extend(_detect_chunk(log.camera, c, options.refine, options.corner_bias))
    bad = [i for i, r in enumerate(results) if r is None]
    results = [r if r is not None else {} for r in results]
    seconds = time.perf_counter() - start
    stats = {"seconds": seconds, "seconds_per_frame": seconds / max(n, 1), "workers": workers,
             "cached": False, "unreadable_frames": bad}
    say(f"detection: {n} frames in {seconds:.1f} s ({seconds / max(n, 1) * 1e3:.1f} ms a frame wall, "
        f"{workers} workers, image reading included)")
    if cache is not None:
        save_detections(cache, results, key)
    return results, stats
