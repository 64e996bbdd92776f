"""Tracker residuals and Jacobians (vs central differences), simulation, and recovery with trackers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import central_differences
from hexcal import calibrate
from hexcal.calibration.ml import initial_poses
from hexcal.geometry import Tracker, pack, unpack
from hexcal.measurements import Measurements
from hexcal.model.evaluation import RowLayout, column_map, evaluate
from hexcal.model.frames import align_rigid
from hexcal.model.trackers import pose_tracker_readings, tracked_poses, tracker_readings
from hexcal.rotation import inverse_right_jacobian, rotation_matrix
from hexcal.simulation import perturb, random_poses, simulate, symmetric_hexapod


def random_frame(rng, position=200.0, angle=np.pi):
    return np.concatenate([rng.uniform(-position, position, 3), rng.uniform(-angle, angle, 3)])


def with_trackers(geometry, rng, sensors=True, kinds=("pose", "point")):
    """``geometry`` with a pose tracker "mocap" and/or a point tracker "lt" at random frames."""
    trackers = {"pose": Tracker("mocap", "pose", random_frame(rng), random_frame(rng, 100.0)),
                "point": Tracker("lt", "point", random_frame(rng), rng.uniform(-100, 100, 3))}
    changes = {"trackers": tuple(trackers[kind] for kind in kinds)}
    return geometry.replace(**changes) if sensors else geometry.without_sensors(**changes)


def assert_recovered(result, truth, groups, tolerance=1e-6):
    """Free parameters equal the truth's: lengths to ``tolerance``, tracker angles as rotations."""
    layout = truth.layout
    index = layout.indices(groups)
    angular = np.array([layout.names[k].rsplit(".", 1)[1] in ("alpha", "beta", "gamma") for k in index])
    difference = pack(result)[index] - pack(truth)[index]
    assert np.abs(difference[~angular]).max(initial=0.0) < tolerance
    for found, true in zip(result.trackers, truth.trackers, strict=True):
        assert np.abs(rotation_matrix(found.frame[3:]) - rotation_matrix(true.frame[3:])).max() < tolerance
        if true.kind == "pose":
            assert np.abs(rotation_matrix(found.tool[3:]) - rotation_matrix(true.tool[3:])).max() < tolerance


def turned_readings(data, rng, degrees):
    """``data`` with each pose tracker's orientation turned by ``degrees`` about a random axis."""
    trackers = dict(data.trackers)
    values = trackers["mocap"].copy()
    axes = rng.normal(size=(data.count, 3))
    axes *= np.radians(degrees) / np.linalg.norm(axes, axis=1, keepdims=True)
    values[:, 3:] = (Rotation.from_quat(values[:, 3:]) * Rotation.from_rotvec(axes)).as_quat()
    trackers["mocap"] = values
    return Measurements(encoders=data.encoders, sensors=data.sensors, trackers=trackers)


