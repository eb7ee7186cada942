"""The tool IMU against its specification, from its own output: ideal signals of known
motions, white-noise level and bias drift of a long static log (Allan deviation), dead
reckoning drift, saturation."""
from __future__ import annotations

import numpy as np
import pytest

from compensation.vio.imu_model import G, ImuModel, imu_times
from compensation.cell.imu import ImuTruth, allan_deviation, integrate_imu, simulate_imu, true_imu_signals
from robots.transforms import rotvec_to_matrix

MODEL = ImuModel()


def _motion(t):
    """Sinusoidal translation and a rotation Rz(alpha) Ry(beta) with analytic rates."""
    t = np.asarray(t, dtype=float)
    A, w, ph = np.array([0.10, 0.05, 0.08]), np.array([2.0, 3.0, 1.5]), np.array([0.0, 0.3, 0.7])
    arg = w * t[:, None] + ph
    p, v, a = A * np.sin(arg), A * w * np.cos(arg), -A * w * w * np.sin(arg)
    al, ald = 0.5 * np.sin(1.1 * t), 0.55 * np.cos(1.1 * t)
    be, bed = 0.3 * np.sin(1.7 * t), 0.51 * np.cos(1.7 * t)
    z = np.zeros_like(t)
    Rz = rotvec_to_matrix(np.stack([z, z, al], axis=1))
    Ry = rotvec_to_matrix(np.stack([z, be, z], axis=1))
    omega_world = np.stack([z, z, ald], axis=1) + np.einsum("nij,nj->ni", Rz, np.stack([z, bed, z], axis=1))
    return Rz @ Ry, p, omega_world, v, a


