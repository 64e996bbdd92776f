"""The maximum-likelihood calibration: noise-free recovery, rank, frames, robustness, status, summary.

Noise-free data of a known robot, a perturbed start, ``calibrate(method="ml")``: the result must be the
truth to 1e-6 mm (after a rigid alignment of the frames the free set leaves undetermined).
"""

import json
import logging

import numpy as np
import pytest

from hexcal import calibration
from hexcal.calibration import calibrate
from hexcal.calibration.ml import _converging, _refined_poses, loss_weights, refine_poses
from hexcal.errors import DataError
from hexcal.examples import example_geometry
from hexcal.executor import task_seeds
from hexcal.geometry import pack
from hexcal.kinematics import encoder_readings, sensor_distances
from hexcal.measurements import Measurements
from hexcal.model.evaluation import column_map, evaluate
from hexcal.model.frames import align_rigid, free_frames, rigid_fit
from hexcal.model.information import information_spectrum
from hexcal.model.uncertainty import covariance
from hexcal.rotation import angles_from_matrix, split_pose
from hexcal.simulation import paper_sequence, perturb, random_poses, simulate, symmetric_hexapod

# free set -> (number of parameters, rank) as functions of the number of sensors n_r
PARAMETER_SETS = {
    "base": (lambda n: 18, lambda n: 18),
    "base,platform": (lambda n: 36, lambda n: 36),
    "base,platform,sensors,targets": (lambda n: 36 + 6 * n, lambda n: 36 + 6 * n - 12),
    "base,platform,offsets,sensors,targets": (lambda n: 42 + 6 * n, lambda n: 42 + 6 * n - 12),
    "sensors,targets": (lambda n: 6 * n, lambda n: 6 * n),
    "offsets": (lambda n: 6, lambda n: 6),
    "base,platform,offsets,scale": (lambda n: 48, lambda n: 48),
}

MM = 1e-6  # the recovery tolerance, mm


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")  # repeated paper poses, FK failures of far starts


@pytest.fixture(scope="module")
def freehex_data(freehex, freehex_paper_data):
    return freehex, freehex_paper_data


def large_robot(units):
    """The 1 m-class hexapod with 6 sensors, in mm or metres, and 80 random poses of it."""
    factor = {"mm": 1.0, "m": 1e-3}[units]
    truth = symmetric_hexapod(600.0 * factor, 350.0 * factor, 800.0 * factor, sensors=6, units=units,
                              stroke=300.0 * factor, rng=7)
    return truth, simulate(truth, random_poses(truth, 80, rng=3))


def aligned_error(result, truth, free) -> float:
    """Largest parameter difference of a result to the truth, in mm, after aligning the free frames."""
    return geometry_error(result.geometry, truth, free)


def geometry_error(geometry, truth, free) -> float:
    """Largest parameter difference to the truth, in mm, after aligning the free frames."""
    base, platform = free_frames(truth, free)
    if base or platform:
        geometry = align_rigid(geometry, truth, base=base, platform=platform)
    return float(np.max(np.abs(pack(geometry) - pack(truth)))) * truth.millimetres_per_unit


def perturbed(geometry, groups, magnitude, rng):
    """``geometry`` with the length groups of ``groups`` moved up to ``magnitude``, encoder scales up to 2 %."""
    lengths = [g for g in groups if g != "scale"]
    if lengths:
        geometry = perturb(geometry, lengths, magnitude, rng)
    return perturb(geometry, "scale", 0.02, rng) if "scale" in groups else geometry


def freehex_start(truth, free, rng):
    """The paper's Table 2 start for the base joints, other free groups perturbed by up to 20 mm."""
    start = example_geometry("start") if "base" in free else truth
    return perturbed(start, [g for g in free.split(",") if g != "base"], 20.0, rng)


