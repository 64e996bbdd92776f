"""Gross readings (a mistyped cell, a wild instrument) are named: pose, file line and column.

A least-squares fit moves the pose to take up one wild reading, so its residuals need not show it;
:func:`hexcal.calibration.gross.gross_readings` checks each pose's readings against each other.
"""

import dataclasses
import json

import numpy as np
import pytest

from hexcal import io
from hexcal.calibration import calibrate
from hexcal.calibration.gross import gross_readings
from hexcal.calibration.ml import initial_poses
from hexcal.calibration.variance import noise_model
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.geometry import Tracker
from hexcal.simulation import paper_sequence, random_poses, simulate, symmetric_hexapod


@pytest.fixture(scope="module")
def paper():
    truth = example_geometry("reference")
    return truth, simulate(truth, paper_sequence(truth), noise_encoder=0.005, noise_sensor=0.002, rng=0)


def screen(start, data):
    poses, _ = initial_poses(start, data)
    return [(entry["pose"], entry["sensor"]) for entry in gross_readings(start, data, poses,
                                                                        noise_model(start, data).sigmas)]


def test_clean_data_have_no_gross_reading(paper):
    truth, data = paper
    assert screen(example_geometry("start"), data) == []
    assert screen(truth, data) == []


def joint_error(result, truth) -> float:
    """The largest base or platform joint error (mm); the paper sequence's frames are the truth's."""
    return float(np.abs(np.concatenate([result.geometry.base_joints - truth.base_joints,
                                        result.geometry.platform_joints - truth.platform_joints])).max())


@pytest.fixture(scope="module")
def clean_fit(paper):
    _, data = paper
    return calibrate(example_geometry("start"), data, free=("base", "platform"))


def test_a_mistyped_encoder_cell_is_left_out_and_the_fit_reaches_the_truth(paper, clean_fit):
    """l1 = 534 for 34 in pose 5: named before the fit and its pose left out (an encoder is always read).
    Before, the fit it pulled ended 339-345 mm off the truth, 'converged' with exit 0 (seed 1) or stalled
    (seed 0); ``--loss huber`` ended 307 mm off. Now the geometry is the one without that pose."""
    truth, data = paper
    encoders = data.encoders.copy()
    encoders[4, 0] += 500.0
    result = calibrate(example_geometry("start"), dataclasses.replace(data, encoders=encoders),
                       free=("base", "platform"))
    without = calibrate(example_geometry("start"), data.subset(np.arange(data.count) != 4), free=("base", "platform"))
    assert result.converged
    assert joint_error(result, truth) < 1.2 * joint_error(clean_fit, truth)
    np.testing.assert_array_equal(result.geometry.base_joints, without.geometry.base_joints)
    first = result.outliers[0]
    assert (first["pose"], first["sensor"], first["gross"], first["left_out"]) == ("5", "l1", True, True)
    assert first["read"] == encoders[4, 0]
    # the calibrated model gives the true leg there: about 500 below the reading (encoder scale 1)
    assert first["residual"] == pytest.approx(data.encoders[4, 0] - encoders[4, 0], abs=0.05)
    assert "left out of the fit: pose 5 l1" in result.message
    # the pose is back in the result, from its other readings; its l1 missing there
    assert result.poses.shape == (data.count, 6) and result.labels == data.labels
    assert np.isnan(result.residuals[4, 0])
    assert np.abs(result.residuals[4, 1:]).max() < 0.05  # the other eight fit there, at the noise's size


