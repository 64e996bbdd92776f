"""``hexcal simulate``, ``ik`` and ``fk`` run in-process through ``hexcal.cli.main``."""

import csv
import hashlib
import re
from pathlib import Path

import numpy as np
import pytest

from hexcal import io
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.kinematics import encoder_readings, sensor_distances

POSE_COLUMNS = ["x", "y", "z", "alpha_deg", "beta_deg", "gamma_deg"]


@pytest.fixture
def geometry_file(tmp_path):
    path = tmp_path / "freehex.toml"
    io.save_geometry(example_geometry(), path)
    return path


def read_columns(path, names):
    with open(path, newline="") as file:
        rows = list(csv.DictReader(line for line in file if not line.startswith("#")))
    return np.array([[float(row[name]) for name in names] for row in rows])


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_then_fk_gives_back_the_true_poses(tmp_path, geometry_file, capsys):
    data = tmp_path / "data.csv"
    code, out, err = run(capsys, "simulate", geometry_file, "-o", data)
    assert (code, err) == (0, "")
    assert "241" in out
    true_poses = read_columns(data, POSE_COLUMNS)
    assert true_poses.shape == (241, 6)
    solved = tmp_path / "solved.csv"
    code, out, err = run(capsys, "fk", geometry_file, "--input", data, "-o", solved)
    assert (code, err) == (0, "")
    np.testing.assert_allclose(read_columns(solved, POSE_COLUMNS), true_poses, atol=1e-9)
    with open(solved) as file:
        rows = list(csv.DictReader(file))
    assert {row["status"] for row in rows} == {"converged"}
    assert rows[4]["pose"] == "5"


def test_simulate_options(tmp_path, geometry_file, capsys):
    first, second = tmp_path / "a.csv", tmp_path / "b.csv"
    for path in (first, second):
        code, _, err = run(capsys, "simulate", geometry_file, "-o", path, "--poses", "random", "--count", 17,
                           "--noise-encoder", 0.001, "--noise-sensor", 0.001, "--seed", 4)
        assert (code, err) == (0, "")
    assert first.read_text() == second.read_text()
    assert len(read_columns(first, ["l1"])) == 17
    code, _, _ = run(capsys, "simulate", geometry_file, "-o", first, "--steps", 2, "--repeats", 1)
    assert code == 0 and len(read_columns(first, ["l1"])) == 25
    code, _, err = run(capsys, "simulate", geometry_file, "-o", first, "--count", 5)
    assert code == 2 and err == "hexcal: error: simulate: --count applies to --poses random only\n"
    code, _, err = run(capsys, "simulate", geometry_file, "-o", first, "--poses", "random", "--repeats", 3)
    assert code == 2 and err == "hexcal: error: simulate: --repeats applies to --poses paper only\n"


def test_ik_single_pose_with_negative_numbers(geometry_file, capsys):
    code, out, err = run(capsys, "ik", geometry_file, "1.5", "-2", "3", "-1", "0.5", "-1e-1")
    assert (code, err) == (0, "")
    lines = out.splitlines()
    geometry = example_geometry()
    pose = np.array([1.5, -2.0, 3.0, *np.radians([-1.0, 0.5, -0.1])])
    printed = [float(v) for v in lines[0].split()]
    np.testing.assert_allclose(printed, encoder_readings(geometry, pose), atol=1e-8)
    sensors = dict(item.split("=") for item in lines[1].removeprefix("sensors: ").split())
    np.testing.assert_allclose([float(sensors[n]) for n in geometry.sensor_names],
                               sensor_distances(geometry, pose), atol=1e-8)


def test_fk_single_pose_inverts_ik(geometry_file, capsys):
    geometry = example_geometry()
    pose = np.array([-3.0, 2.0, -4.0, *np.radians([2.0, -1.5, -3.0])])
    readings = encoder_readings(geometry, pose)
    code, out, err = run(capsys, "fk", geometry_file, *[repr(float(v)) for v in readings])
    assert (code, err) == (0, "")
    values = np.array([float(v) for v in out.splitlines()[0].split()])
    np.testing.assert_allclose(values, [-3.0, 2.0, -4.0, 2.0, -1.5, -3.0], atol=1e-8)
    assert out.splitlines()[1].startswith("status: converged")


def test_fk_not_converged_exits_1(geometry_file, capsys):
    code, out, err = run(capsys, "fk", geometry_file, 90, 0, 0, 0, 0, 0)
    assert code == 1
    assert out.splitlines()[1].startswith("status: ") and "status: converged" not in out
    assert "hexcal: warning: forward kinematics did not converge" in err
    assert "Traceback" not in err