def check_recovery(result, truth, free):
    count, rank = PARAMETER_SETS[free]
    n_r = truth.sensor_count
    assert result.converged, result.message
    assert result.status == "converged"
    assert len(result.parameter_names) == count(n_r)
    assert result.rank == rank(n_r)
    assert len(result.unidentifiable) == count(n_r) - rank(n_r)
    assert result.undetermined == []
    error = aligned_error(result, truth, free)
    assert error < MM, f"{free}: largest error {error:.2e} mm"


@pytest.mark.parametrize("free", list(PARAMETER_SETS))
def test_noise_free_recovery_freehex(freehex_data, free, rng):
    truth, data = freehex_data
    start = freehex_start(truth, free, rng)
    result = calibrate(start, data, free=free, method="ml")
    check_recovery(result, truth, free)
    assert result.method == "ml"


@pytest.mark.parametrize("units", ["mm", "m"])
@pytest.mark.parametrize("free", list(PARAMETER_SETS))
def test_noise_free_recovery_large_hexapod(free, units, rng):
    truth, data = large_robot(units)
    magnitude = 20.0 / truth.millimetres_per_unit
    start = perturbed(truth, free.split(","), magnitude, rng)
    assert geometry_error(start, truth, free) > 1.0
    result = calibrate(start, data, free=free, method="ml")
    check_recovery(result, truth, free)
    assert result.geometry.units == units


def held_values(result):
    values = pack(result.geometry)
    return np.array([values[result.geometry.layout.index(n)] for n in result.held])


def test_paper_frame_convention_holds_six_coordinates_per_free_frame(freehex_data, rng):
    truth, data = freehex_data
    free = "base,platform,offsets,sensors,targets"
    start = freehex_start(truth, free, rng)
    result = calibrate(start, data, free=free)
    assert "Section 4" in result.frame and "F1" in result.frame and "M1" in result.frame
    assert result.held == tuple(f"limb{j}.{side}.{a}" for side in ("base", "platform")
                                for j, a in ((1, "x"), (1, "y"), (1, "z"), (2, "y"), (2, "z"), (3, "z")))
    np.testing.assert_array_equal(held_values(result), 0.0)
    std = result.std_by_name()
    assert all(std[name] == 0.0 for name in result.held)
    assert all(std[name] > 0.0 for name in result.parameter_names if name not in result.held)
    assert result.summary()["frame"] == result.frame

    other = calibrate(start, data, free=free, frame_joints=(2, 4, 6))
    assert other.converged
    assert other.held == tuple(f"limb{j}.{side}.{a}" for side in ("base", "platform")
                               for j, a in ((2, "x"), (2, "y"), (2, "z"), (4, "y"), (4, "z"), (6, "z")))
    np.testing.assert_array_equal(held_values(other), 0.0)
    assert "F2" in other.frame
    assert aligned_error(other, truth, free) < MM


def test_both_frames_free_on_the_large_hexapod(rng):
    truth, data = large_robot("mm")
    free = "base,platform,sensors,targets"
    result = calibrate(perturb(truth, free, 20.0, rng), data, free=free)
    assert len(result.held) == 12
    assert {n.split(".")[1] for n in result.held} == {"base", "platform"}
    np.testing.assert_array_equal(held_values(result), 0.0)
    assert "base frame" in result.frame and "platform frame" in result.frame


def test_no_frame_convention_when_the_frames_are_fixed(freehex_data, freehex_start):
    _, data = freehex_data
    result = calibrate(freehex_start, data, free="base,platform")
    assert result.held == ()
    assert "no frame convention" in result.frame


def test_start_frame_keeps_the_result_near_the_start(rng):
    truth, data = large_robot("mm")
    free = "base,platform,sensors,targets"
    start = perturb(truth, free, 20.0, rng)
    result = calibrate(start, data, free=free, frame="start")
    assert result.converged and result.held == ()
    assert "start estimate" in result.frame
    # the truth's shape, placed where it best fits the start
    expected = align_rigid(truth, start)
    assert np.max(np.abs(pack(result.geometry) - pack(expected))) < MM
    paper = calibrate(start, data, free=free, frame="paper")
    start_distance = np.linalg.norm(pack(result.geometry) - pack(start))
    assert start_distance < np.linalg.norm(pack(paper.geometry) - pack(start))


