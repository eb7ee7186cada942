"""Calibration with what real exports carry (issue 12): per-row standard deviations in the weights, the
thermal layer (length growth with temperature) and the higher gear harmonics, each kept by the k-fold
layer selection only where the data shows it.

The data is seeded and synthetic, made with the product's own forward model (robots.error_model.
predict_poses of a description with known error terms) plus Gaussian noise, and goes through the real
`calibrate`; the simulated cell is not used."""
from __future__ import annotations

import numpy as np
import pytest

from compensation.calibration.model import CalibrationError
from compensation.calibration.noise import measurement_sigma, position_sigma, tracker_sigma
from compensation.calibration.options import CalibrationOptions
from compensation.calibration.pipeline import calibrate
from compensation.io.measurements import Measurements
from robots.description import load_robot
from robots.error_model import ARCSEC, PPM, ErrorTerms, error_terms_of, predict_poses, with_error_terms
from robots.transforms import make_transform, xyz_rpy_to_transform

NOISE = 20e-6  # m per axis


def ur10_with_tool():
    nominal = load_robot("ur10")
    return nominal.replace(tool=make_transform(np.eye(3), [0.03, -0.02, 0.11]),
                           base=xyz_rpy_to_transform(np.array([0.4, -3.2, 0.2]), np.deg2rad([0.2, -0.1, 30.0])))


def true_robot(nominal, seed, gear_high=None, cte=0.0, reference_c=21.0):
    """The nominal UR10 with its DH lengths and joint zeros off by tenths of a mm / hundredths of a degree,
    and the given higher gear harmonics (n, 4) rad and expansion coefficient (1/K)."""
    rng = np.random.default_rng(seed)
    n = nominal.n_joints
    robot = nominal.replace(a=nominal.a + rng.normal(0, 2e-4, n), d=nominal.d + rng.normal(0, 2e-4, n),
                            theta_offset=nominal.theta_offset + rng.normal(0, 3e-4, n))
    terms = ErrorTerms(np.zeros(n), np.zeros((n, 4)), gear_high=gear_high, cte=cte, reference_c=reference_c)
    return with_error_terms(robot, terms)


def measure(true, n, seed, temperature=None, span_deg=170.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.deg2rad(span_deg), np.deg2rad(span_deg), size=(n, true.n_joints))
    t = None if temperature is None else rng.uniform(*temperature, size=n)
    p = predict_poses(true, q, temperature=t)[:, :3, 3] + rng.normal(0, NOISE, (n, 3))
    data = Measurements(q, p)
    if t is not None:
        data.attach(temperature=t)
    return data


# ------------------------------------------------------------------------------ per-row standard deviations


def test_a_row_with_a_large_std_pulls_the_fit_less():
    nominal = ur10_with_tool()
    data = measure(nominal, 40, 1)
    options = CalibrationOptions(terms=(), folds=0, loss="linear", outlier_threshold=float("inf"))

    def base(std_row):
        std = np.full((len(data), 3), 10e-6)
        std[7] = std_row
        data.attach(position_std=std)
        return calibrate(nominal, data, options).robot.base[:3, 3]

    clean = base(10e-6)
    data.p[7] += [3e-3, -2e-3, 1e-3]  # one row 3.7 mm off
    pulled = np.linalg.norm(base(10e-6) - clean)
    weighed_down = np.linalg.norm(base(5e-3) - clean)
    assert pulled > 2e-5  # the 3.7 mm row moves the base by tens of um when it weighs as the others
    assert weighed_down < 0.02 * pulled


def test_position_sigma_uses_each_rows_std_and_falls_back_to_the_data_sheet():
    nominal = ur10_with_tool()
    data = measure(nominal, 6, 2)
    sheet = tracker_sigma(data.p)
    np.testing.assert_allclose(position_sigma(data), sheet)  # no std columns: the tracker's data-sheet model
    std = np.tile([3e-6, 4e-6, 12e-6], (6, 1))
    std[2] = np.nan  # a row without its std: the data sheet for that row
    data.attach(position_std=std)
    sigma = position_sigma(data)
    expected = np.where(np.arange(6) == 2, sheet, np.sqrt((9 + 16 + 144) / 3) * 1e-6)
    np.testing.assert_allclose(sigma, expected)
    # the repeatability (0.1 mm, 3 sigma) is combined with it as before
    np.testing.assert_allclose(measurement_sigma(nominal, data, CalibrationOptions()),
                               np.sqrt(expected ** 2 + (0.1e-3 / 3) ** 2))


