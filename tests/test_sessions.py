"""Several sessions in one calibration, with shared or per-session tracker frames."""

import dataclasses
import json
import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hexcal import calibrate
from hexcal.cli import main
from hexcal.errors import UsageError
from hexcal.geometry import Tracker, pack
from hexcal.io import load_geometry, save_geometry, save_measurements
from hexcal.model.frames import rigid_fit
from hexcal.model.trackers import frame_move, registered_frame, tracker_position_rms
from hexcal.rotation import rotation_matrix
from hexcal.simulation import perturb, random_poses, simulate, symmetric_hexapod
from test_trackers import assert_recovered, random_frame, with_trackers


def moved_tracker(geometry, rng):
    """``geometry`` with every tracker frame set up again elsewhere (a new session)."""
    return geometry.replace(trackers=tuple(dataclasses.replace(t, frame=t.frame + random_frame(rng, 50.0, 0.2))
                                           for t in geometry.trackers))


def two_sessions(geometry, rng, count=30, noise=(0.0, 0.0)):
    """Readings of two sessions of ``geometry``, the second with the trackers moved; both truths."""
    second = moved_tracker(geometry, rng)
    data = [simulate(truth, random_poses(truth, count, rng=rng), noise_tracker=noise, rng=rng)
            for truth in (geometry, second)]
    return data, second


def same_frame(found, truth, tolerance=1e-6):
    return (np.abs(found[:3] - truth[:3]).max() < tolerance
            and np.abs(rotation_matrix(found[3:]) - rotation_matrix(truth[3:])).max() < tolerance)


@pytest.mark.parametrize("kind", ["pose", "point"])
def test_per_session_frames_are_recovered(large_hexapod, rng, kind):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=(kind,))
    data, second = two_sessions(truth, rng)
    free = ("offsets", "tracker-frames", "tracker-tools")  # the tool (point) is shared by the sessions
    start = perturb(truth, free, 10.0, rng=rng, angle_magnitude=np.radians(3))
    result = calibrate(start, data, free=free, per_session=("tracker-frames",))
    assert result.converged
    assert result.rank == len(result.parameter_names)
    name = truth.trackers[0].name
    assert f"{name}.frame.x~2" in result.parameter_names
    assert not any("~" in n for n in result.parameter_names if ".frame." not in n)  # the tool is shared
    assert_recovered(result.geometry, truth, ("offsets", "tracker-tools"))
    assert same_frame(result.geometry.trackers[0].frame, truth.trackers[0].frame)
    assert same_frame(result.session_geometries[1].trackers[0].frame, second.trackers[0].frame)
    summary = result.summary()
    frames = summary["session_frames"][name]
    assert len(frames) == 2 and np.allclose(frames[1][:3], second.trackers[0].frame[:3], atol=1e-6)
    assert f"{name}.frame.gamma~2" in summary["std"]
    # an angle's std is given in degrees, as for the first session's
    assert 0.2 < summary["std"][f"{name}.frame.gamma~2"] / summary["std"][f"{name}.frame.gamma"] < 5
    assert result.residuals.shape == (60, len(result.row_names))
    assert not any("~" in n for n in result.row_names)
    assert np.all(np.isfinite(result.residuals)) and np.nanmax(np.abs(result.residuals)) < 1e-6
    assert len(result.parameters) == len(result.parameter_names)