def far_starts(truth, count, rng):
    return [perturb(truth, "base,platform", 200.0, rng) for _ in range(count)]


def test_converges_from_starts_50_mm_off(freehex_data):
    # what holds today: every joint of the start moved by up to 50 mm (the 200 mm target is below)
    truth, data = freehex_data
    rng = np.random.default_rng(2025)
    for start in [perturb(truth, "base,platform", 50.0, rng) for _ in range(20)]:
        result = calibrate(start, data, free="base,platform")
        assert result.converged, result.message
        assert aligned_error(result, truth, "base,platform") < MM


@pytest.mark.slow  # about 20 s: every one of these starts takes the first-order start (calibration/first_order.py)
def test_converges_from_starts_200_mm_off_in_the_papers_budget(freehex_data):
    truth, data = freehex_data
    rng = np.random.default_rng(2024)
    iterations = []
    for start in far_starts(truth, 20, rng):
        result = calibrate(start, data, free="base,platform", max_iterations=100)
        assert result.converged, result.message
        assert aligned_error(result, truth, "base,platform") < MM
        iterations.append(result.iterations)
    # the paper's budget of 100 iterations holds over all the restarts of a calibration
    assert min(iterations) > 0 and max(iterations) <= 100, iterations


def test_a_fit_out_of_its_share_goes_on_while_it_converges():
    # within the noise, or at most 10 times RESTART_CHI2 and falling fourfold over the last 6 steps
    assert _converging([5.0] * 10, 0.9)
    assert _converging([4000.0, 3000.0, 2000.0, 1500.0, 1200.0, 1000.0, 990.0], 500.0)
    assert not _converging([4000.0, 3000.0, 2000.0, 1500.0, 1200.0, 1100.0, 1010.0], 500.0)  # 3.96 times
    assert not _converging([400.0, 1.0], 500.0)  # too few steps to tell
    assert not _converging([1e6, 1e5, 1e4, 1e3, 1e2, 10.0, 1.0], 2000.0)  # a wrong minimum's level


def test_far_starts_converging_out_of_their_share_are_not_left_for_other_starts(freehex_data, caplog):
    # this start's first first-order fit is at chi2/dof 1e-18 when its share (35 of 100) runs out: it
    # goes on (36 iterations in all) instead of waiting behind three other starts (73 in all before)
    truth, data = freehex_data
    start = far_starts(truth, 8, np.random.default_rng(11))[7]
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = calibrate(start, data, free="base,platform", max_iterations=100)
    assert result.converged and aligned_error(result, truth, "base,platform") < MM
    assert "out of its share but converging" in caplog.text and "trying another start" not in caplog.text
    assert result.iterations < 50, result.iterations


def test_a_far_start_leaves_its_wrong_minima_by_the_flattened_first_order_start(freehex_data, caplog):
    # both unflattened first-order starts of this start lead to wrong minima (chi2/dof in the
    # thousands, 171 mm off with them alone); the flattened one (joints pulled towards a plane per
    # body) leads to the truth in the paper's budget
    truth, data = freehex_data
    start = far_starts(truth, 16, np.random.default_rng(1))[15]
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = calibrate(start, data, free="base,platform", max_iterations=100)
    assert result.converged and aligned_error(result, truth, "base,platform") < MM
    assert "first order (pass 3)" in result.message
    assert result.iterations <= 100


def test_the_iteration_budget_counts_every_start(freehex_data):
    truth, data = freehex_data
    start = far_starts(truth, 1, np.random.default_rng(2024))[0]
    tried = []
    result = calibrate(start, data, free="base,platform", max_iterations=12,
                       progress=lambda iteration, cost: tried.append(iteration))
    assert not result.converged and result.status == "iteration-limit"
    assert result.iterations == len(tried) == 12
    assert tried == list(range(1, 13))  # progress counts over the starts too, not from 1 at each
    assert "over all starts" in result.message



