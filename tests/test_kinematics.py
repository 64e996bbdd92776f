"""Inverse and forward kinematics, the Jacobians S and B, and the FK status."""

import numpy as np
import pytest

from conftest import central_differences
from hexcal.errors import UsageError
from hexcal.kinematics import (
    _LARGEST_MULTIPLIER,
    BATCHED_SOLVE,
    FKStatus,
    _damped_steps,
    _eliminate,
    _Factors,
    _LegEquations,
    _newton_steps,
    _pivot_order,
    encoder_readings,
    fitted_start,
    forward_kinematics,
    leg_jacobian,
    leg_lengths,
    paired_distances,
    point_distances,
    sensor_distances,
    sensor_jacobian,
)
from hexcal.simulation import perturb, random_poses, symmetric_hexapod


def random_geometries(freehex, large_hexapod, rng):
    """The two example robots and two random distortions of them (every point moved up to 20 %)."""
    return [freehex, large_hexapod,
            perturb(freehex, "base,platform,sensors,targets", 50.0, rng),
            perturb(large_hexapod, "base,platform,sensors,targets", 150.0, rng)]


@pytest.mark.parametrize(("jacobian", "distances"), [(leg_jacobian, leg_lengths),
                                                     (sensor_jacobian, sensor_distances)])
def test_jacobians_match_central_differences(freehex, large_hexapod, rng, jacobian, distances):
    for geometry in random_geometries(freehex, large_hexapod, rng):
        poses = random_poses(geometry, 20, rng, angle_range=np.radians(15.0))
        size = geometry.size
        step = np.array([1e-4 * size] * 3 + [1e-4] * 3)
        numeric = central_differences(lambda q, g=geometry: distances(g, q), poses, step)
        analytic = jacobian(geometry, poses)
        scale = np.array([1.0] * 3 + [size] * 3)  # compare angular columns in length per radian
        error = np.max(np.abs((analytic - numeric) / scale)) / np.max(np.abs(analytic / scale))
        assert error < 1e-6, f"{geometry.name}: relative error {error:.2e}"


def test_paired_distances_are_each_sets_distances_at_its_own_pose(freehex, rng):
    """Row i of :func:`paired_distances` against :func:`point_distances` of set i at pose i alone."""
    count = 5
    platform = freehex.platform_joints + rng.normal(scale=20.0, size=(count, 6, 3))
    base = freehex.base_joints + rng.normal(scale=20.0, size=(count, 6, 3))
    poses = random_poses(freehex, count, rng)
    distances, directions, jacobian, rotation = paired_distances(platform, base, poses, jacobian=True)
    assert distances.shape == (count, 6) and jacobian.shape == (count, 6, 6) and rotation.shape == (count, 3, 3)
    np.testing.assert_allclose(paired_distances(platform, base, poses), distances, rtol=0, atol=0)
    for i in range(count):
        alone = point_distances(platform[i], base[i], poses[i:i + 1], jacobian=True)
        for mine, reference in zip((distances, directions, jacobian, rotation), alone, strict=True):
            np.testing.assert_allclose(mine[i], reference[0], rtol=1e-12, atol=1e-12)


def test_single_pose_shapes(freehex):
    assert leg_lengths(freehex, np.zeros(6)).shape == (6,)
    assert leg_jacobian(freehex, np.zeros(6)).shape == (6, 6)
    assert sensor_jacobian(freehex, np.zeros((4, 6))).shape == (4, 3, 6)
    np.testing.assert_allclose(encoder_readings(freehex, np.zeros(6)), 30.0, atol=1e-6)


@pytest.mark.parametrize("robot", ["freehex", "large_hexapod", "large_metres"])
def test_fk_inverts_ik(request, rng, robot):
    if robot == "large_metres":
        geometry = symmetric_hexapod(0.6, 0.35, 0.8, sensors=6, units="m", stroke=0.3, rng=7)
    else:
        geometry = request.getfixturevalue(robot)
    poses = random_poses(geometry, 500, rng)
    result = forward_kinematics(geometry, encoder_readings(geometry, poses))
    assert result.all_converged, result.describe()
    assert result.describe() == "500 converged"
    np.testing.assert_allclose(result.poses, poses, rtol=0, atol=1e-9)
    assert np.max(result.residuals) < 1e-9 * geometry.size


