"""The batched correction against straightforward reference paths, on seeded workspace targets
of a model with every error term (DH, base, tool, compliance, gear, backlash): the reference
forward model (robots.error_model.predict_poses: gear_basis, gravity_torques, link_frames)
at the corrected joints, and the same targets corrected one row at a time."""
import numpy as np
import pytest

from compensation.cell.true_robot import draw_true_robot
from compensation.correction.models import CalibratedModel, controller_model
from compensation.correction.targets import correct_targets
from robots.description import load_robot
from robots.error_model import backlash_sequence, error_terms_of, predict_poses
from robots.kinematics import tool_pose
from robots.transforms import make_transform, rotation_error


def kr210_with_every_error_term():
    """(model, controller): a drawn KR 210 with its backlash, and the controller's nominal model."""
    nominal = load_robot("kuka_kr210_r2700").replace(tool=make_transform(np.eye(3), [0.03, 0.02, 0.25]))
    true = draw_true_robot(nominal, 210)
    model = true.robot.copy()
    model.extras["backlash"] = {"unit": "deg", "width": [float(v) for v in np.rad2deg(true.backlash)]}
    return model, controller_model(model, nominal)


@pytest.fixture(scope="module")
def setup():
    model, controller = kr210_with_every_error_term()
    rng = np.random.default_rng(5)
    N = 400
    q = rng.uniform(controller.q_min + np.deg2rad(10), controller.q_max - np.deg2rad(10), (N, 6))
    q[:, 3] = rng.uniform(-2.5, 2.5, N)
    q[:, 4] = rng.choice([-1, 1], N) * rng.uniform(0.3, 2.0, N)
    q[:, 5] = rng.uniform(-3.0, 3.0, N)
    targets = CalibratedModel(model).pose(q)
    directions = rng.choice([-1.0, 1.0], (N, 6))
    return model, controller, targets, q, directions


def _errors(model, q, targets, direction=None):
    T = predict_poses(model, q, direction=direction)
    return (np.linalg.norm(T[:, :3, 3] - targets[:, :3, 3], axis=1),
            np.linalg.norm(rotation_error(targets[:, :3, :3], T[:, :3, :3]), axis=1))


def test_every_term_is_in_the_model_and_the_correction_is_not_small(setup):
    model, controller, targets, q, _ = setup
    terms = error_terms_of(model)
    assert np.any(terms.backlash > 0) and np.any(terms.gear) and np.any(terms.compliance)
    corr = correct_targets(model, controller, targets, q)
    assert corr.reached.mean() > 0.95
    assert np.median(corr.joint_correction_rad[corr.reached]) > 1e-4  # a no-op correction fails below


@pytest.mark.parametrize("backlash", [False, True])
def test_batched_correction_puts_the_reference_model_on_target(setup, backlash):
    """Converged tightly (tolerance 1e-11 m), the corrected joints put the reference model
    (with the given backlash states) on every reached target to 2e-8 m and 1e-8 rad, and the
    virtual target is the controller model's pose of them. (Not to 1e-11 m: the solver's last
    pass keeps the gravity torques of its start, where the command is ~1e-6 rad from the end,
    which leaves up to 9e-9 m with the torques at the corrected command.)"""
    model, controller, targets, q, directions = setup
    d = directions if backlash else None
    corr = correct_targets(model, controller, targets, q, tolerance_m=1e-11, approach_direction=d)
    ok = corr.reached
    assert ok.mean() > 0.95
    pos, rot = _errors(model, corr.q_corrected[ok], targets[ok], None if d is None else d[ok])
    assert pos.max() < 2e-8 and rot.max() < 1e-8
    # the nominal command misses by the model's error, millimetres
    pos_nom, _ = _errors(model, corr.q_nominal[ok], targets[ok], None if d is None else d[ok])
    assert np.median(pos_nom) > 1e-4
    assert np.allclose(corr.virtual_target, tool_pose(controller, corr.q_corrected), atol=1e-15, rtol=0)


