"""The stops of a recorded joint stream: the intervals where the robot stands still (the
settle and dwell of a pose program, ``trajectories.motion``), found from the encoders alone.

A step from one sample to the next is still when no joint moves by more than a tolerance
(0: the encoder counts do not change at all); a stop is a run of still steps, from the
first sample of the run to the last, lasting at least a minimum duration.
"""
from __future__ import annotations

import numpy as np


def find_stops(t: np.ndarray, q: np.ndarray, tolerance: float = 0.0, min_duration: float = 0.0) -> np.ndarray:
    """(S, 2) [start, end] times of the stops of joint angles q (N, n) sampled at times t (N,):
    runs of steps where every joint moves by at most tolerance, lasting at least min_duration.
    The times keep t's dtype and units (seconds, or int64 nanosecond stamps)."""
    t = np.asarray(t)
    still = np.all(np.abs(np.diff(np.asarray(q, dtype=float), axis=0)) <= tolerance, axis=1)
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]  # ends: last still step + 1
    keep = t[ends] - t[starts] >= min_duration
    return np.stack([t[starts[keep]], t[ends[keep]]], axis=1)


def stop_index(t: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """Per time t (M,): the index of the stop (S, 2) that contains it (start <= t <= end),
    or -1. The stops must be sorted and disjoint, as find_stops returns them."""
    t = np.asarray(t)
    k = np.searchsorted(stops[:, 0], t, side="right") - 1
    inside = (k >= 0) & (t <= stops[np.clip(k, 0, None), 1]) if len(stops) else np.zeros(t.shape, bool)
    return np.where(inside, k, -1)
