"""A Gaussian-process residual layer over the joint angles, on top of a parametric model.

What the parametric model (geometry, compliance, gear...) leaves in the measured positions
is modelled as a zero-mean Gaussian process of the controller angles, the same kernel for
the three position axes (independent outputs), the residuals expressed in the robot's base
frame (so the layer moves with the robot when its base is re-registered). Two kernels:

- "ard": squared exponential with one length scale per joint,
  k(q, q') = s^2 exp(-1/2 sum_i ((q_i - q'_i) / l_i)^2);
- "additive": a sum of one-joint squared exponentials, each with its own length scale and
  size, k(q, q') = sum_i s_i^2 exp(-1/2 ((q_i - q'_i) / l_i)^2): errors that depend on
  one joint's angle at a time (encoder and transmission ripple), which a product kernel
  needs many more poses to learn.

Hyperparameters maximise the log marginal likelihood of the training residuals (analytic
gradient, scipy L-BFGS-B, seeded restarts from short and long length scales); nothing is
set by hand. The prediction is the posterior mean, with its own standard deviation. Outside
the joint ranges of the training data the layer falls back to the parametric model: it
switches off for a row with any joint out of range (an additive component is not carried to
a row whose other joints are elsewhere: the one-joint structure is only checked inside the
region); `outside` flags those rows.

Arrays in, arrays out (SI: rad and m); the calibration decides by held-out data whether the
layer is kept and which kernel (compensation/calibration.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from compensation.calibration.kernels import se_gradient_pairs, se_kernel_pairs

KERNELS = ("ard", "additive")


@dataclass
class ResidualGP:
    """A fitted GP: training inputs, the weights alpha = K^-1 y, hyperparameters, region of validity."""

    x: np.ndarray  # (N, n) controller angles, rad
    alpha: np.ndarray  # (N, 3), base frame
    length: np.ndarray  # (n,) rad
    signal: np.ndarray  # (1,) m for "ard", (n,) m for "additive"
    noise: float  # m
    chol: np.ndarray  # (N, N) lower Cholesky factor of K + noise^2 I
    q_min: np.ndarray  # (n,) joint ranges of the training data (the region of validity)
    q_max: np.ndarray
    kernel: str = "ard"

    def _components(self, a: np.ndarray, b: np.ndarray):
        """The kernel between rows a and b: one (Ma, Mb) matrix (ard) or one per joint (additive)."""
        if self.kernel == "ard":
            d = (a[:, None, :] - b[None, :, :]) / self.length
            return [self.signal[0] ** 2 * np.exp(-0.5 * np.sum(d * d, axis=-1))]
        return [self.signal[i] ** 2 * np.exp(-0.5 * ((a[:, None, i] - b[None, :, i]) / self.length[i]) ** 2)
                for i in range(a.shape[1])]

    def outside(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = np.atleast_2d(q)
        return np.any((q < self.q_min - margin) | (q > self.q_max + margin), axis=1)

    def predict(self, q: np.ndarray, with_std: bool = False, block: int = 2048):
        """Posterior mean (M, 3) m in the base frame (the parametric model's outside the region, i.e. 0);
        with_std: and its standard deviation (M,) m."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        mean = np.zeros((len(q), 3))
        std = np.zeros(len(q))
        for s in range(0, len(q), block):
            qb = q[s:s + block]
            parts = self._components(qb, self.x)
            on = [~self.outside(qb)] * len(parts)  # the whole row inside the calibrated joint ranges
            Ks = sum(P * m[:, None] for P, m in zip(parts, on))
            mean[s:s + block] = Ks @ self.alpha
            if with_std:
                prior = sum(sig ** 2 * m for sig, m in zip(np.atleast_1d(self.signal), on))
                v = scipy.linalg.solve_triangular(self.chol, Ks.T, lower=True)
                std[s:s + block] = np.sqrt(np.clip(prior - np.sum(v * v, axis=0), 0.0, None))
        return (mean, std) if with_std else mean

    def to_dict(self) -> dict:
        return {"kernel": self.kernel, "unit": "deg, mm; residuals in the robot base frame",
                "length_deg": [float(v) for v in np.rad2deg(self.length)],
                "signal_mm": [float(v) for v in np.atleast_1d(self.signal) * 1e3],
                "noise_mm": float(self.noise * 1e3),
                "q_deg": [[float(v) for v in row] for row in np.rad2deg(self.x)],
                "alpha_mm": [[float(v) for v in row] for row in self.alpha * 1e3],
                "region_deg": {"min": [float(v) for v in np.rad2deg(self.q_min)],
                               "max": [float(v) for v in np.rad2deg(self.q_max)]}}

    @classmethod
    def from_dict(cls, d: dict, origin: str = "residual_gp") -> "ResidualGP":
        try:
            kernel = str(d.get("kernel", "ard"))
            x = np.deg2rad(np.asarray(d["q_deg"], dtype=float))
            alpha = np.asarray(d["alpha_mm"], dtype=float) * 1e-3
            length = np.deg2rad(np.asarray(d["length_deg"], dtype=float))
            signal = np.atleast_1d(np.asarray(d["signal_mm"], dtype=float)) * 1e-3
            noise = float(d["noise_mm"]) * 1e-3
            lo = np.deg2rad(np.asarray(d["region_deg"]["min"], dtype=float))
            hi = np.deg2rad(np.asarray(d["region_deg"]["max"], dtype=float))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{origin}: expected kernel, length_deg, signal_mm, noise_mm, q_deg, alpha_mm, "
                             f"region_deg ({exc})") from None
        if kernel not in KERNELS:
            raise ValueError(f"{origin}.kernel: '{kernel}' is not one of {', '.join(KERNELS)}")
        if x.ndim != 2 or alpha.shape != (len(x), 3) or length.shape != (x.shape[1],) or \
                signal.shape != ((1,) if kernel == "ard" else (x.shape[1],)):
            raise ValueError(f"{origin}: q_deg, alpha_mm, length_deg and signal_mm do not agree in size")
        gp = cls(x, alpha, length, signal, noise, np.eye(1), lo, hi, kernel)
        K = sum(gp._components(x, x)) + noise ** 2 * np.eye(len(x))
        gp.chol = np.linalg.cholesky(K + 1e-12 * np.eye(len(x)) * float(np.max(signal)) ** 2)
        return gp


