"""The boards' layout from the images: the pose of every board relative to the first (the
datum), estimated from the frames that see two boards or more, with a stated survey as a
prior (or none).

A survey of boards on a table and on stands is good to about 0.5 mm / 0.05 deg (the realistic
cell's default, docs/realistic_cell.md). An estimator that holds the boards there mixes the
survey's errors into every camera pose that sees more than one board, and the mix changes as
the camera moves (which board holds more of the detected corners): on the paper's Table I line
every 20 mm move then reads 0.2-0.3 mm off. The relative poses of the boards are seen directly
in each frame that sees two of them, far better than the survey.

The estimate is a bundle adjustment of the tag corners: unknowns the pose of every board but
the datum (6 each, a world-frame perturbation of the stated pose) and the pose of every frame
used (6 each); residuals the detected corners against their projections through the log's
camera, whitened by a pixel sigma estimated from the residuals (robust scale), re-weighted by
the Huber loss of compensation.estimation.robust; the survey a Gaussian prior per axis. Solved
with scipy's sparse trust-region least squares. The metric scale is the datum board's printed
size; the datum's pose stays as stated (the world frame of the log).

``layout_from_images`` is the step on a log (``compensate vio`` and the Table I study call it):
the still frames of the log (the robot at rest by its own encoder stream,
compensation.vision.handeye.frames_at_rest) whenever the log states its layout as a survey or
not at all, and a log whose boards then carry the estimate.
"""
from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from compensation.estimation.robust import huber_sqrt_weights, robust_scale
from compensation.io.euroc import boards_layout_source
from compensation.vision.boards import boards_to_dict
from compensation.vision.camera import distort_normalized
from compensation.vision.handeye import frames_at_rest
from compensation.vision.pnp import solve_pnp
from robots.transforms import invert_transform, make_transform, matrix_to_rotvec, mean_pose, rotvec_to_matrix


class LayoutNotObservable(ValueError):
    """No frame sees two boards: the images do not tell the layout."""


@dataclass
class BoardLayout:
    """The estimated layout: boards (copies with the estimated T_world_board), what moved."""

    boards: list
    datum: int
    shift_mm: np.ndarray         # (B,) |position change| from the stated layout, mm (0 for the datum)
    turn_deg: np.ndarray         # (B,) rotation angle from the stated layout, deg
    sigma_position_mm: np.ndarray  # (B, 3) 1 sigma from the normal equations (corner errors taken independent)
    sigma_angle_deg: np.ndarray  # (B, 3)
    sigma_px: float              # corner sigma estimated from the residuals
    rms_px: float                # reprojection RMS of the inliers' corners
    frames: int                  # frames used (seeing two boards or more)
    corners: int
    prior: str                   # "survey" or "none"

    def as_dict(self) -> dict:
        return {"datum_board": self.datum, "frames": self.frames, "corners": self.corners, "prior": self.prior,
                "sigma_px": self.sigma_px, "rms_px": self.rms_px,
                "shift_from_stated_mm": self.shift_mm.tolist(), "turn_from_stated_deg": self.turn_deg.tolist(),
                "sigma_position_mm": self.sigma_position_mm.tolist(), "sigma_angle_deg": self.sigma_angle_deg.tolist()}


def _observations(detections: list[dict], boards, min_tags: int, max_frames: int):
    """Per corner: frame (n,), board (n,), board-frame point (n, 3), pixel (n, 2), of the
    frames that see at least min_tags tags on two boards or more (evenly thinned to max_frames)."""
    owner = {}
    for b, board in enumerate(boards):
        for tag_id, P in board.corners_by_id(frame="board").items():
            owner[int(tag_id)] = (b, P)
    chosen = []
    for k, det in enumerate(detections):
        counts = np.bincount([owner[int(i)][0] for i in det if int(i) in owner], minlength=len(boards))
        if np.sum(counts >= min_tags) >= 2:
            chosen.append(k)
    if len(chosen) > max_frames:
        chosen = [chosen[i] for i in np.unique(np.linspace(0, len(chosen) - 1, max_frames).round().astype(int))]
    f, bb, P, uv = [], [], [], []
    for j, k in enumerate(chosen):
        for tag_id, c in detections[k].items():
            if int(tag_id) in owner:
                b, Pb = owner[int(tag_id)]
                f.append(np.full(4, j))
                bb.append(np.full(4, b))
                P.append(Pb)
                uv.append(np.asarray(c, dtype=float).reshape(4, 2))
    if not chosen:
        return chosen, np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 2))
    return chosen, np.concatenate(f), np.concatenate(bb), np.concatenate(P), np.concatenate(uv)