# ------------------------------------------------------------------------------ thermal layer


def test_thermal_layer_is_kept_where_the_arm_grows_with_temperature_and_finds_its_coefficient():
    nominal = ur10_with_tool()
    true = true_robot(nominal, 3, cte=23e-6, reference_c=21.0)
    data = measure(true, 150, 4, temperature=(17.0, 27.0))  # 10 K: ~0.1 mm of growth over the reach
    result = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "thermal"), residual_gp=False))
    assert "thermal" in result.layers
    row = next(r for r in result.parameters if r["name"] == "cte")
    # the lengths are the model's at the data's mean temperature; the coefficient is the truth's
    assert abs(row["value"] - 23.0) < max(3 * row["std"], 1.0), row
    terms = error_terms_of(result.robot)
    assert terms.cte == pytest.approx(row["value"] * PPM)
    assert terms.reference_c == pytest.approx(float(np.mean(data.temperature)))
    # the calibrated file predicts the growth at a new temperature
    q = data.q[:20]
    t = np.full(20, 30.0)
    shift = predict_poses(result.robot, q, temperature=t)[:, :3, 3] - predict_poses(result.robot, q)[:, :3, 3]
    mean_t = np.full(20, np.mean(data.temperature))
    truth = predict_poses(true, q, temperature=t)[:, :3, 3] - predict_poses(true, q, temperature=mean_t)[:, :3, 3]
    assert np.max(np.linalg.norm(shift - truth, axis=1)) < 10e-6


def test_thermal_layer_is_dropped_where_temperature_does_not_move_the_arm_and_absent_without_a_column():
    nominal = ur10_with_tool()
    true = true_robot(nominal, 3, cte=0.0)
    data = measure(true, 150, 4, temperature=(17.0, 27.0))
    result = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "thermal"), residual_gp=False))
    assert "thermal" not in result.layers and error_terms_of(result.robot).cte == 0.0
    assert any(d["name"] == "thermal" and d["kind"] == "layer" for d in result.dropped)
    plain = measure(true, 60, 5)  # no temperature column: the layer is not a candidate at all
    result = calibrate(nominal, plain, CalibrationOptions(terms=("geometry",), folds=0))
    assert "thermal" not in result.summary["terms"]["requested"]
    with pytest.raises(CalibrationError, match="thermal layer needs the temperature of each row"):
        calibrate(nominal, plain, CalibrationOptions(terms=("geometry", "thermal"), folds=0))


# ------------------------------------------------------------------------------ higher gear harmonics


def _gear_high(n):
    g = np.zeros((n, 4))
    g[1] = [25 * ARCSEC, -15 * ARCSEC, 0.0, 10 * ARCSEC]  # joint 2: 3 and 4 per revolution
    g[2] = [0.0, 20 * ARCSEC, -12 * ARCSEC, 0.0]
    g[0] = [-18 * ARCSEC, 0.0, 0.0, 0.0]
    return g


def test_higher_gear_harmonics_are_kept_where_the_joints_have_them():
    nominal = ur10_with_tool()
    true = true_robot(nominal, 6, gear_high=_gear_high(6))
    data = measure(true, 300, 7)
    result = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "gear", "gear_high"), residual_gp=False))
    assert "gear_high" in result.layers
    found = error_terms_of(result.robot).gear_high
    # the large terms come back to within 5 arcsec
    assert np.max(np.abs(found[:3] - _gear_high(6)[:3])) < 5 * ARCSEC, found[:3] / ARCSEC


def test_higher_gear_harmonics_are_dropped_where_the_joints_have_none():
    nominal = ur10_with_tool()
    true = true_robot(nominal, 6)
    data = measure(true, 300, 7)
    result = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "gear", "gear_high"), residual_gp=False))
    assert "gear_high" not in result.layers
    assert not np.any(error_terms_of(result.robot).gear_high)
    assert "gear_high" not in result.robot.extras


