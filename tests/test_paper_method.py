"""The paper's calibration method: its calibration matrix against finite differences through forward
kinematics, the published matrix's errors, recovery of every parameter set, failure modes."""

import dataclasses
import logging

import numpy as np
import pytest

from hexcal.calibration import calibrate
from hexcal.calibration.paper import calibration_matrix, published_calibration_matrix, solve_paper
from hexcal.calibration.problem import CalibrationProblem
from hexcal.errors import UsageError
from hexcal.geometry import LIMBS, pack, unpack
from hexcal.kinematics import FKStatus, forward_kinematics
from hexcal.model.evaluation import evaluate, row_sigmas
from hexcal.model.frames import align_rigid
from hexcal.simulation import paper_sequence, perturb, random_poses, simulate

SETS = {
    "base": 18,
    "base,platform": 36,
    "base,platform,sensors,targets": 36,       # + 6 n_r
    "base,platform,offsets,sensors,targets": 42,  # + 6 n_r
}
ALL = "base,platform,offsets,sensors,targets"


@pytest.fixture(autouse=True)
def _quiet(caplog):
    """The degenerate starts below log warnings on purpose."""
    caplog.set_level(logging.ERROR, logger="hexcal")


def _count(geometry, free):
    return SETS[free] + (6 * geometry.sensor_count if "sensors" in free else 0)


def _fk_readings(geometry, data, warm):
    """Predicted minus measured sensor readings at the FK poses of ``geometry``."""
    fk = forward_kinematics(geometry, data.encoders, warm, sequence=True)
    assert fk.all_converged, fk.describe()
    return evaluate(geometry, fk.poses, data, jacobians=False).residuals[:, LIMBS:]


def _finite_differences(geometry, data, free_indices, step=1e-4):
    """Central differences of the FK-implicit readings, (n, n_r, c); step in mm."""
    poses = forward_kinematics(geometry, data.encoders, sequence=True).poses
    values = pack(geometry)
    columns = []
    for k in free_indices:
        plus, minus = values.copy(), values.copy()
        plus[k] += step
        minus[k] -= step
        columns.append((_fk_readings(unpack(geometry, plus), data, poses)
                        - _fk_readings(unpack(geometry, minus), data, poses)) / (2 * step))
    return poses, np.stack(columns, axis=-1)


def _relative(matrix, reference):
    return float(np.abs(matrix - reference).max() / np.abs(reference).max())


@pytest.fixture(scope="module", params=["start", "perturbed"])
def linearization(request, freehex, freehex_start):
    """A geometry, 25 poses of the paper sequence, FK poses and FD of every column of ``ALL``."""
    geometry = freehex_start if request.param == "start" else perturb(freehex, ALL, 5.0, rng=3)
    data = simulate(freehex, paper_sequence(freehex)[::10])
    indices = geometry.layout.indices(ALL.split(","))
    poses, differences = _finite_differences(geometry, data, indices)
    return geometry, data, poses, indices, differences


@pytest.mark.parametrize("free", list(SETS))
def test_implicit_matrix_matches_finite_differences_through_fk(linearization, free):
    geometry, data, poses, indices, differences = linearization
    chosen = geometry.layout.indices(free.split(","))
    residuals, matrix = calibration_matrix(geometry, poses, data, chosen)
    reference = differences[..., np.searchsorted(indices, chosen)]
    assert matrix.shape == (data.count, geometry.sensor_count, _count(geometry, free))
    assert _relative(matrix, reference) < 1e-6
    expected = evaluate(geometry, poses, data, jacobians=False).residuals[:, LIMBS:]
    np.testing.assert_allclose(residuals, expected)


def test_published_matrix_is_not_the_derivative(linearization):
    """Eq. 3.8's rotational columns about the sensor point spoil the joint columns; Eq. 3.6 has the
    wrong sign relative to the joint columns (which Eq. 3.10 gets right)."""
    geometry, data, poses, indices, differences = linearization
    groups = np.array(geometry.layout.groups)[indices]
    published = published_calibration_matrix(geometry, poses, data, indices[groups != "offsets"])
    reference = differences[..., groups != "offsets"]
    implicit = calibration_matrix(geometry, poses, data, indices)[1][..., groups != "offsets"]
    kept = groups[groups != "offsets"]
    assert _relative(implicit, reference) < 1e-6
    assert _relative(published, reference) > 1e-2
    joints = np.isin(kept, ["base", "platform"])
    assert _relative(published[..., joints], reference[..., joints]) > 1e-2      # Eq. 3.8
    assert _relative(-published[..., ~joints], reference[..., ~joints]) < 1e-6   # Eq. 3.6: sign


