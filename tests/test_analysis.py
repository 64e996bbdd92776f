"""Identifiability analysis: rank and frame directions, Fisher information, predicted std vs Monte Carlo."""

import re

import numpy as np
import pytest

from conftest import central_differences
from hexcal.analysis import analyze, frame_generators
from hexcal.calibration import calibrate
from hexcal.design import information_factors
from hexcal.errors import UsageError
from hexcal.geometry import Tracker, pack, unpack
from hexcal.measurements import Measurements
from hexcal.model.evaluation import column_map, evaluate, row_sigmas
from hexcal.model.frames import FrameFix, apply_convention, free_frames
from hexcal.model.schur import reduce_poses
from hexcal.simulation import paper_sequence, random_poses, simulate

FULL = "base,platform,offsets,sensors,targets"
FRAME_LABELS = {f"{side} frame {kind} {axis}" for side in ("base", "platform")
                for kind in ("translation along", "rotation about") for axis in "xyz"}


@pytest.fixture(scope="module")
def paper_poses(freehex):
    return paper_sequence(freehex)


def _weighted_information(geometry, poses, groups):
    """Reduced information of ``groups`` at ``poses`` through evaluate and reduce_poses."""
    data = simulate(geometry, poses)
    indices = geometry.layout.indices(groups)
    evaluation = evaluate(geometry, poses, data, column_map(geometry, indices))
    weights = 1.0 / row_sigmas(geometry)
    return reduce_poses(evaluation.pose_jacobian * weights[:, None],
                        evaluation.parameter_jacobian * weights[:, None]).information


def test_full_set_has_rank_48_and_twelve_frame_directions(freehex, paper_poses):
    analysis = analyze(freehex, paper_poses, FULL)
    assert len(analysis.parameters) == 60
    assert analysis.identifiable == 48
    assert len(analysis.unidentifiable) == 12
    assert {entry["label"] for entry in analysis.unidentifiable} == FRAME_LABELS
    assert [entry["frame"] for entry in analysis.unidentifiable].count("base") == 6
    assert analysis.undetermined == []  # the paper convention fixes all twelve
    assert len(analysis.held) == 12 and np.all(analysis.std[[analysis.parameters.index(n)
                                                             for n in analysis.held]] == 0)
    translation = next(e for e in analysis.unidentifiable if e["label"] == "base frame translation along x")
    assert all(p["parameter"].endswith("base.x") for p in translation["parameters"])
    assert analysis.verdict().startswith("48 of 60 identifiable (12 rigid motions of the base and platform frames")


def test_frame_directions_are_null_directions_of_the_information(freehex, paper_poses):
    information = _weighted_information(freehex, paper_poses, FULL)
    free = freehex.layout.indices(FULL.split(","))
    _, generators = frame_generators(freehex)
    scale = np.sqrt(np.diag(information))
    for generator in generators.T:
        scaled = generator[free] * scale
        assert np.linalg.norm(information @ generator[free]) / scale.max() < 1e-6 * np.linalg.norm(scaled)
    # the 12 generators span a 12-dimensional space: they are the whole null space
    assert np.linalg.matrix_rank(generators[free], tol=1e-9) == 12


def test_frame_generators_are_rigid_motions(freehex):
    labels, generators = frame_generators(freehex)
    layout = freehex.layout
    rotation_z = generators[:, labels.index("base frame rotation about z")]
    for i, (x, y, _) in enumerate(freehex.base_joints, start=1):
        assert rotation_z[layout.index(f"limb{i}.base.x")] == pytest.approx(-y, abs=1e-6)
        assert rotation_z[layout.index(f"limb{i}.base.y")] == pytest.approx(x, abs=1e-6)
        assert rotation_z[layout.index(f"limb{i}.platform.x")] == 0
    translation = generators[:, labels.index("platform frame translation along y")]
    moved = {layout.names[k] for k in np.flatnonzero(translation)}
    assert moved == {f"limb{i}.platform.y" for i in range(1, 7)} | {f"{s}.platform.y" for s in freehex.sensor_names}
    assert np.allclose(translation[translation != 0], 1.0)


def test_tracker_frames_and_tools_are_labelled_as_rigid_motions(large_hexapod):
    """A pose tracker whose angles lie outside the principal Euler branch (alpha beyond 90 degrees)."""
    tracker = Tracker("mocap", "pose", frame=[-160.0, -100.0, 120.0, 2.6, -0.4, 0.5],
                      tool=[-4.0, -68.0, 47.0, -2.4, -0.7, 0.1])
    robot = large_hexapod.without_sensors(trackers=(tracker,))
    poses = random_poses(robot, 60, rng=3)
    analysis = analyze(robot, poses, "base,platform,offsets,tracker-frames,tracker-tools")
    assert (analysis.identifiable, len(analysis.parameters)) == (42, 54)
    assert {entry["label"] for entry in analysis.unidentifiable} == FRAME_LABELS
    assert "tracker orientations 0.01 deg" in analysis.verdict()


