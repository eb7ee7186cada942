"""Time-parameterised joint motion of a pose program: move, settle, dwell at each stop.

Every move between two stops is a synchronised point-to-point motion: all joints follow
the same quintic (minimum-jerk) profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 over the
move's duration T, so they start and arrive together, with zero velocity and zero
acceleration at both ends (the IMU sees no acceleration steps). The quintic's peaks are
|qdot| <= 1.875 |dq| / T and |qddot| <= 10 / sqrt(3) |dq| / T^2, so T is the smallest time
that keeps every joint within ``speed x max_velocity`` and ``speed x max_acceleration``
(``speed`` is the controller's override, 1 = the data-sheet limits).

Timeline of a program (times in s from the start of the program):

    lead_in | move 0 | settle 0 | dwell 0 | move 1 | settle 1 | dwell 1 | ... | tail

The robot starts at rest at ``q_start`` (default: the first stop, so move 0 lasts 0 s).
During settle and dwell it stands still at the stop; sensors sample during the dwell.
Every move is monotonic in every joint, which :mod:`compensation.cell.true_robot` uses for backlash.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.description import Robot

_PEAK_VELOCITY = 1.875  # max of s'(tau)
_PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)  # max of |s''(tau)|


def _profile(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic s, ds/dtau, d2s/dtau2 on tau in [0, 1]."""
    t2 = tau * tau
    t3 = t2 * tau
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return s, ds, dds


def move_durations(robot: Robot, q_from: np.ndarray, q_to: np.ndarray, speed: float = 1.0,
                   min_duration: float = 0.0) -> np.ndarray:
    """Shortest synchronised quintic duration of each move (M,), within the joint limits."""
    dq = np.abs(np.atleast_2d(q_to) - np.atleast_2d(q_from))
    vmax = speed * np.asarray(robot.max_velocity, dtype=float)
    amax = speed * np.asarray(robot.max_acceleration, dtype=float)
    t_v = _PEAK_VELOCITY * dq / vmax
    t_a = np.sqrt(_PEAK_ACCELERATION * dq / amax)
    T = np.max(np.maximum(t_v, t_a), axis=1)
    return np.where(T > 0, np.maximum(T, min_duration), 0.0)


def _per_stop(value, M: int, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (M,)).copy()
    if np.any(arr < 0) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite and not negative")
    return arr