def test_batched_correction_is_the_row_by_row_correction(setup):
    """Every row corrected alone (no batch, no active sets, no blocks) gives the batch's
    joints to 1e-9 rad, with and without backlash states."""
    model, controller, targets, q, directions = setup
    rows = np.arange(0, len(q), 25)
    for d in (None, directions):
        batch = correct_targets(model, controller, targets, q, approach_direction=d)
        for k in rows:
            one = correct_targets(model, controller, targets[k:k + 1], q[k:k + 1],
                                  approach_direction=None if d is None else d[k:k + 1])
            assert one.reached[0] == batch.reached[k]
            assert np.max(np.abs(one.q_corrected[0] - batch.q_corrected[k])) < 1e-9
            assert np.max(np.abs(one.q_nominal[0] - batch.q_nominal[k])) < 1e-9


def test_sequence_correction_is_consistent_with_its_own_play_states(setup):
    """approach_direction='sequence': the backlash states are those of the corrected commands
    run in order, and with them the reference model is on target (default tolerance)."""
    model, controller, targets, q, _ = setup
    corr = correct_targets(model, controller, targets, q, approach_direction="sequence", tolerance_m=1e-11)
    states = backlash_sequence(corr.q_corrected, error_terms_of(model).backlash)
    ok = corr.reached
    pos, _ = _errors(model, corr.q_corrected[ok], targets[ok], states[ok])
    assert np.percentile(pos, 99) < 1e-7
    plain = correct_targets(model, controller, targets, q)
    assert np.median(np.abs(corr.q_corrected - plain.q_corrected).max(axis=1)[ok]) > 1e-5  # backlash counted


def test_sequence_correction_is_the_correction_with_the_corrected_commands_states(setup):
    """approach_direction='sequence': the states of the nominal commands run in order give a
    first correction, the states of its corrected commands the answer; only the rows whose
    states that changes are solved again. On a path whose joints turn round (small steps
    there), every row is the correction with those states given, to 1e-9 rad, and some rows
    did change their states (else the test would not see the re-solve)."""
    model, controller, _, q, _ = setup
    widths = error_terms_of(model).backlash
    t = np.linspace(0.0, 4 * np.pi, 400)[:, None]
    path = q[0] + 0.05 * np.sin(t * np.array([1.0, 1.3, 0.7, 1.0, 1.0, 1.0]))
    path[:, 4] = 1.0
    targets = CalibratedModel(model).pose(path)
    seq = correct_targets(model, controller, targets, path, approach_direction="sequence", tolerance_m=1e-11)
    first_states = backlash_sequence(seq.q_nominal, widths)
    first = correct_targets(model, controller, targets, path, approach_direction=first_states, tolerance_m=1e-11)
    states = backlash_sequence(first.q_corrected, widths)
    assert (states != first_states).any(axis=1).sum() >= 5
    given = correct_targets(model, controller, targets, path, approach_direction=states, tolerance_m=1e-11)
    ok = seq.reached & given.reached
    assert ok.mean() > 0.95 and np.array_equal(seq.ok, given.ok)
    assert np.max(np.abs(seq.q_corrected[ok] - given.q_corrected[ok])) < 1e-9