def test_base_and_platform_are_identifiable(freehex, paper_poses):
    analysis = analyze(freehex, paper_poses, "base,platform")
    assert (analysis.identifiable, len(analysis.parameters)) == (36, 36)
    assert analysis.unidentifiable == [] and analysis.held == ()
    assert analysis.count_rule == {"rule": "n_r (n_p - 6) > 36", "n_r": 3, "n_p": 241, "value": 705,
                                   "holds": True}
    assert analysis.verdict().startswith("36 of 36 identifiable; worst joint")
    name, worst = analysis.worst_joint
    index = [analysis.parameters.index(f"{name}.{a}") for a in "xyz"]
    assert worst == pytest.approx(np.sqrt(np.sum(analysis.std[index] ** 2)))
    assert worst == max(analysis.joints.values()) and len(analysis.joints) == 12


def test_few_poses_break_the_count_rule(freehex):
    poses = random_poses(freehex, 12, rng=3, position_range=20.0, angle_range=0.1)
    analysis = analyze(freehex, poses, "base")
    assert analysis.count_rule["value"] == 18 and not analysis.count_rule["holds"]
    assert "count rule" in analysis.verdict()


def test_fisher_information_matches_finite_difference_schur_complement(freehex, rng):
    """Dense route: the stacked Jacobian [A P] by central differences, then the Schur complement."""
    poses = random_poses(freehex, 5, rng=rng, position_range=20.0, angle_range=0.1)
    groups = ("base", "platform")
    data = simulate(freehex, poses)
    weights = 1.0 / row_sigmas(freehex)
    start = pack(freehex, groups)

    def residuals(variables):
        geometry = unpack(freehex, variables[:start.size], groups)
        moved = variables[start.size:].reshape(poses.shape)
        return (evaluate(geometry, moved, data).residuals * weights).ravel()

    variables = np.concatenate([start, poses.ravel()])
    jacobian = central_differences(residuals, variables, 1e-4)
    parameters, pose_part = jacobian[:, :start.size], jacobian[:, start.size:]
    projector = pose_part @ np.linalg.solve(pose_part.T @ pose_part, pose_part.T)
    dense = parameters.T @ parameters - parameters.T @ projector @ parameters
    scale = np.linalg.norm(dense)
    analytic = _weighted_information(freehex, poses, groups)
    assert np.linalg.norm(analytic - dense) / scale < 1e-6
    factors = information_factors(freehex, poses, groups).information
    assert np.linalg.norm(factors - dense) / scale < 1e-6


def test_singular_values_and_indices_from_the_scaled_reduced_jacobian(freehex, paper_poses):
    analysis = analyze(freehex, paper_poses, "base,platform")
    stacked = information_factors(freehex, paper_poses, "base,platform").factors.reshape(-1, 36)
    scaled = stacked / np.linalg.norm(stacked, axis=0)
    singular = np.linalg.svd(scaled, compute_uv=False)
    assert np.allclose(analysis.singular_values, singular, rtol=1e-6, atol=1e-12)
    indices = analysis.observability
    assert indices["O2"] == pytest.approx(1 / analysis.condition_number)
    assert indices["O3"] == pytest.approx(singular[-1], rel=1e-6)
    assert indices["O4"] == pytest.approx(singular[-1] ** 2 / singular[0], rel=1e-6)
    assert indices["O1"] == pytest.approx(np.prod(singular ** (1 / 36)) / np.sqrt(241), rel=1e-6)


def test_correlations_are_the_strongest_pairs(freehex, paper_poses):
    analysis = analyze(freehex, paper_poses, "base,platform")
    pairs = analysis.correlations()
    assert len(pairs) == 10
    values = [abs(p["correlation"]) for p in pairs]
    assert values == sorted(values, reverse=True)
    std = analysis.std
    correlation = analysis.covariance / std[:, None] / std[None, :]
    off_diagonal = np.abs(correlation[np.triu_indices(36, k=1)])
    assert values[0] == pytest.approx(off_diagonal.max(), abs=1e-6)
    first = pairs[0]
    a, b = analysis.parameters.index(first["a"]), analysis.parameters.index(first["b"])
    assert first["correlation"] == pytest.approx(correlation[a, b], abs=1e-6)


