"""A Gaussian-process residual layer over the joint angles, on top of a parametric model.

What the parametric model (geometry, compliance, gear...) leaves in the measured positions
is modelled as a zero-mean Gaussian process of the controller angles with a squared-
exponential kernel and one length scale per joint (automatic relevance determination):

    k(q, q') = s^2 exp(-1/2 sum_i ((q_i - q'_i) / l_i)^2),   y = f(q) + noise (sigma_n^2),

the same kernel for the three position axes (independent outputs). The hyperparameters
(l_i, s, sigma_n) maximise the log marginal likelihood of the training residuals, with the
analytic gradient (scipy L-BFGS-B); nothing is set by hand. The prediction is the posterior
mean, with its own standard deviation; far from the calibration data (a length scale or
more) the mean falls back to zero, i.e. to the parametric model, and `outside` flags rows
outside the joint ranges of the training data, where the layer is switched off.

Arrays in, arrays out (SI: rad and m); the calibration decides by held-out data whether the
layer is kept (compensation/calibration.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize


@dataclass
class ResidualGP:
    """A fitted GP: training inputs, the weights alpha = K^-1 y, hyperparameters, region of validity."""

    x: np.ndarray  # (N, n) controller angles, rad
    alpha: np.ndarray  # (N, 3)
    length: np.ndarray  # (n,) rad
    signal: float  # m
    noise: float  # m
    chol: np.ndarray  # (N, N) lower Cholesky factor of K + noise^2 I
    q_min: np.ndarray  # (n,) joint ranges of the training data (the region of validity)
    q_max: np.ndarray

    def _k(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = (a[:, None, :] - b[None, :, :]) / self.length
        return self.signal ** 2 * np.exp(-0.5 * np.sum(d * d, axis=-1))

    def outside(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        q = np.atleast_2d(q)
        return np.any((q < self.q_min - margin) | (q > self.q_max + margin), axis=1)

    def predict(self, q: np.ndarray, with_std: bool = False, block: int = 4096):
        """Posterior mean (M, 3) m (zero outside the region of validity); with_std: and its std (M,) m."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        mean = np.zeros((len(q), 3))
        std = np.zeros(len(q))
        for s in range(0, len(q), block):
            Ks = self._k(q[s:s + block], self.x)
            mean[s:s + block] = Ks @ self.alpha
            if with_std:
                v = scipy.linalg.solve_triangular(self.chol, Ks.T, lower=True)
                std[s:s + block] = np.sqrt(np.clip(self.signal ** 2 - np.sum(v * v, axis=0), 0.0, None))
        out = self.outside(q)
        mean[out] = 0.0
        std[out] = np.nan
        return (mean, std) if with_std else mean

    def to_dict(self) -> dict:
        return {"kernel": "squared exponential, one length scale per joint", "unit": "deg, mm",
                "length_deg": [float(v) for v in np.rad2deg(self.length)], "signal_mm": float(self.signal * 1e3),
                "noise_mm": float(self.noise * 1e3),
                "q_deg": [[float(v) for v in row] for row in np.rad2deg(self.x)],
                "alpha_mm": [[float(v) for v in row] for row in self.alpha * 1e3],
                "region_deg": {"min": [float(v) for v in np.rad2deg(self.q_min)],
                               "max": [float(v) for v in np.rad2deg(self.q_max)]}}

    @classmethod
    def from_dict(cls, d: dict, origin: str = "residual_gp") -> "ResidualGP":
        try:
            x = np.deg2rad(np.asarray(d["q_deg"], dtype=float))
            alpha = np.asarray(d["alpha_mm"], dtype=float) * 1e-3
            length = np.deg2rad(np.asarray(d["length_deg"], dtype=float))
            signal, noise = float(d["signal_mm"]) * 1e-3, float(d["noise_mm"]) * 1e-3
            lo = np.deg2rad(np.asarray(d["region_deg"]["min"], dtype=float))
            hi = np.deg2rad(np.asarray(d["region_deg"]["max"], dtype=float))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{origin}: expected length_deg, signal_mm, noise_mm, q_deg, alpha_mm, region_deg "
                             f"({exc})") from None
        if x.ndim != 2 or alpha.shape != (len(x), 3) or length.shape != (x.shape[1],):
            raise ValueError(f"{origin}: q_deg, alpha_mm and length_deg do not agree in size")
        gp = cls(x, alpha, length, signal, noise, np.eye(1), lo, hi)
        K = gp._k(x, x) + noise ** 2 * np.eye(len(x))
        gp.chol = np.linalg.cholesky(K + 1e-12 * np.eye(len(x)) * signal ** 2)
        return gp