def test_calibrate_runs_without_numpys_huge_page_advice_and_restores_it(freehex_data):
    """The advice costs a fresh process up to a second of page compaction at 24,100 poses (see
    calibration._without_huge_page_advice): off while the fit runs, the caller's setting again after."""
    switch = calibration._huge_page_advice()
    if switch is None:
        pytest.skip("this numpy has no huge-page advice switch")
    seen = []

    def progress(iteration, cost):
        current = switch(False)
        switch(current)
        seen.append(current)

    truth, data = freehex_data
    before = switch(True)
    try:
        calibrate(truth, data, free="base", progress=progress)
        after = switch(before)
    finally:
        switch(before)
    assert seen and not any(seen)
    assert after is True


def test_a_wrong_minimum_from_a_start_1000_mm_off_is_not_reported_converged(freehex):
    """Every joint up to 1,000 mm off (1 µm noise, nothing stated): the best of the restarts today ends
    245 mm off the truth, converged, its residuals 16 times the replicate scatter (the noise estimate, 8-10
    times that scatter, makes it look good): below the 30 that a fit from a near start may reach, above
    the 10 allowed from a start judged far off. Whatever a later change finds, a fit off the truth is not
    a success."""
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3,
                    rng=np.random.default_rng(0))
    result = calibrate(perturb(freehex, "base,platform", 1000.0, rng=3), data, free="base,platform")
    assert result.summary()["far_start"]
    error = np.abs(result.geometry.base_joints - freehex.base_joints).max()
    assert not (result.converged and error > 1.0), (error, result.message)


def test_restarts_stalling_near_one_wrong_minimum_are_not_reported_converged(freehex, caplog):
    # hexcal reproduce --seed 1, multistart start 38 (every joint up to 200 mm off, 1 um noise), at the
    # default budget: today every start of the restart list ends in a wrong minimum, three of them stalled
    # at chi2/dof 1.44e3-1.48e3 (two costs 7e-4 apart): not one minimum, so none is confirmed and the misfit
    # check is not bypassed. Whatever a later change finds, a fit off the truth is not a success.
    noise_seed, starts_seed, _, _ = task_seeds(1, 4)
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3,
                    rng=np.random.default_rng(noise_seed))
    start = perturb(freehex, "base,platform", 200.0, np.random.default_rng(task_seeds(starts_seed, 100)[38]))
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = calibrate(start, data, free="base,platform")
    at_truth = aligned_error(result, freehex, "base,platform") < 2.0  # 5 sigma of the Table 2 calibration
    assert result.converged == at_truth, result.message
    assert at_truth or not result.extra["minimum_confirmed"]
    assert at_truth or caplog.text.count("stalled, chi2/dof") >= 2  # the case a confirmation is about
    assert "the minimum of the first start again" not in caplog.text or at_truth

def mirror_through_targets(geometry, poses):
    """The mirror image of robot and poses through the plane of the three targets, as a geometry and poses.

    With three distance sensors the targets always span a plane. Reflecting the platform's motion through
    it keeps every target in place and every distance unchanged; the reflected sensor triangle is a proper
    rigid motion of the original one (a planar triangle and its mirror image are congruent), so the sensor
    points keep their platform coordinates, and the base and platform joints move to fixed new places.
    """
    targets = geometry.sensor_base_points
    normal = np.cross(targets[1] - targets[0], targets[2] - targets[0])
    normal /= np.linalg.norm(normal)

    def reflect(points):
        return points - 2 * ((points - targets[0]) @ normal)[..., None] * normal

    positions, rotations = split_pose(poses)
    mirrored_poses, platform = [], []
    for position, rotation in zip(positions, rotations, strict=True):
        new_rotation, new_position = rigid_fit(geometry.sensor_platform_points,
                                               reflect(position + geometry.sensor_platform_points @ rotation.T))
        mirrored_poses.append(np.concatenate([new_position, angles_from_matrix(new_rotation)]))
        platform.append((reflect(position + geometry.platform_joints @ rotation.T) - new_position) @ new_rotation)
    platform = np.array(platform)
    assert np.max(np.abs(platform - platform[0])) < 1e-9  # the reflected joints are fixed to the platform
    return geometry.replace(base_joints=reflect(geometry.base_joints), platform_joints=platform[0]), \
        np.array(mirrored_poses)


