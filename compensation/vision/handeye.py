"""Hand-eye calibration (issue 5, item 5): the camera-to-flange transform X = T_flange_cam
and the world(board)-to-robot-base transform Z = T_world_base, from the robot's flange
poses A_i = T_base_flange,i (nominal forward kinematics of the encoder angles) and the
camera poses B_i = T_world_cam,i (board PnP, or the VIO):

    B_i = Z A_i X        (robot-world / hand-eye, "AX = ZB"; its relative form between
                          two poses is the classic AX = XB)

First guesses come from OpenCV: ``cv2.calibrateHandEye`` (Tsai, Park, Horaud, Andreff,
Daniilidis; X from relative motions, Z then averaged) and
``cv2.calibrateRobotWorldHandEye`` (Shah, Li; X and Z together); the one with the least
cost is refined by nonlinear least squares (``scipy.optimize.least_squares``) over both
transforms at once, each pose's residual whitened by its covariance (the camera pose's,
plus the flange pose's mapped through X). The absolute form uses each pose once, so the
residuals are independent and the covariance (J^T J)^-1 is the estimate's.

Pose perturbations (everywhere in this module): robots.transforms' convention, T (+) xi =
T [Exp(w), v; 0, 1] for xi = (w, v): a rotation w (rad) and a translation v (m), both in
T's own (child) frame (``boxplus``, ``boxminus``, ``conjugation_jacobian`` live there).
Covariances of poses and of the results are of xi; the error of an estimate X_est of
X_true is xi = X_true (-) X_est with X_true = X_est (+) xi.

Also here: ``board_pose`` (per-frame PnP of every detected tag of the known boards, with
its covariance), the camera poses hand-eye and the camera-only baseline need.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from compensation.vision.frontend import corners_of_known_tags, stacked_corners, board_corners
from compensation.vision.pnp import solve_pnp
from robots.transforms import (boxminus, boxplus, conjugation_jacobian, invert_transform, make_transform,
                               matrix_to_rotvec, mean_pose)
from trajectories.stops import find_stops, stop_index

INIT_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


# ------------------------------------------------------------------------------------
# camera pose from the boards (PnP)


@dataclass
class BoardPose:
    """One frame's camera pose from every detected tag of the known boards."""

    T_world_cam: np.ndarray        # (4, 4)
    cov: np.ndarray                # (6, 6) of xi (camera frame), from sigma_px
    rms_px: float                  # reprojection RMS
    sigma_px: float                # pixel sigma the covariance assumes
    n_tags: int
    n_points: int


def tag_correspondences(detections: dict, boards) -> tuple[np.ndarray, np.ndarray, int]:
    """World points (n, 3) and pixels (n, 2) of the detected tags {tag id: (4, 2) px} that
    belong to the boards, in the detections' order, and how many tags that is."""
    return tag_correspondences_of_frames([detections], [board_corners(boards)])[0][0]


def tag_correspondences_of_frames(detections: list[dict], known: list[dict[int, np.ndarray]]
                                  ) -> list[list[tuple[np.ndarray, np.ndarray, int]]]:
    """``tag_correspondences`` of several frames, each against every set of known tags
    {tag id: (4, 3) world corners} of ``known`` (one set per board, say): out[frame][set] =
    (P (n, 3), px (n, 2), tags), in the frame's detection order. The frames' corners are
    stacked once and their ids looked up together (vision.frontend's lookup)."""
    empty = (np.zeros((0, 3)), np.zeros((0, 2)), 0)
    ids = [np.fromiter(d, dtype=int, count=len(d)) if d else np.zeros(0, int) for d in detections]
    counts = np.array([len(i) for i in ids], dtype=int)
    if not counts.sum():
        return [[empty for _ in known] for _ in detections]
    all_ids = np.concatenate(ids)
    px = stacked_corners([c for d in detections if d for c in d.values()]).reshape(-1, 4, 2)
    looked_up = [corners_of_known_tags(all_ids, w) for w in known]
    looked_up = [(found, P_w.reshape(-1, 4, 3)) for found, P_w in looked_up]
    out = []
    ends = np.cumsum(counts)
    for a, b in zip((ends - counts).tolist(), ends.tolist()):
        row = []
        for found, P_w in looked_up:
            f = found[a:b]
            n = int(np.count_nonzero(f))
            row.append((P_w[a:b][f].reshape(-1, 3), px[a:b][f].reshape(-1, 2), n) if n else empty)
        out.append(row)
    return out