def test_thermal_layer_with_an_expansion_no_structure_has_is_not_kept():
    """A growth of 150 ppm/K (no metal expands so; a drift that follows the temperature does) lowers the
    held-out error but is vetoed by the plausibility bound (CalibrationOptions.max_cte)."""
    nominal = ur10_with_tool()
    true = true_robot(nominal, 3, cte=150e-6, reference_c=21.0)
    data = measure(true, 150, 4, temperature=(19.0, 23.0))
    result = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "thermal"), residual_gp=False))
    assert "thermal" not in result.layers and error_terms_of(result.robot).cte == 0.0
    assert any("ppm/K is outside 0 .. 30 ppm/K" in n for n in result.notes)
    assert any(d["name"] == "thermal" and "max_cte" in d["reason"] for d in result.dropped)
    # with a bound that allows it (a user's plastic arm), it is kept and found
    loose = calibrate(nominal, data, CalibrationOptions(terms=("geometry", "thermal"), residual_gp=False, max_cte=300e-6))
    assert "thermal" in loose.layers
    assert error_terms_of(loose.robot).cte == pytest.approx(150e-6, rel=0.05)


def test_a_model_with_both_extensions_round_trips_and_every_command_predicts_with_them(tmp_path):
    """model.yaml carries gear_high and thermal; correct's forward model (CalibratedModel) has the
    harmonics; predict applies the growth from a temperature_c column and says so."""
    import pandas as pd  # noqa: PLC0415
    from click.testing import CliRunner  # noqa: PLC0415

    from compensation.cli import cli  # noqa: PLC0415
    from compensation.correction.models import CalibratedModel  # noqa: PLC0415
    from robots.description import save_robot  # noqa: PLC0415
    nominal = ur10_with_tool()
    model = true_robot(nominal, 8, gear_high=_gear_high(6), cte=20e-6, reference_c=21.5)
    save_robot(model, tmp_path / "m.yaml")
    back = load_robot(tmp_path / "m.yaml")
    terms = error_terms_of(back)
    np.testing.assert_allclose(terms.gear_high, _gear_high(6), atol=1e-12)
    assert terms.cte == pytest.approx(20e-6) and terms.reference_c == pytest.approx(21.5)
    rng = np.random.default_rng(9)
    q = rng.uniform(-2.5, 2.5, (5, 6))
    np.testing.assert_allclose(CalibratedModel(back).pose(q), predict_poses(back, q), atol=1e-12)
    rigid = with_error_terms(back, ErrorTerms.zeros(6))
    assert np.max(np.linalg.norm(predict_poses(back, q)[:, :3, 3] - predict_poses(rigid, q)[:, :3, 3], axis=1)) > 1e-5
    t = np.array([18.0, 21.5, 25.0, 30.0, 21.0])
    joints = pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(q[:, i]) for i in range(6)})
    joints["temperature_c"] = t
    joints.to_csv(tmp_path / "j.csv", index=False)
    res = CliRunner().invoke(cli, ["predict", "--model", str(tmp_path / "m.yaml"), "--joints", str(tmp_path / "j.csv"),
                                   "--out", str(tmp_path / "p.csv")])
    assert res.exit_code == 0, res.output
    assert "thermal growth from the temperature_c column" in res.output
    p = pd.read_csv(tmp_path / "p.csv")[["x_mm", "y_mm", "z_mm"]].to_numpy() * 1e-3
    np.testing.assert_allclose(p, predict_poses(back, q, temperature=t)[:, :3, 3], atol=1e-8)
    # 30 deg C against the reference: the point 8.5 K x 20 ppm/K further from the base origin
    o = back.base[:3, 3]
    cold = predict_poses(back, q)[:, :3, 3]
    np.testing.assert_allclose(p[3] - o, (1 + 20e-6 * 8.5) * (cold[3] - o), atol=1e-9)


# ------------------------------------------------------------------------------ the folds' refits


def _geometry_compliance_problem(robot_seed: int, n: int, seed: int):
    """A UR10 measured at n poses, its closed-form start and the geometry + compliance parameters it identifies,
    with the priors at 1 x their a-priori sizes: (data, options, sigma, start, layers, params, prior)."""
    from compensation.calibration.identification import structural_identifiability  # noqa: PLC0415
    from compensation.calibration.layer_selection import prior_for  # noqa: PLC0415
    from compensation.calibration.model import candidate_parameters, initial_frames, initial_state  # noqa: PLC0415

    nominal = ur10_with_tool()
    data = measure(true_robot(nominal, robot_seed), n, seed)
    options = CalibrationOptions()
    sigma = measurement_sigma(nominal, data, options)
    start = initial_frames(initial_state(nominal, data), data, sigma)
    layers = ("geometry", "compliance")
    cands = candidate_parameters(start.robot, data.target_names, layers)
    params = [cands[j] for j in structural_identifiability(start, cands, 1, options.rank_tolerance).kept]
    return data, options, sigma, start, layers, params, prior_for(params, 1.0, options.priors)


