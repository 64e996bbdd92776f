"""The mirror twin of a distance-only set-up: same readings, other geometry; the start picks one."""

import numpy as np
import pytest

from hexcal.calibration.mirror import mirror_twin, nearer_twin
from hexcal.kinematics import encoder_readings, sensor_distances
from hexcal.simulation import paper_sequence, perturb


@pytest.fixture(scope="module")
def poses(freehex):
    return paper_sequence(freehex)


@pytest.mark.parametrize("free", ["base,platform", "base,platform,sensors,targets",
                                  "base,platform,offsets,sensors,targets"])
def test_twin_reproduces_every_reading_with_another_geometry(freehex, poses, free):
    twin, twin_poses = mirror_twin(freehex, poses, free)
    np.testing.assert_allclose(encoder_readings(twin, twin_poses), encoder_readings(freehex, poses), atol=1e-9)
    np.testing.assert_allclose(sensor_distances(twin, twin_poses), sensor_distances(freehex, poses), atol=1e-9)
    assert np.abs(twin.base_joints - freehex.base_joints).max() > 10.0


def test_twin_keeps_the_fixed_parameters(freehex, poses):
    twin, _ = mirror_twin(freehex, poses, "base,platform")
    np.testing.assert_allclose(twin.sensor_base_points, freehex.sensor_base_points, atol=1e-12)
    np.testing.assert_allclose(twin.sensor_platform_points, freehex.sensor_platform_points, atol=1e-12)
    np.testing.assert_array_equal(twin.offsets, freehex.offsets)


def test_no_twin_when_fixed_points_span_space(freehex, poses):
    # the base joints are fixed and not coplanar (their heights differ): no reflection keeps them
    assert mirror_twin(freehex, poses, "platform") is None


def test_nearer_twin_returns_the_image_on_the_start_side(freehex, poses):
    twin, twin_poses = mirror_twin(freehex, poses, "base,platform")
    start = perturb(freehex, "base,platform", 5.0, rng=3)
    chosen, chosen_poses, flipped = nearer_twin(start, twin, twin_poses, "base,platform")
    assert flipped
    np.testing.assert_allclose(chosen.base_joints, freehex.base_joints, atol=1e-9)
    np.testing.assert_allclose(chosen_poses, poses, atol=1e-9)
    _, _, flipped_again = nearer_twin(start, freehex, poses, "base,platform")
    assert not flipped_again