def test_inverse_right_jacobian_inverts_the_right_jacobian(rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    # 0.9e-4 and 1e-6 use the series branch
    for phi in (rng.normal(size=3) * 1.2, 2.5 * axis, 1e-3 * axis, 0.9e-4 * axis, 1e-6 * axis, np.zeros(3)):
        theta = np.linalg.norm(phi)
        k = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
        if theta > 0:
            first = 2 * np.sin(theta / 2) ** 2 / theta**2  # (1 - cos) / theta^2 without cancellation
            right = np.eye(3) - first * k + (theta - np.sin(theta)) / theta**3 * k @ k
        else:
            right = np.eye(3)
        assert np.allclose(inverse_right_jacobian(phi) @ right, np.eye(3), rtol=0, atol=1e-14)


def test_readings_are_predicted_exactly(freehex, rng):
    geometry = with_trackers(freehex, rng)
    poses = random_poses(geometry, 20, rng=rng)
    data = simulate(geometry, poses)
    evaluation = evaluate(geometry, poses, data, jacobians=False)
    assert np.abs(evaluation.residuals).max() < 1e-9
    # the point tracker reads the point independently computed
    lt = geometry.trackers[1]
    position, rotation = poses[:, :3], Rotation.from_euler("zxy", poses[:, [5, 3, 4]])
    frame_rotation = Rotation.from_euler("zxy", lt.frame[[5, 3, 4]])
    expected = frame_rotation.inv().apply(position + rotation.apply(np.array(lt.tool)) - lt.frame[:3])
    assert np.allclose(data.trackers["lt"], expected, atol=1e-9)


@pytest.mark.parametrize("degrees", [0.0, 3.0, 40.0])
def test_jacobians_match_central_differences(freehex, rng, degrees):
    geometry = with_trackers(freehex, rng)
    poses = random_poses(geometry, 6, rng=rng)
    data = turned_readings(simulate(geometry, poses, noise_tracker=(1.0, 0.0), rng=rng), rng, degrees)
    layout = RowLayout.of(geometry)
    tracker_rows = np.array([k for k, kind in enumerate(layout.kinds) if kind.startswith("tracker")])
    free = geometry.layout.indices(["tracker-frames", "tracker-tools"])
    evaluation = evaluate(geometry, poses, data, column_map(geometry, free))
    if degrees:
        assert np.degrees(np.abs(evaluation.residuals[:, -3:]).max()) > 0.5 * degrees
    def tracker_residuals(moved_geometry, moved_poses):
        return evaluate(moved_geometry, moved_poses, data, jacobians=False).residuals[:, tracker_rows]

    by_pose = central_differences(lambda moved: tracker_residuals(geometry, moved), poses, 1e-6)
    by_parameter = central_differences(lambda values: tracker_residuals(unpack(geometry, values), poses),
                                       pack(geometry), 1e-6, free)
    pose_names = [f"pose coordinate {k}" for k in range(6)]
    parameter_names = [geometry.layout.names[index] for index in free]
    for analytic, numeric, names in [(evaluation.pose_jacobian[:, tracker_rows], by_pose, pose_names),
                                     (evaluation.parameter_jacobian[:, tracker_rows], by_parameter, parameter_names)]:
        error = np.abs(analytic - numeric).max(axis=(0, 1))
        wrong = error >= 1e-6 * np.maximum(1.0, np.abs(numeric).max(axis=(0, 1)))
        assert not wrong.any(), [name for name, bad in zip(names, wrong, strict=True) if bad]


def test_missing_readings_give_invalid_zero_rows(freehex, rng):
    geometry = with_trackers(freehex, rng)
    poses = random_poses(geometry, 5, rng=rng)
    data = simulate(geometry, poses, noise_tracker=(0.1, 0.01), rng=rng)
    trackers = {name: values.copy() for name, values in data.trackers.items()}
    trackers["mocap"][1] = np.nan
    trackers.pop("lt")
    data = Measurements(encoders=data.encoders, sensors=data.sensors, trackers=trackers)
    evaluation = evaluate(geometry, poses, data, column_map(geometry, np.arange(len(geometry.layout))))
    names = RowLayout.of(geometry).names
    mocap = [names.index(f"mocap.{a}") for a in ("x", "y", "z", "rx", "ry", "rz")]
    lt = [names.index(f"lt.{a}") for a in "xyz"]
    assert not evaluation.valid[1, mocap].any() and evaluation.valid[[0, 2, 3, 4]][:, mocap].all()
    assert not evaluation.valid[:, lt].any()
    for rows in (np.ix_([1], mocap), np.ix_(range(5), lt)):
        assert np.all(evaluation.residuals[rows] == 0)
        assert np.all(evaluation.pose_jacobian[rows] == 0)
        assert np.all(evaluation.parameter_jacobian[rows] == 0)


def test_simulated_noise_has_the_requested_spread(freehex, rng):
    geometry = with_trackers(freehex, rng)
    poses = random_poses(geometry, 2000, rng=rng)
    clean, noisy = simulate(geometry, poses), simulate(geometry, poses, noise_tracker=(0.2, 0.01), rng=rng)
    position = noisy.trackers["lt"] - clean.trackers["lt"]
    turn = (Rotation.from_quat(clean.trackers["mocap"][:, 3:]).inv()
            * Rotation.from_quat(noisy.trackers["mocap"][:, 3:])).as_rotvec()
    assert np.std(position) == pytest.approx(0.2, rel=0.05)
    assert np.std(turn) == pytest.approx(0.01, rel=0.05)
    assert np.all(noisy.trackers["mocap"][:, 6] >= 0)
    assert tracker_readings(geometry, poses)["mocap"].shape == (2000, 7)


def test_recovery_with_a_pose_tracker(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    poses = random_poses(truth, 60, rng=rng)
    data = simulate(truth, poses)
    free = ("base", "platform", "offsets")
    start = perturb(truth, free, 20.0, rng=rng)
    result = calibrate(start, data, free=free)
    assert result.converged
    assert result.rank == len(result.parameter_names) == 42
    assert result.held == ()
    assert_recovered(result.geometry, truth, free)


@pytest.mark.parametrize("kind", ["pose", "point"])
@pytest.mark.parametrize("groups, deficit", [
    (("base", "offsets", "tracker-frames"), 6),
    (("platform", "offsets", "tracker-tools"), 6),
    (("base", "platform", "offsets", "tracker-frames", "tracker-tools"), 12),
])
def test_frames_the_data_cannot_see(large_hexapod, rng, kind, groups, deficit):
    """A tracker frame free with the base joints, or its tool/point with the platform joints."""
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=(kind,))
    poses = random_poses(truth, 40, rng=rng)
    data = simulate(truth, poses)
    start = perturb(truth, groups, 10.0, rng=rng, angle_magnitude=np.radians(3))
    result = calibrate(start, data, free=groups)
    assert result.converged
    assert len(result.parameter_names) - result.rank == deficit
    assert len(result.held) == deficit and not result.undetermined
    for name in result.held:
        assert pack(result.geometry)[result.geometry.layout.index(name)] == pytest.approx(0.0, abs=1e-9)
    aligned = align_rigid(result.geometry, truth, base="base" in groups, platform="platform" in groups)
    assert_recovered(aligned, truth, groups)


def test_recovery_with_a_point_tracker(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("point",))
    poses = random_poses(truth, 60, rng=rng)
    data = simulate(truth, poses)
    free = ("base", "offsets", "tracker-tools")
    start = perturb(truth, free, 20.0, rng=rng)
    result = calibrate(start, data, free=free)
    assert result.converged
    assert result.rank == len(result.parameter_names) == 27
    assert_recovered(result.geometry, truth, free)


def test_a_point_tracker_alone_cannot_orient_the_platform_frame(large_hexapod, rng):
    """Platform joints free, the point fixed: turning the platform frame about the point is invisible."""
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("point",))
    data = simulate(truth, random_poses(truth, 40, rng=rng))
    result = calibrate(perturb(truth, "platform", 5.0, rng=rng), data, free="platform")
    assert result.converged
    assert len(result.parameter_names) - result.rank == 3
    assert len(result.undetermined) == 3 and result.held == ()