def _initial_boards(camera, boards, datum: int, f, bb, P, uv, use_stated: bool) -> list[np.ndarray]:
    """T_world_board of every board: the stated ones, or (no layout stated) the mean over the
    frames of the board's pose seen from the datum's (one PnP per board and frame)."""
    T = [np.asarray(b.T_world_board, dtype=float).copy() for b in boards]
    if use_stated:
        return T
    for b in range(len(boards)):
        if b == datum:
            continue
        seen = []
        for j in np.unique(f[bb == b]):
            d, o = (f == j) & (bb == datum), (f == j) & (bb == b)
            if d.sum() < 8 or o.sum() < 8:
                continue
            T_datum_cam = solve_pnp(P[d], uv[d], camera.K, camera.dist)
            T_board_cam = solve_pnp(P[o], uv[o], camera.K, camera.dist)
            if T_datum_cam is not None and T_board_cam is not None:
                seen.append(T[datum] @ T_datum_cam @ invert_transform(T_board_cam))
        if seen:
            T[b] = mean_pose(np.stack(seen))
    return T


def _perturbed(T0: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (N, 3, 3), p (N, 3)) of poses T0 (N, 4, 4) moved by world-frame x (N, 6) = (rotvec, dp)."""
    R = rotvec_to_matrix(x[:, :3]) @ T0[:, :3, :3]
    return R, T0[:, :3, 3] + x[:, 3:]


def _sparsity(f, board_slot, n_b: int, n_f: int, surveyed: bool):
    """Which parameters each residual depends on: a corner's two rows on its frame's 6 and its
    board's 6 (none for the datum); a prior row on its own parameter."""
    rows, cols = [], []
    r = np.arange(len(f))
    ob = board_slot >= 0
    for off in (0, 1):
        for c in range(6):
            rows += [2 * r + off, 2 * r[ob] + off]
            cols += [6 * n_b + 6 * f + c, 6 * board_slot[ob] + c]
    if surveyed:
        rows.append(2 * len(f) + np.arange(6 * n_b))
        cols.append(np.arange(6 * n_b))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    n_res = 2 * len(f) + (6 * n_b if surveyed else 0)
    return coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_res, 6 * (n_b + n_f))).tocsr()