def _project(camera, T_world_cam: np.ndarray, P: np.ndarray) -> np.ndarray:
    T_cw = invert_transform(T_world_cam)
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    px, _ = cv2.projectPoints(P.reshape(-1, 1, 3), rvec, T_cw[:3, 3].copy(), camera.K, camera.dist)
    return px.reshape(-1, 2)


def pose_jacobian(camera, T_world_cam: np.ndarray, P: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d(pixels)/d(xi) (2n, 6) of world points P (n, 3) at T_world_cam (central differences)."""
    J = np.empty((2 * len(P), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (_project(camera, boxplus(T_world_cam, d), P) - _project(camera, boxplus(T_world_cam, -d), P)
                   ).ravel() / (2 * h)
    return J


def board_pose(camera, detections: dict, boards, sigma_px: float | None = None, min_tags: int = 1,
               guess: np.ndarray | None = None) -> BoardPose | None:
    """The camera pose T_world_cam of one frame by PnP on every detected tag corner of the
    known boards (compensation.vision.pnp.solve_pnp: SQPnP, then Levenberg-Marquardt), with its covariance
    sigma_px^2 (J^T J)^-1 (sigma_px: given, or from the residuals). None with fewer than
    min_tags tags."""
    P, px, n_tags = tag_correspondences(detections, boards)
    if n_tags < max(1, min_tags) or len(P) < 4:
        return None
    T = solve_pnp(P, px, camera.K, camera.dist, guess=guess)
    if T is None:
        return None
    r = (px - _project(camera, T, P)).ravel()
    rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2.0))
    J = pose_jacobian(camera, T, P)
    dof = max(len(r) - 6, 1)
    s = float(sigma_px) if sigma_px is not None else float(np.sqrt(r @ r / dof))
    try:
        cov = s * s * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    return BoardPose(T, cov, rms, s, n_tags, len(P))


# ------------------------------------------------------------------------------------
# flange poses from the encoders


def flange_poses(robot, q: np.ndarray) -> np.ndarray:
    """Nominal T_base_flange (N, 4, 4) of controller angles q (N, n): the robot's forward
    kinematics without its base and tool frames."""
    from robots.kinematics import tool_pose  # noqa: PLC0415
    return tool_pose(robot.replace(base=np.eye(4), tool=np.eye(4)), np.atleast_2d(q))


def joints_at(stream, stamps_ns: np.ndarray) -> np.ndarray:
    """Joint angles (N, n) of an encoders.JointStream interpolated (linearly) at stamps (ns)."""
    s = np.asarray(stream.stamp_ns, dtype=np.int64)
    x = (np.asarray(stamps_ns, dtype=np.int64) - s[0]).astype(float)
    xs = (s - s[0]).astype(float)
    return np.stack([np.interp(x, xs, stream.q[:, j]) for j in range(stream.q.shape[1])], axis=1)


def frames_at_rest(stream, stamps_ns: np.ndarray) -> np.ndarray:
    """(M,) bool: the frames at stamps_ns whose neighbours before and after both fall in one
    stop of the encoders.JointStream (trajectories.stops.find_stops: the counts do not change),
    so the flange interpolated at the frame stands still whatever the camera's clock offset."""
    s = np.asarray(stream.stamp_ns, dtype=np.int64)
    stops = find_stops(s, stream.q).astype(float)
    # joints_at holds the first and last samples beyond the stream's ends: still there too
    head = [] if len(stops) and stops[0, 0] == s[0] else [[-np.inf, s[0]]]
    tail = [] if len(stops) and stops[-1, 1] == s[-1] else [[s[-1], np.inf]]
    stops = np.concatenate([np.reshape(head, (-1, 2)), stops, np.reshape(tail, (-1, 2))])
    stops[0, 0], stops[-1, 1] = -np.inf, np.inf
    k = stop_index(np.asarray(stamps_ns, dtype=np.int64), stops)
    still = np.zeros(len(k), bool)
    still[1:-1] = (k[:-2] >= 0) & (k[:-2] == k[2:])
    return still


# ------------------------------------------------------------------------------------
# hand-eye


@dataclass
class HandEyeResult:
    """X = T_flange_cam, Z = T_world_base, their joint covariance (12 x 12: xi_X then xi_Z),
    the residuals of every pose and the first guesses."""

    T_flange_cam: np.ndarray
    T_world_base: np.ndarray
    cov: np.ndarray                  # (12, 12) of (xi_X, xi_Z)
    residuals: np.ndarray            # (N, 6) B_i (-) Z A_i X: rotation (rad), translation (m), camera frame
    rms_rotation_rad: float
    rms_translation_m: float
    chi2: float                      # sum of whitened squared residuals
    dof: int
    scaled: bool                     # cov scaled by chi2 / dof (no noise model, or residuals beyond it)
    method: str                      # the first guess refined
    initial: dict = field(default_factory=dict)  # method -> {"cost": whitened cost, "T_flange_cam", "T_world_base"}
    n_poses: int = 0
    nfev: int = 0

    @property
    def sigma_flange_cam(self) -> np.ndarray:
        """1 sigma of xi_X: rotation (rad) x, y, z, translation (m) x, y, z (camera frame)."""
        return np.sqrt(np.diag(self.cov)[:6])

    @property
    def sigma_world_base(self) -> np.ndarray:
        """1 sigma of xi_Z (rotation rad, translation m, in the base frame)."""
        return np.sqrt(np.diag(self.cov)[6:])

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / max(self.dof, 1)

    def as_dict(self) -> dict:
        def pose(T):
            return {"matrix": [[float(v) for v in row] for row in T]}
        return {"T_flange_cam": pose(self.T_flange_cam), "T_world_base": pose(self.T_world_base),
                "sigma_flange_cam": {"rotation_rad": self.sigma_flange_cam[:3].tolist(),
                                     "translation_m": self.sigma_flange_cam[3:].tolist()},
                "sigma_world_base": {"rotation_rad": self.sigma_world_base[:3].tolist(),
                                     "translation_m": self.sigma_world_base[3:].tolist()},
                "rms_rotation_rad": self.rms_rotation_rad, "rms_translation_m": self.rms_translation_m,
                "chi2": self.chi2, "dof": self.dof, "reduced_chi2": self.reduced_chi2, "scaled": self.scaled,
                "method": self.method, "n_poses": self.n_poses,
                "initial_cost": {k: float(v["cost"]) for k, v in self.initial.items()}}


def _check_inputs(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or B.shape != A.shape:
        raise ValueError(f"hand-eye: flange and camera poses must both be (N, 4, 4), got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise ValueError(f"hand-eye: at least 3 poses are needed, got {len(A)}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("hand-eye: poses must be finite")
    # observability: the relative rotations must turn about at least two different axes
    w = matrix_to_rotvec(np.swapaxes(A[:1, :3, :3], 1, 2) @ A[1:, :3, :3])
    big = w[np.linalg.norm(w, axis=1) > np.deg2rad(1.0)]
    if len(big) < 2 or np.linalg.svd(big / np.linalg.norm(big, axis=1, keepdims=True), compute_uv=False)[1] < 0.1:
        raise ValueError("hand-eye: the flange rotations turn about fewer than two distinct axes (by more than 1 deg): "
                         "X is not observable; rotate the tool about at least two axes")
    return A, B


def _noise_model(A, B, X, cov_cam, sigma_flange) -> np.ndarray | None:
    """Per-pose whitening matrices W_i (N, 6, 6) with W_i^T W_i = Sigma_i^-1, or None."""
    if cov_cam is None and sigma_flange is None:
        return None
    N = len(A)
    S = np.zeros((N, 6, 6)) if cov_cam is None else np.array(np.broadcast_to(np.asarray(cov_cam, dtype=float),
                                                                             (N, 6, 6)))
    if sigma_flange is not None:
        sf = np.asarray(sigma_flange, dtype=float)
        Sf = np.diag(np.concatenate([np.full(3, sf[0]), np.full(3, sf[1])]) ** 2) if sf.shape == (2,) else \
            np.diag(sf ** 2) if sf.shape == (6,) else sf
        M = conjugation_jacobian(X)
        S = S + M @ Sf @ M.T
    L = np.linalg.cholesky(S)
    return np.linalg.inv(L)


def _residuals(A, B, X, Z) -> np.ndarray:
    return boxminus(B, Z @ A @ X)


def _initial_guesses(A, B, methods) -> dict:
    B_inv = invert_transform(B)  # T_cam_world = target2cam
    out = {}
    for name in methods:
        try:
            if name in INIT_METHODS:
                R, t = cv2.calibrateHandEye(list(A[:, :3, :3]), list(A[:, :3, 3:]), list(B_inv[:, :3, :3]),
                                            list(B_inv[:, :3, 3:]), method=INIT_METHODS[name])
                X = make_transform(R, np.asarray(t).ravel())
                Z = mean_pose(B @ invert_transform(X) @ invert_transform(A))
            elif name in ROBOT_WORLD_METHODS:
                A_inv = invert_transform(A)  # base2gripper
                R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                    list(B_inv[:, :3, :3]), list(B_inv[:, :3, 3:]), list(A_inv[:, :3, :3]), list(A_inv[:, :3, 3:]),
                    method=ROBOT_WORLD_METHODS[name])
                Z = make_transform(R_bw, np.asarray(t_bw).ravel())
                X = invert_transform(make_transform(R_gc, np.asarray(t_gc).ravel()))
            else:
                raise ValueError(f"hand-eye: unknown method '{name}' "
                                 f"(one of {', '.join(list(INIT_METHODS) + list(ROBOT_WORLD_METHODS))})")
        except cv2.error:
            continue
        if np.all(np.isfinite(X)) and np.all(np.isfinite(Z)) and abs(np.linalg.det(X[:3, :3]) - 1) < 1e-6:
            out[name] = (X, Z)
    return out


def _numeric_jacobian(fun, n: int, f0: np.ndarray, h: float = 1e-7) -> np.ndarray:
    J = np.empty((len(f0), n))
    for k in range(n):
        d = np.zeros(n)
        d[k] = h
        J[:, k] = (fun(d) - fun(-d)) / (2 * h)
    return J


def calibrate_hand_eye(T_base_flange: np.ndarray, T_world_cam: np.ndarray, cov_cam: np.ndarray | None = None,
                       sigma_flange=None, methods=("tsai", "park", "daniilidis", "shah"),
                       robust: bool = False, scale_covariance: str = "auto") -> HandEyeResult:
    """Solve B_i = Z A_i X for X = T_flange_cam and Z = T_world_base.

    T_base_flange: (N, 4, 4) flange poses A_i (nominal FK of the encoder angles);
    T_world_cam: (N, 4, 4) camera poses B_i in the board (world) frame; cov_cam: (N, 6, 6)
    or (6, 6) covariance of each camera pose (xi in the camera frame, e.g.
    BoardPose.cov); sigma_flange: the flange poses' uncertainty (the robot's model
    error and repeatability): (rotation rad, translation m) isotropic, a (6,) sigma or a
    (6, 6) covariance of xi in the flange frame. Without any noise model the rotation and
    translation residuals are weighted by their own RMS at the solution and the covariance
    is scaled by chi2 / dof.
    methods: the OpenCV first guesses to try (the cheapest cost is refined). robust: a
    soft-L1 loss against outlier poses (the covariance is then approximate).
    scale_covariance: "auto" scales the covariance by chi2 / dof when there is no noise
    model, or when the residuals are significantly larger than the noise model says
    (chi2 / dof > 1 + 3 sqrt(2 / dof): e.g. the robot's model errors were not declared in
    sigma_flange); "always" / "never" force it. ``scaled`` tells which was done."""
    if scale_covariance not in ("auto", "always", "never"):
        raise ValueError(f"hand-eye: scale_covariance must be auto, always or never, got '{scale_covariance}'")
    A, B = _check_inputs(T_base_flange, T_world_cam)
    guesses = _initial_guesses(A, B, methods)
    if not guesses:
        raise ValueError("hand-eye: no OpenCV method gave a first guess (degenerate poses?)")
    scaled = cov_cam is None and sigma_flange is None
    loss = "soft_l1" if robust else "linear"

    def weights(X, Z):
        W = _noise_model(A, B, X, cov_cam, sigma_flange)
        if W is None:  # no noise model: each group weighted by its own RMS at (X, Z)
            r = _residuals(A, B, X, Z)
            s_rot = max(float(np.sqrt(np.mean(r[:, :3] ** 2))), 1e-12)
            s_tr = max(float(np.sqrt(np.mean(r[:, 3:] ** 2))), 1e-12)
            W = np.broadcast_to(np.diag(np.r_[np.full(3, 1 / s_rot), np.full(3, 1 / s_tr)]), (len(A), 6, 6)).copy()
        return W

    def whitened(W, X, Z):
        return np.einsum("nij,nj->ni", W, _residuals(A, B, X, Z)).ravel()

    initial = {}
    for name, (X, Z) in guesses.items():
        r = whitened(weights(X, Z) if not scaled else weights(*guesses[next(iter(guesses))]), X, Z)
        initial[name] = {"cost": float(0.5 * r @ r), "T_flange_cam": X, "T_world_base": Z}
    method = min(initial, key=lambda k: initial[k]["cost"])
    X, Z = initial[method]["T_flange_cam"], initial[method]["T_world_base"]
    nfev = 0
    # the weights depend on X (the flange noise through X) or on the residuals (no noise
    # model): refit with the weights of the solution until they settle (twice is enough)
    for _ in range(1 if (cov_cam is not None and sigma_flange is None) else 3):
        W, X0, Z0 = weights(X, Z), X, Z
        sol = least_squares(lambda p: whitened(W, boxplus(X0, p[:6]), boxplus(Z0, p[6:])), np.zeros(12),
                            method="trf", x_scale="jac", loss=loss, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        nfev += int(sol.nfev)
        X, Z = boxplus(X0, sol.x[:6]), boxplus(Z0, sol.x[6:])
    # covariance in the tangent space at the solution
    fun = lambda p: whitened(W, boxplus(X, p[:6]), boxplus(Z, p[6:]))  # noqa: E731
    r = fun(np.zeros(12))
    J = _numeric_jacobian(fun, 12, r)
    chi2 = float(r @ r)
    dof = int(len(r) - 12)
    cov = np.linalg.pinv(J.T @ J)
    red = chi2 / max(dof, 1)
    if scale_covariance == "always" or (scale_covariance == "auto" and (
            scaled or red > 1.0 + 3.0 * np.sqrt(2.0 / max(dof, 1)))):
        cov *= red
        scaled = True
    elif scale_covariance == "never":
        scaled = False
    res = _residuals(A, B, X, Z)
    return HandEyeResult(T_flange_cam=X, T_world_base=Z, cov=cov, residuals=res,
                         rms_rotation_rad=float(np.sqrt(np.mean(np.sum(res[:, :3] ** 2, axis=1)))),
                         rms_translation_m=float(np.sqrt(np.mean(np.sum(res[:, 3:] ** 2, axis=1)))),
                         chi2=chi2, dof=dof, scaled=scaled, method=method, initial=initial, n_poses=len(A), nfev=nfev)


def hand_eye_from_log(log, robot, boards=None, frames=None, sigma_flange=None, max_frames: int = 60,
                      refine: str = "edges", progress=None) -> HandEyeResult:
    """Hand-eye from a EuRoC log with a joints stream: board PnP of chosen frames (default:
    max_frames spread over the log), flange poses from the encoders (nominal FK of
    ``robot``, a robots.description.Robot) interpolated at the frames' stamps.

    The camera's stamps carry the camera clock offset; at the stops, where the flange
    stands still, it does not matter: pass frames taken at rest (the default spreads
    frames over the whole log and keeps those where the joints are still)."""
    from compensation.vision.camera import detect_tags  # noqa: PLC0415
    if log.joints is None:
        raise ValueError(f"{log.root}: the log has no joints stream (joints/data.csv): no flange poses")
    boards = boards if boards is not None else log.boards
    if frames is None:
        idx = np.nonzero(frames_at_rest(log.joints, log.cam_stamps_ns))[0]
        frames = idx[np.unique(np.linspace(0, len(idx) - 1, min(len(idx), max_frames)).round().astype(int))] \
            if len(idx) else np.zeros(0, int)
    T_cam, covs, used = [], [], []
    for k in frames:
        det = detect_tags(log.camera, log.image(int(k)), refine=refine)
        bp = board_pose(log.camera, det, boards, min_tags=2)
        if bp is not None:
            T_cam.append(bp.T_world_cam)
            covs.append(bp.cov)
            used.append(int(k))
        if progress:
            progress(f"hand-eye: frame {k}: {0 if bp is None else bp.n_tags} tags")
    if len(used) < 3:
        raise ValueError(f"{log.root}: only {len(used)} frames with the boards in view: hand-eye needs 3 or more")
    A = flange_poses(robot, joints_at(log.joints, log.cam_stamps_ns[used]))
    return calibrate_hand_eye(A, np.stack(T_cam), np.stack(covs), sigma_flange=sigma_flange)
