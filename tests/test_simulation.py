"""Simulated robots, pose sequences, readings with noise, perturbed estimates."""

import numpy as np
import pytest

from hexcal.errors import UsageError
from hexcal.examples import example_geometry
from hexcal.kinematics import encoder_readings, forward_kinematics, leg_lengths, sensor_distances
from hexcal.simulation import (
    outside_strokes,
    paper_sequence,
    paper_sequence_readings,
    perturb,
    random_poses,
    simulate,
    symmetric_hexapod,
)


def test_example_geometries(freehex, freehex_start):
    assert freehex.sensor_names == ("bb1", "bb2", "bb3")
    assert freehex.base_joints[0, 0] == -120.47
    assert freehex_start.base_joints[0, 2] == 0.0
    np.testing.assert_array_equal(freehex.platform_joints, freehex_start.platform_joints)
    with pytest.raises(UsageError, match="expected one of reference, start, got 'table3'"):
        example_geometry("table3")


def test_paper_sequence_structure(freehex):
    readings = paper_sequence_readings(freehex)
    zero = encoder_readings(freehex, np.zeros(6))
    assert readings.shape == (241, 6)
    np.testing.assert_array_equal(readings[0], zero)
    moves = np.concatenate([np.arange(1, 11), -np.arange(1, 11)])
    for limb in range(6):
        block = readings[1 + 20 * limb: 21 + 20 * limb]
        np.testing.assert_allclose(block[:, limb] - zero[limb], moves, atol=1e-12)
        others = np.delete(block, limb, axis=1)
        np.testing.assert_array_equal(others, np.tile(np.delete(zero, limb), (20, 1)))
    np.testing.assert_array_equal(readings[121:241], readings[1:121])


def test_paper_sequence_options_and_scale(large_hexapod):
    scale = np.array([2.0, 1.0, 1.0, 1.0, 1.0, 0.5])
    geometry = large_hexapod.replace(encoder_scale=scale)
    readings = paper_sequence_readings(geometry, step=4.0, steps=3, repeats=3)
    assert readings.shape == (1 + 36 * 3, 6)
    zero = readings[0]
    np.testing.assert_allclose(readings[1:7, 0] - zero[0], [2, 4, 6, -2, -4, -6])
    np.testing.assert_allclose(readings[31:37, 5] - zero[5], [8, 16, 24, -8, -16, -24])
    with pytest.raises(UsageError, match="steps: expected an integer >= 1"):
        paper_sequence_readings(geometry, steps=0)
    with pytest.raises(UsageError, match="step: expected a positive finite number"):
        paper_sequence_readings(geometry, step=-1.0)