def _poses(ts):
    R, p, *_ = _motion(ts)
    T = np.zeros((len(ts), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
    return T


def test_model_figures_and_dict_round_trip():
    assert MODEL.rate_hz == 200.0
    assert (MODEL.gyro_noise_density, MODEL.gyro_random_walk) == (1.6968e-4, 1.9393e-5)
    assert (MODEL.accel_noise_density, MODEL.accel_random_walk) == (2.0e-3, 3.0e-3)
    assert np.isclose(MODEL.gyro_sigma_discrete, 1.6968e-4 * np.sqrt(200.0))
    assert ImuModel.from_dict(MODEL.to_dict()) == MODEL
    with pytest.raises(ValueError):
        ImuModel(accel_noise_density=-1.0)


def test_static_level_and_tilted_specific_force():
    t = imu_times(0.0, 1.0)
    assert len(t) == 201 and np.isclose(t[1] - t[0], 0.005)
    for R in (np.eye(3), rotvec_to_matrix(np.array([0.3, -0.5, 1.0]))):
        def still(tt, R=R):
            n = len(tt)
            return np.broadcast_to(R, (n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        sig = true_imu_signals(t, still)
        assert np.allclose(sig.accel, R.T @ np.array([0.0, 0.0, G]))  # f = R^T (a - g), g = -9.81 z
        assert np.allclose(sig.gyro, 0.0)


def test_signals_from_sampled_poses_match_the_analytic_motion():
    t = imu_times(0.0, 8.0)
    exact = true_imu_signals(t, _motion)
    ts = np.arange(0.0, 8.0 + 1e-9, 1e-3)                      # poses at 1 kHz
    sampled = true_imu_signals(t, (ts, _poses(ts)))
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()    # noqa: E731
    assert rel(sampled.gyro, exact.gyro) < 1e-6
    assert rel(sampled.accel, exact.accel) < 1e-6
    assert np.abs(sampled.R_world_imu - exact.R_world_imu).max() < 1e-9
    assert np.abs(sampled.v_world - exact.v_world).max() < 1e-8
    # off the sample grid, and from poses sampled at the IMU rate itself
    tq = np.sort(np.random.default_rng(0).uniform(0.0, 8.0, 300))
    assert rel(true_imu_signals(tq, (ts, _poses(ts))).accel, true_imu_signals(tq, _motion).accel) < 1e-6
    own = true_imu_signals(t, (t, _poses(t)))
    assert rel(own.gyro, exact.gyro) < 1e-6 and rel(own.accel, exact.accel) < 1e-6


def test_noise_free_signals_integrate_back_to_the_trajectory():
    errs = []
    for rate in (500.0, 1000.0):
        t = imu_times(0.0, 2.0, rate)
        sig = true_imu_signals(t, _motion)
        R, p, v = integrate_imu(t, sig.gyro, sig.accel, sig.R_world_imu[0], sig.p_world[0], sig.v_world[0])
        errs.append(np.abs(p - sig.p_world).max())
        assert np.abs(R - sig.R_world_imu).max() < 1e-6
    assert errs[1] < 1e-5                    # 10 um after 2 s of 0.1 m, 1.5 rad motion at 1 kHz
    assert 3.0 < errs[0] / errs[1] < 5.0     # second order: the residual is the integrator's


@pytest.fixture(scope="module")
def static_log():
    t = imu_times(0.0, 4000.0)              # 800 000 samples
    n = len(t)
    truth = (np.zeros((n, 3)), np.tile([0.0, 0.0, G], (n, 1)))
    return t, simulate_imu(t, truth, MODEL, np.random.default_rng(42))


def test_static_white_noise_level(static_log):
    t, data = static_log
    # first differences cancel the (slow) bias: var = 2 sigma_d^2 + walk^2 dt
    for x, sd, walk in ((data.gyro, MODEL.gyro_sigma_discrete, MODEL.gyro_random_walk),
                        (data.accel, MODEL.accel_sigma_discrete, MODEL.accel_random_walk)):
        got = np.diff(x, axis=0).std(axis=0)
        want = np.sqrt(2 * sd ** 2 + walk ** 2 * MODEL.dt)
        assert np.all(np.abs(got / want - 1.0) < 0.02), (got, want)


def test_allan_deviation_at_1_s_and_100_s_within_20_percent(static_log):
    t, data = static_log
    taus = np.array([1.0, 100.0])
    for x, N, K in ((data.gyro, MODEL.gyro_noise_density, MODEL.gyro_random_walk),
                    (data.accel - [0.0, 0.0, G], MODEL.accel_noise_density, MODEL.accel_random_walk)):
        adev = allan_deviation(x, MODEL.dt, taus)             # (2, 3)
        want = np.sqrt(N ** 2 / taus + K ** 2 * taus / 3.0)
        ratio = adev.mean(axis=1) / want
        assert np.all(np.abs(ratio - 1.0) < 0.2), ratio


def test_true_biases_follow_the_random_walk_and_turn_on_sigma():
    rng = np.random.default_rng(7)
    t = imu_times(0.0, 100.0)
    n = len(t)
    zero = (np.zeros((n, 3)), np.zeros((n, 3)))
    starts = np.array([simulate_imu(t[:2], (np.zeros((2, 3)), np.zeros((2, 3))), MODEL, rng).accel_bias[0]
                       for _ in range(400)])
    assert abs(starts.std() / MODEL.accel_bias_sigma - 1.0) < 0.1
    d = simulate_imu(t, zero, MODEL, rng)
    steps = np.diff(d.gyro_bias, axis=0).std() / (MODEL.gyro_random_walk * np.sqrt(MODEL.dt))
    assert abs(steps - 1.0) < 0.02


def _drift_sigma(T):
    """Per-axis RMS dead-reckoning position error after T s with known initial biases:
    accel white noise, accel bias walk, and (x, y) tilt from gyro white noise and walk."""
    Na, Ka, Ng, Kg = MODEL.accel_noise_density, MODEL.accel_random_walk, MODEL.gyro_noise_density, MODEL.gyro_random_walk
    z = Na ** 2 * T ** 3 / 3 + Ka ** 2 * T ** 5 / 20
    tilt = G ** 2 * (Ng ** 2 * T ** 5 / 20 + Kg ** 2 * T ** 7 / 252)
    return np.sqrt(np.array([z + tilt, z + tilt, z]))


def test_dead_reckoning_drift_with_known_biases():
    horizons = (0.1, 1.0)
    t = imu_times(0.0, 1.0)
    n = len(t)
    truth = (np.zeros((n, 3)), np.tile([0.0, 0.0, G], (n, 1)))
    drift = []
    for seed in range(50):
        d = simulate_imu(t, truth, MODEL, np.random.default_rng(1000 + seed))
        gyro = d.gyro - d.gyro_bias[0]              # biases known at the start, not their walk
        accel = d.accel - d.accel_bias[0]
        _, p, _ = integrate_imu(t, gyro, accel, np.eye(3), np.zeros(3), np.zeros(3))
        drift.append([np.linalg.norm(p[int(round(h * MODEL.rate_hz))]) for h in horizons])
    drift = np.array(drift)
    rms = np.sqrt((drift ** 2).mean(axis=0))
    want = np.array([np.linalg.norm(_drift_sigma(h)) for h in horizons])
    assert np.all(np.abs(rms / want - 1.0) < 0.3), (rms, want)
    # the scale of the issue (real EuRoC ADIS16448 data with known biases: 0.5 mm in 0.1 s,
    # 27 mm in 1 s). The data-sheet noise alone drifts ~0.1x and ~0.08x of that: the real
    # figure includes what this model leaves out (vibration, scale and axis errors,
    # imperfect bias knowledge); see ImuModel's optional scale/misalignment terms.
    ratio = np.median(drift, axis=0) / np.array([0.5e-3, 27e-3])
    assert np.all((ratio > 0.05) & (ratio < 10.0)), ratio


def test_saturation_clips_and_flags():
    t = imu_times(0.0, 0.1)
    n = len(t)
    w = np.zeros((n, 3))
    w[5, 0] = 30.0                                   # 1700 deg/s > 1000 deg/s range
    f = np.tile([0.0, 0.0, G], (n, 1))
    f[7, 1] = -300.0                                 # 30 g > 18 g
    d = simulate_imu(t, (w, f), MODEL, np.random.default_rng(0))
    assert d.saturated[5] and d.saturated[7] and d.saturated.sum() == 2
    assert d.gyro[5, 0] == MODEL.gyro_range and d.accel[7, 1] == -MODEL.accel_range


def test_scale_and_misalignment_errors_are_optional_and_off_by_default():
    t = imu_times(0.0, 1.0)
    n = len(t)
    truth = ImuTruth(t, np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
                     np.tile([1.0, 0.0, 0.0], (n, 1)), np.tile([0.0, 0.0, G], (n, 1)))
    quiet = ImuModel(gyro_noise_density=0, gyro_random_walk=0, accel_noise_density=0, accel_random_walk=0,
                     gyro_bias_sigma=0, accel_bias_sigma=0)
    d = simulate_imu(t, truth, quiet, np.random.default_rng(0))
    assert np.allclose(d.gyro, truth.gyro) and np.allclose(d.accel, truth.accel)
    skewed = ImuModel(**{**quiet.to_dict(), "accel_scale_sigma": 0.01, "accel_misalignment_sigma": 1e-3})
    d = simulate_imu(t, truth, skewed, np.random.default_rng(0))
    assert 1e-4 < np.abs(d.accel - truth.accel).max() < 0.5


def test_bad_inputs():
    with pytest.raises(ValueError, match="outside the sampled motion"):
        true_imu_signals(np.array([0.0, 5.0]), (np.linspace(0, 1, 20), _poses(np.linspace(0, 1, 20))))
    with pytest.raises(ValueError, match="increase"):
        simulate_imu(np.array([0.0, 0.0]), (np.zeros((2, 3)), np.zeros((2, 3))), MODEL, np.random.default_rng(0))