def test_missing_readings_increase_the_predicted_std(freehex, paper_poses):
    full = simulate(freehex, paper_poses)
    sensors = full.sensors.copy()
    sensors[::2, 0] = np.nan
    partial = type(full)(encoders=full.encoders, sensors=sensors)
    complete = analyze(freehex, paper_poses, "base", data=full)
    reduced = analyze(freehex, paper_poses, "base", data=partial)
    assert np.all(reduced.std >= complete.std * (1 - 1e-9)) and np.any(reduced.std > 1.05 * complete.std)


def test_noise_levels_scale_the_std(freehex, paper_poses):
    one = analyze(freehex, paper_poses, "base")
    ten = analyze(freehex, paper_poses, "base", sigma_encoder=0.01, sigma_sensor=0.01)
    assert np.allclose(ten.std, 10 * one.std, rtol=1e-6)
    assert "at 10 µm noise" in ten.verdict()


def test_to_dict_keys(freehex, paper_poses):
    summary = analyze(freehex, paper_poses, "base,platform").to_dict()
    for key in ("parameters", "identifiable", "unidentifiable", "std", "singular_values", "condition_number",
                "observability", "count_rule", "correlations", "worst_joint_std", "verdict"):
        assert key in summary
    assert set(summary["std"]) == set(summary["parameters"])


def _monte_carlo(truth, poses, free, count, rng):
    """Empirical std of each free parameter's error over ``count`` noisy calibrations from the truth."""
    groups = free.split(",")
    fix = FrameFix(*free_frames(truth, groups), convention="paper", joints=(1, 2, 3))
    reference, _ = apply_convention(truth, None, fix)
    indices = truth.layout.indices(groups)
    errors = []
    for _ in range(count):
        data = simulate(truth, poses, noise_encoder=0.001, noise_sensor=0.001, rng=rng)
        result = calibrate(truth, data, free=free)
        assert result.converged
        errors.append(pack(result.geometry)[indices] - pack(reference)[indices])
    return np.std(errors, axis=0, ddof=1)


@pytest.mark.parametrize("free", ["base,platform", "base,platform,sensors,targets"])
def test_predicted_std_matches_monte_carlo_scatter(freehex, free):
    poses = paper_sequence(freehex, repeats=1)
    analysis = analyze(freehex, poses, free)
    empirical = _monte_carlo(freehex, poses, free, 40, np.random.default_rng(11))
    known = analysis.std > 0  # the held frame coordinates are exactly zero in both
    assert np.all(empirical[~known] < 1e-9)
    ratio = empirical[known] / analysis.std[known]
    assert 0.8 < np.median(ratio) < 1.2
    assert np.all((ratio > 0.5) & (ratio < 1.6))


def test_analyze_takes_measurements_as_calibrate_does(freehex):
    from hexcal.kinematics import forward_kinematics

    poses = paper_sequence(freehex, steps=5, repeats=1)
    data = simulate(freehex, poses, noise_encoder=1e-3, noise_sensor=1e-3, rng=4)
    sensors = np.array(data.sensors)
    sensors[7, 1] = np.nan
    data = Measurements(encoders=data.encoders, sensors=sensors)
    result = analyze(freehex, data, free=("base", "platform"))
    fk = forward_kinematics(freehex, data.encoders, sequence=True)
    expected = analyze(freehex, fk.poses, ("base", "platform"), data=data)
    np.testing.assert_allclose(result.covariance, expected.covariance, rtol=1e-9, atol=1e-15)
    assert result.poses == 61 and result.failed_poses == () and not result.planned


def test_analyze_names_the_bad_argument(freehex):
    poses = paper_sequence(freehex, steps=2, repeats=1)
    data = simulate(freehex, poses)
    cases = [
        (lambda: analyze("freehex.toml", poses, "base"), "geometry: expected a Geometry"),
        (lambda: analyze(freehex, "poses.csv", "base"), "poses: expected an array of shape (n, 6) or Measurements"),
        (lambda: analyze(freehex, data, "base", data=data), "poses: Measurements given both as poses and as data"),
        (lambda: analyze(freehex, poses, "base", data=[1, 2]), "data: expected Measurements"),
        (lambda: analyze(freehex, poses, "base", frame="mine"), "frame: expected one of paper, start"),
        (lambda: analyze(freehex, poses, "base", frame_joints=(1, 1, 2)), "frame joints: expected three different"),
    ]
    for call, message in cases:
        with pytest.raises(UsageError, match=re.escape(message)):
            call()