def test_per_session_frames_with_free_base_joints(large_hexapod, rng):
    """Base joints and every session's frame free: one base-frame direction set (6), fixed by convention."""
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data, second = two_sessions(truth, rng)
    free = ("base", "offsets", "tracker-frames")
    start = perturb(truth, free, 10.0, rng=rng, angle_magnitude=np.radians(3))
    result = calibrate(start, data, free=free, per_session="tracker-frames")
    assert result.converged
    assert len(result.parameter_names) - result.rank == 6 and not result.undetermined
    assert all(pack(result.geometry)[result.geometry.layout.index(n)] == pytest.approx(0, abs=1e-9)
               for n in result.held)
    # the same rigid motion takes the result's base frame to the truth's, for both sessions
    rotation, translation = rigid_fit(result.geometry.base_joints, truth.base_joints)
    assert np.abs(result.geometry.base_joints @ rotation.T + translation - truth.base_joints).max() < 1e-6
    for found, true in ((result.session_geometries[0], truth), (result.session_geometries[1], second)):
        frame = found.trackers[0].frame
        position = rotation @ frame[:3] + translation
        assert np.abs(position - true.trackers[0].frame[:3]).max() < 1e-6
        turned = rotation @ rotation_matrix(frame[3:])
        assert np.abs(turned - rotation_matrix(true.trackers[0].frame[3:])).max() < 1e-6


def low_platform_rig():
    """A 400/250 mm hexapod whose zero pose lies in the base plane, working 565 mm up, with a laser
    tracker high above, looking down; and random poses at the working height."""
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=1, stroke=200.0, rng=11)
    drop = np.array([0.0, 0.0, np.mean(upright.platform_joints[:, 2] - upright.base_joints[:, 2]) - 1.0])
    tracker = Tracker("mocap", "pose", [0.0, 0.0, 60.0, 0.0, 0.0, 0.0], [-30.0, 20.0, 1400.0, 3.1, 0.02, 0.4])
    robot = upright.without_sensors(platform_joints=upright.platform_joints - drop, trackers=(tracker,))

    def poses(count, rng):
        drawn = random_poses(upright, count, rng=rng, position_range=40.0, angle_range=np.radians(10))
        drawn[:, :3] += rotation_matrix(drawn[:, 3:]) @ drop  # the same platform joints, h + R drop
        return drawn

    return robot, poses


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tracker_set_up_far_away_again_starts_where_its_readings_put_it(seed, caplog):
    """The second session's tracker 170 mm and about 35 degrees from the first's, on a robot whose FK
    start the tracker decides: each session's frame starts from its own readings. (Started from the one
    start frame, the second session's tracked poses put FK on the wrong side: the fit stalled or ran out
    of iterations 1 to 3 m off on seeds 0-2, noise-free.)"""
    rng = np.random.default_rng(seed)
    truth, poses = low_platform_rig()
    second = truth.replace(trackers=(dataclasses.replace(
        truth.trackers[0], frame=np.array([-180.0, 110.0, 1340.0, 2.9, 0.1, 1.0])),))
    data = [simulate(robot, poses(30, rng)) for robot in (truth, second)]
    free = ("base", "platform", "offsets", "tracker-frames")
    start = perturb(truth, free, 2.0, rng=rng, angle_magnitude=np.radians(1))
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = calibrate(start, data, free=free, per_session=("tracker-frames",))
    assert result.converged
    rotation, translation = rigid_fit(result.geometry.base_joints, truth.base_joints)
    assert np.abs(result.geometry.base_joints @ rotation.T + translation - truth.base_joints).max() < 1e-6
    for found, true in ((result.session_geometries[0], truth), (result.session_geometries[1], second)):
        frame = found.trackers[0].frame
        assert np.abs(rotation @ frame[:3] + translation - true.trackers[0].frame[:3]).max() < 1e-6
    assert "session 2: the mocap frame starts where its readings put it" in caplog.text


