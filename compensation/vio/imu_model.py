"""The IMU as the estimator sees it: its data-sheet noise figures and its samples.

Noise model (the Kalibr / EuRoC convention, discrete time at rate 1/dt): white noise
densities and bias random walks per axis; ``ImuData`` holds the samples of a log.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np


G = 9.81


@dataclass(frozen=True)
class ImuModel:
    """ADIS16448 figures of the reference cell (EuRoC's Kalibr values)."""

    rate_hz: float = 200.0
    gyro_noise_density: float = 1.6968e-4     # rad / s / sqrt(Hz)
    gyro_random_walk: float = 1.9393e-5       # rad / s^2 / sqrt(Hz)
    accel_noise_density: float = 2.0e-3       # m / s^2 / sqrt(Hz)
    accel_random_walk: float = 3.0e-3         # m / s^3 / sqrt(Hz)
    gyro_bias_sigma: float = 0.01             # rad / s, turn-on bias per axis (data sheet: +-0.7 deg/s)
    accel_bias_sigma: float = 0.1             # m / s^2, turn-on bias per axis (data sheet: +-16 mg)
    gyro_range: float = float(np.deg2rad(1000.0))  # rad / s (ADIS16448: +-1000 deg/s)
    accel_range: float = 18.0 * 9.80665       # m / s^2 (+-18 g)
    gyro_scale_sigma: float = 0.0             # relative scale-factor error per axis, 1 sigma
    accel_scale_sigma: float = 0.0
    gyro_misalignment_sigma: float = 0.0      # rad, cross-axis terms, 1 sigma
    accel_misalignment_sigma: float = 0.0
    gravity: float = G

    def __post_init__(self):
        if self.rate_hz <= 0:
            raise ValueError("imu: rate_hz must be positive")
        for f in fields(self):
            if f.name != "rate_hz" and getattr(self, f.name) < 0:
                raise ValueError(f"imu: {f.name} must be >= 0")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def gyro_sigma_discrete(self) -> float:
        return self.gyro_noise_density * np.sqrt(self.rate_hz)

    @property
    def accel_sigma_discrete(self) -> float:
        return self.accel_noise_density * np.sqrt(self.rate_hz)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ImuModel":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"imu: unknown keys {sorted(unknown)}")
        return cls(**{k: float(v) for k, v in d.items()})


@dataclass
class ImuData:
    """IMU readings (what a log holds), with the true biases when simulated."""

    t: np.ndarray                          # (N,) s, IMU clock
    gyro: np.ndarray                       # (N, 3) rad/s
    accel: np.ndarray                      # (N, 3) m/s^2
    gyro_bias: np.ndarray | None = None    # (N, 3) true biases (simulation only)
    accel_bias: np.ndarray | None = None
    saturated: np.ndarray | None = None    # (N,) a reading at the end of its range

    def __len__(self) -> int:
        return len(self.t)


def imu_times(t0: float, t1: float, rate_hz: float = 200.0) -> np.ndarray:
    """Sample times of an IMU running at rate_hz from t0 up to and including t1 (if on the grid)."""
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(n) / rate_hz