def test_published_joint_columns_are_right_when_the_sensor_points_sit_at_h(freehex):
    """With every s_j = 0, Eq. 3.8's (m_i - s_j) is Eq. 2.4's m_i: then B S^-1 M is the derivative,
    which pins the error of the joint columns on Eq. 3.8."""
    geometry = perturb(freehex, ALL, 5.0, rng=4)
    geometry = geometry.replace(sensor_platform_points=np.zeros_like(geometry.sensor_platform_points))
    data = simulate(geometry, paper_sequence(geometry)[::20])
    indices = geometry.layout.indices(["base", "platform"])
    poses, differences = _finite_differences(geometry, data, indices)
    published = published_calibration_matrix(geometry, poses, data, indices)
    assert _relative(published, differences) < 1e-6


def test_published_matrix_has_no_offset_columns(freehex):
    data = simulate(freehex, paper_sequence(freehex)[:3])
    with pytest.raises(UsageError, match="offsets"):
        published_calibration_matrix(freehex, data.true_poses, data, freehex.layout.indices(["offsets"]))


def _recovered_error(result, truth, free):
    geometry = result.geometry
    if "targets" in free:  # the set leaves both frames free: compare up to a rigid motion of each
        geometry = align_rigid(geometry, truth)
    return float(np.abs(pack(geometry) - pack(truth)).max())


@pytest.mark.parametrize("free", list(SETS))
def test_recovers_the_freehex_from_the_paper_start(freehex, freehex_start, freehex_paper_data, free):
    result = calibrate(freehex_start, freehex_paper_data, free=free, method="paper")
    assert result.converged, result.message
    assert len(result.parameter_names) == _count(freehex, free)
    assert _recovered_error(result, freehex, free) < 1e-6
    assert 1 <= result.iterations < 500
    assert result.extra["jacobian"].startswith("implicit")
    history = result.history
    assert len(history) == result.iterations + 1
    assert history[-1] < 1e-12 * history[0]
    # the backtracking keeps the cost from growing, up to rounding near zero
    assert np.all(np.diff(history) <= 1e-6 * freehex_paper_data.sensors.size)


def test_progress_counts_on_through_the_noise_re_fit(freehex, freehex_start):
    # 5 um encoders, 2 um ball-bars, nothing stated: one re-fit with the estimated sigmas after the first fit
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=0.005, noise_sensor=0.002, rng=1)
    seen = []
    result = calibrate(freehex_start, data, free="base,platform", method="paper",
                       progress=lambda iteration, cost: seen.append(iteration))
    assert "re-fit" in result.message
    assert seen == list(range(1, result.iterations + 1))  # not 1, 2, ..., then 1 again


@pytest.mark.parametrize("free", list(SETS))
def test_recovers_a_large_hexapod(large_hexapod, free):
    data = simulate(large_hexapod, random_poses(large_hexapod, 60, rng=1))
    start = perturb(large_hexapod, free, 5.0, rng=2)
    result = calibrate(start, data, free=free, method="paper")
    assert result.converged, result.message
    assert len(result.parameter_names) == _count(large_hexapod, free)
    assert _recovered_error(result, large_hexapod, free) < 1e-6


def test_missing_sensor_readings_are_left_out(freehex, freehex_start, freehex_paper_data, rng):
    sensors = freehex_paper_data.sensors.copy()
    sensors[rng.random(sensors.shape) < 0.1] = np.nan
    data = dataclasses.replace(freehex_paper_data, sensors=sensors)
    result = calibrate(freehex_start, data, free="base,platform", method="paper")
    assert result.converged, result.message
    assert _recovered_error(result, freehex, "base,platform") < 1e-6


def test_identical_limbs_make_fk_fail_cleanly_where_ml_converges(freehex, freehex_start, freehex_paper_data):
    """Limbs 1 and 2 start on top of each other (both joints coincide): S is singular at every pose."""
    base, platform = freehex_start.base_joints.copy(), freehex_start.platform_joints.copy()
    base[1], platform[1] = base[0], platform[0]
    start = freehex_start.replace(base_joints=base, platform_joints=platform)
    paper = calibrate(start, freehex_paper_data, free="base,platform", method="paper")
    assert not paper.converged
    assert paper.status == "fk-failed"
    count = freehex_paper_data.count
    assert f"forward kinematics failed for {count} of {count} poses" in paper.message
    assert "base joints of limbs 1 and 2 coincide" in paper.message
    assert paper.iterations == 0
    ml = calibrate(start, freehex_paper_data, free="base,platform", method="ml")
    assert ml.converged, ml.message
    assert _recovered_error(ml, freehex, "base,platform") < 1e-6


