"""Frame changes: the readings cannot see them (the invariance the conventions rely on)."""

import numpy as np
import pytest

from hexcal.geometry import pack, unpack
from hexcal.kinematics import leg_lengths, sensor_distances
from hexcal.model.frames import (
    FrameFix,
    align_rigid,
    apply_base_transform,
    apply_convention,
    apply_platform_transform,
    convention_transform,
    fit_conditions,
    rigid_fit,
)
from hexcal.rotation import rotation_matrix
from hexcal.simulation import random_poses


def random_transform(rng, size):
    return np.concatenate([rng.uniform(-size, size, 3), rng.uniform(-np.pi, np.pi, 3) * [0.5, 0.45, 1.0]])


@pytest.fixture(params=["freehex", "large_hexapod"])
def robot(request):
    return request.getfixturevalue(request.param)


@pytest.mark.parametrize("apply", [apply_base_transform, apply_platform_transform])
def test_transforms_leave_every_reading_unchanged(robot, rng, apply):
    poses = random_poses(robot, 15, rng, angle_range=np.radians(10.0))
    for _ in range(3):
        moved, moved_poses = apply(robot, poses, random_transform(rng, robot.size))
        assert np.max(np.abs(pack(moved) - pack(robot))) > 0.1 * robot.size  # something really moved
        np.testing.assert_allclose(leg_lengths(moved, moved_poses), leg_lengths(robot, poses),
                                   rtol=0, atol=1e-9 * robot.size)
        np.testing.assert_allclose(sensor_distances(moved, moved_poses), sensor_distances(robot, poses),
                                   rtol=0, atol=1e-9 * robot.size)
        np.testing.assert_array_equal(moved.offsets, robot.offsets)


@pytest.mark.parametrize("joints", [(1, 2, 3), (2, 4, 6), (6, 1, 3)])
def test_paper_convention_zeroes_its_six_coordinates(robot, rng, joints):
    fix = FrameFix(base_free=True, platform_free=True, convention="paper", joints=joints)
    # start from an arbitrary frame: the convention must not depend on where the points were
    geometry, _ = apply_base_transform(robot, None, random_transform(rng, robot.size))
    geometry, _ = apply_platform_transform(geometry, None, random_transform(rng, robot.size))
    poses = random_poses(robot, 5, rng)
    base, platform = convention_transform(geometry, fix)
    assert base.shape == platform.shape == (6,)
    fixed, fixed_poses = apply_convention(geometry, poses, fix)
    values = pack(fixed)
    assert len(fix.held) == 12
    for name in fix.held:
        assert values[fixed.layout.index(name)] == 0.0, name
    _, b, c = (j - 1 for j in joints)
    assert fixed.base_joints[b, 0] > 0 and fixed.base_joints[c, 1] > 0  # X through F_b, F_c on +Y side
    assert fixed.platform_joints[b, 0] > 0 and fixed.platform_joints[c, 1] > 0
    # shape preserved, readings preserved
    for side in ("base_joints", "platform_joints"):
        before, after = getattr(geometry, side), getattr(fixed, side)
        np.testing.assert_allclose(np.linalg.norm(after[:, None] - after[None], axis=-1),
                                   np.linalg.norm(before[:, None] - before[None], axis=-1), atol=1e-9)
    np.testing.assert_allclose(sensor_distances(fixed, fixed_poses), sensor_distances(geometry, poses), atol=1e-9)


def test_convention_only_moves_free_frames(freehex, rng):
    fix = FrameFix(base_free=True, platform_free=False, convention="paper", joints=(1, 2, 3))
    base, platform = convention_transform(freehex, fix)
    assert platform is None and base is not None
    fixed, _ = apply_convention(freehex, None, fix)
    np.testing.assert_array_equal(fixed.platform_joints, freehex.platform_joints)
    assert fix.held == ("limb1.base.x", "limb1.base.y", "limb1.base.z", "limb2.base.y", "limb2.base.z",
                        "limb3.base.z")
    nothing = FrameFix(base_free=False, platform_free=False, convention="paper", joints=(1, 2, 3))
    assert convention_transform(freehex, nothing) == (None, None)


def test_start_convention_returns_to_the_start_frame(large_hexapod, rng):
    fix = FrameFix(base_free=True, platform_free=True, convention="start", joints=(1, 2, 3))
    moved, _ = apply_base_transform(large_hexapod, None, random_transform(rng, large_hexapod.size))
    moved, _ = apply_platform_transform(moved, None, random_transform(rng, large_hexapod.size))
    back, _ = apply_convention(moved, None, fix, start=large_hexapod)
    np.testing.assert_allclose(pack(back), pack(large_hexapod), atol=1e-9 * large_hexapod.size)


