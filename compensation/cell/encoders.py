"""Joint encoders: the robot controller's stream of commanded and measured joint angles.

Model: the controller reports at 250 Hz (REFERENCE_CELL.md) the commanded angle of each
axis and the encoder's measured angle, quantised to 20 bits per revolution
(2 pi / 2^20 = 6.0e-6 rad = 1.24 arcsec). The encoder sits on the drive side: it sees
the commanded motion (an optional servo lag), not compliance, gear error or backlash,
which happen after it - that is exactly why the tool is not where the encoders say.

File: ``joints/data.csv`` of the EuRoC-like log, in EuRoC's style (SI units, integer
nanosecond stamps on the IMU/controller clock, see clock.py)::

    #timestamp [ns],q1_rad,...,qN_rad,cmd_q1_rad,...,cmd_qN_rad

``q*_rad`` is the measured (encoder) angle, ``cmd_q*_rad`` the commanded one; both are
controller angles as the pendant shows them. The reader also accepts ``_deg`` columns
and a file without the commanded columns, and rejects missing or unit-less columns,
NaN rows and timestamps that do not increase, naming the file and the row.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compensation.io.joint_stream import JointStream


@dataclass
class EncoderModel:
    rate_hz: float = 250.0
    bits_per_revolution: int = 20
    lag_s: float = 0.0  # servo following lag of the measured angle behind the command

    @property
    def resolution(self) -> float:
        """One encoder count, rad."""
        return 2.0 * np.pi / 2 ** self.bits_per_revolution

    def quantise(self, q: np.ndarray) -> np.ndarray:
        return np.round(np.asarray(q, dtype=float) / self.resolution) * self.resolution

    def sample_times(self, duration_s: float, start_s: float = 0.0) -> np.ndarray:
        n = int(np.floor((duration_s - start_s) * self.rate_hz + 1e-9)) + 1
        return start_s + np.arange(n) / self.rate_hz

    def to_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "bits_per_revolution": self.bits_per_revolution, "lag_s": self.lag_s}

    @classmethod
    def from_dict(cls, data: dict | None, origin: str = "encoders") -> "EncoderModel":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ValueError(f"{origin}: expected a mapping (rate_hz, bits_per_revolution, lag_s)")
        out = cls()
        for key, value in data.items():
            if key not in ("rate_hz", "bits_per_revolution", "lag_s"):
                raise ValueError(f"{origin}.{key}: unknown encoder field (known: rate_hz, bits_per_revolution, lag_s)")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ValueError(f"{origin}.{key}: expected a non-negative number, got {value!r}")
            if key in ("rate_hz", "bits_per_revolution") and value <= 0:
                raise ValueError(f"{origin}.{key}: must be positive")
            setattr(out, key, int(value) if key == "bits_per_revolution" else float(value))
        return out


def simulate_encoders(model: EncoderModel, t_s: np.ndarray, commanded, stamp) -> JointStream:
    """Sample the stream at times t_s.

    commanded: callable t -> (N, n) commanded controller angles (e.g. ProgramMotion.sample's
    q); stamp: callable t -> int64 ns stamps (CellClock.stamp_ns).
    """
    t_s = np.asarray(t_s, dtype=float)
    q_cmd = np.asarray(commanded(t_s), dtype=float)
    q_meas = model.quantise(commanded(t_s - model.lag_s) if model.lag_s else q_cmd)
    return JointStream(stamp_ns=np.asarray(stamp(t_s), dtype=np.int64), q=q_meas, q_cmd=q_cmd)


