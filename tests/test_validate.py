"""hexcal validate: predictions on held-out sessions, with and without registration of the trackers."""

import dataclasses
import json

import numpy as np
import pytest

from hexcal import calibrate
from hexcal.cli import main
from hexcal.errors import UsageError
from hexcal.io import save_geometry, save_measurements
from hexcal.rotation import rotation_matrix
from hexcal.simulation import random_poses, simulate
from hexcal.validate import tracker_platform_poses, validate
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
