"""Camera intrinsic calibration from views of a calibration board (issue 5, item 1).

Two kinds of board (compensation.vision.boards):

- a ChArUco board (``CharucoTarget``): chessboard corners found by OpenCV's
  ``cv2.aruco.CharucoDetector`` (markers give the identities, the corners are saddle
  points refined by ``cornerSubPix``: no model of the camera is needed to find them);
- an AprilTag grid of known geometry (``TagBoard``): the tags' four corners each, found by
  ``compensation.vision.camera.detect_tags``. Its default "edges" refiner fits the tag
  sides in undistorted coordinates and so needs a camera model: without one the OpenCV
  sub-pixel refiner (with its measured inward bias removed) gives a first calibration, and
  ``refine_with_edges`` re-detects with the edge fit through that first model.

The calibration itself is ``cv2.calibrateCameraExtended`` (Zhang's method: homography
initialisation, then Levenberg-Marquardt over intrinsics and every view's pose), which
also returns the standard deviations of the intrinsics (from the Jacobian and the residual
variance) and the per-view RMS. The model is OpenCV's / EuRoC's radial-tangential one
(k1, k2, p1, p2; k3 held at 0 unless asked for, as the reference cell's camera has none).

Pixels follow OpenCV (and compensation.vision.camera): the centre of the first pixel is
(0, 0). Arrays in, arrays out; ``calibrate_from_log`` is the edge that reads a EuRoC log.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from robots.transforms import invert_transform, make_transform

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
MIN_POINTS_PER_VIEW = 8


@dataclass
class CalibrationViews:
    """Board observations: per view, board-frame points (n_i, 3) and their pixels (n_i, 2)."""

    object_points: list = field(default_factory=list)
    image_points: list = field(default_factory=list)
    frames: list = field(default_factory=list)      # index of each view in the input images
    point_ids: list = field(default_factory=list)   # board point ids per view (corner or tag*4+corner)

    def __len__(self) -> int:
        return len(self.object_points)

    @property
    def n_points(self) -> int:
        return int(sum(len(p) for p in self.image_points))

    def add(self, obj: np.ndarray, img: np.ndarray, frame: int = -1, ids: np.ndarray | None = None) -> bool:
        obj = np.asarray(obj, dtype=float).reshape(-1, 3)
        img = np.asarray(img, dtype=float).reshape(-1, 2)
        if len(obj) != len(img):
            raise ValueError("CalibrationViews.add: as many board points as pixels are needed")
        if len(obj) < MIN_POINTS_PER_VIEW or _collinear(obj):
            return False
        self.object_points.append(obj)
        self.image_points.append(img)
        self.frames.append(int(frame))
        self.point_ids.append(np.arange(len(obj)) if ids is None else np.asarray(ids).ravel())
        return True


def _collinear(P: np.ndarray) -> bool:
    c = P - P.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[1] <= 1e-6 * max(s[0], 1e-12))


# ------------------------------------------------------------------------------------
# detection


def detect_charuco(image: np.ndarray, target, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Chessboard corners of a ChArUco target in an 8-bit image: (ids (n,), pixels (n, 2))
    (ids index ``target.corners_board()``); empty arrays when the board is not found.

    refine: refine the corners again with ``cornerSubPix`` in a window sized to the view:
    half-size 0.5 of the white margin between a square's corner and its marker, in pixels.
    OpenCV's fixed window reaches into the markers when the board is small in the image (0.18 px
    rms, outliers to 0.7 px, on the reference cell's renders at 0.3-0.55 m). A larger window
    (0.8 of the margin, this function until issue 13) is as precise per corner (0.05 px rms) but
    biased with the perspective: 40 views at 0.35-0.8 m, up to 45 deg, gave fx and fy +0.7 px
    (4 of their stated sigmas); at 0.5 of the margin +0.1 px (0.5 sigma), 0.055 px rms."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError("detect_charuco needs a single-channel uint8 image")
    corners, ids, _, _ = _charuco_detector(target).detectBoard(image)
    if ids is None or len(ids) == 0:
        return np.zeros(0, int), np.zeros((0, 2))
    ids = ids.ravel().astype(int)
    px = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    if refine and len(ids) >= 2:
        d = np.linalg.norm(px[:, None, 0] - px[None, :, 0], axis=-1)
        np.fill_diagonal(d, np.inf)
        square_px = float(np.median(d.min(axis=1)))  # neighbouring corners are one square apart
        margin_px = square_px * (target.square_size - target.marker_size) / (2.0 * target.square_size)
        win = int(np.clip(np.floor(0.5 * margin_px), 2, 15))
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        px = cv2.cornerSubPix(image, px, (win, win), (-1, -1), crit)
    return ids, np.asarray(px, dtype=float).reshape(-1, 2)


_CHARUCO_DETECTORS: dict = {}


def _charuco_detector(target) -> cv2.aruco.CharucoDetector:
    key = (target.squares_x, target.squares_y, target.square_size, target.marker_size, target.first_id)
    if key not in _CHARUCO_DETECTORS:
        _CHARUCO_DETECTORS[key] = cv2.aruco.CharucoDetector(target.opencv_board())
    return _CHARUCO_DETECTORS[key]


def detect_grid(image: np.ndarray, board, camera=None, refine: str | None = None,
                thresholds: str = "one") -> tuple[np.ndarray, np.ndarray]:
    """Tag corners of an AprilTag grid (TagBoard or Kalibr's AprilGrid): (point ids = 4 * tag
    index on the board + corner in the detector's order, pixels (n, 2)). refine defaults to
    "edges" with a camera model, "subpix" without one; thresholds: camera.detector_parameters'."""
    from compensation.vision.camera import CameraModel, detect_tags  # noqa: PLC0415
    refine = refine or ("edges" if camera is not None else "subpix")
    if refine == "edges" and camera is None:
        raise ValueError("detect_grid: the edges refiner needs a camera model (a first calibration)")
    cam = camera if camera is not None else CameraModel(width=image.shape[1], height=image.shape[0])
    det = detect_tags(cam, image, refine=refine, border_bits=int(getattr(board, "border_bits", 1)),
                      thresholds=thresholds)
    return grid_points(det, board)


def grid_points(detections: dict, board) -> tuple[np.ndarray, np.ndarray]:
    """Tag detections {tag id: (4, 2) px, detector order} of a tag grid as (point ids, pixels (n, 2))."""
    first = int(board.first_id)
    ids, px = [], []
    for tag_id, c in sorted(detections.items()):
        k = int(tag_id) - first
        if 0 <= k < board.n_tags:
            ids.append(4 * k + np.arange(4))
            px.append(np.asarray(c, dtype=float).reshape(4, 2))
    if not ids:
        return np.zeros(0, int), np.zeros((0, 2))
    return np.concatenate(ids), np.concatenate(px)


def detect_checkerboard(image: np.ndarray, board) -> tuple[np.ndarray, np.ndarray]:
    """Inner corners of a Checkerboard by OpenCV's sector-based detector
    (``findChessboardCornersSB``, sub-pixel by construction): (ids (n,), pixels (n, 2)), the
    whole board or nothing."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError("detect_checkerboard needs a single-channel uint8 image")
    ok, px = cv2.findChessboardCornersSB(image, (board.target_cols, board.target_rows),
                                         flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    if not ok:
        return np.zeros(0, int), np.zeros((0, 2))
    return np.arange(board.n_points), np.asarray(px, dtype=float).reshape(-1, 2)


def detect_target(image: np.ndarray, board, camera=None, refine: str | None = None,
                  thresholds: str = "one") -> tuple[np.ndarray, np.ndarray]:
    """The points of any calibration target in an image: (ids into ``board_points``, pixels (n, 2))."""
    from compensation.vision.boards import target_kind  # noqa: PLC0415
    kind = target_kind(board)
    if kind == "charuco":
        return detect_charuco(image, board)
    if kind == "checkerboard":
        return detect_checkerboard(image, board)
    return detect_grid(image, board, camera, refine, thresholds)


def board_points(board) -> np.ndarray:
    """Board-frame points indexed by the ids of detect_target (detect_charuco, detect_grid,
    detect_checkerboard), (n, 3)."""
    P = board.corners_board()
    return P.reshape(-1, 3)


def collect_views(images, board, camera=None, refine: str | None = None, frames=None,
                  thresholds: str = "one") -> CalibrationViews:
    """Detect the board in each image and keep the views with enough points."""
    P = board_points(board)
    views = CalibrationViews()
    for k, img in enumerate(images):
        ids, px = detect_target(img, board, camera, refine, thresholds)
        views.add(P[ids], px, frames[k] if frames is not None else k, ids)
    return views


# ------------------------------------------------------------------------------------
# calibration


@dataclass
class IntrinsicsResult:
    """The calibrated camera: K, distortion (k1, k2, p1, p2, k3), the fit's quality and the
    parameters' standard deviations (1 sigma, OpenCV's from the residual variance)."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms_px: float                  # reprojection RMS over all points (OpenCV's retval)
    std: dict                      # {fx, fy, cx, cy, k1, k2, p1, p2, k3}: 1 sigma (0 when held fixed)
    per_view_rms_px: np.ndarray    # (V,)
    T_cam_board: np.ndarray        # (V, 4, 4) board pose in each view
    n_views: int
    n_points: int
    frames: list
    fixed: tuple = ()

    @property
    def values(self) -> dict:
        d = np.zeros(5)
        d[: min(5, len(self.dist))] = self.dist[:5]
        return {"fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]), "cx": float(self.K[0, 2]),
                "cy": float(self.K[1, 2]), "k1": float(d[0]), "k2": float(d[1]), "p1": float(d[2]),
                "p2": float(d[3]), "k3": float(d[4])}

    def camera(self, base=None):
        """A compensation.vision.camera.CameraModel with these intrinsics (rate and noise from base)."""
        from compensation.vision.camera import CameraModel  # noqa: PLC0415
        base = base or CameraModel(width=self.image_size[0], height=self.image_size[1])
        return replace(base, width=self.image_size[0], height=self.image_size[1], **self.values)

    def as_dict(self) -> dict:
        return {"values": self.values, "std": {k: float(v) for k, v in self.std.items()},
                "rms_px": float(self.rms_px), "n_views": int(self.n_views), "n_points": int(self.n_points),
                "image_size": [int(v) for v in self.image_size], "fixed": list(self.fixed),
                "per_view_rms_px": [float(v) for v in self.per_view_rms_px]}