def test_paper_sequence_poses(freehex):
    poses = paper_sequence(freehex)
    assert poses.shape == (241, 6)
    np.testing.assert_allclose(poses[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(encoder_readings(freehex, poses), paper_sequence_readings(freehex), atol=1e-9)


def test_paper_sequence_warns_outside_strokes(freehex, caplog):
    paper_sequence_readings(freehex, step=4.0)
    assert "outside the strokes" in caplog.text


def test_paper_sequence_raises_when_fk_fails(freehex):
    with pytest.raises(UsageError, match="paper sequence: forward kinematics failed"):
        paper_sequence(freehex, step=100.0, steps=10)


@pytest.mark.parametrize("robot", ["freehex", "large_hexapod"])
def test_simulate_noise_free_gives_back_true_poses(request, rng, robot):
    geometry = request.getfixturevalue(robot)
    poses = random_poses(geometry, 200, rng)
    data = simulate(geometry, poses, labels=[f"p{k}" for k in range(200)])
    assert data.labels[3] == "p3"
    np.testing.assert_array_equal(data.true_poses, poses)
    np.testing.assert_allclose(data.sensors, sensor_distances(geometry, poses), atol=1e-12)
    result = forward_kinematics(geometry, data.encoders)
    assert result.all_converged
    np.testing.assert_allclose(result.poses, poses, atol=1e-9)


def test_noise_levels(freehex):
    geometry = freehex.replace(encoder_scale=np.full(6, 0.5))
    poses = np.zeros((4000, 6))
    clean = simulate(geometry, poses)
    noisy = simulate(geometry, poses, noise_encoder=0.01, noise_sensor=0.002, rng=5)
    encoder_error = (noisy.encoders - clean.encoders) * geometry.encoder_scale
    sensor_error = noisy.sensors - clean.sensors
    # 24000 / 12000 samples: the standard deviation is known to about 1 %
    assert np.std(encoder_error) == pytest.approx(0.01, rel=0.03)
    assert np.std(sensor_error) == pytest.approx(0.002, rel=0.03)
    assert abs(np.mean(encoder_error)) < 3 * 0.01 / np.sqrt(encoder_error.size)
    again = simulate(geometry, poses, noise_encoder=0.01, noise_sensor=0.002, rng=5)
    np.testing.assert_array_equal(again.encoders, noisy.encoders)


def test_simulate_rejects_bad_arguments(freehex):
    with pytest.raises(UsageError, match="noise_sensor: expected a non-negative"):
        simulate(freehex, np.zeros((1, 6)), noise_sensor=-1.0)
    with pytest.raises(UsageError, match="poses: expected finite values of shape"):
        simulate(freehex, np.zeros((1, 5)))


def test_random_poses_stay_within_strokes(freehex, rng):
    poses = random_poses(freehex, 500, rng, position_range=25.0, angle_range=np.radians(10.0))
    readings = encoder_readings(freehex, poses)
    assert poses.shape == (500, 6)
    assert np.all((readings >= 0.0) & (readings <= 60.0))
    assert not np.any(outside_strokes(freehex, readings))
    assert np.max(np.abs(poses[:, :3])) > 15.0  # the box is used, not only its centre
    assert np.all(np.abs(poses[:, 3:]) <= np.radians(10.0))


def test_random_poses_default_box_and_reproducibility(large_hexapod):
    poses = random_poses(large_hexapod, 300, rng=3)
    half = 0.05 * np.mean(leg_lengths(large_hexapod, np.zeros(6)))
    assert np.all(np.abs(poses[:, :3]) <= half)
    assert np.max(np.abs(poses[:, :3])) > 0.9 * half
    np.testing.assert_array_equal(poses, random_poses(large_hexapod, 300, rng=3))


def test_random_poses_give_up_when_strokes_are_too_tight(freehex):
    tight = freehex.replace(strokes=np.tile([29.9, 30.1], (6, 1)))
    with pytest.raises(UsageError, match=r"random poses: only \d+ of 10 poses drawn inside the strokes"):
        random_poses(tight, 10, rng=1, position_range=20.0, max_draws=5)


def test_symmetric_hexapod_layout():
    g = symmetric_hexapod(600.0, 350.0, 800.0, sensors=4, stroke=200.0)
    np.testing.assert_allclose(g.platform_joints[:, 2], 800.0)
    np.testing.assert_allclose(np.linalg.norm(g.base_joints[:, :2], axis=1), 600.0)
    np.testing.assert_allclose(encoder_readings(g, np.zeros(6)), 100.0, atol=1e-9)
    np.testing.assert_array_equal(g.strokes, np.tile([0.0, 200.0], (6, 1)))
    assert g.sensor_count == 4
    free = symmetric_hexapod(0.6, 0.35, 0.8, units="m")
    assert free.units == "m"
    np.testing.assert_allclose(encoder_readings(free, np.zeros(6)), 0.0, atol=1e-12)
    assert np.all(np.isnan(free.strokes))
    jittered = symmetric_hexapod(600.0, 350.0, 800.0, rng=1)
    moved = np.linalg.norm(jittered.base_joints - symmetric_hexapod(600.0, 350.0, 800.0).base_joints, axis=1)
    assert np.all(moved <= 7.0) and np.all(moved > 0)
    with pytest.raises(UsageError, match="height: expected a positive"):
        symmetric_hexapod(600.0, 350.0, -1.0)


def test_perturb_moves_only_the_given_groups(freehex):
    moved = perturb(freehex, "base,targets,offsets", 200.0, rng=2)
    distances = np.linalg.norm(moved.base_joints - freehex.base_joints, axis=1)
    assert np.all(distances <= 200.0) and np.all(distances > 0)
    assert np.all(np.linalg.norm(moved.sensor_base_points - freehex.sensor_base_points, axis=1) <= 200.0)
    assert np.all(np.abs(moved.offsets - freehex.offsets) <= 200.0)
    np.testing.assert_array_equal(moved.platform_joints, freehex.platform_joints)
    np.testing.assert_array_equal(moved.sensor_platform_points, freehex.sensor_platform_points)
    np.testing.assert_array_equal(moved.encoder_scale, freehex.encoder_scale)
    np.testing.assert_array_equal(perturb(freehex, "base,targets,offsets", 200.0, rng=2).base_joints,
                                  moved.base_joints)


def test_perturb_displacements_are_spread(freehex):
    rng = np.random.default_rng(9)
    shifts = np.concatenate([perturb(freehex, "platform", 1.0, rng).platform_joints - freehex.platform_joints
                             for _ in range(300)])
    lengths = np.linalg.norm(shifts, axis=1)
    assert np.mean(lengths) == pytest.approx(0.5, abs=0.03)  # length uniform in [0, 1]
    directions = shifts / lengths[:, None]
    np.testing.assert_allclose(np.mean(directions, axis=0), 0.0, atol=0.06)  # no preferred direction
