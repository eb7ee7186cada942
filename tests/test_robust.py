import numpy as np
import pytest
from scipy.stats import chi

from compensation.estimation.robust import (CHI_MEDIAN, huber_sqrt_weights, huber_weight, robust_scale,
                                            robust_weight)


def test_chi_medians_are_the_chi_distributions_medians():
    for dof, value in CHI_MEDIAN.items():
        assert abs(value - chi(dof).median()) < 1e-4


def test_robust_scale_of_whitened_vectors_is_one(rng):
    for dof in (1, 3, 6):
        norms = np.linalg.norm(rng.normal(size=(200000, dof)), axis=1)
        assert abs(robust_scale(norms, dof) - 1.0) < 0.01
    # one dimension: the MAD scale
    x = rng.normal(0.0, 2.0, 1001)
    assert np.isclose(robust_scale(np.abs(x), 1), 1.4826 * np.median(np.abs(x)))


def test_robust_scale_takes_the_mask_and_falls_back_to_all():
    u = np.array([1.0, 2.0, 3.0, 100.0])
    assert robust_scale(u, 3, np.array([True, True, True, False])) == 2.0 / CHI_MEDIAN[3]
    assert robust_scale(u, 3, np.zeros(4, bool)) == robust_scale(u, 3)
    assert robust_scale(np.zeros(3), 3, floor=1e-6) == 1e-6


def test_robust_scale_median_is_numpys_to_the_bit(rng):
    # the scale's median comes from one partition (robust._median): the same value as np.median, odd and even
    # counts, ties, a NaN, and a 2-D array without a mask (flattened, as np.median does)
    for n in (1, 2, 3, 4, 500, 1501):
        for values in (rng.normal(size=n) ** 2, rng.integers(0, 3, n).astype(float)):
            assert robust_scale(values, 1) == max(float(np.median(values)) / CHI_MEDIAN[1], 1e-9)
    with_nan = rng.normal(size=101) ** 2
    with_nan[17] = np.nan
    assert np.isnan(robust_scale(with_nan, 3))
    grid = rng.normal(size=(40, 3)) ** 2
    assert robust_scale(grid, 3) == float(np.median(grid)) / CHI_MEDIAN[3]


def test_huber_sqrt_weights_are_the_root_of_the_irls_weights(rng):
    r = rng.normal(0, 3, (50, 2))
    assert np.allclose(huber_sqrt_weights(r, 2.0) ** 2, huber_weight(np.linalg.norm(r, axis=1), 2.0))
    assert np.all(huber_sqrt_weights(r, np.inf) == 1.0)


def test_robust_weight_knows_its_losses():
    z = np.array([0.5, 3.0, 6.0])
    assert np.array_equal(robust_weight(z, "huber", 3.0), [1.0, 1.0, 0.5])
    assert np.allclose(robust_weight(z, "cauchy", 3.0), 1.0 / (1.0 + (z / 3.0) ** 2))
    assert np.array_equal(robust_weight(z, "linear", 3.0), np.ones(3))
    with pytest.raises(ValueError, match="unknown robust loss"):
        robust_weight(z, "tukey", 3.0)


def test_damped_step_raises_the_damping_until_the_cost_falls():
    """compensation.estimation.damped: the LM step acceptance of the calibration and the fusion."""
    from compensation.estimation.damped import damped_step
    # cost(x) = (x - 3)^2 + 10 max(0, x - 2)^2 from x = 0 (cost 9); the damped model sees only the
    # parabola (step 3 / (1 + lam)), so its long steps are rejected until the damping shortens them
    cost = lambda x: (x - 3.0) ** 2 + 10.0 * max(0.0, x - 2.0) ** 2  # noqa: E731
    tried = []

    def solve(lam):
        tried.append(lam)
        return None if lam < 1e-3 else np.array([3.0 / (1.0 + lam)])  # a failed solve below 1e-3

    step, trial, lam = damped_step(solve, lambda s: (s[0], cost(s[0])), cost(0.0), 1e-4, tries=10, raise_floor=1e-6)
    # 1e-4: no solution; 1e-3: x = 2.997, cost 9.94; 1e-2: x = 2.970, cost 9.41; 0.1: x = 2.727, cost 5.36
    assert tried == pytest.approx([1e-4, 1e-3, 1e-2, 1e-1])
    assert step[0] == pytest.approx(3.0 / 1.1) and trial[1] == pytest.approx(5.3636, abs=1e-4)
    assert lam == pytest.approx(1e-2)  # a tenth of the accepted damping
    # no acceptable step within the tries: none, and the damping raised tenfold per try from the floor
    step, trial, lam = damped_step(lambda lam: np.array([10.0]), lambda s: (s[0], cost(s[0])), cost(0.0), 0.0,
                                   tries=3, raise_floor=1e-6)
    assert step is None and trial is None and lam == pytest.approx(1e-4)
