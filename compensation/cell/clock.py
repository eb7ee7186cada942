"""Clocks of the cell: one time base for every stream, and the camera's unknown offset.

Every stream is stamped in integer nanoseconds, EuRoC style: ``stamp = epoch_ns + t``,
t the true time in s from the start of the run. The IMU, the joint encoders (robot
controller) and the tracker share the true clock. The camera's clock is off by a
constant, unknown ``camera_offset_s`` (REFERENCE_CELL.md: up to +-5 ms), drawn from the
cell's seed: an image taken at true time t is stamped ``epoch_ns + t + camera_offset_s``.
In Kalibr's convention (t_imu = t_cam + timeshift_cam_imu) that is
``timeshift_cam_imu_s = -camera_offset_s``.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

DEFAULT_EPOCH_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z, any fixed start works
DEFAULT_MAX_OFFSET_S = 0.005


@dataclass
class CellClock:
    epoch_ns: int = DEFAULT_EPOCH_NS
    camera_offset_s: float = 0.0

    @property
    def timeshift_cam_imu_s(self) -> float:
        """Kalibr's timeshift_cam_imu: t_imu = t_cam + shift."""
        return -self.camera_offset_s

    def stamp_ns(self, t_s) -> np.ndarray:
        """True-clock stamps (IMU, encoders, tracker), int64 ns."""
        return self.epoch_ns + np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)

    def camera_stamp_ns(self, t_s) -> np.ndarray:
        """Stamps the camera writes for images taken at true times t_s, int64 ns."""
        return self.stamp_ns(np.asarray(t_s, dtype=float) + self.camera_offset_s)

    def time_s(self, stamp_ns) -> np.ndarray:
        """True-clock stamps back to s from the start of the run."""
        return (np.asarray(stamp_ns, dtype=np.int64) - self.epoch_ns) * 1e-9

    def to_dict(self) -> dict:
        return {"epoch_ns": int(self.epoch_ns), "camera_offset_s": float(self.camera_offset_s),
                "timeshift_cam_imu_s": float(self.timeshift_cam_imu_s),
                "convention": "camera stamp = true time + camera_offset_s; t_imu = t_cam + timeshift_cam_imu_s"}


def draw_clock(seed: int, max_offset_s: float = DEFAULT_MAX_OFFSET_S,
               epoch_ns: int = DEFAULT_EPOCH_NS) -> CellClock:
    """The cell's clocks: camera offset uniform in [-max_offset_s, max_offset_s] from the seed."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(b"clock/camera_offset")])
    return CellClock(epoch_ns=int(epoch_ns), camera_offset_s=float(rng.uniform(-max_offset_s, max_offset_s)))