def test_fk_with_encoder_scale(large_hexapod, rng):
    scale = np.array([0.5, 1.0, 2.0, 4.0, 0.25, 1.5])
    zero = encoder_readings(large_hexapod, np.zeros(6))
    geometry = large_hexapod.replace(encoder_scale=scale, offsets=large_hexapod.offsets + zero * (1 - scale))
    poses = random_poses(geometry, 50, rng)
    readings = encoder_readings(geometry, poses)
    np.testing.assert_allclose(geometry.offsets + scale * readings, leg_lengths(geometry, poses), atol=1e-9)
    np.testing.assert_allclose(forward_kinematics(geometry, readings).poses, poses, atol=1e-9)


def test_unreachable_lengths_give_the_least_squares_pose(freehex):
    # limb 1 50 mm longer than the others allow (all limbs +500 mm together is reachable: z ~ 507 mm)
    readings = encoder_readings(freehex, np.zeros(6)) + np.array([50.0, 0, 0, 0, 0, 0])
    result = forward_kinematics(freehex, readings, max_iterations=200)
    assert result.status[0] == FKStatus.UNREACHABLE
    pose = result.poses[0]
    assert np.all(np.isfinite(pose))
    residual = leg_lengths(freehex, pose) - (freehex.offsets + readings)
    assert result.residuals[0] == pytest.approx(np.max(np.abs(residual)))
    assert result.residuals[0] > 1.0
    jacobian = leg_jacobian(freehex, pose)
    gradient = jacobian.T @ residual
    # stationary: the gradient of the squared residual vanishes relative to its scale
    assert np.linalg.norm(gradient) < 1e-6 * np.linalg.norm(jacobian) * np.linalg.norm(residual)
    assert not result.all_converged


def test_grossly_unreachable_lengths_are_flagged_within_the_default_iterations(freehex):
    readings = encoder_readings(freehex, np.zeros(6)) + np.array([500.0, 0, 0, 0, 0, 0])
    assert forward_kinematics(freehex, readings).status[0] == FKStatus.UNREACHABLE


def test_all_limbs_500_mm_longer_is_reachable(freehex):
    readings = encoder_readings(freehex, np.zeros(6)) + 500.0
    result = forward_kinematics(freehex, readings)
    assert result.all_converged
    np.testing.assert_allclose(encoder_readings(freehex, result.poses[0]), readings, atol=1e-9)
    assert result.poses[0, 2] > 400.0


def test_coincident_joints_do_not_raise(freehex):
    base, platform = freehex.base_joints.copy(), freehex.platform_joints.copy()
    base[1], platform[1] = base[0], platform[0]
    geometry = freehex.replace(base_joints=base, platform_joints=platform)
    # limbs 1 and 2 are now one line: lengths differing by 5 mm cannot both be met
    readings = np.full(6, 30.0)
    readings[0] = (freehex.offsets[1] + 30.0 + 5.0) - freehex.offsets[0]
    result = forward_kinematics(geometry, readings)
    assert result.status[0] in (FKStatus.UNREACHABLE, FKStatus.SINGULAR)
    assert result.status[0] != FKStatus.CONVERGED
    if result.status[0] == FKStatus.SINGULAR:
        assert np.all(np.isnan(result.poses[0]))


def test_coincident_platform_joints_any_status_without_raising(freehex, rng):
    platform = freehex.platform_joints.copy()
    platform[1] = platform[0]
    geometry = freehex.replace(platform_joints=platform)
    readings = 30.0 + rng.uniform(-10, 10, size=(20, 6))
    result = forward_kinematics(geometry, readings)
    assert set(result.status.tolist()) <= {s.value for s in FKStatus}
    assert result.poses.shape == (20, 6)


def test_sequence_helps_a_pose_that_fails_from_the_zero_start(freehex):
    target = np.array([15.0, -12.0, 20.0, 0.25, -0.2, 0.5])
    path = np.linspace(0.0, 1.0, 30)[:, None] * target
    readings = encoder_readings(freehex, path)
    alone = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4)
    assert alone.status[-1] != FKStatus.CONVERGED
    assert alone.status[-1] == FKStatus.ITERATION_LIMIT
    chained = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4, sequence=True)
    assert chained.all_converged, chained.describe()
    np.testing.assert_allclose(chained.poses, path, atol=1e-9)