def test_cli_leaves_out_a_mistyped_encoder_and_writes_the_geometry(tmp_path, paper, capsys):
    """The CLI with l1 = 534 for 34: exit 0, the geometry written, the cell named with its line; its
    prediction figures take every row (a row left out of the fit is back in the result)."""
    _, data = paper
    start = example_geometry("start")
    encoders = data.encoders.copy()
    encoders[4, 0] += 500.0
    path, summary = tmp_path / "data.csv", tmp_path / "summary.json"
    io.save_measurements(dataclasses.replace(data, encoders=encoders), start, path)
    io.save_geometry(start, tmp_path / "start.toml")
    assert main(["calibrate", str(tmp_path / "start.toml"), str(path), "--free", "base,platform",
                 "-o", str(tmp_path / "cal.toml"), "--summary", str(summary), "--cross-validate", "3"]) == 0
    assert "LEFT OUT of the fit (gross): pose 5 (line 6) l1 reads 534" in capsys.readouterr().out
    written = json.loads(summary.read_text())
    assert written["outliers"][0]["left_out"] and written["poses"] == data.count
    assert (tmp_path / "cal.toml").exists()


def test_a_wild_ball_bar_reading_the_fit_took_up_is_left_out(paper, clean_fit):
    """bb1 5 mm off in pose 5 (2500 of its sigmas): too small for the screen at the start geometry, but
    the linear fit takes it up by moving the joints along what the paper sequence sees weakly (their z):
    it ended 'converged', chi2/dof 1.01, 73-75 mm off the truth, exit 0, the reading at 26 sigma. Found
    after the fit, it is left out and the fit done again."""
    truth, data = paper
    sensors = data.sensors.copy()
    sensors[4, 0] += 5.0
    result = calibrate(example_geometry("start"), dataclasses.replace(data, sensors=sensors), free=("base", "platform"))
    assert result.converged
    assert joint_error(result, truth) < 1.2 * joint_error(clean_fit, truth)
    first = result.outliers[0]
    assert (first["pose"], first["sensor"], first["left_out"]) == ("5", "bb1", True)
    assert first["residual"] == pytest.approx(-5.0, abs=0.05)  # modelled minus read
    assert np.isnan(result.residuals[4, 6])  # treated as missing: the pose itself stays


@pytest.mark.parametrize("cell", ["l1", "bb1"])
def test_kept_gross_readings_make_a_misfit(paper, cell):
    """--keep-gross: the fit pulled off by the reading is not reported as success (exit 1)."""
    _, data = paper
    encoders, sensors = data.encoders.copy(), data.sensors.copy()
    if cell == "l1":
        encoders[4, 0] += 500.0
    else:
        sensors[4, 0] += 5.0
    result = calibrate(example_geometry("start"), dataclasses.replace(data, encoders=encoders, sensors=sensors),
                       free=("base", "platform"), keep_gross=True)
    assert not result.converged
    assert not any(entry.get("left_out") for entry in result.outliers)
    assert f"pose 5 {cell}" in result.message


def test_clean_sessions_with_a_tracker_set_up_again_have_no_gross_reading():
    """A tracker moved 50 mm and 17 degrees for session 2: the start's session-2 residuals are far off
    at every pose; judged against the pooled sessions' medians, 11 of its encoder readings were called
    gross (and would now be left out); each session is judged against its own."""
    rng = np.random.default_rng(3)
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    truth = geometry.without_sensors(trackers=(Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0, 0, 0.5]),))
    moved = truth.replace(trackers=(dataclasses.replace(truth.trackers[0],
                                                        frame=np.array([40.0, -25.0, 20.0, 0.05, -0.03, 0.3])),))
    sessions = [simulate(robot, random_poses(truth, 60, rng=rng, position_range=60.0, angle_range=np.radians(8)),
                         noise_encoder=0.005, noise_tracker=(0.05, np.radians(0.02)), rng=rng)
                for robot in (truth, moved)]
    result = calibrate(truth, sessions, free=("base", "platform", "tracker-frames"), per_session=("tracker-frames",))
    assert result.converged
    assert not any(entry.get("gross") for entry in result.outliers)


def test_a_wild_sensor_reading_is_named(paper):
    """bb2 = 413 for 113 in pose 101 (a mistyped digit)."""
    _, data = paper
    sensors = data.sensors.copy()
    sensors[100, 1] += 300.0
    assert screen(example_geometry("start"), dataclasses.replace(data, sensors=sensors)) == [("101", "bb2")]