def calibrate_intrinsics(views: CalibrationViews, image_size: tuple[int, int], *, guess=None,
                         estimate_k3: bool = False, fix_principal_point: bool = False,
                         fix_aspect_ratio: bool = False, zero_tangential: bool = False,
                         max_iterations: int = 200) -> IntrinsicsResult:
    """Calibrate from board views with cv2.calibrateCameraExtended.

    image_size: (width, height). guess: a CameraModel (or 3x3 K) to start from (otherwise
    OpenCV's homography initialisation). Returns the intrinsics, the reprojection RMS, the
    standard deviations and each view's board pose."""
    if len(views) < 3:
        raise ValueError(f"calibrate_intrinsics: at least 3 views of the board are needed, got {len(views)}")
    w, h = int(image_size[0]), int(image_size[1])
    flags, fixed = 0, []
    if not estimate_k3:
        flags |= cv2.CALIB_FIX_K3
        fixed.append("k3")
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
        fixed += ["cx", "cy"]
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
        fixed += ["p1", "p2"]
    K0, d0 = None, None
    if guess is not None:
        if hasattr(guess, "K"):
            K0, d0 = guess.K.copy(), guess.dist.copy()
        else:
            K0, d0 = np.asarray(guess, dtype=float).copy(), np.zeros(5)
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    elif fix_principal_point:
        K0 = np.array([[1.0, 0, (w - 1) / 2.0], [0, 1.0, (h - 1) / 2.0], [0, 0, 1.0]])
        d0 = np.zeros(5)
    obj = [np.asarray(p, np.float32).reshape(-1, 1, 3) for p in views.object_points]
    img = [np.asarray(p, np.float32).reshape(-1, 1, 2) for p in views.image_points]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(max_iterations), 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, (w, h), K0, d0, flags=flags, criteria=crit)
    dist = np.asarray(dist, dtype=float).ravel()
    std_in = np.asarray(std_in, dtype=float).ravel()
    std = {name: float(std_in[i]) if i < len(std_in) else 0.0 for i, name in enumerate(INTRINSIC_NAMES)}
    T = np.stack([make_transform(cv2.Rodrigues(r)[0], np.asarray(t, float).ravel()) for r, t in zip(rvecs, tvecs)])
    return IntrinsicsResult(K=np.asarray(K, dtype=float), dist=np.pad(dist, (0, max(0, 5 - len(dist))))[:5],
                            image_size=(w, h), rms_px=float(rms), std=std,
                            per_view_rms_px=np.asarray(per_view, dtype=float).ravel(), T_cam_board=T,
                            n_views=len(views), n_points=views.n_points, frames=list(views.frames),
                            fixed=tuple(fixed))


