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

Detection dominates the cost (benchmarks/camera_path.py); it runs in a process pool over
chunks of frames (joblib, ``workers``) and can be cached in a file (``detections.npz``) so
re-runs skip it. ``tracking`` (the default): within a chunk, ``vision.tracking.TagTracker``
follows the tags of the previous frames from their predicted corners (no quad search in
between; the corners are the full search's to a fraction of their noise, as accurate
against the rendered truth: benchmarks/camera_path.py, rms 0.0228 px both); a tag that
comes into view is found at the next full search, every ``full_every`` frames, at each
chunk's first and after a lost track. ``tracking=False``: every frame searched in full.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable

import numpy as np

from compensation.vision.camera import CameraModel, CornerBias, detect_tags, distortion_jacobian, undistort_pixels

CACHE_NAME = "detections.npz"
_CACHE_VERSION = 3  # 3: keyed by the images' sizes and times, skipped frames kept; no cell-measured bias


@dataclass(frozen=True)
class FrontendOptions:
    refine: str = "edges"            # camera.detect_tags refiner
    corner_bias: CornerBias | None = None   # a bias the user measured for this camera and refiner (None: none)
    workers: int = 2                 # processes for detection (1: in this process)
    chunk: int = 32                  # frames per job
    tracking: bool = True            # follow the tags of the previous frames between full searches
    #                                  (vision.tracking.TagTracker; 2-3x faster, as accurate; a tag that comes
    #                                  into view waits for the next full search); False: a full search every frame
    full_every: int = 10             # with tracking: a full-frame search every this many frames (and at each chunk)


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
    return observations_of_frames(camera, [detections], known)[0]


def observations_of_frames(camera: CameraModel, detections: list[dict[int, np.ndarray]],
                           known: dict[int, np.ndarray]) -> list[FrameObservations]:
    """``observations`` of several frames at once: their corners undistorted in one call
    (each point's iteration is its own: the same numbers as frame by frame), the known
    tags' world corners looked up for all frames together; each frame's arrays are its rows
    of the batch's."""
    tag_ids = [sorted(d) if d else [] for d in detections]
    counts = np.array([4 * len(i) for i in tag_ids], dtype=int)
    if not counts.sum():
        return [FrameObservations.empty() for _ in detections]
    px = stacked_corners([d[i] for d, frame_ids in zip(detections, tag_ids) for i in frame_ids])
    z_all = undistort_pixels(camera, px)
    D_all = distortion_jacobian(camera, z_all)
    ids = np.array([i for frame_ids in tag_ids for i in frame_ids], dtype=int)
    found, P_w = corners_of_known_tags(ids, known)
    tag, corner, is_known = np.repeat(ids, 4), np.tile(np.arange(4), len(ids)), np.repeat(found, 4)
    vel = np.zeros((len(px), 2))
    out = []
    ends = np.cumsum(counts)
    for a, b in zip((ends - counts).tolist(), ends.tolist()):
        if a == b:
            out.append(FrameObservations.empty())
            continue
        out.append(FrameObservations(tag[a:b], corner[a:b], px[a:b], z_all[a:b], D_all[a:b], is_known[a:b],
                                     P_w[a:b], vel[a:b]))
    return out


def stacked_corners(corners: list) -> np.ndarray:
    """(4 n, 2) float pixels of n tags' (4, 2) corners (any array of 8 values each)."""
    try:
        px = np.array(corners, dtype=float)
    except ValueError:      # of differing shapes: each on its own (reshape names a wrong one)
        px = None
    if px is None or px.size != 8 * len(corners):
        px = np.concatenate([np.asarray(c, dtype=float).reshape(4, 2) for c in corners])
    return px.reshape(-1, 2)