def test_retry_if_sees_the_first_attempt_and_decides_the_retries(freehex):
    target = np.array([15.0, -12.0, 20.0, 0.25, -0.2, 0.5])
    readings = encoder_readings(freehex, np.linspace(0.0, 1.0, 30)[:, None] * target)
    alone = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4)
    chained = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4, sequence=True)
    seen = []

    def decide(answer):
        def retry_if(first):
            seen.append(first)
            return answer
        return retry_if

    kept = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4, sequence=True, retry_if=decide(False))
    np.testing.assert_array_equal(kept.status, alone.status)
    np.testing.assert_array_equal(kept.poses, alone.poses)
    np.testing.assert_array_equal(seen[0].status, alone.status)
    retried = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=4, sequence=True,
                                 retry_if=decide(True))
    np.testing.assert_array_equal(retried.status, chained.status)
    np.testing.assert_array_equal(retried.poses, chained.poses)
    assert len(seen) == 2  # once per call: only before the first retry
    forward_kinematics(freehex, readings[:5], np.zeros(6), sequence=True, retry_if=decide(False))
    assert len(seen) == 2  # nothing failed: not asked


def test_iteration_limit_status(freehex):
    readings = encoder_readings(freehex, [20.0, 10.0, 10.0, 0.2, 0.1, 0.3])
    result = forward_kinematics(freehex, readings, max_iterations=1)
    assert result.status[0] == FKStatus.ITERATION_LIMIT
    assert result.iterations[0] == 1
    assert "iteration limit" in result.describe()


def test_fk_rejects_bad_input(freehex):
    with pytest.raises(ValueError, match=r"readings: expected shape \(n, 6\)"):
        forward_kinematics(freehex, np.zeros(5))
    with pytest.raises(ValueError, match="non-finite encoder reading in row 2"):
        forward_kinematics(freehex, [[30.0] * 6, [np.nan] * 6])
    with pytest.raises(ValueError, match="max_iterations"):
        forward_kinematics(freehex, [30.0] * 6, max_iterations=0)


def flat_robot():
    """A robot whose zero pose has its platform in the base plane (every leg horizontal: singular).

    It works 565 mm up, or 565 mm down, hanging (the same legs): its platform frame sits in the plane
    of its platform joints, not at the working height.
    """
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=3)
    drop = np.array([0.0, 0.0, 565.0])
    return upright.replace(platform_joints=upright.platform_joints - drop,
                           sensor_platform_points=upright.sensor_platform_points - drop)


def working_poses(rng, count, height):
    poses = np.zeros((count, 6))
    poses[:, :3] = rng.uniform(-30.0, 30.0, (count, 3)) + np.array([0.0, 0.0, height])
    poses[:, 3:] = rng.uniform(-np.radians(5.0), np.radians(5.0), (count, 3))
    return poses


def test_fk_of_a_robot_whose_zero_pose_is_singular_starts_where_the_legs_fit(rng):
    robot = flat_robot()
    assert np.linalg.cond(leg_jacobian(robot, np.zeros(6))) > 1e12  # the zero pose is singular
    poses = working_poses(rng, 50, 565.0)
    readings = encoder_readings(robot, poses)
    from_zero = forward_kinematics(robot, readings, np.zeros(6))
    assert np.all(from_zero.status == FKStatus.SINGULAR)  # what starting at the zero pose blindly says
    result = forward_kinematics(robot, readings)
    assert result.all_converged, result.describe()
    np.testing.assert_allclose(result.poses, poses, atol=1e-8)
    start = fitted_start(robot, readings)
    np.testing.assert_allclose(start[:, 2], poses[:, 2], atol=40.0)  # the height search, before Newton