def calibrate_from_images(images, board, image_size: tuple[int, int] | None = None, *, refine_with_edges: bool = True,
                          **options) -> IntrinsicsResult:
    """Detect the board in each image and calibrate. For an AprilTag grid the first pass
    uses the (bias-corrected) sub-pixel refiner; with refine_with_edges the tags are
    detected again with the edge fit through the first model and calibrated again."""
    images = list(images)
    if not images:
        raise ValueError("calibrate_from_images: no images")
    size = image_size or (images[0].shape[1], images[0].shape[0])
    views = collect_views(images, board)
    result = calibrate_intrinsics(views, size, **options)
    if refine_with_edges and hasattr(board, "n_tags"):
        cam = result.camera()
        views = collect_views(images, board, camera=cam, refine="edges")
        result = calibrate_intrinsics(views, size, guess=cam, **options)
    return result


def calibrate_from_log(log, board=None, max_views: int = 40, **options) -> IntrinsicsResult:
    """Calibrate the camera of a EuRoC log (compensation.io.euroc.EurocLog, or its
    directory) from its frames of a board (default: the log's ChArUco target if it lists
    one, else its first tag grid). Uses at most max_views frames spread over the log."""
    from compensation.io.euroc import EurocLog, read_euroc  # noqa: PLC0415
    log = log if isinstance(log, EurocLog) else read_euroc(log)
    if board is None:
        boards = log.boards
        if not boards:
            raise ValueError(f"{log.root}: cam0/sensor.yaml lists no board to calibrate from")
        board = next((b for b in boards if hasattr(b, "squares_x")), boards[0])
    n = len(log.image_paths)
    if n == 0:
        raise ValueError(f"{log.root}: the log has no frames")
    frames = np.unique(np.linspace(0, n - 1, min(n, 4 * max_views)).round().astype(int))
    P = board_points(board)
    charuco = not hasattr(board, "n_tags")
    found = []
    for k in frames:
        img = log.image(int(k))
        ids, px = detect_target(img, board)
        if len(ids) >= MIN_POINTS_PER_VIEW:
            found.append((int(k), ids, px))
    if len(found) > max_views:
        keep = np.unique(np.linspace(0, len(found) - 1, max_views).round().astype(int))
        found = [found[i] for i in keep]
    views = CalibrationViews()
    for k, ids, px in found:
        views.add(P[ids], px, k, ids)
    size = (log.camera.width, log.camera.height)
    result = calibrate_intrinsics(views, size, **options)
    if not charuco:
        cam = result.camera(log.camera)
        views = CalibrationViews()
        for k, _, _ in found:
            ids, px = detect_grid(log.image(k), board, camera=cam, refine="edges")
            views.add(P[ids], px, k, ids)
        result = calibrate_intrinsics(views, size, guess=cam, **options)
    return result