@dataclass
class ProgramMotion:
    """The executed program: analytic q, qdot, qddot at any time, and the stops' timing."""

    q_start: np.ndarray  # (n,) rest configuration before move 0
    q_stops: np.ndarray  # (M, n)
    move_start: np.ndarray  # (M,) s
    move_duration: np.ndarray  # (M,) s
    settle_s: np.ndarray  # (M,)
    dwell_s: np.ndarray  # (M,)
    tail_s: float
    initial_direction: np.ndarray  # (n,) sign a joint is assumed to have last moved before move 0

    @property
    def n_stops(self) -> int:
        return self.q_stops.shape[0]

    @property
    def move_end(self) -> np.ndarray:
        return self.move_start + self.move_duration

    @property
    def dwell_start(self) -> np.ndarray:
        return self.move_end + self.settle_s

    @property
    def dwell_end(self) -> np.ndarray:
        return self.dwell_start + self.dwell_s

    @property
    def stop_intervals(self) -> np.ndarray:
        """(M, 2) start and end time of each dwell."""
        return np.stack([self.dwell_start, self.dwell_end], axis=1)

    @property
    def duration(self) -> float:
        return float(self.dwell_end[-1] + self.tail_s)

    @property
    def move_from(self) -> np.ndarray:
        """(M, n) configuration each move starts from."""
        return np.vstack([self.q_start[None], self.q_stops[:-1]])

    @property
    def last_direction(self) -> np.ndarray:
        """(M, n) +1/-1: the direction each joint last moved, at each stop (for backlash).

        A joint that does not move in a move keeps the direction of its previous motion.
        """
        steps = np.sign(self.q_stops - self.move_from)
        out = np.empty_like(steps)
        current = np.asarray(self.initial_direction, dtype=float).copy()
        for k in range(steps.shape[0]):
            current = np.where(steps[k] != 0, steps[k], current)
            out[k] = current
        return out

    def segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the move each time belongs to (the last move started at or before t;
        -1 before move 0) and the move's normalised time tau in [0, 1] (1 once it has ended)."""
        t = np.asarray(t, dtype=float)
        k = np.searchsorted(self.move_start, t, side="right") - 1
        kc = np.clip(k, 0, self.n_stops - 1)
        T = self.move_duration[kc]
        with np.errstate(invalid="ignore", divide="ignore"):
            tau = np.where(T > 0, (t - self.move_start[kc]) / np.where(T > 0, T, 1.0), 1.0)
        tau = np.where(t >= self.move_start[kc] + T, 1.0, tau)  # exactly at rest from move_end on
        tau = np.where(k < 0, 0.0, np.clip(tau, 0.0, 1.0))
        return k, tau

    def progress(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Move index (as :meth:`segment`) and the profile's progress s(tau) in [0, 1]:
        the fraction of the move's joint displacement done at time t."""
        k, tau = self.segment(t)
        return k, _profile(tau)[0]

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint position, velocity, acceleration (N, n) each, at times t (N,) (or a scalar)."""
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k, tau = self.segment(t)
        kc = np.clip(k, 0, self.n_stops - 1)
        q0 = np.where((k < 0)[:, None], self.q_start[None], self.move_from[kc])
        dq = np.where((k < 0)[:, None], 0.0, self.q_stops[kc] - self.move_from[kc])
        T = self.move_duration[kc]
        s, ds, dds = _profile(tau)
        moving = (k >= 0) & (tau < 1.0) & (T > 0)
        Ts = np.where(moving, T, 1.0)
        q = q0 + dq * s[:, None]
        qd = np.where(moving[:, None], dq * (ds / Ts)[:, None], 0.0)
        qdd = np.where(moving[:, None], dq * (dds / Ts ** 2)[:, None], 0.0)
        if scalar:
            return q[0], qd[0], qdd[0]
        return q, qd, qdd

    def is_dwelling(self, t) -> np.ndarray:
        """True where t lies inside a dwell interval."""
        t = np.asarray(t, dtype=float)
        i = np.searchsorted(self.dwell_start, t, side="right") - 1
        ic = np.clip(i, 0, self.n_stops - 1)
        return (i >= 0) & (t <= self.dwell_end[ic])

    def stop_at(self, t) -> np.ndarray:
        """Index of the last stop reached (arrived) at time t, -1 before the first arrival."""
        t = np.asarray(t, dtype=float)
        return np.searchsorted(self.move_end, t, side="right") - 1


def plan_program(robot: Robot, q_stops: np.ndarray, dwell_s=1.0, settle_s=0.5, *,
                 q_start: np.ndarray | None = None, speed: float = 1.0, lead_in_s: float = 0.0,
                 tail_s: float = 0.0, min_move_s: float = 0.0,
                 initial_direction: np.ndarray | None = None) -> ProgramMotion:
    """Plan the motion through M stops (controller angles, rad, (M, n)).

    dwell_s and settle_s: scalars or one value per stop. speed: fraction (0, 1] of the
    joints' max_velocity and max_acceleration. lead_in_s: rest at q_start before move 0.
    min_move_s: lower bound of a non-zero move's duration. initial_direction: the sign
    each joint last moved before the program (default +1 for all).
    """
    q_stops = np.atleast_2d(np.asarray(q_stops, dtype=float))
    M, n = q_stops.shape
    if M == 0:
        raise ValueError("a program needs at least one stop")
    if n != robot.n_joints:
        raise ValueError(f"stops have {n} joints but the robot has {robot.n_joints}")
    if not 0 < speed <= 1.0:
        raise ValueError(f"speed must be in (0, 1], got {speed}")
    if not np.all(np.isfinite(q_stops)):
        raise ValueError("stops must be finite")
    q_start = q_stops[0].copy() if q_start is None else np.asarray(q_start, dtype=float).copy()
    dwell = _per_stop(dwell_s, M, "dwell_s")
    settle = _per_stop(settle_s, M, "settle_s")
    q_from = np.vstack([q_start[None], q_stops[:-1]])
    T = move_durations(robot, q_from, q_stops, speed, min_move_s)
    start = np.empty(M)
    t = float(lead_in_s)
    for k in range(M):
        start[k] = t
        t += T[k] + settle[k] + dwell[k]
    direction = np.ones(n) if initial_direction is None else np.sign(np.asarray(initial_direction, dtype=float))
    return ProgramMotion(q_start=q_start, q_stops=q_stops, move_start=start, move_duration=T,
                         settle_s=settle, dwell_s=dwell, tail_s=float(tail_s),
                         initial_direction=np.where(direction == 0, 1.0, direction))


def estimate_duration(robot: Robot, q_stops: np.ndarray, dwell_s=1.0, settle_s=0.5, *,
                      q_start: np.ndarray | None = None, speed: float = 1.0, lead_in_s: float = 0.0,
                      tail_s: float = 0.0, min_move_s: float = 0.0) -> float:
    """Total duration (s) of the program plan_program would make."""
    return plan_program(robot, q_stops, dwell_s, settle_s, q_start=q_start, speed=speed,
                        lead_in_s=lead_in_s, tail_s=tail_s, min_move_s=min_move_s).duration