def test_fitted_start_takes_the_candidate_that_fits_the_legs(rng):
    robot = flat_robot()
    hanging = working_poses(rng, 4, -565.0)
    readings = encoder_readings(robot, hanging)
    # the legs alone cannot tell a hanging platform from its mirror image above: the height is taken
    # on the platform's side at the zero pose (above, for joints in the base plane)...
    assert np.all(fitted_start(robot, readings)[:, 2] > 0)
    # ...unless a candidate, e.g. a tracker's reading, fits the legs better
    near = hanging + rng.uniform(-5.0, 5.0, hanging.shape) * [1, 1, 1, 0.01, 0.01, 0.01]
    np.testing.assert_array_equal(fitted_start(robot, readings, near), near)
    result = forward_kinematics(robot, readings, fitted_start(robot, readings, near))
    np.testing.assert_allclose(result.poses, hanging, atol=1e-8)


def test_fk_of_a_hanging_robot_whose_zero_pose_is_where_it_works(rng):
    # the platform joints 565 mm under the base at the zero pose (legs sloping down): the legs alone are
    # solved on that side, not at the mirror image above (where a platform normally is)
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=3)
    flip = np.array([1.0, 1.0, -1.0])
    hanging = upright.replace(platform_joints=upright.platform_joints * flip,
                              sensor_platform_points=upright.sensor_platform_points * flip)
    poses = working_poses(rng, 20, 0.0)
    result = forward_kinematics(hanging, encoder_readings(hanging, poses))
    assert result.all_converged, result.describe()
    np.testing.assert_allclose(result.poses, poses, atol=1e-8)


def test_fk_angles_are_wrapped_to_a_half_open_turn(freehex):
    # Newton turns the platform by more than two turns (beta -862.9 degrees) on the way to
    # these (reachable, far out) lengths; the angles come back in (-180, 180] degrees, same pose
    readings = np.array([-98.0, 62.0, 184.0, 166.0, -4.0, -51.0])
    result = forward_kinematics(freehex, readings)
    assert result.status[0] == FKStatus.CONVERGED
    angles = result.poses[0, 3:]
    assert np.all((angles > -np.pi) & (angles <= np.pi))
    assert abs(angles[2]) > np.radians(150)  # the case is the one that wrapped
    np.testing.assert_allclose(encoder_readings(freehex, result.poses[0]), readings, atol=1e-8)


def test_batched_newton_steps_match_lapack_where_the_shared_row_order_suits_and_where_not(freehex, rng):
    count = BATCHED_SOLVE + 60
    poses = random_poses(freehex, count, rng, angle_range=np.radians(15.0))
    equations = _LegEquations(freehex)
    _, parts = equations.residuals(np.ascontiguousarray(poses.T), np.zeros((6, count)))
    stacked = equations.jacobian(parts)  # leg Jacobians in twist coordinates, poses last
    residual = rng.normal(size=(6, count))
    order = _pivot_order(stacked[..., 0])
    # systems unlike the first: a near-zero first pivot in its row order (which then fails them)...
    stacked[order[0], 0, -20:-1] = 1e-9
    stacked[:, 0, -1] = 0.0  # ...and one exactly singular (a zero column): the pseudo-inverse step
    with np.errstate(all="ignore"):  # the singular system divides by zero
        _, multiplier = _eliminate(stacked[order], residual.copy())
    unsuited = multiplier[:-1] > _LARGEST_MULTIPLIER
    assert 0 < np.count_nonzero(unsuited) < count // 2
    steps = _newton_steps(stacked, residual)[0]
    blocks = np.moveaxis(stacked, -1, 0)
    expected = -np.linalg.solve(blocks[:-1], residual[:, :-1].T[..., None])[..., 0].T
    np.testing.assert_allclose(steps[:, :-1], expected, rtol=1e-9, atol=1e-12 * np.max(np.abs(expected)))
    np.testing.assert_allclose(steps[:, -1], -np.linalg.pinv(blocks[-1]) @ residual[:, -1], rtol=1e-9)