def _pairwise_squares(x: np.ndarray) -> np.ndarray:
    """(n, M) squared differences, per column, of the M = N (N - 1) / 2 pairs of distinct rows of x (N, n), in the
    order (i, then j > i) of the strict upper triangle (the kernel matrix is symmetric with the signal on its
    diagonal), one row per joint: what every evaluation of the likelihood scales by its length scales (the
    compiled loops of compensation.calibration.kernels walk each joint's row along the pairs)."""
    iu = np.triu_indices(len(x), 1)
    return np.ascontiguousarray(((x[iu[0]] - x[iu[1]]) ** 2).T)


def _nll(theta: np.ndarray, pairs: np.ndarray, y: np.ndarray, floor: float, kernel: str):
    """Negative log marginal likelihood of y (N, 3) and its gradient w.r.t. theta (logs of the
    length scales, the signal size(s), the noise above the floor); pairs: _pairwise_squares of the inputs.

    The kernel matrix is written into one triangle only (LAPACK's Cholesky, solve and inverse read one):
    pair (i < j) at entry (i, j) of a row-major matrix, the lower triangle of its (column-major) transpose.
    The pair loops (the kernel values, the gradient's sums) are compiled (kernels.se_kernel_pairs,
    kernels.se_gradient_pairs)."""
    D2 = pairs
    N, m = y.shape
    n = D2.shape[0]
    additive = kernel != "ard"
    inv = np.exp(-2.0 * theta[:n])  # 1 / length^2
    signal = np.exp(theta[n:2 * n]) if additive else np.exp(theta[n:n + 1])
    noise = np.exp(theta[-1]) + floor
    K = np.empty((N, N))
    E = np.empty((n if additive else 1, D2.shape[1]))  # the pairs' kernel values (ard) or per-joint factors
    se_kernel_pairs(D2, inv, signal ** 2, additive, K, E)
    K = K.T  # column-major: its lower triangle holds the pairs; the upper one is never read
    K.flat[::N + 1] = float(np.sum(signal ** 2)) + noise ** 2
    L, info = scipy.linalg.lapack.dpotrf(K, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        return 1e30, np.zeros_like(theta)
    alpha, info = scipy.linalg.lapack.dpotrs(L, y, lower=1)
    nll = 0.5 * np.sum(y * alpha) + m * np.sum(np.log(np.diag(L))) + 0.5 * N * m * np.log(2 * np.pi)
    Kinv, info = scipy.linalg.lapack.dpotri(L, lower=1, overwrite_c=1)  # K^-1 from its factor: the lower triangle
    if info != 0:
        return 1e30, np.zeros_like(theta)
    # d nll = -1/2 tr(W dK), W = alpha alpha^T - m K^-1: each pair stands for both of its (symmetric) entries
    sums, sizes = se_gradient_pairs(D2, E, np.ascontiguousarray(alpha), Kinv.T, float(m), additive)
    trace = float(np.sum(alpha * alpha) - m * np.trace(Kinv))
    grad = np.empty_like(theta)
    if not additive:  # dK / d log l_i = K d2_i (zero on the diagonal), dK / d log s = 2 K
        grad[:n] = -0.5 * sums * inv
        grad[n] = -sizes[0] - trace * signal[0] ** 2
    else:  # dK / d log l_i = s_i^2 E_i d2_i, dK / d log s_i = 2 s_i^2 E_i
        grad[:n] = -0.5 * signal ** 2 * sums * inv
        grad[n:2 * n] = -signal ** 2 * (sizes + trace)
    grad[-1] = -0.5 * trace * 2.0 * noise * (noise - floor)
    return float(nll), grad


HYPER_ROWS = 200  # rows (a seeded random subset) the hyperparameters are optimised on; the mean uses all rows


@dataclass
class GPHyperparameters:
    """A kernel and its hyperparameters (what the marginal likelihood chooses; ResidualGP adds the posterior)."""

    kernel: str
    length: np.ndarray  # (n,) rad
    signal: np.ndarray  # (1,) m for "ard", (n,) m for "additive"
    noise: float  # m


def gp_hyperparameters(q: np.ndarray, residuals: np.ndarray, sigma: np.ndarray | float, seed: int = 0,
                       restarts: int = 6, start: "ResidualGP | GPHyperparameters | None" = None, kernel: str = "ard",
                       hyper_rows: int = HYPER_ROWS) -> GPHyperparameters:
    """The hyperparameters of a GP of residuals (N, 3) m over controller angles q (N, n) rad by maximum marginal
    likelihood (fit_residual_gp): seeded restarts; given a start, one optimisation from its hyperparameters."""
    if start is not None:
        kernel = start.kernel
    if kernel not in KERNELS:
        raise ValueError(f"unknown GP kernel '{kernel}' (use {', '.join(KERNELS)})")
    q = np.atleast_2d(np.asarray(q, dtype=float))
    y = np.asarray(residuals, dtype=float)
    N, n = q.shape
    ns = 1 if kernel == "ard" else n
    floor = float(np.median(np.atleast_1d(sigma)))
    spread = np.maximum(q.max(axis=0) - q.min(axis=0), 1e-3)
    rms = float(np.sqrt(np.mean(y ** 2))) or 1e-6
    rng = np.random.default_rng(seed)
    sub = np.sort(rng.choice(N, size=hyper_rows, replace=False)) if N > hyper_rows else np.arange(N)
    bounds = [(np.log(s * 0.01), np.log(s * 50.0)) for s in spread] + \
        [(np.log(rms * 1e-4), np.log(rms * 10))] * ns + [(np.log(1e-9), np.log(rms * 10))]
    lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    best = None
    pairs = _pairwise_squares(q[sub])
    for r in range(1 if start is not None else restarts):
        # the likelihood has a trivial optimum (long scales, no signal): starts from short and long scales,
        # per joint log-uniform over [0.02, 1] of its spread (seeded)
        scale = np.full(n, 0.1) if r == 0 else np.exp(rng.uniform(np.log(0.02), 0.0, size=n))
        size = rms * (0.7 if kernel == "ard" else 0.7 / np.sqrt(n))
        theta0 = np.concatenate([np.log(spread * scale), np.full(ns, np.log(size)), [np.log(max(rms * 0.7, 1e-9))]])
        if start is not None:
            theta0 = np.concatenate([np.log(start.length), np.log(np.atleast_1d(start.signal)),
                                     [np.log(max(start.noise - floor, 1e-9))]])
        res = scipy.optimize.minimize(_nll, np.clip(theta0, lo, hi), args=(pairs, y[sub], floor, kernel), jac=True,
                                      method="L-BFGS-B", bounds=bounds, options={"maxiter": 200})
        if best is None or res.fun < best.fun:
            best = res
    theta = best.x
    return GPHyperparameters(kernel, np.exp(theta[:n]), np.exp(theta[n:n + ns]), float(np.exp(theta[-1]) + floor))


def gp_posterior(q: np.ndarray, residuals: np.ndarray, hyper: GPHyperparameters) -> ResidualGP:
    """The GP of residuals (N, 3) m at controller angles q (N, n) rad with these hyperparameters: its weights
    K^-1 y over all rows, the factor of K, the rows' joint ranges as its region."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    y = np.asarray(residuals, dtype=float)
    N = len(q)
    gp = ResidualGP(q.copy(), np.zeros((N, 3)), hyper.length, hyper.signal, hyper.noise, np.eye(1), q.min(axis=0),
                    q.max(axis=0), hyper.kernel)
    K = sum(gp._components(q, q)) + gp.noise ** 2 * np.eye(N)
    gp.chol = np.linalg.cholesky(K)
    gp.alpha = scipy.linalg.cho_solve((gp.chol, True), y)
    return gp


def fit_residual_gp(q: np.ndarray, residuals: np.ndarray, sigma: np.ndarray | float, seed: int = 0,
                    restarts: int = 6, start: "ResidualGP | GPHyperparameters | None" = None, kernel: str = "ard",
                    hyper_rows: int = HYPER_ROWS) -> ResidualGP:
    """GP of residuals (N, 3) m (base frame) over controller angles q (N, n) rad; sigma: the
    measurements' 1-sigma (m), a floor under the fitted noise. Hyperparameters by maximum marginal
    likelihood (gp_hyperparameters: seeded restarts; given a start, one optimisation from its
    hyperparameters, as cross-validation folds do), then the posterior over all rows (gp_posterior)."""
    return gp_posterior(q, residuals, gp_hyperparameters(q, residuals, sigma, seed, restarts, start, kernel, hyper_rows))


def base_rotation(robot) -> np.ndarray:
    return np.asarray(robot.base)[:3, :3]


def model_positions(robot, q: np.ndarray, target: str | None = None, direction: np.ndarray | None = None,
                    temperature: np.ndarray | None = None):
    """A model's tool poses (N, 4, 4) at controller angles q with every term it has, its GP residual
    layer included (positions only; the parametric model's outside the layer's region), its thermal
    growth where the rows' temperatures (N,) deg C are given, and the rows outside the model's region
    of validity (compensation.calibration.region; None if it records none)."""
    from robots.error_model import predict_poses  # noqa: PLC0415
    T = predict_poses(robot, q, target, direction, temperature)
    spec = robot.extras.get("residual_gp")
    if spec is not None and target is None:
        gp = ResidualGP.from_dict(spec, f"{robot.path}: residual_gp")
        T[:, :3, 3] += gp.predict(q) @ base_rotation(robot).T
    from compensation.calibration.region import outside_region  # noqa: PLC0415
    return T, outside_region(robot, q)
