"""hexcal validate: predictions on held-out sessions, with and without registration of the trackers."""

import dataclasses
import json
import logging
import re

import numpy as np
import pytest

from hexcal import calibrate
from hexcal.cli import main
from hexcal.errors import UsageError
from hexcal.geometry import Tracker
from hexcal.io import load_geometry, save_geometry, save_measurements
from hexcal.kinematics import forward_kinematics
from hexcal.model.trackers import tracker_platform_poses
from hexcal.rotation import rotation_matrix
from hexcal.simulation import random_poses, simulate, symmetric_hexapod
from hexcal.validate import validate
from test_trackers import with_trackers

NOISE = {"noise_encoder": 0.005, "noise_sensor": 0.005, "noise_tracker": (0.05, np.radians(0.02))}


@pytest.fixture(scope="module")
def robot(large_hexapod):
    """The 1 m hexapod with its six distance sensors, a pose tracker and a point tracker."""
    return with_trackers(large_hexapod, np.random.default_rng(3))


def moved(geometry):
    """The instrument set up again: every tracker frame 40 mm and about 10 degrees away."""
    shift = np.array([40.0, -20.0, 15.0, 0.1, -0.05, 0.15])
    return geometry.replace(trackers=tuple(dataclasses.replace(t, frame=t.frame + shift) for t in geometry.trackers))


def session(geometry, count, seed, **noise):
    rng = np.random.default_rng(seed)
    return simulate(geometry, random_poses(geometry, count, rng=rng), rng=rng, **noise)


def test_tracker_platform_poses_are_the_true_poses(robot, rng):
    poses = random_poses(robot, 20, rng=rng)
    found = tracker_platform_poses(robot.trackers[0], simulate(robot, poses).trackers["mocap"])
    assert np.abs(found[:, :3] - poses[:, :3]).max() < 1e-9
    assert np.abs(rotation_matrix(found[:, 3:]) - rotation_matrix(poses[:, 3:])).max() < 1e-12


def test_exact_geometry_predicts_exactly_and_a_wrong_offset_shows(robot):
    data = session(robot, 15, 1)
    result = validate(robot, data)
    assert max(s["max"] for s in result.readings.values()) < 1e-9
    assert result.limbs["mocap"]["all"]["max"] < 1e-9 and result.limbs["mocap"]["all"]["count"] == 90
    offsets = robot.offsets.copy()
    offsets[2] += 1.0
    limbs = validate(robot.replace(offsets=offsets), data).limbs["mocap"]
    assert limbs["l3"]["rms"] == pytest.approx(1.0, abs=1e-9)
    assert limbs["l1"]["max"] < 1e-9


def test_held_out_sessions_with_and_without_registration(robot):
    fitted = calibrate(robot, session(robot, 60, 2, **NOISE), free=("offsets", "platform"))
    assert fitted.converged
    same_day = validate(fitted.geometry, session(robot, 40, 3, **NOISE))
    assert same_day.readings["s1"]["rms"] < 0.05 and same_day.trackers["mocap"]["position"]["rms"] < 0.5
    later = session(moved(robot), 40, 4, **NOISE)
    plain = validate(fitted.geometry, later)
    registered = validate(fitted.geometry, later, register=True)
    # the sensors see the robot, not the instrument: unaffected either way
    assert plain.readings["s1"]["rms"] == pytest.approx(same_day.readings["s1"]["rms"], rel=0.5)
    for name in ("mocap", "lt"):
        assert plain.trackers[name]["position"]["rms"] > 20.0
        assert registered.trackers[name]["position"]["rms"] < 0.2
    assert plain.limbs["mocap"]["all"]["rms"] > 20.0
    assert registered.limbs["mocap"]["all"]["rms"] < 0.5
    assert registered.trackers["mocap"]["angle_deg"]["rms"] < 0.1
    assert registered.registration.converged
    for found, true in zip(registered.geometry.trackers, moved(robot).trackers, strict=True):
        assert np.abs(found.frame[:3] - true.frame[:3]).max() < 0.5
    # only the tracker frames changed
    assert np.array_equal(registered.geometry.platform_joints, fitted.geometry.platform_joints)
    summary = registered.summary()
    assert summary["registered"] and summary["registration"]["moved"]["mocap"]["position"] > 30
    json.dumps(summary)


def test_registration_needs_trackers_or_displacement_sensors(freehex, rng):
    data = simulate(freehex, random_poses(freehex, 10, rng=rng))
    assert validate(freehex, data).limbs == {}
    with pytest.raises(UsageError, match="has neither"):
        validate(freehex, data, register=True)