def test_shoulder_reach_tells_poses_beyond_the_stretch_with_the_verdicts_of_every_seed(setup):
    """The bad-seed diagnostic's shortcut: the longest shoulder-to-wrist stretch of the KR 210
    is a2 + |(a3, d4)|; a pose 1 mm past it is refused without IK, one at the stretch or inside
    is tried, and the verdicts are those of IK from every candidate seed at once."""
    from trajectories.configurations import _from_candidate_seeds, beyond_reach, reachable_from_candidate_seeds, \
        shoulder_reach, stretched_elbow_angle
    _, controller, targets, _, _ = setup
    reach = shoulder_reach(controller)
    assert reach is not None
    a, d = controller.a, controller.d
    assert reach.longest == pytest.approx(abs(a[1]) + np.hypot(a[2], d[3]), abs=1e-8)
    rng = np.random.default_rng(11)
    q = rng.uniform(controller.q_min * 0.7, controller.q_max * 0.7, (12, 6))
    q[:6, 2] = stretched_elbow_angle(controller)
    poses = tool_pose(controller, q)
    gap = reach.gap(poses)
    assert np.all(np.abs(gap[:6]) < 1e-6) and np.all(gap[6:] < -1e-3)
    w = np.einsum("nij,j->ni", poses[:, :3, :3], reach.wrist_in_tool) + poses[:, :3, 3]
    out = poses[:3].copy()
    shoulder = w[:3] - reach.axis_point
    radial = shoulder - (shoulder @ reach.axis)[:, None] * reach.axis
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    o1 = reach.axis_point + reach.height * reach.axis + reach.radius * radial  # the nearest shoulder
    u = (w[:3] - o1) / np.linalg.norm(w[:3] - o1, axis=1)[:, None]
    out[:, :3, 3] += 1e-3 * u
    assert np.allclose(reach.gap(out), 1e-3, atol=1e-6)
    assert beyond_reach(controller, out).all() and not beyond_reach(controller, poses).any()
    poses = np.concatenate([poses, out, targets[:20]])
    every_seed = _from_candidate_seeds(controller, poses).success.reshape(len(poses), -1).any(axis=1)
    got = reachable_from_candidate_seeds(controller, poses, near=np.zeros((len(poses), 6)))
    assert got.tolist() == every_seed.tolist() and not got[12:15].any() and got[6:12].sum() >= 3
    wrist_offset = controller.replace(a=np.r_[controller.a[:4], 0.05, controller.a[5]])
    assert shoulder_reach(wrist_offset) is None


def test_near_start_evaluation_is_the_reference_evaluation(setup):
    """The calibrated solve's evaluation without trigonometry (near.NearStart: the start's
    cosines turned by the angle since it) gives the residual of the reference evaluation
    (CalibratedModel.rigid_angles, then the chain's full trigonometry) to 1e-13 m / rad, at
    commands near the start and far from it (past SMALL_ANGLE: the reference evaluation), for
    every row and for a subset, with gravity torques and backlash states. A gear harmonic or a
    compliance term left out would be off by 1e-5 and more."""
    from compensation.correction.near import SMALL_ANGLE, NearStart, reference_residual
    from robots.ik import _soa_poses
    model, _, targets, q, directions = setup
    cal = CalibratedModel(model)
    assert NearStart.applies(cal)
    rng = np.random.default_rng(7)
    G = _soa_poses(targets)
    tau = cal.torques(q)
    qq = q + rng.normal(0.0, 3e-3, q.shape)
    qq[::10] += 2 * SMALL_ANGLE  # every tenth row far from the start
    rows = np.arange(3, len(q), 7)
    for t, d in ((tau, directions), (None, None), (tau, None), (None, directions)):
        near = NearStart(cal, q, G, d)
        near.phase(t)
        ref = reference_residual(cal, G, qq, t, d)
        assert np.abs(near.residual(slice(None), qq.T) - ref).max() < 1e-13
        assert np.abs(near.residual(rows, qq[rows].T) - ref[rows]).max() < 1e-13
    assert np.abs(cal.rigid_angles(qq, None, None) - qq).max() > 1e-4  # the gear terms: 1e-4 rad, 1e-4 m at the tool
    assert np.abs(cal.rigid_angles(q, tau, None) - cal.rigid_angles(q, None, None)).max() > 1e-4  # compliance