def test_a_wild_tracker_reading_is_named():
    rng = np.random.default_rng(4)
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    truth = geometry.without_sensors(trackers=(Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0, 0, 0.5]),))
    data = simulate(truth, random_poses(truth, 40, rng=rng, position_range=60.0, angle_range=np.radians(8)),
                    noise_encoder=0.005, noise_tracker=(0.05, np.radians(0.02)), rng=rng)
    trackers = {"mocap": data.trackers["mocap"].copy()}
    trackers["mocap"][12, 2] += 8.0  # the z of pose 13 mistyped
    assert screen(truth, dataclasses.replace(data, trackers=trackers)) == [("13", "mocap.z")]


def test_cli_names_the_line_and_column_of_a_gross_reading(tmp_path, paper, capsys):
    _, data = paper
    start = example_geometry("start")
    path, summary = tmp_path / "data.csv", tmp_path / "summary.json"
    sensors = data.sensors.copy()
    sensors[100, 1] += 300.0
    io.save_measurements(dataclasses.replace(data, sensors=sensors), start, path)
    io.save_geometry(start, tmp_path / "start.toml")
    line = next(k for k, text in enumerate(path.read_text().splitlines(), start=1) if text.startswith("101,"))
    assert main(["calibrate", str(tmp_path / "start.toml"), str(path), "--free", "base,platform",
                 "-o", str(tmp_path / "cal.toml"), "--summary", str(summary)]) == 0
    out = capsys.readouterr().out
    assert f"LEFT OUT of the fit (gross): pose 101 (line {line}) bb2 reads {sensors[100, 1]:.6g}" in out
    first = json.loads(summary.read_text())["outliers"][0]
    assert (first["pose"], first["line"], first["sensor"], first["gross"], first["left_out"]) == (
        "101", line, "bb2", True, True)
    assert (tmp_path / "cal.toml").exists()
    code = main(["calibrate", str(tmp_path / "start.toml"), str(path), "--free", "base,platform",
                 "-o", str(tmp_path / "kept.toml"), "--keep-gross"])
    assert code == 1 and not (tmp_path / "kept.toml").exists()


def test_kept_gross_readings_that_move_the_geometry_make_a_misfit():
    """Seed 1, l1 = 534 for 34 kept: the fit took the reading up entirely (every residual within 5 sigma,
    the encoder sigma estimated 19 times the replicate scatter) and 'converged' 339 mm off the truth,
    exit 0. The fit without the reading puts a joint 254 of its std elsewhere: a misfit."""
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.005, noise_sensor=0.002, rng=1)
    encoders = data.encoders.copy()
    encoders[4, 0] += 500.0
    result = calibrate(example_geometry("start"), dataclasses.replace(data, encoders=encoders),
                       free=("base", "platform"), keep_gross=True)
    assert result.status == "misfit" and not result.converged
    assert "gross reading(s) kept (--keep-gross) move" in result.message


def test_a_gross_reading_of_a_later_session_is_left_out_with_its_file_and_line(tmp_path, paper):
    """Two files: bb2 300 mm off in the second's pose 101 is named by its file and line and left out."""
    _, data = paper
    start = example_geometry("start")
    sensors = data.sensors.copy()
    sensors[100, 1] += 300.0
    first, second = tmp_path / "one.csv", tmp_path / "two.csv"
    io.save_measurements(data, start, first)
    io.save_measurements(dataclasses.replace(data, sensors=sensors), start, second)
    line = next(k for k, text in enumerate(second.read_text().splitlines(), start=1) if text.startswith("101,"))
    sessions = [io.load_measurements(path, start) for path in (first, second)]
    result = calibrate(start, sessions, free=("base", "platform"))
    entry = result.outliers[0]
    assert (entry["pose"], entry["line"], entry["sensor"], entry["left_out"]) == (f"{second}:101", line, "bb2", True)
    assert result.converged