def test_ik_input_file_round_trip(tmp_path, geometry_file, capsys):
    poses = tmp_path / "poses.csv"
    poses.write_text("# commanded poses\npose,x,y,z,alpha_deg,beta_deg,gamma_deg\n"
                     "a,0,0,0,0,0,0\nb,1,-2,3,-1,2,-3\n")
    readings = tmp_path / "readings.csv"
    assert run(capsys, "ik", geometry_file, "--input", poses, "-o", readings)[0] == 0
    header = readings.read_text().splitlines()[0]
    assert header == "pose,l1,l2,l3,l4,l5,l6,bb1,bb2,bb3"
    back = tmp_path / "back.csv"
    assert run(capsys, "fk", geometry_file, "--input", readings, "-o", back)[0] == 0
    np.testing.assert_allclose(read_columns(back, POSE_COLUMNS), [[0] * 6, [1, -2, 3, -1, 2, -3]], atol=1e-9)
    assert back.read_text().splitlines()[2].startswith("b,")


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("case", ["missing geometry", "missing input", "bad number", "unknown option",
                                  "output is input", "bad cell", "missing column", "wrong count",
                                  "negative step", "output is geometry"])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, geometry_file, capsys, case):
    data = tmp_path / "data.csv"
    assert run(capsys, "simulate", geometry_file, "-o", data, "--steps", 1, "--repeats", 1)[0] == 0
    bad = tmp_path / "bad.csv"
    bad.write_text("l1,l2,l3,l4,l5,l6\n30,30,30,x,30,30\n")
    short = tmp_path / "short.csv"
    short.write_text("l1,l2,l3\n30,30,30\n")
    argv = {
        "missing geometry": ["fk", tmp_path / "nope.toml", 30, 30, 30, 30, 30, 30],
        "missing input": ["fk", geometry_file, "--input", tmp_path / "nope.csv", "-o", tmp_path / "o.csv"],
        "bad number": ["ik", geometry_file, 0, 0, "zero", 0, 0, 0],
        "unknown option": ["fk", geometry_file, "--frobnicate", 30, 30, 30, 30, 30, 30],
        "output is input": ["fk", geometry_file, "--input", data, "-o", data],
        "bad cell": ["fk", geometry_file, "--input", bad, "-o", tmp_path / "o.csv"],
        "missing column": ["fk", geometry_file, "--input", short, "-o", tmp_path / "o.csv"],
        "wrong count": ["fk", geometry_file, 30, 30, 30],
        "negative step": ["simulate", geometry_file, "-o", tmp_path / "o.csv", "--step", "-1"],
        "output is geometry": ["simulate", geometry_file, "-o", geometry_file],
    }[case]
    before = {path: digest(path) for path in (geometry_file, data, bad, short)}
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("hexcal"), err
    assert "error: " in err and "Traceback" not in err
    assert {path: digest(path) for path in before} == before
    assert not (tmp_path / "o.csv").exists()


def test_error_messages_name_what_is_wrong(tmp_path, geometry_file, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("# c\nl1,l2,l3,l4,l5,l6\n30,30,30,30,30,30\n30,30,30,x,30,30\n")
    _, _, err = run(capsys, "fk", geometry_file, "--input", bad, "-o", tmp_path / "o.csv")
    assert err == f"hexcal: error: {bad}, line 4, column l4: expected a number, got 'x'\n"
    _, _, err = run(capsys, "ik", geometry_file, 0, 0, 0, "nan", 0, 0)
    assert err == "hexcal ik: error: argument x y z alpha beta gamma: expected a finite number, got 'nan'\n"


@pytest.mark.parametrize("command", ["simulate", "ik", "fk"])
def test_help_names_units_and_frames(capsys, command):
    code, out, _ = run(capsys, command, "--help")
    assert code == 0
    text = " ".join(out.split())
    assert "degrees" in text and "base frame" in text and "length units" in text


def test_version(capsys):
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.startswith("hexcal ")


def test_fk_prints_angles_within_a_half_turn(geometry_file, capsys):
    code, out, err = run(capsys, "fk", geometry_file, -98, 62, 184, 166, -4, -51)
    assert code == 0, err
    angles = [float(v) for v in out.splitlines()[0].split()[3:]]
    assert all(-180 < a <= 180 for a in angles)
    assert max(abs(a) for a in angles) > 150


def test_simulate_says_how_many_poses_forward_kinematics_failed_for(tmp_path, geometry_file, capsys):
    code, _, err = run(capsys, "simulate", geometry_file, "-o", tmp_path / "d.csv", "--step", 5)
    assert code == 2
    match = re.search(r"forward kinematics failed for (\d+) of 241 poses \((\d+) converged, ", err)
    assert match, err
    assert int(match[1]) + int(match[2]) == 241 and int(match[1]) > 0
    assert "_" not in err.split("first:")[1]
    assert not (tmp_path / "d.csv").exists()


def test_simulate_adds_tracker_noise(tmp_path):
    """--noise-tracker 0.05,0.02 on the real-like rig: the tracker positions scatter by 0.05 mm per axis
    about the noise-free run's (same seed, same poses); without a tracker it is refused."""
    truth = Path(__file__).parent.parent / "examples" / "reallike_truth.toml"
    geometry = io.load_geometry(truth)
    runs = []
    for noise in (["--noise-tracker", "0.05,0.02"], []):
        path = tmp_path / f"sim{len(noise)}.csv"
        assert main(["simulate", str(truth), "-o", str(path), "--poses", "random", "--count", "400",
                     "--seed", "5", *noise]) == 0
        runs.append(io.load_measurements(path, geometry))
    noisy, clean = runs
    np.testing.assert_array_equal(noisy.encoders, clean.encoders)
    scatter = np.std(noisy.trackers["mocap"][:, :3] - clean.trackers["mocap"][:, :3])
    assert scatter == pytest.approx(0.05, rel=0.1)
    dots = np.abs(np.sum(noisy.trackers["mocap"][:, 3:] * clean.trackers["mocap"][:, 3:], axis=1))
    angles = np.degrees(2 * np.arccos(np.clip(dots, 0.0, 1.0)))  # a rotation vector of 0.02 deg per axis
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(0.02 * np.sqrt(3), rel=0.1)
    assert main(["simulate", str(truth.parent / "freehex_reference.toml"), "-o", str(tmp_path / "x.csv"),
                 "--noise-tracker", "0.05"]) == 2
