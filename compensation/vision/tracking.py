"""Tag detection that uses the previous frames: OpenCV's quad search and decoding only now
and then, the tags followed from frame to frame in between.

At 100 Hz a tag moves a few pixels from one frame to the next, so the image of frame k
says where it is in frame k + 1: each tag's corners are predicted by constant image
velocity from its last two sets of corners (the image-side form of "last pose plus
motion": the pose and the IMU predict the same corners through the projection, and the
last two corner sets carry both).

- The edge refiner (``refine="edges"``, the default): a tracked tag's predicted corners are
  the seeds of ``camera.refine_corners_edges`` (the full search seeds it from OpenCV's
  quads). The refiner converges from anywhere within its profiles' half width, so the
  corners are the full search's to a small fraction of their noise (the benchmark,
  benchmarks/camera_path.py, compares them and both against the rendered truth), and no
  quad search or decoding runs at all in these frames: the tag's identity is carried from
  the frame that decoded it. A tag is kept when its four sides are fitted, its corners
  land within ``gate_px`` of the prediction (the tag the prediction is about, not a
  neighbour's edges) and lie as far inside the image as the full search requires
  (OpenCV's minDistanceToBorder: a tag leaving the view is dropped, not fitted on what is
  left of its edges); the refiner's one pass from such a close seed is usually its last.
- The other refiners (OpenCV's, cornersubpix): their corners come from the quads, so the
  quad search and decoding run on windows around the predicted tags only (each tag's size
  plus a margin, overlapping windows merged into rectangles, a board's tags into one;
  quads shorter than half the smallest predicted tag's perimeter are not searched for).
  The quads are the full search's (the threshold and the contours are local; the margin
  keeps the crop's edge away from the tags), so the corners are too.

The whole frame is searched (OpenCV's detector, as ``camera.detect_tags``) when there is no
track yet, every ``full_every`` frames (tags that come into view are picked up there, and
every identity is decoded afresh), and when a predicted tag well inside the image is not
found (tracking lost: occluded, blurred, or the motion not as predicted; that frame is
searched again in full, and so is the next, whose corners and the lost frame's give the
tags' image velocities afresh). A tag first seen in a full search moves, in the prediction
of the next frame, by the affine image motion of the tags seen in both frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from compensation.vision.boards import dictionary
from compensation.vision.camera import (CameraModel, CornerBias, aruco_detector, corners_by_id, detector_parameters,
                                        refine_corners_edges, refine_quads)


@dataclass(frozen=True)
class TrackingOptions:
    full_every: int = 10         # a full-frame search every this many frames
    gate_px: float = 2.0         # edges: a tracked tag's corners within this of its prediction, px
    margin_px: float = 12.0      # windows: margin beyond the predicted tag, px (plus margin_rel x the tag's side)
    margin_rel: float = 0.35
    cell_px: int = 16            # windows: merged on a grid of this cell size

    def __post_init__(self):
        if self.full_every < 1 or self.margin_px < 0 or self.margin_rel < 0 or self.cell_px < 1 or self.gate_px <= 0:
            raise ValueError("tracking: full_every >= 1, margins >= 0, cell_px >= 1 and gate_px > 0 are required")


_EMPTY = (np.zeros(0, int), np.zeros((0, 4, 2)))


class TagTracker:
    """``detect_tags`` frame after frame, tags followed between full searches (see the module
    docstring).

    ``detect(image)`` returns what ``detect_tags(camera, image, refine, bias, border_bits,
    thresholds)`` returns in the full frames; ``stats`` counts the full and the other
    frames, the frames searched again in full because a tag was lost, and the fraction of
    the image quad-searched in the other frames (0 with the edge refiner)."""

    def __init__(self, camera: CameraModel, refine: str = "edges", bias: CornerBias | None = None,
                 border_bits: int = 1, thresholds: str = "one", options: TrackingOptions | None = None):
        self.camera, self.refine, self.bias = camera, refine, bias
        self.border_bits, self.thresholds = int(border_bits), thresholds
        self.o = options or TrackingOptions()
        self.last: dict[int, np.ndarray] = {}     # the refined corners before the bias correction
        self.prev: dict[int, np.ndarray] = {}
        self.since_full = 0
        self.refresh = False                      # the last frame lost track: search the next one in full too
        self.stats = {"full": 0, "windowed": 0, "lost": 0, "area": 0.0}

    def reset(self) -> None:
        self.last, self.prev, self.since_full, self.refresh = {}, {}, 0, False

    def predict(self) -> dict[int, np.ndarray]:
        """Each tracked tag's corners (4, 2) in the next frame, by constant image velocity (a
        tag seen in the last frame only: by the affine image motion of the tags seen in both,
        their mean motion when fewer than two)."""
        both = [i for i in self.last if i in self.prev]
        out = {i: 2.0 * self.last[i] - self.prev[i] for i in both}
        new = [i for i in self.last if i not in self.prev]
        if new:
            c_new = np.stack([self.last[i] for i in new]).reshape(-1, 2)
            if len(both) >= 2:   # last = [prev, 1] A: applied to the new tags' last corners
                a = np.stack([self.prev[i] for i in both]).reshape(-1, 2)
                b = np.stack([self.last[i] for i in both]).reshape(-1, 2)
                A = np.linalg.lstsq(np.c_[a, np.ones(len(a))], b, rcond=None)[0]
                c_next = np.c_[c_new, np.ones(len(c_new))] @ A
            else:
                c_next = c_new + (np.mean([self.last[i] - self.prev[i] for i in both], axis=(0, 1)) if both else 0.0)
            out.update(zip(new, c_next.reshape(-1, 4, 2)))
        return out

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

    def detect(self, image: np.ndarray) -> dict[int, np.ndarray]:
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError("TagTracker.detect needs a single-channel uint8 image")
        raw, refresh = None, False
        if self.last and not self.refresh and self.since_full + 1 < self.o.full_every:
            predicted = self.predict()
            ids, c, area = self._followed(image, predicted) if self.refine == "edges" else self._windowed(image, predicted)
            raw = corners_by_id(ids, c)
            if self._lost(predicted, raw):
                # the motion was not as predicted: this frame in full, and the next (a velocity from two searches)
                self.stats["lost"] += 1
                raw, refresh = None, True
            else:
                self.stats["windowed"] += 1
                self.stats["area"] += area
                self.since_full += 1
        if raw is None:
            raw = self._full(image)
        self.refresh = refresh
        self.prev, self.last = self.last, raw
        if self.bias is None:
            return dict(raw)
        return {i: self.bias.correct(c) for i, c in raw.items()}

    def _full(self, image) -> dict[int, np.ndarray]:
        self.stats["full"] += 1
        self.since_full = 0
        c, i, _ = aruco_detector(self.refine, self.border_bits, self.thresholds).detectMarkers(image)
        if i is None or len(i) == 0:
            return {}
        return corners_by_id(*refine_quads(self.camera, image, i.ravel().astype(int),
                                           np.asarray(c, dtype=float).reshape(-1, 4, 2), self.refine,
                                           self.border_bits))

    def _followed(self, image, predicted) -> tuple[np.ndarray, np.ndarray, float]:
        """The edge refiner from the predicted corners: the tags it fits within the gate (ids,
        corners, and 0: no part of the image quad-searched)."""
        ids = np.fromiter(predicted, dtype=int, count=len(predicted))
        seeds = np.stack([predicted[i] for i in ids])
        c, ok = refine_corners_edges(self.camera, image, seeds, border_bits=self.border_bits)
        ok &= np.abs(c - seeds).max(axis=(1, 2)) <= self.o.gate_px
        # and in the image as the full search requires (its minDistanceToBorder): a tag going out of
        # view is dropped, not fitted on the part of its edges that is left
        b = detector_parameters(self.refine, self.border_bits, self.thresholds).minDistanceToBorder
        ok &= ((c.min(axis=1) >= b) & (c.max(axis=1) <= [self.camera.width - 1 - b, self.camera.height - 1 - b])).all(axis=1)
        return ids[ok], c[ok], 0.0

    def _windowed(self, image, predicted) -> tuple[np.ndarray, np.ndarray, float]:
        """OpenCV's quad search and decoding in the windows around the predicted tags: (ids,
        corners, the fraction of the image searched)."""
        P = np.stack(list(predicted.values()))
        perimeter = np.linalg.norm(np.roll(P, -1, axis=1) - P, axis=-1).sum(axis=1).min()
        params = detector_parameters(self.refine, self.border_bits, self.thresholds)
        quads, ids = [], []
        area = 0
        for x0, y0, x1, y1 in self.windows(predicted):
            # the rate is relative to the crop's longer side: half the smallest predicted tag's perimeter
            params.minMarkerPerimeterRate = float(min(1.0, 0.5 * perimeter / max(x1 - x0, y1 - y0)))
            c, i, _ = cv2.aruco.ArucoDetector(dictionary(), params).detectMarkers(image[y0:y1, x0:x1])
            area += (x1 - x0) * (y1 - y0)
            if i is not None and len(i):
                quads.append(np.asarray(c, dtype=float).reshape(-1, 4, 2) + [x0, y0])
                ids.append(i.ravel().astype(int))
        area /= float(self.camera.width * self.camera.height)
        if not quads:
            return (*_EMPTY, area)
        return (*refine_quads(self.camera, image, np.concatenate(ids), np.concatenate(quads), self.refine,
                              self.border_bits), area)

    def _lost(self, predicted: dict[int, np.ndarray], found: dict[int, np.ndarray]) -> bool:
        """A predicted tag well inside the image (its window not cut by the border) not found."""
        W, H = self.camera.width, self.camera.height
        for i, c in predicted.items():
            if i in found:
                continue
            lo, hi = c.min(axis=0), c.max(axis=0)
            if lo[0] > 8 and lo[1] > 8 and hi[0] < W - 9 and hi[1] < H - 9:
                return True
        return False
