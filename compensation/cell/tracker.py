"""Laser tracker (Leica AT960 class): the simulated instrument and the measurements file.

Model: the tracker is the world frame (levelled, z up, origin at its head). A static
measurement of a reflector at distance r from the head has an error within the data
sheet's maximum permissible error MPE = +-(15 um + 6 um/m x r); as REFERENCE_CELL.md
fixes, 1 sigma per axis is half of it, independent per axis. In static mode the tracker
averages its samples over the measuring window (the dwell); the MPE is the figure of
the averaged point (it is dominated by angle-encoder and ranging systematics that do not
average down), so the averaged true position over the window gets exactly this noise.

File: the measurements table of DESIGN.md, one row per measured pose:
``id, t_s, q1_deg ... qN_deg, x_mm, y_mm, z_mm`` and a ``target`` column when several
reflectors are measured. Joint angles are the controller's commanded angles at the stop;
positions are in the tracker frame. The reader takes ``_deg``/``_rad`` and ``_mm``/``_m``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np



@dataclass
class TrackerModel:
    """Laser tracker figures; defaults: Leica AT960 class (REFERENCE_CELL.md)."""

    name: str = "Leica AT960"
    mpe_constant_um: float = 15.0
    mpe_per_m_um: float = 6.0
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # head position in the world, m

    def sigma(self, positions: np.ndarray) -> np.ndarray:
        """1 sigma per axis (m) of a static measurement at world positions (..., 3)."""
        r = np.linalg.norm(np.asarray(positions, dtype=float) - self.origin, axis=-1)
        return 0.5 * (self.mpe_constant_um + self.mpe_per_m_um * r) * 1e-6

    def measure(self, true_positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Measured world positions (N, 3), m.

        true_positions: (N, 3) static reflector positions, or (N, S, 3) positions sampled
        over each measuring window, averaged as the tracker does in static mode.
        """
        p = np.asarray(true_positions, dtype=float)
        if p.ndim == 3:
            p = p.mean(axis=1)
        p = np.atleast_2d(p)
        return p + rng.normal(size=p.shape) * self.sigma(p)[:, None]

    def to_dict(self) -> dict:
        return {"name": self.name, "mpe_constant_um": self.mpe_constant_um,
                "mpe_per_m_um": self.mpe_per_m_um, "origin_mm": [float(v) for v in self.origin * 1e3]}

    @classmethod
    def from_dict(cls, data: dict | None, origin: str = "tracker") -> "TrackerModel":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ValueError(f"{origin}: expected a mapping (name, mpe_constant_um, mpe_per_m_um, origin_mm)")
        known = ("name", "mpe_constant_um", "mpe_per_m_um", "origin_mm")
        for key in data:
            if key not in known:
                raise ValueError(f"{origin}.{key}: unknown tracker field (known: {', '.join(known)})")
        out = cls()
        if "name" in data:
            out.name = str(data["name"])
        for key in ("mpe_constant_um", "mpe_per_m_um"):
            if key in data:
                v = data[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                    raise ValueError(f"{origin}.{key}: expected a non-negative number, got {v!r}")
                setattr(out, key, float(v))
        if "origin_mm" in data:
            v = data["origin_mm"]
            try:
                arr = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                arr = np.zeros(0)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{origin}.origin_mm: expected [x, y, z], got {v!r}")
            out.origin = arr * 1e-3
        return out