def corners_of_known_tags(ids: np.ndarray, known: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(found (n,) bool, P_w (4 n, 3)) of tag ids: whether each is a known board's tag, and
    its (4, 3) world corners (NaN for the others)."""
    P_w = np.full((len(ids), 4, 3), np.nan)
    found = np.zeros(len(ids), bool)
    if known:
        kid = np.fromiter(known.keys(), dtype=int, count=len(known))
        order = np.argsort(kid)
        pos = np.minimum(np.searchsorted(kid[order], ids), len(kid) - 1)
        found = kid[order][pos] == ids
        if found.any():
            table = np.array([np.asarray(c, dtype=float).reshape(4, 3) for c in known.values()])
            P_w[found] = table[order[pos[found]]]
    return found, P_w.reshape(-1, 3)


# ------------------------------------------------------------------------------------
# detection over a log


def read_grey(path: str | Path, camera: CameraModel | None = None) -> tuple[np.ndarray | None, str]:
    """A frame as the detector takes it: 8-bit single channel. Colour (BGR, BGRA) is
    converted to grey and 16-bit scaled to 8 bits; returns (image, note) with note ""
    or "colour" / "16-bit" for a converted frame, or (None, reason) for a frame that cannot
    be used: missing, empty, truncated or corrupt (no decoder reads it), or of another size
    than the camera's."""
    import cv2  # noqa: PLC0415
    p = Path(path)
    if not p.is_file():
        return None, "missing"
    if p.stat().st_size == 0:
        return None, "empty file"
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        return None, "truncated or corrupt (not a readable image)"
    note = ""
    if img.dtype == np.uint16:
        img, note = (img >> 8).astype(np.uint8), "16-bit"
    elif img.dtype != np.uint8:
        return None, f"unsupported pixel type {img.dtype}"
    if img.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(img.shape[2])
        if code is None:
            return None, f"{img.shape[2]} channels"
        img, note = cv2.cvtColor(img, code), "colour"
    if camera is not None and img.shape[:2] != (camera.height, camera.width):
        return None, f"{img.shape[1]} x {img.shape[0]} pixels, the camera's are {camera.width} x {camera.height}"
    return img, note


def _detect_chunk(camera: CameraModel, paths: list[str], refine: str, corner_bias: CornerBias | None,
                  border_bits: tuple = (1,), full_every: int | None = None):
    """Detections of consecutive frames; full_every: with a TagTracker per tag border (None: each frame alone)."""
    import cv2  # noqa: PLC0415
    cv2.setNumThreads(1)
    trackers = None
    if full_every is not None:
        from compensation.vision.tracking import TagTracker, TrackingOptions  # noqa: PLC0415
        trackers = {bits: TagTracker(camera, refine, corner_bias, bits, options=TrackingOptions(full_every=full_every))
                    for bits in border_bits}
    out = []
    for p in paths:
        img, note = read_grey(p, camera)
        if img is None:
            out.append((None, note))
            continue
        det: dict = {}
        for bits in border_bits:   # one pass per tag border the log's boards carry (Kalibr's grids: 2)
            if trackers is not None:
                det.update(trackers[bits].detect(img))
            else:
                det.update(detect_tags(camera, img, refine=refine, bias=corner_bias, border_bits=bits))
        out.append((det, note))
    return out


def _tracking_every(options: FrontendOptions) -> int | None:
    return int(options.full_every) if options.tracking else None


def _border_bits(log) -> tuple:
    bits = sorted({int(getattr(b, "border_bits", 1)) for b in getattr(log, "boards", []) if hasattr(b, "ids")})
    return tuple(bits) or (1,)


def _cache_key(log, options: FrontendOptions, frames: np.ndarray | None = None) -> str:
    """The detections' identity: the log's stamps and camera, the detector, the frames
    detected, and every image's name, size and modification time (a re-rendered or
    replaced image is detected afresh)."""
    h = hashlib.sha1()
    h.update(np.asarray(log.cam_stamps_ns, dtype=np.int64).tobytes())
    h.update(repr(log.camera).encode())
    h.update(f"{options.refine}/{options.corner_bias}/{_CACHE_VERSION}".encode())
    if options.tracking:
        h.update(f"tracking2/{options.full_every}/{options.chunk}".encode())   # 2: tags followed, not re-searched
    if _border_bits(log) != (1,):
        h.update(f"border_bits{_border_bits(log)}".encode())
    paths = log.image_paths if frames is None else [log.image_paths[int(k)] for k in frames]
    if frames is not None:
        h.update(b"frames" + np.asarray(frames, dtype=np.int64).tobytes())
    for p in paths:
        try:
            st = os.stat(p)
            stamp = f"{st.st_size}/{st.st_mtime_ns}"
        except OSError:
            stamp = "missing"
        h.update(f"{Path(p).name}/{stamp};".encode())
    return h.hexdigest()


def save_detections(path: str | Path, detections: list[dict], key: str = "", stats: dict | None = None) -> None:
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
                        n_frames=np.int64(len(detections)), key=np.array(key),
                        stats=np.array(json.dumps(stats or {})))
    os.replace(tmp, path)


def load_detections(path: str | Path, key: str | None = None, with_stats: bool = False):
    """Detections saved by ``save_detections``; None if the file is missing, unreadable or
    was made for another log, other images or another detector (key mismatch). with_stats:
    (detections, the skipped and converted frames saved with them)."""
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
            stats = json.loads(str(f["stats"])) if "stats" in f.files else {}
    except (OSError, KeyError, ValueError):
        return None
    return (out, stats) if with_stats else out


CORNERS_CSV = "corners.csv"   # detections made by another tool, beside (or instead of) the images


def detections_from_csv(log, path: Path, index: np.ndarray, say=lambda _m: None) -> tuple[list[dict], dict]:
    """Detections of a log from its cam0/corners.csv (compensation.io.camera_inputs: t_ns,
    tag_id, corner 0-3 in each board's own order, u_px, v_px), converted to the detector's
    corner order of the log's boards; every t_ns must be a stamp of cam0/data.csv."""
    from compensation.io.camera_inputs import read_corners_csv  # noqa: PLC0415
    from robots.io import TableError  # noqa: PLC0415
    start = time.perf_counter()
    frames = read_corners_csv(path).frames(list(log.boards))
    pos = {int(s): k for k, s in enumerate(np.asarray(log.cam_stamps_ns, dtype=np.int64))}
    extra = [t for t in frames if t not in pos]
    if extra:
        raise TableError(f"{path}: t_ns {extra[0]} is not a stamp of {Path(log.root) / 'cam0' / 'data.csv'}")
    out: list[dict] = [{} for _ in range(len(log.cam_stamps_ns))]
    wanted = set(int(k) for k in index)
    for t, det in frames.items():
        if pos[t] in wanted:
            out[pos[t]] = det
    say(f"detection: {len(frames)} frames, {sum(len(d) for d in frames.values())} tags from {path} (not detected here)")
    return out, {"seconds": time.perf_counter() - start, "seconds_per_frame": float("nan"), "workers": 0,
                 "cached": False, "source": str(path), "unreadable_frames": [], "unreadable": [], "converted": []}