def test_registered_frame_maps_the_readings_onto_the_poses(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    tracker = truth.trackers[0]
    poses = random_poses(truth, 12, rng=rng)
    readings = simulate(truth, poses).trackers[tracker.name]
    moved = dataclasses.replace(tracker, frame=tracker.frame + np.array([80.0, 30.0, -20.0, 0.3, 0.2, -0.1]))
    frame = registered_frame(moved, poses, readings)
    assert same_frame(frame, tracker.frame, 1e-9)
    assert tracker_position_rms(tracker, poses, readings) < 1e-9 < 1.0 < tracker_position_rms(moved, poses, readings)
    shift, turn = frame_move(moved.frame, frame)
    assert shift == pytest.approx(np.linalg.norm([80.0, 30.0, -20.0]))
    relative = rotation_matrix(moved.frame[3:]).T @ rotation_matrix(frame[3:])
    assert turn == pytest.approx(np.degrees(np.linalg.norm(Rotation.from_matrix(relative).as_rotvec())))
    too_few = readings.copy()
    too_few[2:] = np.nan
    assert np.array_equal(registered_frame(moved, poses, too_few), moved.frame)


def test_shared_frame_when_sessions_agree(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data = [simulate(truth, random_poses(truth, 20, rng=rng)) for _ in range(2)]
    free = ("platform", "offsets", "tracker-frames")
    result = calibrate(perturb(truth, free, 10.0, rng=rng), data, free=free)
    assert result.converged and "session_frames" not in result.summary()
    assert same_frame(result.geometry.trackers[0].frame, truth.trackers[0].frame)


def test_one_shared_frame_cannot_explain_a_moved_tracker(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data, _ = two_sessions(truth, rng)
    free = ("offsets", "tracker-frames")
    shared = calibrate(truth, data, free=free)
    separate = calibrate(truth, data, free=free, per_session=["tracker-frames"])
    assert separate.summary()["rms_residual"] < 1e-9 < 1.0 < shared.summary()["rms_residual"]


def test_per_session_checks(large_hexapod, freehex, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data, _ = two_sessions(truth, rng, count=10)
    with pytest.raises(UsageError, match="must also be free"):
        calibrate(truth, data, free="offsets", per_session=("tracker-frames",))
    with pytest.raises(UsageError, match="unknown parameter group 'feet'"):
        calibrate(truth, data, free="offsets", per_session=("feet",))
    sensors_only = simulate(freehex, random_poses(freehex, 10, rng=rng))
    with pytest.raises(UsageError, match="'tracker-frames' has no parameters"):
        calibrate(freehex, [sensors_only, sensors_only], free="base", per_session=("tracker-frames",))


def test_calibrate_command_per_session(large_hexapod, rng, tmp_path, capsys):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data, second = two_sessions(truth, rng, count=20)
    paths = [tmp_path / "day1.csv", tmp_path / "day2.csv"]
    for path, session in zip(paths, data, strict=True):
        save_measurements(session, truth, path)
    start, output, summary = tmp_path / "start.toml", tmp_path / "out.toml", tmp_path / "summary.json"
    save_geometry(perturb(truth, "offsets", 5.0, rng=rng), start)
    arguments = ["calibrate", str(start), *map(str, paths), "-o", str(output), "--free", "offsets,tracker-frames",
                 "--summary", str(summary), "--sigma-tracker", "0.01,0.01"]
    assert main([*arguments, "--per-session", "tracker-frames"]) == 0
    assert "mocap frame in session 2" in capsys.readouterr().out
    frames = json.loads(summary.read_text())["session_frames"]["mocap"]
    assert np.allclose(frames[1][:3], second.trackers[0].frame[:3], atol=1e-6)
    assert same_frame(load_geometry(output).trackers[0].frame, truth.trackers[0].frame, tolerance=1e-5)
    assert main([*arguments, "--per-session", "tracker-tools"]) == 2
    assert "'tracker-tools' must also be free" in capsys.readouterr().err


def test_paper_method_with_per_session_frames(large_hexapod, rng):
    truth = with_trackers(large_hexapod, rng, sensors=False, kinds=("pose",))
    data, second = two_sessions(truth, rng)
    free = ("offsets", "tracker-frames")
    start = perturb(truth, free, 5.0, rng=rng, angle_magnitude=np.radians(2))
    result = calibrate(start, data, free=free, method="paper", per_session=("tracker-frames",))
    assert result.converged and result.method == "paper"
    assert same_frame(result.session_geometries[1].trackers[0].frame, second.trackers[0].frame)
    assert np.abs(result.geometry.offsets - truth.offsets).max() < 1e-6
