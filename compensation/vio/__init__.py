"""Visual-inertial estimation of the tool pose (the seed paper's equations 1-4, after VINS-Mono).

One residual per module, each with its analytic Jacobians and nothing else:

- ``preintegration``: IMU preintegration on the manifold (Forster et al., TRO 2017):
  preintegrated rotation, velocity and position between two frame times, their 9x9
  covariance, the first-order bias-correction Jacobians; a batched form for many
  consecutive intervals; the SO(3) Jacobians it needs.
- ``imu_residual``: the paper's equation 3 residual (15-vector) between two states
  x = (p, v, R, b_a, b_g), its analytic Jacobians, information and whitening.
- ``camera_residual``: the paper's equation 4 reprojection residual of a known or
  estimated point, with the camera-IMU extrinsic and time offset, and Huber weights.
- ``marginalization``: the Schur-complement prior of the oldest state, and the window's
  bookkeeping of the states that leave it (oldest frames, non-keyframes).

The sliding-window estimator over them, by concept: ``options`` (options, flags, state
layout, ``VioResult``), ``frames`` (frames and IMU factors), ``window`` (states,
membership, prior), ``factors`` (the factors' cached quadratics and the normal
equations), ``solve`` (Levenberg-Marquardt, covariances), ``initialisation`` (first state,
gravity), ``landmarks`` (tags not on a known board), ``report`` (pose covariances, their
inflation, summary, ground-truth errors) and ``estimator`` (``run_vio``, one pass over a log).

The small-matrix inner loops of these modules (preintegration, the residuals' Jacobians,
the window's quadratics and normal equations, the staleness tests) are compiled with numba
in ``kernels``; the modules keep their documented batched functions as thin wrappers.

The math modules take arrays and return arrays; logs are read at the edges.
"""