def test_block_inverses_are_lapacks(setup):
    """solve.inverse_soa (3 x 3 blocks, Schur complement of the wrist's block) gives LAPACK's
    inverses of the scaled Jacobians to 1e-10 relative, with a row at the wrist singularity (the
    wrist's block singular: LAPACK's pseudo-inverse of it) and general matrices among them; the
    smallest singular values from them are those from LAPACK's inverses, and bound the exact
    ones from above (the power iteration's estimate)."""
    from compensation.correction.solve import _smallest_singular_values, inverse_soa
    from robots.kinematics import geometric_jacobian
    model, _, _, q, _ = setup
    qs = q[:60].copy()
    qs[0, 4] = 0.0  # wrist singularity: axes 4 and 6 in line
    J = geometric_jacobian(model, qs)
    J[:, :3] /= model.reach()
    J[-5:] = np.random.default_rng(3).normal(size=(5, 6, 6))
    P = inverse_soa(J).transpose(2, 0, 1)
    assert np.abs(P[1:] - np.linalg.inv(J[1:])).max() / np.abs(np.linalg.inv(J[1:])).max() < 1e-10
    assert np.allclose(P[1:] @ J[1:], np.eye(6), atol=1e-9)
    assert np.all(np.isfinite(P[0])) and np.allclose(J[0] @ P[0] @ J[0], J[0], atol=1e-6)
    sv = _smallest_singular_values(inverse_soa(J))
    lapack = _smallest_singular_values(np.ascontiguousarray(np.linalg.inv(J[1:]).transpose(1, 2, 0)))
    assert np.abs(sv[1:] - lapack).max() < 1e-10 and sv[0] < 1e-3  # refused as near a singularity (< 0.01)
    exact = np.linalg.svd(J[1:], compute_uv=False)[:, -1]  # power iteration: from above, mostly exact
    assert np.all(sv[1:] >= exact * (1 - 1e-9)) and np.median(sv[1:] / exact - 1) < 1e-9


@pytest.mark.parametrize("orientation", [True, False])
def test_fast_correction_is_the_reference_path(setup, orientation):
    """correct_targets (evaluations near the start, block inverses) against its reference path
    (reference=True: full trigonometry in every evaluation, LAPACK's inverses): the same rows
    pass, and the corrected joints agree to 1e-12 rad on them, with backlash states given and
    along the row order."""
    model, controller, targets, q, directions = setup
    for d in (directions, "sequence"):
        fast = correct_targets(model, controller, targets, q, approach_direction=d, orientation=orientation)
        ref = correct_targets(model, controller, targets, q, approach_direction=d, orientation=orientation,
                              reference=True)
        assert np.array_equal(fast.ok, ref.ok) and fast.ok.mean() > 0.9
        ok = fast.ok.copy()
        assert np.abs(fast.q_corrected[ok] - ref.q_corrected[ok]).max() < 1e-12
        assert np.abs(fast.residual_m[ok] - ref.residual_m[ok]).max() < 1e-13
        assert np.abs(fast.singular_value - ref.singular_value).max() < 1e-10


def test_a_refused_row_sets_no_play_state_along_the_rows(setup):
    """approach_direction='sequence': a row that cannot be reached (its target 3 m beyond the
    arm) is refused and never run, so it must not set the play state of the rows after it:
    every other row is corrected as on the same path without that row (to 1e-9 rad)."""
    model, controller, _, q, _ = setup
    t = np.linspace(0.0, 4 * np.pi, 300)[:, None]
    path = q[0] + 0.05 * np.sin(t * np.array([1.0, 1.3, 0.7, 1.0, 1.0, 1.0]))
    path[:, 4] = 1.0
    targets = CalibratedModel(model).pose(path)
    bad = 150
    with_bad = targets.copy()
    with_bad[bad, :3, 3] += [3.0, 0.0, 0.0]
    seq = correct_targets(model, controller, with_bad, path, approach_direction="sequence", tolerance_m=1e-11)
    keep = np.arange(len(path)) != bad
    clean = correct_targets(model, controller, targets[keep], path[keep], approach_direction="sequence",
                            tolerance_m=1e-11)
    assert not seq.reached[bad] and clean.reached.all() and seq.reached[keep].all()
    assert np.max(np.abs(seq.q_corrected[keep] - clean.q_corrected)) < 1e-9
