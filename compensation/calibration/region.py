"""A calibrated model's region of validity: the joint ranges of the rows it was calibrated on.

`calibrate` records it under the model's ``calibration.region`` key (``region_record``);
`predict`, `correct` and `table` flag the rows outside it (``outside_region``), one test for all
three. A model without the record (a bundled description, an older file) flags nothing.
"""
from __future__ import annotations

import numpy as np


def region_record(q: np.ndarray) -> dict:
    """The record of a region: the joint ranges (deg) of the controller angles q (N, n), rad."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return {"q_min_deg": [float(v) for v in np.rad2deg(q.min(axis=0))],
            "q_max_deg": [float(v) for v in np.rad2deg(q.max(axis=0))]}


def outside_region(robot, q: np.ndarray) -> np.ndarray | None:
    """(N,) bool: rows of controller angles q (N, n), rad, outside the joint ranges of the model's
    calibration data; None when the model records no region (or one for another number of joints)."""
    cal = robot.extras.get("calibration")
    region = cal.get("region") if isinstance(cal, dict) else None
    if not isinstance(region, dict) or "q_min_deg" not in region or "q_max_deg" not in region:
        return None
    lo, hi = np.deg2rad(np.asarray(region["q_min_deg"], dtype=float)), np.deg2rad(np.asarray(region["q_max_deg"], dtype=float))
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if lo.shape != (q.shape[1],) or hi.shape != (q.shape[1],):
        return None
    return np.any((q < lo) | (q > hi), axis=1)