def test_the_factors_of_a_batched_step_solve_other_right_hand_sides(freehex, rng):
    count = BATCHED_SOLVE + 60
    poses = random_poses(freehex, count, rng, angle_range=np.radians(15.0))
    _, parts = _LegEquations(freehex).residuals(np.ascontiguousarray(poses.T), np.zeros((6, count)))
    stacked = _LegEquations.jacobian(parts)
    _, factors = _newton_steps(stacked, rng.normal(size=(6, count)))
    assert isinstance(factors, _Factors) and factors.valid.all()
    other = rng.normal(size=(6, count))
    expected = -np.linalg.solve(np.moveaxis(stacked, -1, 0), other.T[..., None])[..., 0].T
    np.testing.assert_allclose(factors.steps(other), expected, rtol=1e-9, atol=1e-12 * np.max(np.abs(expected)))
    assert _newton_steps(stacked[..., :50], other[:, :50])[1] is None  # LAPACK below the batched count


def test_a_large_batch_gives_the_poses_and_statuses_of_small_ones(freehex, rng):
    # a large batch goes on near the solution by chord steps (the factors of a Newton step before) and
    # skips the polish at rounding level; small batches take every step as a Newton step, by LAPACK
    count = 3 * BATCHED_SOLVE
    poses = random_poses(freehex, count, rng, angle_range=np.radians(10.0))
    readings = encoder_readings(freehex, poses)
    readings[::97, 0] += 60.0  # unreachable
    start = fitted_start(freehex, np.median(readings, axis=0))  # one start for all, as without ``initial``
    large = forward_kinematics(freehex, readings, start)
    small = [forward_kinematics(freehex, readings[k:k + 100], start) for k in range(0, count, 100)]
    small_poses = np.concatenate([part.poses for part in small])
    small_status = np.concatenate([part.status for part in small])
    solved = large.converged
    np.testing.assert_array_equal(small_status == FKStatus.CONVERGED, solved)
    # the unreachable: whether the least-squares pose is singular (condition above 1e12) is decided at
    # rounding level, in either batch
    assert set(large.status[~solved]) | set(small_status[~solved]) <= {FKStatus.UNREACHABLE, FKStatus.SINGULAR}
    assert np.count_nonzero(~solved) == len(readings[::97])
    np.testing.assert_allclose(large.poses[solved], small_poses[solved], rtol=0, atol=1e-11)
    np.testing.assert_allclose(large.poses[solved], poses[solved], rtol=0, atol=1e-9)
    assert np.max(large.residuals[solved]) < 1e-13 * freehex.size


@pytest.mark.parametrize("count", [50, 700])
def test_damped_steps_solve_the_damped_normal_equations(freehex, rng, count):
    poses = random_poses(freehex, count, rng, angle_range=np.radians(15.0))
    stacked = np.ascontiguousarray(np.moveaxis(leg_jacobian(freehex, poses), 0, -1))
    residual, damping = rng.normal(size=(6, count)), 10.0 ** rng.uniform(-6, 3, count)
    steps = _damped_steps(stacked, residual, damping)
    for k in range(0, count, 7):
        jacobian = stacked[..., k]
        normal = jacobian.T @ jacobian
        normal += damping[k] * np.diag(np.diag(normal))
        np.testing.assert_allclose(steps[:, k], -np.linalg.solve(normal, jacobian.T @ residual[:, k]), rtol=1e-8)


def test_without_least_squares_an_unreachable_pose_stops_where_it_is_found_so(freehex, rng):
    poses = random_poses(freehex, 30, rng, angle_range=np.radians(10.0))
    readings = encoder_readings(freehex, poses)
    readings[::3, 0] += 60.0  # every third pose: limb 1 60 mm longer than the others allow
    full = forward_kinematics(freehex, readings, max_iterations=200)
    cheap = forward_kinematics(freehex, readings, max_iterations=200, least_squares=False)
    unreachable = full.status == FKStatus.UNREACHABLE
    np.testing.assert_array_equal(unreachable, np.arange(30) % 3 == 0)
    np.testing.assert_array_equal(cheap.status, full.status)
    np.testing.assert_array_equal(cheap.poses[~unreachable], full.poses[~unreachable])
    assert np.all(cheap.iterations[unreachable] < full.iterations[unreachable])
    # the least-squares pose fits the lengths at least as well (sum of squares) as where the cheap run stopped
    def squares(result):
        errors = leg_lengths(freehex, result.poses[unreachable]) - (freehex.offsets + readings[unreachable])
        return np.sum(errors**2, axis=1)

    assert np.all(squares(full) <= squares(cheap) * (1 + 1e-12))