def revolution_hexapod(geometry, rng):
    """``geometry`` with encoders in revolutions (about 70 mm each) and a pose tracker for the base frame."""
    scale = 70.0 + rng.uniform(-1.5, 1.5, 6)
    tool = [5.0, -12.0, 820.0, 0.02, -0.01, 0.5]
    return geometry.without_sensors(encoder_scale=scale, strokes=geometry.strokes / scale[:, None],
                                    trackers=(Tracker("mocap", "pose", np.zeros(6), tool),))


def test_recovery_with_scale_free(large_hexapod, rng):
    """Encoder scales and offsets together (the strokes vary), the 48 parameters of a motion-capture job."""
    truth = revolution_hexapod(large_hexapod, rng)
    poses = random_poses(truth, 80, rng=rng, position_range=60.0, angle_range=np.radians(8))
    data = simulate(truth, poses)
    free = ("base", "platform", "offsets", "scale")
    start = perturb(perturb(truth, free[:3], 40.0, rng=rng), "scale", 2.0, rng=rng)
    result = calibrate(start, data, free=free)
    assert result.converged
    assert result.rank == len(result.parameter_names) == 48
    assert_recovered(result.geometry, truth, free)
    assert np.abs(result.geometry.encoder_scale - truth.encoder_scale).max() < 1e-8


def test_tracked_poses_invert_the_readings(freehex, rng):
    geometry = with_trackers(freehex, rng)
    poses = random_poses(geometry, 12, rng)
    data = simulate(geometry, poses)
    np.testing.assert_allclose(tracked_poses(geometry, data), poses, atol=1e-9)
    readings = data.trackers["mocap"].copy()
    readings[3] = np.nan
    missing = Measurements(data.encoders, data.sensors, {"mocap": readings})
    assert np.all(np.isnan(tracked_poses(geometry, missing)[3]))


def test_a_row_takes_the_next_pose_tracker_that_read_it(freehex, rng):
    """Only pose trackers with readings count, in order: a row the first missed comes from the second."""
    geometry = with_trackers(freehex, rng)
    geometry = geometry.replace(trackers=(*geometry.trackers, Tracker("cam", "pose", random_frame(rng),
                                                                      random_frame(rng, 100.0))))
    poses = random_poses(geometry, 6, rng)
    data = simulate(geometry, poses)
    first = data.trackers["mocap"].copy()
    first[3] = np.nan
    both = Measurements(data.encoders, data.sensors, {**data.trackers, "mocap": first})
    assert [t.name for t, _ in pose_tracker_readings(geometry, both)] == ["mocap", "cam"]
    np.testing.assert_allclose(tracked_poses(geometry, both), poses, atol=1e-9)
    without = Measurements(data.encoders, data.sensors, {"lt": data.trackers["lt"], "cam": data.trackers["cam"]})
    assert [t.name for t, _ in pose_tracker_readings(geometry, without)] == ["cam"]


def test_initial_poses_start_on_the_trackers_side(rng):
    # a hanging robot whose platform joints lie in the base plane at the zero pose: the legs alone
    # cannot tell its poses from their mirror images above the base; a pose tracker can
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=3)
    drop = np.array([0.0, 0.0, 565.0])
    robot = upright.replace(platform_joints=upright.platform_joints - drop,
                            sensor_platform_points=upright.sensor_platform_points - drop)
    robot = robot.replace(trackers=(Tracker("mocap", "pose", random_frame(rng), random_frame(rng, 100.0)),))
    poses = np.zeros((20, 6))
    poses[:, :3] = rng.uniform(-30.0, 30.0, (20, 3)) + np.array([0.0, 0.0, -565.0])
    poses[:, 3:] = rng.uniform(-0.05, 0.05, (20, 3))
    data = simulate(robot, poses)
    started, fk = initial_poses(robot, data)
    assert fk.all_converged
    np.testing.assert_allclose(started, poses, atol=1e-6)
    untracked, _ = initial_poses(robot.replace(trackers=()), Measurements(data.encoders, data.sensors, {}))
    assert np.all(untracked[:, 2] > 0)  # the mirror image: what the legs alone give