def _nll(theta: np.ndarray, x: np.ndarray, y: np.ndarray, sigma_floor: float):
    """Negative log marginal likelihood of y (N, 3) and its gradient w.r.t. theta = log(l_1..l_n, s, sigma_n)."""
    n = x.shape[1]
    length, signal, noise = np.exp(theta[:n]), np.exp(theta[n]), np.exp(theta[n + 1]) + sigma_floor
    d2 = ((x[:, None, :] - x[None, :, :]) / length) ** 2  # (N, N, n)
    K0 = signal ** 2 * np.exp(-0.5 * d2.sum(-1))
    N, m = y.shape
    K = K0 + noise ** 2 * np.eye(N)
    try:
        L = np.linalg.cholesky(K)
    except np.linalg.LinAlgError:
        return 1e30, np.zeros_like(theta)
    alpha = scipy.linalg.cho_solve((L, True), y)
    nll = 0.5 * np.sum(y * alpha) + m * np.sum(np.log(np.diag(L))) + 0.5 * N * m * np.log(2 * np.pi)
    Kinv = scipy.linalg.cho_solve((L, True), np.eye(N))
    W = alpha @ alpha.T - m * Kinv  # d nll = -1/2 tr(W dK)
    grad = np.empty_like(theta)
    for i in range(n):
        grad[i] = -0.5 * np.sum(W * K0 * d2[:, :, i])
    grad[n] = -0.5 * np.sum(W * 2.0 * K0)
    grad[n + 1] = -0.5 * np.trace(W) * 2.0 * noise * (noise - sigma_floor)
    return float(nll), grad


def fit_residual_gp(q: np.ndarray, residuals: np.ndarray, sigma: np.ndarray | float, seed: int = 0,
                    restarts: int = 6, start: "ResidualGP | None" = None) -> ResidualGP:
    """GP of residuals (N, 3) m over controller angles q (N, n) rad; sigma: the measurements' 1-sigma (m),
    a floor under the fitted noise. Hyperparameters by maximum marginal likelihood (seeded restarts;
    given a start, one optimisation from its hyperparameters, as cross-validation folds do)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    y = np.asarray(residuals, dtype=float)
    N, n = q.shape
    floor = float(np.median(np.atleast_1d(sigma)))
    spread = np.maximum(q.max(axis=0) - q.min(axis=0), 1e-3)
    rms = float(np.sqrt(np.mean(y ** 2))) or 1e-6
    rng = np.random.default_rng(seed)
    best = None
    for r in range(1 if start is not None else restarts):
        # the likelihood has a trivial optimum (long scales, no signal): starts from short and long scales,
        # per joint log-uniform over [0.02, 1] of its spread (seeded)
        scale = np.full(n, 0.1) if r == 0 else np.exp(rng.uniform(np.log(0.02), 0.0, size=n))
        theta0 = np.concatenate([np.log(spread * scale), [np.log(rms * 0.7), np.log(max(rms * 0.7, 1e-9))]])
        if start is not None:
            theta0 = np.concatenate([np.log(start.length), [np.log(start.signal), np.log(max(start.noise - floor, 1e-9))]])
        bounds = [(np.log(s * 0.02), np.log(s * 50.0)) for s in spread] + \
            [(np.log(rms * 1e-3), np.log(rms * 10)), (np.log(1e-9), np.log(rms * 10))]
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        theta0 = np.clip(theta0, lo, hi)
        res = scipy.optimize.minimize(_nll, theta0, args=(q, y, floor), jac=True, method="L-BFGS-B",
                                      bounds=bounds, options={"maxiter": 200})
        if best is None or res.fun < best.fun:
            best = res
    theta = best.x
    length, signal, noise = np.exp(theta[:n]), float(np.exp(theta[n])), float(np.exp(theta[n + 1]) + floor)
    d = (q[:, None, :] - q[None, :, :]) / length
    K = signal ** 2 * np.exp(-0.5 * np.sum(d * d, axis=-1)) + noise ** 2 * np.eye(N)
    L = np.linalg.cholesky(K)
    alpha = scipy.linalg.cho_solve((L, True), y)
    return ResidualGP(q.copy(), alpha, length, signal, noise, L, q.min(axis=0), q.max(axis=0))


def model_positions(robot, q: np.ndarray, target: str | None = None, direction: np.ndarray | None = None):
    """A model's tool poses (N, 4, 4) at controller angles q with every term it has, its GP residual
    layer included (positions only; zero outside the layer's region), and the rows outside the
    model's region of validity (the joint ranges of its calibration data; None if it records none)."""
    from robots.error_model import predict_poses  # noqa: PLC0415
    T = predict_poses(robot, q, target, direction)
    spec = robot.extras.get("residual_gp")
    if spec is not None and target is None:
        gp = ResidualGP.from_dict(spec, f"{robot.path}: residual_gp")
        T[:, :3, 3] += gp.predict(q)
    region = (robot.extras.get("calibration") or {}).get("region")
    outside = None
    if isinstance(region, dict) and "q_min_deg" in region and "q_max_deg" in region:
        lo, hi = np.deg2rad(region["q_min_deg"]), np.deg2rad(region["q_max_deg"])
        if len(lo) == np.atleast_2d(q).shape[1]:
            outside = np.any((np.atleast_2d(q) < lo) | (np.atleast_2d(q) > hi), axis=1)
    return T, outside