def test_align_rigid_recovers_a_known_motion(large_hexapod, rng):
    moved, _ = apply_base_transform(large_hexapod, None, random_transform(rng, large_hexapod.size))
    only_base = align_rigid(moved, large_hexapod, base=True, platform=False)
    np.testing.assert_allclose(pack(only_base), pack(large_hexapod), atol=1e-9 * large_hexapod.size)
    moved, _ = apply_platform_transform(moved, None, random_transform(rng, large_hexapod.size))
    both = align_rigid(moved, large_hexapod)
    np.testing.assert_allclose(pack(both), pack(large_hexapod), atol=1e-9 * large_hexapod.size)
    # without the platform alignment the platform stays where it was
    base_only = align_rigid(moved, large_hexapod, platform=False)
    assert np.max(np.abs(base_only.platform_joints - large_hexapod.platform_joints)) > 1.0


def test_rigid_fit_recovers_rotation_and_translation(rng):
    points = rng.normal(size=(8, 3)) * 100.0
    rotation = rotation_matrix(rng.uniform(-1.0, 1.0, 3))
    translation = rng.normal(size=3) * 50.0
    found_rotation, found_translation = rigid_fit(points, points @ rotation.T + translation)
    np.testing.assert_allclose(found_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(found_translation, translation, atol=1e-9)


def test_fit_conditions_hold_for_a_change_the_start_fit_leaves_in_place(freehex, rng):
    # a non-rigid change of the base points, minus its best rigid part, refits to the identity;
    # the rigid motions themselves do not meet the conditions
    fix = FrameFix(base_free=True, platform_free=False, convention="start", joints=(1, 2, 3))
    names = freehex.layout.names
    conditions = fit_conditions(freehex, fix, names)
    change = pack(freehex) * 0.0
    moved_names = [n for n in names if ".base." in n]
    change[[names.index(n) for n in moved_names]] = rng.normal(size=len(moved_names)) * 1e-4
    changed = unpack(freehex, pack(freehex) + change)
    refitted = align_rigid(changed, freehex, platform=False)
    residual_change = pack(refitted) - pack(freehex)
    # zero to first order (the change is 1e-4 mm, what remains of second order)
    np.testing.assert_allclose(conditions.T @ residual_change, 0.0, atol=1e-6 * np.linalg.norm(conditions.T @ change))
    assert np.linalg.matrix_rank(conditions.T @ conditions) == 6
    transform = random_transform(rng, 1e-6)
    rigid = pack(apply_base_transform(freehex, None, transform)[0]) - pack(freehex)
    assert np.linalg.norm(conditions.T @ rigid) > 1e-3 * np.linalg.norm(conditions.T @ conditions)


def test_start_frame_covariance_matches_the_spread_of_the_estimates():
    """Both frames free, ``frame="start"``: the reported std is the spread of fits from noisy data.

    Nothing is held and nothing is left undetermined: the rigid fit to the start fixes the 12
    directions. (The covariance used to be the pseudo-inverse, whose gauge is not the fit's: per
    parameter the spread was 0.3 to 2.9 times the reported std.)
    """
    from hexcal.analysis import analyze
    from hexcal.calibration import calibrate
    from hexcal.examples import example_geometry
    from hexcal.simulation import paper_sequence, simulate

    truth = example_geometry("reference")
    poses = paper_sequence(truth, steps=5, repeats=1)
    noise = np.random.default_rng(5)
    errors, stds = [], []
    for _ in range(20):
        data = simulate(truth, poses, noise_encoder=1e-4, noise_sensor=1e-4, rng=noise)
        result = calibrate(truth, data, free="base,platform,sensors,targets", frame="start",
                           sigma_encoder=1e-4, sigma_sensor=1e-4)
        assert result.converged and result.held == () and result.undetermined == []
        assert result.rank == 42 and np.all(result.std > 0)
        true_values = pack(truth)[[truth.layout.index(n) for n in result.parameter_names]]
        errors.append(result.parameters - true_values)
        stds.append(result.std)
    z = np.array(errors) / np.array(stds)
    assert 0.8 < float(np.std(z)) < 1.25
    per_parameter = np.std(z, axis=0)
    assert np.all((per_parameter > 0.55) & (per_parameter < 1.6)), per_parameter
    # the prediction before measuring agrees
    predicted = analyze(truth, poses, "base,platform,sensors,targets", 1e-4, 1e-4, frame="start")
    assert predicted.undetermined == [] and "fixed by the frame convention" in predicted.verdict()
    np.testing.assert_allclose(predicted.std, np.mean(stds, axis=0), rtol=0.05)