def test_fold_refits_from_the_shared_linearisation_reach_each_folds_own_optimum():
    """The layer selection refits each fold from the all-rows fit with that fit's Jacobian kept (one
    linearisation for all folds, CrossValidator.heldout): its held-out errors are those of a fold fit that
    re-linearises at every step and is converged to 1e-14, to a hundredth of a micrometre (the errors are
    tens of micrometres; the all-rows fit itself, a fold that was not refitted, is ten micrometres off)."""
    from compensation.calibration.fitting import fit  # noqa: PLC0415
    from compensation.calibration.layer_selection import CrossValidator  # noqa: PLC0415
    from compensation.calibration.model import predict  # noqa: PLC0415

    data, options, sigma, start, layers, params, prior = _geometry_compliance_problem(5, 150, 6)
    warm = fit(start, data, params, sigma, prior=prior).state
    reject = np.zeros(len(data), dtype=bool)
    cv = CrossValidator(start, data, sigma, options, reject, ("base", "tool"))
    held = cv.heldout(layers, params, prior, warm=warm)
    for kind, fold in cv.splits.items():
        reference = np.full(len(data), np.nan)
        for k in range(options.folds):
            test, train = fold == k, fold != k
            f = fit(warm, data.subset(train), params, sigma[train], robust=False, prior=prior, tolerance=1e-14,
                    max_iterations=200)
            reference[test] = np.linalg.norm(data.p[test] - predict(f.state, data.subset(test)), axis=1)
        assert 10e-6 < np.sqrt(np.mean(reference ** 2)) < 100e-6, kind
        np.testing.assert_allclose(held[kind], reference, rtol=0, atol=1e-8)
        # the all-rows fit has seen the held-out rows: its errors there are not the folds'
        assert np.max(np.abs(np.linalg.norm(data.p - predict(warm, data), axis=1) - reference)) > 1e-7


def test_a_folds_normal_matrix_from_all_rows_gram_is_the_direct_one():
    """A fold's normal matrix is made from the all-rows Gram matrix of the shared linearisation minus its left-out
    rows (fitting._scaled_normal_matrix with gram_all): the same matrix and column norms as from its rows directly."""
    from compensation.calibration.fitting import _scaled_normal_matrix  # noqa: PLC0415

    rng = np.random.default_rng(3)
    Jw = rng.normal(size=(200, 3, 12)) * np.logspace(-3, 3, 12)  # columns of very different sizes, as a model's
    w = np.ones(200)
    w[rng.choice(200, 45, replace=False)] = 0.0  # a fold's test rows and a few rejected ones
    w[:3] = 0.5  # and rows of other weights
    Ds = np.concatenate([np.zeros(6), rng.uniform(0.1, 1.0, 6)])
    A = Jw.reshape(-1, 12)
    cn, H = _scaled_normal_matrix(Jw, w, Ds, A.T @ A)
    cn_direct, H_direct = _scaled_normal_matrix(Jw, w, Ds)
    np.testing.assert_allclose(cn, cn_direct, rtol=1e-12)
    np.testing.assert_allclose(H, H_direct, rtol=0, atol=1e-12)
    assert not np.allclose(H, _scaled_normal_matrix(Jw, np.ones(200), Ds)[1], atol=1e-3)  # the rows' weights matter


def test_folds_from_the_fits_last_evaluation_are_the_folds_from_a_new_one():
    """The folds of a combination start from its all-rows fit's last evaluation (Fit.final_rows) instead of
    evaluating the rows at its optimum again: the same held-out errors, to the bit."""
    from compensation.calibration.fitting import fit  # noqa: PLC0415
    from compensation.calibration.layer_selection import CrossValidator, final_rows_for  # noqa: PLC0415

    data, options, sigma, start, layers, params, prior = _geometry_compliance_problem(8, 120, 9)
    f = fit(start, data, params, sigma, prior=prior)
    assert final_rows_for(f, params) is not None and final_rows_for(f, params[:-1]) is None
    reject = np.zeros(len(data), dtype=bool)
    held = {}
    for rows in (None, final_rows_for(f, params)):
        cv = CrossValidator(start, data, sigma, options, reject, ("base", "tool"))
        held[rows is None] = cv.heldout(layers, params, prior, warm=f.state, warm_rows=rows)
    for kind in held[True]:
        assert np.array_equal(held[True][kind], held[False][kind]), kind
        assert 5e-6 < np.sqrt(np.mean(held[True][kind] ** 2)) < 200e-6