def test_command(robot, tmp_path, capsys):
    geometry, data, out = tmp_path / "calibrated.toml", tmp_path / "later.csv", tmp_path / "validation.json"
    save_geometry(robot, geometry)
    save_measurements(session(moved(robot), 30, 5, **NOISE), robot, data)
    assert main(["validate", str(geometry), str(data), "--register", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mocap.rz" in printed and "limb lengths at mocap poses" in printed
    summary = json.loads(out.read_text())
    assert summary["registered"] and summary["limbs"]["mocap"]["all"]["rms"] < 0.5
    assert main(["validate", str(geometry), str(data), "--json", str(data)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["validate", str(geometry), str(data), "--sigma-tracker", "0.1,-1"]) == 2


def test_command_registers_with_estimated_sigmas_as_the_library_does(robot, tmp_path):
    """``--sigma-... auto`` on the command line: the registration estimates the noise (as ``"auto"`` in Python)."""
    # the file states sigmas 20 times too small for the trackers: stated and estimated registrations differ
    small = {"pose": (0.0025, np.radians(1e-3)), "point": (0.0025,)}
    stated = robot.replace(encoder_sigma=0.005, trackers=tuple(dataclasses.replace(t, sigma=small[t.kind])
                                                               for t in robot.trackers))
    geometry, data_file, out = tmp_path / "calibrated.toml", tmp_path / "later.csv", tmp_path / "validation.json"
    save_geometry(stated, geometry)
    later = session(moved(robot), 30, 6, **NOISE)
    save_measurements(later, robot, data_file)
    auto = ["--sigma-encoder", "auto", "--sigma-sensor", "auto", "--sigma-tracker", "auto"]
    assert main(["validate", str(geometry), str(data_file), "--register", *auto, "--json", str(out)]) == 0
    frames = json.loads(out.read_text())["registration"]["frames"]
    library = validate(stated, later, register=True, sigma_encoder="auto", sigma_sensor="auto",
                       sigma_tracker="auto").summary()["registration"]["frames"]
    as_stated = validate(stated, later, register=True).summary()["registration"]["frames"]
    for name in frames:
        np.testing.assert_allclose(frames[name], library[name], atol=1e-9)
    assert max(np.abs(np.subtract(frames[name], as_stated[name])).max() for name in frames) > 1e-6


def test_forward_kinematics_takes_the_assembly_mode_the_tracker_sees(rng):
    """A hanging robot whose platform joints lie just below the base plane at the zero pose, working 565 mm down.

    Its legs alone put the platform above the base, where a platform normally is (the mirror image,
    which has the same leg lengths); the tracker, set up again far from where the geometry says, tells
    the two apart.
    """
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=1)
    tracker = Tracker("mocap", "pose", [-30.0, 20.0, 1400.0, 3.1, 0.02, 0.4], [0.0, 0.0, 60.0, 0.0, 0.0, 0.0])
    robot = upright.without_sensors(platform_joints=upright.platform_joints - [0.0, 0.0, 566.0], trackers=(tracker,))
    poses = np.zeros((20, 6))
    poses[:, :3] = rng.uniform(-30.0, 30.0, (20, 3)) + np.array([0.0, 0.0, -564.0])
    poses[:, 3:] = rng.uniform(-0.1, 0.1, (20, 3))
    later = simulate(robot.replace(trackers=(dataclasses.replace(tracker, frame=[-180.0, 110.0, 1340.0, 2.9, 0.1,
                                                                                   1.0]),)), poses)
    from_legs = forward_kinematics(robot, later.encoders, sequence=True)
    assert np.all(from_legs.poses[:, 2] > 0)  # what the legs alone give
    result = validate(robot, later, register=True)
    np.testing.assert_allclose(result.poses, poses, atol=1e-6)
    assert result.limbs["mocap"]["all"]["max"] < 1e-6


def test_a_robot_whose_platform_joints_sit_below_the_base_plane_at_the_zero_pose(tmp_path, capsys):
    """Platform joints 5 mm under the base plane at the zero pose, working 565 mm up, ball-bars only.

    Nothing but the leg lengths places the platform: simulate, calibrate, validate and fk all find it
    above the base, where it is, not at its mirror image below (same leg lengths).
    """
    rng = np.random.default_rng(11)
    upright = symmetric_hexapod(400.0, 250.0, 565.0, sensors=3, rng=rng)
    drop = np.array([0.0, 0.0, 570.0])
    truth = upright.replace(platform_joints=upright.platform_joints - drop,
                            sensor_platform_points=upright.sensor_platform_points - drop)
    assert np.all(truth.platform_joints[:, 2] - truth.base_joints[:, 2] < -1.0)
    start = truth.replace(base_joints=truth.base_joints + rng.uniform(-0.5, 0.5, (6, 3)),
                          platform_joints=truth.platform_joints + rng.uniform(-0.5, 0.5, (6, 3)))

    def working(count):
        poses = np.zeros((count, 6))
        poses[:, :3] = rng.uniform(-40.0, 40.0, (count, 3)) + drop
        poses[:, 3:] = rng.uniform(-0.08, 0.08, (count, 3))
        return poses

    files = {name: tmp_path / f"{name}.csv" for name in ("first", "second")}
    sessions = {name: working(count) for name, count in (("first", 80), ("second", 30))}
    for name, poses in sessions.items():
        save_measurements(simulate(truth, poses), truth, files[name])
    save_geometry(start, tmp_path / "start.toml")
    calibrated, summary = tmp_path / "calibrated.toml", tmp_path / "summary.json"
    assert main(["calibrate", str(tmp_path / "start.toml"), str(files["first"]), "--free", "base,platform",
                 "--sigma-encoder", "0.001", "--sigma-sensor", "0.001", "-o", str(calibrated),
                 "--summary", str(summary)]) == 0
    capsys.readouterr()
    fitted = load_geometry(calibrated)
    np.testing.assert_allclose(fitted.platform_joints, truth.platform_joints, atol=1e-5)
    np.testing.assert_allclose(fitted.base_joints, truth.base_joints, atol=1e-5)
    images = json.loads(summary.read_text()).get("mirror")
    assert images is None or (images["platform_height"] > 0 and not images["warning"])
    out = tmp_path / "validation.json"
    assert main(["validate", str(calibrated), str(files["second"]), "--json", str(out)]) == 0
    capsys.readouterr()
    validation = json.loads(out.read_text())
    assert validation["fk_failed"] == 0 and validation["readings"]["s1"]["max"] < 1e-5
    solved = tmp_path / "solved.csv"
    assert main(["fk", str(calibrated), "--input", str(files["second"]), "-o", str(solved)]) == 0
    capsys.readouterr()
    fk = np.loadtxt(solved, delimiter=",", skiprows=1, usecols=range(1, 7), ndmin=2)
    np.testing.assert_allclose(fk[:, :3], sessions["second"][:, :3], atol=1e-5)


def test_validating_on_a_plan_without_readings_is_refused(freehex, tmp_path, capsys):
    """A plan (the CSV design or plan writes, its sensor cells empty) has nothing to compare: exit 2, one line."""
    planned = simulate(freehex, random_poses(freehex, 12, rng=3))
    planned = dataclasses.replace(planned, sensors=np.full_like(planned.sensors, np.nan))
    save_geometry(freehex, tmp_path / "cal.toml")
    save_measurements(planned, freehex, tmp_path / "plan.csv")
    code = main(["validate", str(tmp_path / "cal.toml"), str(tmp_path / "plan.csv"), "--json",
                 str(tmp_path / "out.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and not (tmp_path / "out.json").exists()
    assert err.startswith(f"hexcal: error: {tmp_path / 'plan.csv'}: no sensor or tracker reading at all"), err


def test_a_tracker_set_up_again_is_said_without_registration(robot, caplog):
    """A session taken with the trackers elsewhere, validated without --register: a note names each
    tracker, how far its frame moved (the true 40-50 mm, about 10 degrees) and --register; none for a
    session with the trackers in place."""
    same_day = session(robot, 40, 3, **NOISE)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        validate(robot, same_day)
    assert "set up again" not in caplog.text
    later = session(moved(robot), 40, 4, **NOISE)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        validate(robot, later)
    notes = [r.getMessage() for r in caplog.records if "set up again" in r.getMessage()]
    assert [note.split()[1] for note in notes] == ["mocap", "lt"] and all("--register" in n for n in notes)
    for note, tracker, after in zip(notes, robot.trackers, moved(robot).trackers, strict=True):
        moved_by, turned = (float(v) for v in re.search(r"moved ([\d.]+) mm and turned ([\d.]+) degrees",
                                                        note).groups())
        relative = rotation_matrix(tracker.frame[3:]).T @ rotation_matrix(after.frame[3:])
        assert moved_by == pytest.approx(np.linalg.norm(after.frame[:3] - tracker.frame[:3]), abs=0.5)
        assert turned == pytest.approx(np.degrees(np.arccos((np.trace(relative) - 1) / 2)), abs=0.2)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        caplog.clear()
        validate(robot, later, register=True)
    assert "set up again" not in caplog.text
