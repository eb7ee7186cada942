"""Tag detection that uses the previous frames: the quad search only in windows around
the tags where they are predicted to be.

At 100 Hz a tag moves a few pixels from one frame to the next, so the image of frame k
says where to look in frame k + 1: each tag's corners are predicted by constant image
velocity from its last two detections (the image-side form of "last pose plus motion":
the pose and the IMU predict the same corners through the projection, and the last two
corner sets carry both), each predicted tag gets a window of its size plus a margin,
overlapping windows are merged into rectangles (a board's tags into one), and OpenCV's
quad search and decoding run on those crops only. The quads found are the full search's
quads (the adaptive threshold and the contours are local; a window's margin keeps the
crop's edge away from the tag), so the same refiner (``camera.detect_tags``'s edge fit on
the full image from the same seeds) gives the same corners.

The whole frame is searched when there is no track yet, every ``full_every`` frames (tags
that come into view outside the windows are picked up there), and when a predicted tag
well inside the image is not found in its window (tracking lost; that frame is searched
again in full).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from compensation.vision.camera import CameraModel, CornerBias, aruco_detector, detect_tags, quads_to_corners


@dataclass(frozen=True)
class TrackingOptions:
    full_every: int = 10         # a full-frame search every this many frames
    margin_px: float = 12.0      # window margin beyond the predicted tag, px (plus margin_rel x the tag's side)
    margin_rel: float = 0.35
    cell_px: int = 16            # the windows are merged on a grid of this cell size

    def __post_init__(self):
        if self.full_every < 1 or self.margin_px < 0 or self.margin_rel < 0 or self.cell_px < 1:
            raise ValueError("tracking: full_every >= 1, margins >= 0 and cell_px >= 1 are required")


class TagTracker:
    """``detect_tags`` frame after frame with windowed quad search (see the module docstring).

    ``detect(image)`` returns what ``detect_tags(camera, image, refine, bias, border_bits,
    thresholds)`` returns; ``stats`` counts the full and the windowed frames and the
    fraction of the image searched."""

    def __init__(self, camera: CameraModel, refine: str = "edges", bias: CornerBias | None = None,
                 border_bits: int = 1, thresholds: str = "one", options: TrackingOptions | None = None):
        self.camera, self.refine, self.bias = camera, refine, bias
        self.border_bits, self.thresholds = int(border_bits), thresholds
        self.o = options or TrackingOptions()
        self.last: dict[int, np.ndarray] = {}
        self.prev: dict[int, np.ndarray] = {}
        self.since_full = 0
        self.stats = {"full": 0, "windowed": 0, "lost": 0, "area": 0.0}

    def reset(self) -> None:
        self.last, self.prev, self.since_full = {}, {}, 0

    def predict(self) -> dict[int, np.ndarray]:
        """Each tracked tag's corners (4, 2) in the next frame, by constant image velocity."""
        return {i: (2.0 * c - self.prev[i]) if i in self.prev else c for i, c in self.last.items()}

    def windows(self, predicted: dict[int, np.ndarray]) -> list[tuple[int, int, int, int]]:
        """Rectangles (x0, y0, x1, y1), pixel ranges [x0, x1) x [y0, y1), covering every
        predicted tag with its margin, merged where they touch (on a grid of cell_px)."""
        W, H, g = self.camera.width, self.camera.height, self.o.cell_px
        P = np.stack(list(predicted.values()))                        # (n, 4, 2)
        side = np.linalg.norm(np.roll(P, -1, axis=1) - P, axis=-1).max(axis=1)
        m = self.o.margin_px + self.o.margin_rel * side
        lo = np.floor((P.min(axis=1) - m[:, None]) / g).astype(int)
        hi = np.ceil((P.max(axis=1) + m[:, None]) / g).astype(int)
        gw, gh = -(-W // g), -(-H // g)
        lo = np.clip(lo, 0, [gw, gh])
        hi = np.clip(hi, 0, [gw, gh])
        grid = np.zeros((gh, gw), np.uint8)
        for (x0, y0), (x1, y1) in zip(lo, hi):
            grid[y0:y1, x0:x1] = 1
        n, _, st, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
        out = []
        for x, y, w, h, _a in st[1:n]:
            out.append((int(x * g), int(y * g), int(min(W, (x + w) * g)), int(min(H, (y + h) * g))))
        return out

    def _full(self, image) -> dict[int, np.ndarray]:
        self.stats["full"] += 1
        self.since_full = 0
        return detect_tags(self.camera, image, self.refine, self.bias, self.border_bits, self.thresholds)

    def detect(self, image: np.ndarray) -> dict[int, np.ndarray]:
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError("TagTracker.detect needs a single-channel uint8 image")
        if not self.last or self.since_full + 1 >= self.o.full_every:
            det = self._full(image)
        else:
            det = self._windowed(image)
        self.prev, self.last = self.last, det
        return det

    def _windowed(self, image) -> dict[int, np.ndarray]:
        predicted = self.predict()
        rects = self.windows(predicted)
        detector = aruco_detector(self.refine, self.border_bits, self.thresholds)
        quads, ids = [], []
        area = 0
        for x0, y0, x1, y1 in rects:
            c, i, _ = detector.detectMarkers(image[y0:y1, x0:x1])
            area += (x1 - x0) * (y1 - y0)
            if i is not None and len(i):
                quads.append(np.asarray(c, dtype=float).reshape(-1, 4, 2) + [x0, y0])
                ids.append(i.ravel().astype(int))
        if quads:
            det = quads_to_corners(self.camera, image, np.concatenate(ids), np.concatenate(quads), self.refine,
                                   self.bias, self.border_bits)
        else:
            det = {}
        # lost: a predicted tag well inside the image (its window not cut by the border) not found
        W, H = self.camera.width, self.camera.height
        for i, c in predicted.items():
            if i in det:
                continue
            if c.min(axis=0)[0] > 8 and c.min(axis=0)[1] > 8 and c.max(axis=0)[0] < W - 9 and c.max(axis=0)[1] < H - 9:
                self.stats["lost"] += 1
                return self._full(image)
        self.stats["windowed"] += 1
        self.stats["area"] += area / float(W * H)
        self.since_full += 1
        return det