def reprojection_errors(result: IntrinsicsResult, views: CalibrationViews) -> list[np.ndarray]:
    """Per view, the pixel residuals (n_i, 2) of the calibrated model (detected - projected)."""
    out = []
    for T, obj, img in zip(result.T_cam_board, views.object_points, views.image_points):
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        px, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, T[:3, 3].copy(), result.K, result.dist)
        out.append(img - px.reshape(-1, 2))
    return out


def board_poses_world(result: IntrinsicsResult, T_world_board: np.ndarray) -> np.ndarray:
    """Camera poses T_world_cam (V, 4, 4) of the calibration views for a board at T_world_board."""
    return np.asarray(T_world_board, dtype=float) @ invert_transform(result.T_cam_board)


def calibrate_robust(views: CalibrationViews, image_size, loss: str = "cauchy", k: float = 3.0, rounds: int = 3,
                     **options) -> tuple[IntrinsicsResult, CalibrationViews, int]:
    """calibrate_intrinsics, then corners whose residual's robust weight (a loss of
    compensation.estimation.robust on the norm over the robust scale) falls below 0.5 are
    dropped and the camera calibrated again (up to ``rounds`` times, until none drops).
    Returns (result, the views kept, corners dropped)."""
    from compensation.estimation.robust import robust_scale, robust_weight  # noqa: PLC0415
    result = calibrate_intrinsics(views, image_size, **options)
    kept, dropped = views, 0
    for _ in range(rounds):
        res = reprojection_errors(result, kept)
        norms = np.linalg.norm(np.concatenate(res), axis=1)
        w = robust_weight(norms / robust_scale(norms, 2), loss, k)
        if (w >= 0.5).all():
            break
        new, start = CalibrationViews(), 0
        for obj, img, fr, ids in zip(kept.object_points, kept.image_points, kept.frames, kept.point_ids):
            keep = w[start:start + len(obj)] >= 0.5
            start += len(obj)
            dropped += int((~keep).sum())
            new.add(obj[keep], img[keep], fr, ids[keep])
        kept = new
        result = calibrate_intrinsics(kept, image_size, guess=result.camera(), **options)
    return result, kept, dropped