def test_two_coincident_base_joints_alone_do_not_stop_it(freehex, freehex_start, freehex_paper_data):
    """Unlike the paper's remark (Section 5), two base joints at one point leave S regular here."""
    base = freehex_start.base_joints.copy()
    base[1] = base[0]
    result = calibrate(freehex_start.replace(base_joints=base), freehex_paper_data, free="base", method="paper")
    assert result.converged, result.message
    assert _recovered_error(result, freehex, "base") < 1e-6


def test_the_cost_bound_on_trials_changes_nothing(freehex, freehex_paper_data, monkeypatch):
    """A far start whose trials are mostly rejected: the same fit with every trial's FK run to the end, its
    retries made (not skipped on the bound, nor FK given up while it runs, :class:`paper._CostTally`)."""
    from hexcal.calibration import paper

    monkeypatch.setattr(paper, "_FK_GIVE_UP", None)  # a far start's path depends on the poses FK gives up
    start = perturb(freehex, "base,platform", 200.0, rng=np.random.default_rng(2))
    bounded = calibrate(start, freehex_paper_data, free="base,platform", method="paper", max_iterations=40)
    point, skipped, abandoned = paper._point, [], []

    def unbounded(problem, parameters, warm, bound=None, watch=False):
        full = point(problem, parameters, warm)
        if bound is not None:
            trial = point(problem, parameters, warm, bound, watch)
            skipped.append(trial.solved.sum() < full.solved.sum())
            abandoned.append(trial.fk is None)
        return full

    monkeypatch.setattr(paper, "_point", unbounded)
    full = calibrate(start, freehex_paper_data, free="base,platform", method="paper", max_iterations=40)
    assert sum(skipped) > 10, "few trials rejected on the bound: the test does not test it"
    assert sum(abandoned) > 5, "few trials given up while FK ran: the test does not test it"
    assert (bounded.status, bounded.iterations) == (full.status, full.iterations)
    np.testing.assert_array_equal(pack(bounded.geometry), pack(full.geometry))
    np.testing.assert_array_equal(bounded.history, full.history)


@pytest.mark.parametrize("displacement", [0.0, 1.0])
def test_giving_up_stagnating_poses_leaves_near_fits_bit_for_bit(freehex, freehex_start, freehex_paper_data,
                                                                 monkeypatch, displacement):
    """From the paper's Table 2 start, or 1 mm off the truth, no pose is given up: the same fit without it."""
    from hexcal.calibration import paper

    start = freehex_start if displacement == 0 else perturb(freehex, "base,platform", displacement, rng=3)
    given = calibrate(start, freehex_paper_data, free="base,platform", method="paper")
    monkeypatch.setattr(paper, "_FK_GIVE_UP", None)
    plain = calibrate(start, freehex_paper_data, free="base,platform", method="paper")
    assert given.converged and (given.iterations, given.message.split(",")[:2]) == (
        plain.iterations, plain.message.split(",")[:2])
    np.testing.assert_array_equal(pack(given.geometry), pack(plain.geometry))
    np.testing.assert_array_equal(given.history, plain.history)


def test_trial_start_poses_are_the_fk_poses_to_first_order(freehex_start, freehex_paper_data, rng):
    """The start of a trial's FK (:meth:`paper._Point.predicted_poses`) against FK at the trial's parameters:
    its error falls with the square of the step (a quarter for half of it), far below how far the poses move."""
    from hexcal.calibration import paper

    free = freehex_start.layout.indices(["base", "platform"])
    problem = CalibrationProblem(freehex_start, freehex_paper_data, free, row_sigmas(freehex_start), method="paper")
    start = paper._point(problem, pack(freehex_start), np.zeros((freehex_paper_data.count, 6)))
    point = paper._linearized(problem, start, "implicit")
    direction = rng.normal(size=free.size)
    errors, moves = [], []
    for length in (2.0, 1.0):  # mm, every joint coordinate
        change = length * direction / np.abs(direction).max()
        parameters = point.parameters.copy()
        parameters[free] += change
        exact = forward_kinematics(problem.geometry(parameters), freehex_paper_data.encoders, point.poses)
        assert exact.all_converged
        errors.append(np.abs(point.predicted_poses(change) - exact.poses).max())
        moves.append(np.abs(point.poses - exact.poses).max())
    assert errors[0] < 0.02 * moves[0]
    assert 0.15 < errors[1] / errors[0] < 0.35


