"""Simulated imperfections that are not white noise: joint play under load, a smooth tracker bias."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hexcal.geometry import Tracker
from hexcal.kinematics import leg_lengths
from hexcal.rotation import split_pose
from hexcal.simulation import (
    leg_forces,
    random_poses,
    simulate,
    symmetric_hexapod,
    with_joint_play,
    with_tracker_bias,
)

CENTRE, FORCE = np.array([120.0, -60.0, 900.0]), np.array([0.4, 0.2, -1.0])


@pytest.fixture(scope="module")
def robot():
    return symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)


def test_leg_forces_balance_the_load_by_virtual_work(robot):
    """sum_i t_i dL_i = F . dc for any small motion of the platform (the legs' tensions do the work)."""
    rng = np.random.default_rng(1)
    poses = random_poses(robot, 5, rng=2)
    tensions = leg_forces(robot, poses, CENTRE, FORCE)
    for pose, tension in zip(poses, tensions, strict=True):
        step = 1e-6 * rng.normal(size=6)

        def centre(q):
            position, rotation = split_pose(q[None])
            return position[0] + rotation[0] @ CENTRE

        change = (leg_lengths(robot, (pose + step)[None]) - leg_lengths(robot, (pose - step)[None]))[0] / 2
        work = FORCE @ (centre(pose + step) - centre(pose - step)) / 2
        assert tension @ change == pytest.approx(work, rel=1e-5)


def test_joint_play_follows_the_force_and_repeats_at_a_pose(robot):
    poses = random_poses(robot, 40, rng=3)
    data = simulate(robot, np.concatenate([poses, poses]))
    played = with_joint_play(robot, data, 0.2, CENTRE, FORCE)
    longer = (data.encoders - played.encoders) * robot.encoder_scale  # what the legs exceed the encoders by
    forces = leg_forces(robot, data.true_poses, CENTRE, FORCE)
    assert np.all(np.sign(longer) == np.sign(forces)) and np.max(np.abs(longer)) <= 0.2
    assert np.max(np.abs(longer)) > 0.1 and len(np.unique(np.sign(longer))) == 2  # both signs occur
    np.testing.assert_array_equal(longer[:40], longer[40:])  # the same pose plays the same way


def test_tracker_bias_is_smooth_and_fixed_to_the_tracker(robot):
    mocap = Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0.02, -0.01, 0.5])
    geometry = robot.replace(trackers=(mocap,))
    data = simulate(geometry, random_poses(geometry, 30, rng=4))
    biased = with_tracker_bias(data, "mocap", 0.1, 400.0, np.radians(0.01))
    shift = biased.trackers["mocap"][:, :3] - data.trackers["mocap"][:, :3]
    expected = 0.1 * np.sin(2 * np.pi * data.trackers["mocap"][:, :3] / 400.0 + np.array([0.3, 1.9, 4.1]))
    np.testing.assert_allclose(shift, expected, atol=1e-12)
    turned = (Rotation.from_quat(data.trackers["mocap"][:, 3:]).inv()
              * Rotation.from_quat(biased.trackers["mocap"][:, 3:])).magnitude()
    assert 0 < np.max(turned) <= np.radians(0.01) * np.sqrt(3) + 1e-12