def estimate_board_layout(camera, detections: list[dict], boards, prior_position_m: float | None = None,
                          prior_angle_rad: float | None = None, datum: int = 0, min_tags: int = 2,
                          max_frames: int = 200, huber_k: float = 2.5, iterations: int = 3) -> BoardLayout:
    """The boards' layout from the detections ({tag id: (4, 2) corners} per frame) of the log's
    camera: every board but ``datum`` estimated, the stated poses a prior of prior_position_m
    per axis and prior_angle_rad per axis (both None: no prior; the start is then the boards'
    poses seen from the datum's). Raises LayoutNotObservable (a ValueError) when no frame sees
    two boards."""
    chosen, f, bb, P, uv = _observations(detections, boards, min_tags, max_frames)
    if not chosen:
        raise LayoutNotObservable("the board layout cannot be estimated: no frame sees two boards")
    surveyed = prior_position_m is not None and prior_angle_rad is not None
    T_boards0 = np.stack(_initial_boards(camera, boards, datum, f, bb, P, uv, use_stated=surveyed))
    free = [b for b in range(len(boards)) if b != datum]
    n_b, n_f = len(free), len(chosen)
    slot = {b: i for i, b in enumerate(free)}
    T_cams0 = []
    for j in range(n_f):  # each frame's pose by PnP on every board at the starting layout
        s = f == j
        Pw = np.einsum("nij,nj->ni", T_boards0[bb[s], :3, :3], P[s]) + T_boards0[bb[s], :3, 3]
        T_cams0.append(solve_pnp(Pw, uv[s], camera.K, camera.dist))
    keep = np.array([T is not None for T in T_cams0])
    T_cams0 = np.stack([T if T is not None else np.eye(4) for T in T_cams0])
    obs = keep[f]
    f, bb, P, uv = f[obs], bb[obs], P[obs], uv[obs]
    board_slot = np.array([slot.get(int(b), -1) for b in bb])

    def unpack(x):
        xb = np.zeros((len(boards), 6))
        if n_b:
            xb[free] = x[:6 * n_b].reshape(n_b, 6)
        return xb, x[6 * n_b:].reshape(n_f, 6)

    def project(x):
        xb, xc = unpack(x)
        Rb, pb = _perturbed(T_boards0, xb)
        Rc, pc = _perturbed(T_cams0, xc)
        Pw = np.einsum("nij,nj->ni", Rb[bb], P) + pb[bb]
        Xc = np.einsum("nji,nj->ni", Rc[f], Pw - pc[f])  # R^T (Pw - p)
        return distort_normalized(camera, Xc[:, :2] / Xc[:, 2:3])

    sigma = 1.0
    weights = np.ones(len(f))
    prior_sd = np.tile(np.r_[np.full(3, prior_angle_rad or np.inf), np.full(3, prior_position_m or np.inf)], n_b)

    def residuals(x):
        r = ((project(x) - uv) / sigma) * weights[:, None]
        prior = x[:6 * n_b] / prior_sd if surveyed else np.zeros(0)
        return np.concatenate([r.ravel(), prior])

    sparsity = _sparsity(f, board_slot, n_b, n_f, surveyed)
    x = np.zeros(6 * (n_b + n_f))
    e = np.linalg.norm(project(x) - uv, axis=1)
    sigma = robust_scale(e, 2)
    for _ in range(max(1, iterations)):
        sol = least_squares(residuals, x, jac_sparsity=sparsity, method="trf", x_scale="jac",
                            xtol=1e-12, ftol=1e-12, gtol=1e-10, max_nfev=100)
        x = sol.x
        e = np.linalg.norm(project(x) - uv, axis=1)
        inl = huber_sqrt_weights((e / sigma)[:, None], huber_k) >= 1.0
        sigma = robust_scale(e, 2, mask=inl)
        weights = huber_sqrt_weights((e / sigma)[:, None], huber_k)
    return _layout(boards, datum, free, T_boards0, x, sol, n_b, sigma, e, weights, n_f, surveyed)


def _layout(boards, datum, free, T_boards0, x, sol, n_b, sigma, e, weights, n_f, surveyed) -> BoardLayout:
    """The BoardLayout of a solution: boards moved, shifts from the stated layout, sigmas."""
    xb = np.zeros((len(boards), 6))
    if n_b:
        xb[free] = x[:6 * n_b].reshape(n_b, 6)
    Rb, pb = _perturbed(T_boards0, xb)
    out = []
    shift, turn = np.zeros(len(boards)), np.zeros(len(boards))
    for b, board in enumerate(boards):
        nb = copy.deepcopy(board)
        nb.T_world_board = make_transform(Rb[b], pb[b])
        out.append(nb)
        T_stated = np.asarray(board.T_world_board, dtype=float)
        shift[b] = 1e3 * np.linalg.norm(pb[b] - T_stated[:3, 3])
        turn[b] = np.rad2deg(np.linalg.norm(matrix_to_rotvec(Rb[b] @ T_stated[:3, :3].T)))
    sd_p, sd_a = np.zeros((len(boards), 3)), np.zeros((len(boards), 3))
    if n_b:
        J = sol.jac.tocsc() if hasattr(sol.jac, "tocsc") else sol.jac
        JtJ = (J.T @ J)
        JtJ = JtJ.toarray() if hasattr(JtJ, "toarray") else np.asarray(JtJ)
        try:
            d = np.sqrt(np.clip(np.diag(np.linalg.inv(JtJ))[:6 * n_b], 0, None)).reshape(n_b, 6)
            sd_a[free], sd_p[free] = np.rad2deg(d[:, :3]), 1e3 * d[:, 3:]
        except np.linalg.LinAlgError:
            sd_a[free], sd_p[free] = np.inf, np.inf
    inl = weights >= 1.0
    rms = float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else float(np.sqrt(np.mean(e ** 2)))
    return BoardLayout(boards=out, datum=datum, shift_mm=shift, turn_deg=turn, sigma_position_mm=sd_p,
                       sigma_angle_deg=sd_a, sigma_px=float(sigma), rms_px=rms, frames=int(n_f), corners=int(len(e)),
                       prior="survey" if surveyed else "none")