def detect_log(log, options: FrontendOptions | None = None, cache_dir: str | Path | None = None,
               progress: Callable[[str], None] | None = None, frames: np.ndarray | None = None,
               cache_name: str = CACHE_NAME) -> tuple[list[dict], dict]:
    """Detect the tags of every frame of a EuRoC log (or of the given frame indices only):
    one {tag id: (4, 2) px} per frame of the log ({} for frames not detected), and
    statistics {seconds, seconds_per_frame (wall), workers, cached, unreadable_frames (frame
    indices), unreadable ([{frame, file, reason}]), converted ([{frame, file, kind}])}.

    A frame that cannot be read (missing, empty, truncated, corrupt, of another size) is
    skipped, listed and named in the progress; colour and 16-bit frames are converted. With
    ``cache_dir``, detections are read from / written to cache_dir/cache_name, keyed by the
    images' names, sizes and modification times; a whole-log cache serves any frame subset.
    A log with ``cam0/corners.csv`` (another tool's detections) is not detected: its
    corners are read instead (``detections_from_csv``)."""
    options = options or FrontendOptions()
    say = progress or (lambda _m: None)
    n_all = len(log.image_paths)
    index = np.arange(n_all) if frames is None else np.asarray(frames, dtype=int)
    given = Path(log.root) / "cam0" / CORNERS_CSV
    if given.exists():
        return detections_from_csv(log, given, index, say)
    cache = Path(cache_dir) / cache_name if cache_dir is not None else None
    full_cache = Path(cache_dir) / CACHE_NAME if cache_dir is not None else None
    key = _cache_key(log, options, None if frames is None else index)
    if cache is not None:
        for path, k in ((full_cache, _cache_key(log, options)), (cache, key)):
            hit = load_detections(path, k, with_stats=True)
            if hit is not None and len(hit[0]) == n_all:
                say(f"detection: {len(index)} frames from the cache {path}")
                return hit[0], {"seconds": 0.0, "seconds_per_frame": float("nan"), "workers": 0, "cached": True,
                                **hit[1]}
    paths = [str(log.image_paths[int(k)]) for k in index]
    bits = _border_bits(log)
    n = len(paths)
    start = time.perf_counter()
    chunks = [paths[i:i + options.chunk] for i in range(0, n, options.chunk)]
    results: list = []
    workers = max(1, int(options.workers))
    if workers > 1 and len(chunks) > 1:
        from joblib import Parallel, delayed  # noqa: PLC0415
        par = Parallel(n_jobs=workers, backend="loky", return_as="generator")
        done = 0
        for part in par(delayed(_detect_chunk)(log.camera, c, options.refine, options.corner_bias, bits,
                                               _tracking_every(options)) for c in chunks):
            results.extend(part)
            done += len(part)
            if len(chunks) >= 10 and (done // options.chunk) % max(1, len(chunks) // 10) == 0:
                say(f"  detection: {done}/{n} frames ({done / (time.perf_counter() - start):.0f} frames/s)")
    else:
        for c in chunks:
            results.extend(_detect_chunk(log.camera, c, options.refine, options.corner_bias, bits,
                                         _tracking_every(options)))
    out: list[dict] = [{} for _ in range(n_all)]
    unreadable, converted = [], []
    for k, p, (det, note) in zip(index.tolist(), paths, results):
        if det is None:
            unreadable.append({"frame": int(k), "file": p, "reason": note})
            continue
        out[k] = det
        if note:
            converted.append({"frame": int(k), "file": p, "kind": note})
    seconds = time.perf_counter() - start
    stats = {"unreadable_frames": [u["frame"] for u in unreadable], "unreadable": unreadable,
             "converted": converted}
    say(f"detection: {n} frames in {seconds:.1f} s ({seconds / max(n, 1) * 1e3:.1f} ms a frame wall, "
        f"{workers} workers, image reading included)")
    if unreadable:
        say(f"detection: skipped {len(unreadable)} unreadable frames (first: {unreadable[0]['file']}: "
            f"{unreadable[0]['reason']})")
    if converted:
        say(f"detection: converted {len(converted)} {converted[0]['kind']} frames to 8-bit grey "
            f"(first: {converted[0]['file']})")
    if cache is not None:
        save_detections(cache, out, key, stats)
    return out, {"seconds": seconds, "seconds_per_frame": seconds / max(n, 1), "workers": workers,
                 "cached": False, **stats}
