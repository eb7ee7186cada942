"""The camera reprojection residual r_C of the seed paper's equation 4, with analytic Jacobians.

A world point P_w seen from camera frame j. Body (IMU) pose (p, R) = (p_wb, R_wb) of the
state x_j; camera-IMU extrinsic T_imu_cam = (p_bc, R_bc) (camera -> body, EuRoC's T_BS);
time offset td with t_imu = t_cam + td (Kalibr's timeshift_cam_imu):

    P_b = R^T (P_w - p)                         the point in the body frame
    P_c = R_bc^T (P_b - p_bc)                   ... in the camera frame (OpenCV axes)
    z_c = z - (td - td_j) u                     the observation moved to the state's time
    e   = [X_c / Z_c, Y_c / Z_c] - z_c          normalised-plane error
    r   = S e                                   whitened: S = D / sigma_px

z is the detected corner undistorted to normalised coordinates, u its image velocity in
normalised coordinates per second, td_j the time offset the state's time was set with
(the state x_j is at t_j = stamp_j + td_j on the IMU clock): VINS-Mono's ProjectionTdFactor,
where an error in td moves the observation along the feature's image velocity. D is the
2 x 2 Jacobian of the distortion (pixels per normalised unit) at the observation, so
|r| is the pixel error in units of the corner noise sigma_px: the normalised-plane form
weighted exactly like a pixel residual (the paper's unit-sphere tangent form differs only
by this weighting).

Perturbations (right for rotations, additive for vectors), as in imu_residual:
p <- p + d_p, R <- R Exp(d_theta), p_bc <- p_bc + d_pbc, R_bc <- R_bc Exp(d_phi),
td <- td + d_td, P_w <- P_w + d_P.

Robust weighting: Huber on |r| with threshold k (whitened units, i.e. multiples of
sigma_px): rho(s) = s for s = |r|^2 <= k^2, 2 k sqrt(s) - k^2 above, from
``compensation.estimation.robust`` (``huber_sqrt_weights`` gives sqrt(rho'(s)), the factor
residual and Jacobian rows are scaled by; ``huber_cost`` gives rho).

Every function is vectorised over observations (leading dimension n): a compiled loop
(``kernels``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compensation.vio import kernels
from compensation.vio.kernels import as_array, as_rows


@dataclass
class CameraJacobians:
    """Whitened residual and Jacobians of n observations (rows of r are [u, v])."""

    r: np.ndarray          # (n, 2)
    pose: np.ndarray       # (n, 2, 6)  w.r.t. [d_p (world), d_theta (body)]
    extrinsic: np.ndarray  # (n, 2, 6)  w.r.t. [d_pbc (body), d_phi (camera)]
    td: np.ndarray         # (n, 2)     w.r.t. d_td (s)
    point: np.ndarray      # (n, 2, 3)  w.r.t. d_P (world)
    depth: np.ndarray      # (n,)       Z_c, m (<= 0: behind the camera)


def _args(p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, sqrt_info, pose_of):
    n = np.shape(P_w)[0]
    if pose_of is None:
        p, R, pose_of = np.broadcast_to(p, (n, 3)), np.broadcast_to(R, (n, 3, 3)), np.arange(n)
    return (as_rows(p, 3), as_rows(R, 3, 3), np.asarray(pose_of, np.int64), as_rows(p_bc, 3)[0],
            as_rows(R_bc, 3, 3)[0], float(td), as_rows(P_w, 3), as_rows(z, 2), as_rows(vel, 2),
            as_rows(np.broadcast_to(td_ref, (n,))), as_rows(sqrt_info, 2, 2))


def camera_residual(p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, sqrt_info, pose_of=None) -> np.ndarray:
    """Whitened residual r (n, 2) of n observations.

    p (n, 3), R (n, 3, 3): body pose of each observation's frame (or, with pose_of (n,), the
    poses (m, 3), (m, 3, 3) and the row of each observation's); p_bc (3,), R_bc (3, 3);
    td (): time offset; P_w (n, 3); z (n, 2) normalised observation; vel (n, 2) its image
    velocity (normalised units / s); td_ref (n,) the td of each frame's state time;
    sqrt_info (n, 2, 2) = D / sigma_px. (Compiled: ``kernels.camera_jacobians``.)"""
    return kernels.camera_jacobians(*_args(p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, sqrt_info, pose_of), False)[0]


def camera_jacobians(p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, sqrt_info, pose_of=None) -> CameraJacobians:
    """Residual and analytic Jacobians of n observations (arguments as ``camera_residual``;
    compiled: ``kernels.camera_jacobians``). With A = S d(pi)/dP_c, d(pi)/dP_c = [[1/Z, 0,
    -X/Z^2], [0, 1/Z, -Y/Z^2]] and B = A R_bc^T (= dr/dP_b):

        dr/dP_w = B R^T,  dr/d[d_p, d_theta] = [-B R^T, B [P_b]x],
        dr/d[d_pbc, d_phi] = [-B, A [P_c]x],  dr/d td = S u."""
    return CameraJacobians(*kernels.camera_jacobians(
        *_args(p, R, p_bc, R_bc, td, P_w, z, vel, td_ref, sqrt_info, pose_of), True))


def predicted_image_velocity(p, R, v, omega_b, p_bc, R_bc, P_w) -> np.ndarray:
    """Image velocity (n, 2) of world points in normalised coordinates (1/s), predicted
    from the body's motion: velocity v (3,) (world) and angular rate omega_b (3,) (body
    frame, the bias-corrected gyro) at pose (p, R), extrinsic (p_bc, R_bc).

    dP_b/dt = -omega_b x P_b - R^T v, dP_c/dt = R_bc^T dP_b/dt, u = d/dt (X/Z, Y/Z).
    This is the velocity the time-offset term of the residual multiplies. (VINS-Mono
    differences a feature's positions in consecutive frames instead; with corners as
    precise as these, the difference is correlated with the corner's own noise and biases
    td towards half a frame period, the errors-in-variables effect.) Compiled:
    ``kernels.predicted_image_velocity``."""
    return kernels.predicted_image_velocity(as_array(p), as_array(R), as_array(v), as_array(omega_b), as_array(p_bc),
                                            as_array(R_bc), as_rows(P_w, 3))
