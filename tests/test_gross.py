"""Gross readings (a mistyped cell, a wild instrument) are named: pose, file line and column.

A least-squares fit moves the pose to take up one wild reading, so its residuals need not show it;
:func:`hexcal.diagnostics.gross_readings` checks each pose's readings against each other.
"""

import dataclasses
import json

import numpy as np
import pytest

from hexcal import io
from hexcal.calibration import calibrate
from hexcal.calibration.ml import initial_poses
from hexcal.calibration.variance import noise_model
from hexcal.cli import main
from hexcal.diagnostics import gross_readings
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


def test_a_mistyped_encoder_cell_is_the_first_outlier_and_the_fit_still_fails(paper):
    """l1 = 534 for 34 in pose 5: the fit's pose takes it up (its residuals there are 15 µm), the fit
    stalls 337 mm off; before, 24 other readings were listed as outliers and pose 5 not at all."""
    _, data = paper
    encoders = data.encoders.copy()
    encoders[4, 0] += 500.0
    result = calibrate(example_geometry("start"), dataclasses.replace(data, encoders=encoders),
                       free=("base", "platform"))
    assert not result.converged  # the misfit exit stays (issue 13)
    first = result.outliers[0]
    assert (first["pose"], first["sensor"], first["gross"]) == ("5", "l1", True)
    assert first["residual"] < -300  # the model gives far less than the 534 read
    assert "pose 5 l1" in result.message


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
    main(["calibrate", str(tmp_path / "start.toml"), str(path), "--free", "base,platform",
          "-o", str(tmp_path / "cal.toml"), "--summary", str(summary)])
    out = capsys.readouterr().out
    assert f"gross: pose 101 (line {line}) bb2" in out
    first = json.loads(summary.read_text())["outliers"][0]
    assert (first["pose"], first["line"], first["sensor"], first["gross"]) == ("101", line, "bb2", True)