def test_three_sensor_mirror_is_an_exact_second_solution(freehex_data):
    """Why a far start can end elsewhere: base,platform with three sensors has two exact solutions.

    The mirror robot (platform below the targets' plane, joints up to ~180 mm away) explains noise-free
    data exactly, so a local solver whose start and poses are nearer to it can converge to it; telling
    the two apart needs a rule such as "the platform stays on the start's side of the base" (hexcal
    reports the twin on the start's side, :mod:`hexcal.calibration.mirror`).
    """
    truth, data = freehex_data
    mirror, mirror_poses = mirror_through_targets(truth, data.true_poses)
    assert np.max(np.abs(pack(mirror) - pack(truth))) > 100.0
    np.testing.assert_allclose(encoder_readings(mirror, mirror_poses), data.encoders, atol=1e-9)
    np.testing.assert_allclose(sensor_distances(mirror, mirror_poses), data.sensors, atol=1e-9)
    # the platform is on the other side of the targets' plane
    assert np.all(mirror_poses[:, 2] < -150.0) and np.all(np.abs(data.true_poses[:, 2]) < 20.0)


def coincident(geometry, side):
    joints = getattr(geometry, side).copy()
    joints[1] = joints[0]
    return geometry.replace(**{side: joints})


def test_start_with_two_coincident_base_joints(freehex_data, freehex_start):
    truth, data = freehex_data
    result = calibrate(coincident(freehex_start, "base_joints"), data, free="base,platform")
    assert result.converged, result.message
    assert aligned_error(result, truth, "base,platform") < MM


def test_start_with_two_coincident_platform_joints(freehex_data, freehex_start):
    truth, data = freehex_data
    result = calibrate(coincident(freehex_start, "platform_joints"), data, free="base,platform")
    assert result.converged, result.message
    assert aligned_error(result, truth, "base,platform") < MM


def test_missing_sensor_readings_still_recover(freehex_data, freehex_start, rng):
    truth, data = freehex_data
    sensors = np.array(data.sensors)
    sensors[rng.random(sensors.shape) < 0.1] = np.nan
    gappy = Measurements(encoders=data.encoders, sensors=sensors)
    result = calibrate(freehex_start, gappy, free="base,platform")
    check_recovery(result, truth, "base,platform")
    missing = np.isnan(sensors)
    sensor_columns = [k for k, kind in enumerate(result.row_kinds) if kind == "sensor"]
    np.testing.assert_array_equal(np.isnan(result.residuals[:, sensor_columns]), missing)
    assert result.residual_statistics()["bb1"]["count"] == int(np.sum(~missing[:, 0]))


SPEC_KEYS = {"converged": bool, "method": str, "free": list, "iterations": int, "parameters": int,
             "identifiable": int, "rms_residual": float, "max_residual": float, "seconds": float,
             "frame": str, "std": dict, "outliers": list}


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_reported_uncertainty_is_that_of_the_final_estimate(freehex, freehex_start, loss):
    """The result's rank and covariance equal those computed afresh at its geometry and poses.

    (The solver hands its last reduction to the result when it stopped where it stood.)
    """
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3,
                    rng=np.random.default_rng(8))
    result = calibrate(freehex_start, data, free="base,platform", loss=loss)
    assert result.converged and result.held == ()
    indices = freehex.layout.indices(["base", "platform"])
    evaluation = evaluate(result.geometry, result.poses, data, column_map(result.geometry, indices))
    row_weights = evaluation.valid / result.sigmas
    if loss == "huber":
        row_weights = row_weights * loss_weights(evaluation.residuals * row_weights, loss, 2.0)[0]
    fresh = information_spectrum(evaluation, row_weights)
    assert result.rank == fresh.rank == 36
    # the estimated sigmas rescale the solver's spectrum (exactly: 1 / sigma^2), where the fresh one is
    # formed at the rescaled weights: the two differ by rounding times the condition (~1e7), 2.5e-9 of
    # the largest entry here; the covariance at parameters 5e-5 mm off (the last step) differs by 5e-6 of it
    np.testing.assert_allclose(result.covariance, covariance(fresh), rtol=1e-6,
                               atol=1e-8 * np.abs(result.covariance).max())