# ------------------------------------------------------------------------------------
# the step on a log


def layout_held_reason(log) -> str | None:
    """Why the log's stated layout is kept as it is (one board; a layout the log states as known,
    cam0/sensor.yaml ``boards_layout.source`` not survey or none), or None: estimate it."""
    if len(log.boards) < 2:
        return f"{len(log.boards)} board(s) in the log: no layout to estimate"
    source = boards_layout_source(log.cam_extras)
    if source not in ("survey", "none"):
        return "the log states its boards' layout as known (cam0/sensor.yaml boards_layout.source is not survey|none)"
    return None


def still_frames(log) -> np.ndarray:
    """Indices of the log's frames taken while the robot stands still, by the log's own encoder
    stream (joints/data.csv; compensation.vision.handeye.frames_at_rest); none without it."""
    if log.joints is None or len(log.cam_stamps_ns) < 3:
        return np.zeros(0, int)
    return np.nonzero(frames_at_rest(log.joints, np.asarray(log.cam_stamps_ns, dtype=np.int64)))[0]


def layout_from_images(log, detections: list[dict], frames: np.ndarray | None = None,
                       progress: Callable[[str], None] | None = None, max_frames: int = 200) -> tuple[object, dict]:
    """The log with its boards' layout estimated from the still frames (frames: indices into the
    log's frames; None: still_frames(log)) and what the estimate found: the first board the
    datum, the log's survey a prior (no prior when the log states no layout). When the layout is
    kept (layout_held_reason, no still frame, no frame seeing two boards) the log comes back as
    it is, with {"estimated": False, "note": why}. max_frames: of the frames seeing two boards,
    at most this many (evenly thinned) go into the bundle adjustment. One progress line either way."""
    say = progress or (lambda _m: None)
    frames = still_frames(log) if frames is None else np.asarray(frames, dtype=int)
    note = layout_held_reason(log)
    if note is None and not len(frames):
        note = "no still frame in the log (the layout is estimated from frames taken at rest, by joints/data.csv)"
    layout = None
    if note is None:
        stated = log.cam_extras.get("boards_layout") or {}
        survey = stated.get("source") == "survey"
        pos = float(stated["position_mm_1sigma"]) * 1e-3 if survey else None
        ang = np.deg2rad(float(stated["angle_deg_1sigma"])) if survey else None
        try:
            layout = estimate_board_layout(log.camera, [detections[int(k)] or {} for k in frames], log.boards,
                                           prior_position_m=pos, prior_angle_rad=ang, max_frames=max_frames)
        except LayoutNotObservable as exc:
            note = f"{exc} among the {len(frames)} still frames"
    if layout is None:
        say(f"board layout held as stated: {note}")
        return log, {"estimated": False, "note": note}
    say(f"board layout estimated from {layout.frames} still frames (sigma {layout.sigma_px:.3f} px): "
        + ", ".join(f"board {b + 1} moved {s:.3f} mm / {a:.4f} deg" for b, (s, a) in
                    enumerate(zip(layout.shift_mm, layout.turn_deg)) if b != layout.datum))
    extras = {**log.cam_extras, "boards": boards_to_dict(layout.boards),
              "boards_layout": {**stated, "estimated": "from the images of the still frames (board_layout)"}}
    return dataclasses.replace(log, cam_extras=extras), {"estimated": True, "still_frames": int(len(frames)),
                                                         **layout.as_dict()}