def test_a_far_start_gives_up_poses_and_fails_as_without(freehex, freehex_paper_data, monkeypatch):
    """200 mm off (the multistart's displacement), FK gives up poses in the trials; the fit still fails."""
    from hexcal.calibration import paper

    start = perturb(freehex, "base,platform", 200.0, rng=np.random.default_rng(2))
    forward, given_up = paper.forward_kinematics, []

    def counted(*args, **kwargs):
        result = forward(*args, **kwargs)
        given_up.append(int(np.sum((result.status == FKStatus.ITERATION_LIMIT)
                                   & (result.iterations < paper._FK_ITERATIONS))))
        return result

    monkeypatch.setattr(paper, "forward_kinematics", counted)
    given = calibrate(start, freehex_paper_data, free="base,platform", method="paper", max_iterations=40)
    assert sum(given_up) > 100, "few poses given up: the test does not test it"
    monkeypatch.setattr(paper, "_FK_GIVE_UP", None)
    plain = calibrate(start, freehex_paper_data, free="base,platform", method="paper", max_iterations=40)
    assert not given.converged and not plain.converged


def test_iteration_limit_and_progress(freehex, freehex_start, freehex_paper_data):
    calls = []
    result = calibrate(freehex_start, freehex_paper_data, free="base,platform", method="paper", max_iterations=2,
                       progress=lambda iteration, cost: calls.append((iteration, cost)))
    assert not result.converged
    assert result.status == "iteration-limit"
    assert result.iterations == 2
    assert [c[0] for c in calls] == [1, 2]
    np.testing.assert_allclose([c[1] for c in calls], result.history[1:])


@pytest.mark.parametrize("free", ["base", "base,platform"])
def test_published_jacobian_stalls_even_next_to_the_truth(freehex, freehex_paper_data, free):
    """Used as printed, the paper's C is not a descent direction: from a start 10 um off it stalls,
    where the true C converges in a few iterations."""
    start = perturb(freehex, free, 0.01, rng=1)
    indices = start.layout.indices(free.split(","))
    poses = forward_kinematics(start, freehex_paper_data.encoders, sequence=True).poses
    problem = CalibrationProblem(start, freehex_paper_data, indices, row_sigmas(start), method="paper",
                                 max_iterations=50)
    published = solve_paper(problem, start, poses, jacobian="published")
    assert published.extra["jacobian"].startswith("published")
    assert published.status == "stalled"
    assert "published calibration matrix is not the derivative" in published.message
    assert np.abs(published.parameters[indices] - pack(freehex)[indices]).max() > 1e-3
    implicit = solve_paper(problem, start, poses)
    assert implicit.status == "converged" and implicit.iterations <= 5
    assert np.abs(implicit.parameters[indices] - pack(freehex)[indices]).max() < 1e-6


def test_unknown_jacobian_is_refused(freehex, freehex_paper_data):
    indices = freehex.layout.indices(["base"])
    with pytest.raises(UsageError, match="jacobian"):
        solve_paper(CalibrationProblem(freehex, freehex_paper_data, indices, row_sigmas(freehex)), freehex,
                    freehex_paper_data.true_poses, jacobian="exact")


def test_paper_std_is_reported_when_identifiable_and_not_below_the_ml_bound(freehex, freehex_paper_data):
    result = calibrate(freehex, freehex_paper_data, free="base,platform", method="paper")
    paper_std = np.array([result.extra["paper_std"][n] for n in result.parameter_names])
    assert np.all(paper_std >= result.std * (1 - 1e-9))
    free_frames = calibrate(freehex, freehex_paper_data, free="base,platform,sensors,targets", method="paper")
    assert "paper_std" not in free_frames.extra
    assert free_frames.extra["paper_rank"] == 54 - 12


def test_paper_std_matches_monte_carlo(freehex):
    """Normalized errors of 40 noisy calibrations (1 um on encoders and ball-bars) have unit spread."""
    poses = paper_sequence(freehex)
    indices = freehex.layout.indices(["base"])
    errors, std = [], None
    for seed in range(40):
        data = simulate(freehex, poses, noise_encoder=0.001, noise_sensor=0.001, rng=seed)
        result = calibrate(freehex, data, free="base", method="paper")
        assert result.converged, result.message
        errors.append(result.parameters - pack(freehex)[indices])
        std = np.array([result.extra["paper_std"][n] for n in result.parameter_names])
    normalized = np.array(errors) / std
    assert 0.8 < float(np.std(normalized)) < 1.25
