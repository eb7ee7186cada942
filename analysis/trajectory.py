"""Trajectory error metrics: alignment, absolute trajectory error (ATE) and relative pose
error (RPE), with the conventions of the evo package (Grupp, github.com/MichaelGrupp/evo)
so that the numbers agree with ``evo_ape`` / ``evo_rpe`` on the same files.

Pure math on arrays: timestamps (N,) in s and poses (N, 4, 4) (or positions (N, 3) where
only positions matter); files are read elsewhere (TUM files: ``compensation.io.tum``).

Conventions (evo's):
- Alignment maps the estimate onto the reference: p_ref ~ s R p_est + t, least squares
  over the associated positions (Umeyama 1991; s = 1 for SE(3), Kabsch). A pose is moved
  as T -> [R t; 0 1] [s R_T  s p_T; 0 1]: its position scaled then moved, its rotation
  rotated.
- ATE ("APE translation part"): e_i = |p_est,i - p_ref,i| after the alignment.
- RPE: pairs (i, i + delta) of frame indices; consecutive pairs (0, d), (d, 2d), ... by
  default, or every (i, i + d) with ``all_pairs``. The error of a pair is
  E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) (Q reference, P estimate); its translation part |t_E|
  or its rotation angle |log R_E|.
- Association (evo's ``associate_trajectories``, nearest time): starting from the
  trajectory with fewer poses (the second one when they have as many), each stamp takes
  the nearest stamp of the other within ``max_diff`` (``offset_2`` added to the second
  trajectory's stamps); the other trajectory's poses may be matched more than once.
- Statistics: rmse, mean, median, std (population), min, max, sse.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robots.transforms import fit_rigid_transform, invert_transform, make_transform, matrix_to_rotvec

ALIGNMENTS = ("none", "se3", "sim3", "scale")
RPE_RELATIONS = ("translation", "rotation_rad", "rotation_deg")


# ------------------------------------------------------------------------------------
# alignment


@dataclass(frozen=True)
class Alignment:
    """A similarity transform x -> scale R x + t (scale 1 for a rigid alignment)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        """4 x 4 matrix [s R, t; 0, 1] acting on positions."""
        S = make_transform(self.R, self.t)
        S[:3, :3] *= self.scale
        return S

    def apply_positions(self, p: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(p, dtype=float) @ self.R.T + self.t

    def apply_poses(self, T: np.ndarray) -> np.ndarray:
        """Poses (N, 4, 4) moved as evo moves them: position scaled and moved, rotation rotated."""
        T = np.asarray(T, dtype=float)
        out = T.copy()
        out[..., :3, :3] = self.R @ T[..., :3, :3]
        out[..., :3, 3] = self.apply_positions(T[..., :3, 3])
        return out


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid, Kabsch) transform mapping source points onto
    target points (N, 3) each: target ~ s R source + t (Umeyama 1991; the fit itself is
    robots.transforms.fit_rigid_transform). Degenerate points (rank of the centred
    cross-covariance below 2, evo's test) are refused."""
    x = np.asarray(source, dtype=float)
    y = np.asarray(target, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama: source and target must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"umeyama: at least 3 points are needed, got {n}")
    d = np.linalg.svd((y - y.mean(axis=0)).T @ (x - x.mean(axis=0)) / n, compute_uv=False)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise ValueError("umeyama: the points are degenerate (collinear or coincident), no alignment")
    T, c = fit_rigid_transform(x, y, with_scale=with_scale)
    return Alignment(R=T[:3, :3], t=T[:3, 3].copy(), scale=float(c))


def scale_only(source: np.ndarray, target: np.ndarray) -> Alignment:
    """evo's ``correct_only_scale``: the Umeyama scale alone (no rotation, no translation)."""
    return Alignment(scale=umeyama(source, target, with_scale=True).scale)


def align(T_ref: np.ndarray, T_est: np.ndarray, mode: str = "se3", n: int | None = None
          ) -> tuple[np.ndarray, Alignment]:
    """The estimate's poses (N, 4, 4) aligned to the reference's, and the alignment.

    mode: none | se3 (rigid, Kabsch/Umeyama) | sim3 (with scale) | scale (scale only);
    n: align on the first n poses only (evo's --n_to_align), default all."""
    if mode not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got '{mode}'")
    T_ref, T_est = _poses(T_ref, "reference"), _poses(T_est, "estimate")
    _same_length(T_ref, T_est)
    if mode == "none":
        return T_est.copy(), Alignment()
    k = len(T_ref) if n is None or n < 0 else int(n)
    src, dst = T_est[:k, :3, 3], T_ref[:k, :3, 3]
    a = scale_only(src, dst) if mode == "scale" else umeyama(src, dst, with_scale=(mode == "sim3"))
    return a.apply_poses(T_est), a


# ------------------------------------------------------------------------------------
# association


def associate(t_1: np.ndarray, t_2: np.ndarray, max_diff: float = 0.01, offset_2: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_1, i_2) of two trajectories' stamps matched by nearest time, as evo's
    ``sync.associate_trajectories`` (nearest_time) matches them (see the module notes)."""
    t_1 = np.asarray(t_1, dtype=float).ravel()
    t_2 = np.asarray(t_2, dtype=float).ravel()
    if len(t_2) > len(t_1):   # the second is longer: the first one's stamps look for partners
        i_1, i_2 = _nearest(t_1, t_2 + offset_2, max_diff)
    else:
        i_2, i_1 = _nearest(t_2, t_1 - offset_2, max_diff)
    if len(i_1) == 0:
        raise ValueError(f"associate: no matching stamps within max_diff = {max_diff} s (offset {offset_2} s)")
    return i_1, i_2


def _nearest(short: np.ndarray, long: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's matching_time_indices: for each short stamp, the nearest long stamp within max_diff."""
    if len(short) == 0 or len(long) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    if not np.all(np.diff(long) >= 0):  # evo's linear fallback for unsorted stamps
        d = np.abs(long[None, :] - short[:, None])
        j = np.argmin(d, axis=1)
        ok = d[np.arange(len(short)), j] <= max_diff
        return np.nonzero(ok)[0], j[ok]
    inside = (short >= long[0] - max_diff) & (short <= long[-1] + max_diff)
    j = np.minimum(np.searchsorted(long, short, side="right"), len(long) - 1)
    diff_ub = long[j] - short
    diff_lb = np.where(j > 0, short - long[np.maximum(j - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = inside & (take_ub | take_lb)
    best = np.where(take_ub, j, j - 1)
    return np.nonzero(ok)[0], best[ok]


def interpolate_poses(t: np.ndarray, T: np.ndarray, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4, 4) at stamps t (increasing) resampled at t_query: positions linearly,
    rotations by slerp. Returns (mask of the queries inside [t[0], t[-1]], poses (K, 4, 4) at
    those). Nearest-stamp association errs by speed x half the reference's period; a
    reference at 200 Hz and a tool at 0.5 m/s: up to 1.25 mm, so interpolate a dense
    reference instead (evo's association is the nearest stamp, for evo's numbers)."""
    from scipy.spatial.transform import Rotation, Slerp  # noqa: PLC0415
    t = np.asarray(t, dtype=float)
    T = _poses(T, "reference")
    q = np.asarray(t_query, dtype=float)
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("interpolate_poses: needs at least 2 reference poses with increasing stamps")
    inside = (q >= t[0]) & (q <= t[-1])
    qi = q[inside]
    p = np.stack([np.interp(qi, t, T[:, :3, 3][:, k]) for k in range(3)], axis=1)
    R = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(qi).as_matrix()
    return inside, make_transform(R, p)


# ------------------------------------------------------------------------------------
# metrics


def statistics(errors: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error vector: rmse, mean, median, std, min, max, sse."""
    e = np.asarray(errors, dtype=float).ravel()
    if e.size == 0:
        raise ValueError("statistics: no errors")
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e ** 2))}


@dataclass
class TrajectoryError:
    """Per-pose (ATE) or per-pair (RPE) errors, their statistics and the alignment used."""

    kind: str                      # ate | rpe
    relation: str                  # translation | rotation_rad | rotation_deg
    errors: np.ndarray             # (K,) m, rad or deg
    stats: dict
    alignment: Alignment
    pairs: np.ndarray | None = None  # (K, 2) RPE frame index pairs
    unit: str = "m"

    def as_dict(self) -> dict:
        out = {"kind": self.kind, "relation": self.relation, "unit": self.unit, "n": int(len(self.errors)),
               **self.stats, "alignment_scale": float(self.alignment.scale)}
        if self.pairs is not None and len(self.pairs):
            out["delta_frames"] = int(self.pairs[0, 1] - self.pairs[0, 0])
        return out


def ate(T_ref: np.ndarray, T_est: np.ndarray, align_mode: str = "se3", n_align: int | None = None) -> TrajectoryError:
    """Absolute trajectory error: translation error after aligning the estimate to the
    reference (evo_ape, translation part, ``-a`` for se3 and ``-as`` for sim3). Poses
    (N, 4, 4) or positions (N, 3) already associated one to one."""
    T_ref, T_est = _poses(T_ref, "reference"), _poses(T_est, "estimate")
    aligned, a = align(T_ref, T_est, align_mode, n_align)
    e = np.linalg.norm(aligned[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    return TrajectoryError("ate", "translation", e, statistics(e), a)


def rpe_pairs(n: int, delta: int = 1, all_pairs: bool = False) -> np.ndarray:
    """(K, 2) frame index pairs of the RPE (evo's filter_pairs_by_index)."""
    if delta < 1:
        raise ValueError(f"rpe: delta must be at least 1 frame, got {delta}")
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def rpe(T_ref: np.ndarray, T_est: np.ndarray, relation: str = "translation", delta: int = 1,
        all_pairs: bool = False, align_mode: str = "none", n_align: int | None = None) -> TrajectoryError:
    """Relative pose error over frame pairs (i, i + delta) (evo_rpe: delta in frames,
    consecutive pairs by default). relation: translation (m) | rotation_rad | rotation_deg.
    A rigid alignment does not change the RPE; a Sim(3) one scales its translations."""
    if relation not in RPE_RELATIONS:
        raise ValueError(f"rpe: relation must be one of {RPE_RELATIONS}, got '{relation}'")
    T_ref, T_est = _poses(T_ref, "reference"), _poses(T_est, "estimate")
    aligned, a = align(T_ref, T_est, align_mode, n_align)
    pairs = rpe_pairs(len(T_ref), delta, all_pairs)
    if len(pairs) == 0:
        raise ValueError(f"rpe: {len(T_ref)} poses give no pair at delta {delta}")
    i, j = pairs[:, 0], pairs[:, 1]
    Q = invert_transform(T_ref[i]) @ T_ref[j]
    P = invert_transform(aligned[i]) @ aligned[j]
    E = invert_transform(Q) @ P
    if relation == "translation":
        e, unit = np.linalg.norm(E[:, :3, 3], axis=1), "m"
    else:
        e = np.linalg.norm(matrix_to_rotvec(E[:, :3, :3]), axis=1)
        e, unit = (np.rad2deg(e), "deg") if relation == "rotation_deg" else (e, "rad")
    return TrajectoryError("rpe", relation, e, statistics(e), a, pairs=pairs, unit=unit)


def evaluate(t_ref: np.ndarray, T_ref: np.ndarray, t_est: np.ndarray, T_est: np.ndarray, *,
             max_diff: float = 0.01, offset_est: float = 0.0, align_mode: str = "se3",
             delta: int = 1, all_pairs: bool = False) -> dict:
    """Associate an estimate with a reference by time and report ATE (after ``align_mode``)
    and RPE (translation, m, and rotation, deg; on the aligned estimate, as evo_rpe -a
    does) in one dict: {"n_matched", "ate": {...}, "rpe_translation": {...},
    "rpe_rotation_deg": {...}} (each the statistics of TrajectoryError.as_dict)."""
    T_ref, T_est = _poses(T_ref, "reference"), _poses(T_est, "estimate")
    i_ref, i_est = associate(t_ref, t_est, max_diff, offset_est)
    R, E = T_ref[i_ref], T_est[i_est]
    out = {"n_reference": int(len(T_ref)), "n_estimate": int(len(T_est)), "n_matched": int(len(i_ref)),
           "max_diff_s": float(max_diff), "alignment": align_mode,
           "ate": ate(R, E, align_mode).as_dict()}
    if len(R) > delta:
        out["rpe_translation"] = rpe(R, E, "translation", delta, all_pairs, align_mode).as_dict()
        out["rpe_rotation_deg"] = rpe(R, E, "rotation_deg", delta, all_pairs, align_mode).as_dict()
    return out


# ------------------------------------------------------------------------------------
# helpers


def _poses(T: np.ndarray, what: str) -> np.ndarray:
    """Poses (N, 4, 4) from poses or positions (N, 3) (identity rotations)."""
    T = np.asarray(T, dtype=float)
    if T.ndim == 2 and T.shape[1] == 3:
        return make_transform(np.broadcast_to(np.eye(3), (len(T), 3, 3)), T)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected poses (N, 4, 4) or positions (N, 3), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: poses must be finite")
    return T


def _same_length(a: np.ndarray, b: np.ndarray) -> None:
    if len(a) != len(b):
        raise ValueError(f"reference and estimate must be associated one to one ({len(a)} vs {len(b)} poses); "
                         "use associate() first")


def ground_truth_metrics(t_gt: np.ndarray, T_gt: np.ndarray, t_est: np.ndarray, T_est: np.ndarray) -> dict | None:
    """ATE (SE(3)-aligned) and RPE of estimated poses against a ground truth sampled at other
    times: the truth interpolated at the estimate's times (cubic spline on positions, slerp
    on rotations), over the estimates inside the truth's time span; None with fewer than 3."""
    from scipy.interpolate import CubicSpline  # noqa: PLC0415
    from scipy.spatial.transform import Rotation, Slerp  # noqa: PLC0415

    if len(t_gt) < 4:
        return None
    ok = (t_est >= t_gt[0]) & (t_est <= t_gt[-1])
    if ok.sum() < 3:
        return None
    t = t_est[ok]
    p = CubicSpline(t_gt, T_gt[:, :3, 3], axis=0)(t)
    R = Slerp(t_gt, Rotation.from_matrix(T_gt[:, :3, :3]))(t).as_matrix()
    T_ref = np.tile(np.eye(4), (len(t), 1, 1))
    T_ref[:, :3, :3] = R
    T_ref[:, :3, 3] = p
    out = evaluate(t, T_ref, t, T_est[ok], max_diff=1e-6, align_mode="se3")
    raw = np.linalg.norm(T_est[ok, :3, 3] - p, axis=1)
    out["unaligned_position_error_m"] = {"rmse": float(np.sqrt(np.mean(raw ** 2))), "max": float(raw.max())}
    return out
