"""The camera pose from known world points and their image points (PnP): the one routine
every estimator uses (board poses for hand-eye, fusion and the camera-only baseline; the
VIO's initialisation and re-seeding; the corner-noise estimate).

OpenCV's SQPnP gives the global minimum without a guess; the pose is then refined on the
reprojection error, by Levenberg-Marquardt (``solvePnPRefineLM``, to 1e-12) or by OpenCV's
iterative solver (``SOLVEPNP_ITERATIVE`` from the SQPnP pose), as the caller asks.
``pnp_rvec_tvec`` returns OpenCV's own (rvec, tvec) of the world-to-camera transform (for a
caller that projects with them next); ``solve_pnp`` the camera pose T_world_cam.
"""
from __future__ import annotations

import cv2
import numpy as np

from robots.transforms import invert_transform, make_transform

REFINEMENTS = ("lm", "iterative")


def pnp_rvec_tvec(P_world: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
                  guess: tuple[np.ndarray, np.ndarray] | None = None, refine: str = "lm",
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """(rvec (3, 1), tvec (3, 1)) of T_cam_world, OpenCV's convention, of world points P_world
    (n, 3) seen at image_points (n, 2), or None when OpenCV finds no pose. K, dist: as
    ``solve_pnp``; guess: an (rvec, tvec) to refine instead of SQPnP's pose."""
    if refine not in REFINEMENTS:
        raise ValueError(f"unknown PnP refinement {refine!r}: one of {', '.join(REFINEMENTS)}")
    P = np.asarray(P_world, dtype=np.float64).reshape(-1, 1, 3)
    z = np.asarray(image_points, dtype=np.float64).reshape(-1, 1, 2)
    if guess is not None:
        rvec, tvec = guess
    else:
        ok, rvec, tvec = cv2.solvePnP(P, z, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
    if refine == "lm":
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        return cv2.solvePnPRefineLM(P, z, K, dist, rvec, tvec, crit)
    ok, rvec, tvec = cv2.solvePnP(P, z, K, dist, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    return (rvec, tvec) if ok else None


def solve_pnp(P_world: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
              guess: np.ndarray | None = None, refine: str = "lm") -> np.ndarray | None:
    """T_world_cam (4, 4) of world points P_world (n, 3) seen at image_points (n, 2), or None
    when OpenCV finds no pose. K, dist: the camera matrix and distortion (np.eye(3) and None
    for normalised undistorted coordinates). guess: a T_world_cam to refine instead of
    SQPnP's pose. refine: "lm" or "iterative" (REFINEMENTS)."""
    rt = None
    if guess is not None:
        T_cw = invert_transform(guess)
        rt = (cv2.Rodrigues(T_cw[:3, :3])[0], T_cw[:3, 3].reshape(3, 1).copy())
    rt = pnp_rvec_tvec(P_world, image_points, K, dist, guess=rt, refine=refine)
    if rt is None:
        return None
    return invert_transform(make_transform(cv2.Rodrigues(rt[0])[0], rt[1].ravel()))