@pytest.mark.parametrize("iterations", [1, 3])
def test_refined_poses_return_the_evaluation_at_their_poses(freehex, freehex_start, iterations):
    """Residuals and both Jacobians equal a fresh evaluation at the refined poses, also where some pose's
    step was refused (it keeps the evaluation at its old pose)."""
    poses = random_poses(freehex, 40, rng=5)
    data = simulate(freehex, poses, noise_encoder=1e-3, noise_sensor=1e-3, rng=6)
    columns = column_map(freehex_start, freehex_start.layout.indices(["base", "platform"]))
    weights = np.full((40, 9), 1e3)
    # the first five at their best already: their steps gain nothing (four of them are refused here)
    start = refine_poses(freehex_start, poses, data, weights, iterations=50)
    start[5:] += np.random.default_rng(7).normal(scale=0.2, size=start[5:].shape)
    refined, evaluation = _refined_poses(freehex_start, start, data, weights, iterations, None, columns)
    fresh = evaluate(freehex_start, refined, data, columns)
    np.testing.assert_allclose(evaluation.residuals, fresh.residuals, atol=1e-12)
    np.testing.assert_allclose(evaluation.pose_jacobian, fresh.pose_jacobian, atol=1e-12)
    np.testing.assert_allclose(evaluation.parameter_jacobian, fresh.parameter_jacobian, atol=1e-12)


def test_summary_has_every_spec_key(freehex_data, freehex_start):
    _, data = freehex_data
    # one gross sensor error, so that the outlier list is not empty
    sensors = np.array(data.sensors)
    sensors[17, 1] += 0.5
    result = calibrate(freehex_start, Measurements(encoders=data.encoders, sensors=sensors, labels=data.labels),
                       free="base")
    summary = json.loads(json.dumps(result.summary()))  # JSON-ready
    for key, kind in SPEC_KEYS.items():
        assert isinstance(summary[key], kind), key
    assert summary["converged"] is True and summary["method"] == "ml"
    assert summary["free"] == ["base"] and summary["parameters"] == 18 and summary["identifiable"] == 18
    assert summary["iterations"] == result.iterations > 0
    assert set(summary["std"]) == set(result.parameter_names)
    assert all(isinstance(v, float) and v > 0 for v in summary["std"].values())
    assert 0 < summary["rms_residual"] <= summary["max_residual"]
    worst = max(summary["outliers"], key=lambda o: abs(o["normalized"]))
    assert worst["pose"] == "18" and worst["sensor"] == "bb2" and isinstance(worst["residual"], float)
    assert len(summary["cost_history"]) == result.iterations + 1


def test_iteration_limit_is_a_status(freehex_data, freehex_start):
    _, data = freehex_data
    result = calibrate(freehex_start, data, free="base,platform", max_iterations=2)
    assert result.converged is False
    assert result.status == "iteration-limit"
    assert "2" in result.message and "limit" in result.message
    assert result.iterations == 2
    assert result.summary()["converged"] is False


def test_too_few_poses_is_a_data_error(freehex_data, freehex_start):
    _, data = freehex_data
    few = data.subset(np.arange(3))
    with pytest.raises(DataError, match="too few readings") as error:
        calibrate(freehex_start, few, free="base,platform")
    message = str(error.value)
    assert "36 parameters" in message and "3 poses" in message
    assert "27" in message and "54" in message  # 18 encoder + 9 sensor equations for 36 + 18 unknowns