def test_on_solved_reports_converged_poses_as_they_leave_and_can_stop_the_solve(freehex, rng):
    truth = random_poses(freehex, 300, rng=rng)
    readings = encoder_readings(freehex, truth)
    readings[:3] += 400.0  # unreachable: never reported
    plain = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=30, least_squares=False)
    reported = []
    watched = forward_kinematics(freehex, readings, np.zeros(6), max_iterations=30, least_squares=False,
                                 on_solved=lambda rows, poses: reported.append((rows, poses)))
    np.testing.assert_array_equal(watched.poses, plain.poses)
    rows = np.concatenate([r for r, _ in reported])
    assert len(reported) > 1 and len(np.unique(rows)) == len(rows) > 250
    assert np.all(plain.converged[rows])
    np.testing.assert_array_equal(np.concatenate([p for _, p in reported]), plain.poses[rows])

    class Enough(Exception):
        pass

    def stop(rows, poses):
        raise Enough

    with pytest.raises(Enough):
        forward_kinematics(freehex, readings, np.zeros(6), on_solved=stop)


def test_give_up_stops_stagnating_poses_and_leaves_the_others_bit_for_bit(freehex, rng):
    poses = random_poses(freehex, 60, rng, angle_range=np.radians(10.0))
    readings = encoder_readings(freehex, poses)
    readings[::3, 0] += 60.0  # every third pose: limb 1 60 mm longer than the others allow
    start = poses + rng.normal(scale=[1.0, 1.0, 1.0, 0.01, 0.01, 0.01], size=poses.shape)
    plain = forward_kinematics(freehex, readings, start, max_iterations=20, least_squares=False)
    quick = forward_kinematics(freehex, readings, start, max_iterations=20, least_squares=False, give_up=3)
    bad = np.arange(60) % 3 == 0
    assert plain.converged[~bad].all() and not plain.converged[bad].any()
    # the poses whose leg errors cannot be met stop once a step fails to lower their cost, or at a check
    # (every 3 iterations) once their error is no longer halved, with the status of the iteration limit,
    # well before it or the unreachable test
    np.testing.assert_array_equal(quick.status[bad], FKStatus.ITERATION_LIMIT)
    assert np.all(quick.iterations[bad] < plain.iterations[bad])
    # those that converge (quadratically, from 1 mm off) are untouched
    np.testing.assert_array_equal(quick.status[~bad], plain.status[~bad])
    np.testing.assert_array_equal(quick.poses[~bad], plain.poses[~bad])
    np.testing.assert_array_equal(quick.iterations[~bad], plain.iterations[~bad])
    with pytest.raises(UsageError, match="give_up"):
        forward_kinematics(freehex, readings, start, give_up=0)


def test_give_up_stops_a_pose_at_its_first_failed_step(freehex, rng):
    """Without a check in reach (give_up beyond the iterations), a pose stops when a step fails far off."""
    poses = random_poses(freehex, 30, rng, angle_range=np.radians(10.0))
    readings = encoder_readings(freehex, poses)
    readings[::2, 0] += 60.0  # every other pose: limb 1 60 mm longer than the others allow
    bad = np.arange(30) % 2 == 0
    steps = []
    for limit in range(1, 21):  # the iteration at which each pose's cost first fails to fall, without giving up
        result = forward_kinematics(freehex, readings, poses, max_iterations=limit, least_squares=False)
        steps.append(np.sum((leg_lengths(freehex, result.poses) - freehex.offsets - readings) ** 2, axis=1))
    costs = np.array(steps)
    rejected = costs[1:] >= costs[:-1]  # no cost change: the step was rejected
    assert rejected[:, bad].any(axis=0).all()
    failed = np.argmax(rejected, axis=0) + 2
    quick = forward_kinematics(freehex, readings, poses, max_iterations=20, least_squares=False, give_up=100)
    np.testing.assert_array_equal(quick.status[bad], FKStatus.ITERATION_LIMIT)
    np.testing.assert_array_equal(quick.iterations[bad], failed[bad])
    np.testing.assert_array_equal(quick.poses[~bad], forward_kinematics(
        freehex, readings[~bad], poses[~bad], max_iterations=20, least_squares=False).poses)
