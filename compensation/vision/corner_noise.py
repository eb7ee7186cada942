"""How noisy a camera's tag corners are, estimated from the log itself.

A corner's noise depends on the camera, the lens, the light, the print and the detector:
our renderer gives 0.016 px per axis with the edge refiner, real AprilTag corners scatter
0.25-0.4 px. No default can be right for both, so the estimators take it from the data:

- ``reprojection_scale``: the robust scale (1.4826 x MAD, corrected for the 6 pose degrees
  of freedom) of the per-board PnP residuals of a sample of frames. Each board is fitted
  on its own, so that an error of the boards' layout does not count as corner noise. This
  is the per-frame corner error the pose cannot explain (random and systematic parts).
- ``static_floor``: of stop-averaged corners, the part of that error which averaging the
  frames of a stop does not remove (what is left of the fit's residual scale once the
  averaged frame-to-frame scatter is taken out).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAD_TO_SIGMA = 1.4826  # sigma of a normal distribution per unit of its median absolute deviation


def robust_scale(r: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of residuals r (any shape), about their median."""
    r = np.asarray(r, dtype=float).ravel()
    r = r[np.isfinite(r)]
    if r.size == 0:
        return float("nan")
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


@dataclass
class CornerNoise:
    """A corner-noise estimate: sigma_px per axis, from ``residuals`` values in ``views`` views."""

    sigma_px: float
    views: int
    residuals: int
    rms_px: float          # plain per-axis RMS of the same residuals (outliers included)

    def as_dict(self) -> dict:
        return {"sigma_px": self.sigma_px, "views": self.views, "residuals": self.residuals, "rms_px": self.rms_px}


def reprojection_scale(camera, detections: list[dict], boards, min_tags: int = 4, max_frames: int = 60,
                       ) -> CornerNoise | None:
    """Per-axis corner noise of a log: the robust scale of per-board PnP residuals.

    detections: one {tag id: (4, 2) px} per frame; boards: the known boards (their poses do
    not matter, each board is fitted alone). Up to ``max_frames`` frames with a board of at
    least ``min_tags`` tags in view, spread evenly over the log, are used. None when no
    frame has one.

    The poses are vision.pnp's (SQPnP, then OpenCV's LM), most of the time spent here. Where
    that LM stops decides the last digits (a second LM pass from its pose moves sigma_px
    by 3.5e-5 relative and the VIO's ATE in its 7th digit), so a cheaper or more converged
    refinement is a change of the answer, not of the speed."""
    import cv2  # noqa: PLC0415

    from compensation.vision.handeye import tag_correspondences_of_frames  # noqa: PLC0415
    from compensation.vision.pnp import pnp_rvec_tvec  # noqa: PLC0415

    ids = [{int(j) for j in b.ids} for b in boards]
    usable = [k for k, det in enumerate(detections)
              if det and any(len(s.intersection(det)) >= min_tags for s in ids)]
    if not usable:
        return None
    pick = np.unique(np.linspace(0, len(usable) - 1, min(max_frames, len(usable))).round().astype(int))
    frames = [detections[usable[i]] for i in pick]
    # each board's tags of every picked frame, looked up at once; its pose alone (board_pose's, without its covariance)
    per_frame = tag_correspondences_of_frames(frames, [b.corners_by_id() if hasattr(b, "corners_by_id") else {}
                                                       for b in boards])
    K, dist = camera.K, camera.dist
    res, views = [], 0
    for row in per_frame:
        for P, px, n_tags in row:
            if n_tags < max(1, min_tags) or len(P) < 4:
                continue
            rt = pnp_rvec_tvec(P, px, K, dist)
            if rt is None:
                continue
            r = (px - cv2.projectPoints(P, rt[0], rt[1], K, dist)[0].reshape(-1, 2)).ravel()
            if len(r) <= 12:
                continue
            res.append(r * np.sqrt(len(r) / (len(r) - 6)))   # the pose took 6 degrees of freedom
            views += 1
    if not res:
        return None
    r = np.concatenate(res)
    return CornerNoise(robust_scale(r), views, int(r.size), float(np.sqrt(np.mean(r * r))))


def static_floor(residual_sigma_px: np.ndarray, averaged_scatter_px: np.ndarray) -> float:
    """The corner error of stop-averaged views that averaging does not remove, per axis, px.

    residual_sigma_px: (m,) per-axis residual scale of each stop-averaged board fit (dof
    corrected); averaged_scatter_px: (m,) the frame-to-frame scatter of its corners divided
    by sqrt(frames) (what is left of the random part after averaging; NaN: unknown, taken as
    zero). The floor is the median over the fits of sqrt(residual^2 - scatter^2), at least 0."""
    s = np.asarray(residual_sigma_px, dtype=float)
    a = np.nan_to_num(np.asarray(averaged_scatter_px, dtype=float), nan=0.0)
    ok = np.isfinite(s)
    if not ok.any():
        return float("nan")
    return float(np.median(np.sqrt(np.clip(s[ok] ** 2 - a[ok] ** 2, 0.0, None))))
