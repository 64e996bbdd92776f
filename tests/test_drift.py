"""Readings that drift with time, found from replicates (a pose read again later in the session)."""

import dataclasses
import logging

import numpy as np
import pytest

from hexcal.calibration import calibrate
from hexcal.calibration.drift import SIGNIFICANCE, drift_notes
from hexcal.examples import example_geometry
from hexcal.geometry import Tracker
from hexcal.simulation import paper_sequence, simulate, with_joint_play

#: mm per pose: 7.2 um over the paper's 241 poses on bb1, half that on bb3, none on bb2.
RATE = 3e-5
PER_SENSOR = np.array([1.0, 0.0, 0.5])


@pytest.fixture(scope="module")
def truth():
    return example_geometry("reference")


def drifted(data, rate=RATE, per_sensor=PER_SENSOR):
    return dataclasses.replace(data, sensors=data.sensors + rate * np.arange(data.count)[:, None] * per_sensor)


@pytest.mark.parametrize("seed", range(6))
def test_no_note_on_white_noise_or_joint_play(truth, seed):
    data = simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=1e-3, rng=seed)
    assert drift_notes(truth, data) == []
    # joint play changes a reading with the pose, not with the time: replicates read alike
    played = with_joint_play(truth, data, 0.3, centre=(40.0, -20.0, 260.0), force=(0.4, 0.2, -1.0))
    assert drift_notes(truth, played) == []


def test_a_drifting_sensor_is_named_with_how_much_a_pose_read_again_reads_more(truth):
    data = drifted(simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=1e-3, rng=1))
    notes = drift_notes(truth, data)
    assert [note.split()[0] for note in notes] == ["bb1", "bb3"]
    # independent route: the replicates of the paper's sequence are its two runs, 120 poses apart
    gap = 120
    for note, rate in zip(notes, RATE * PER_SENSOR[[0, 2]], strict=True):
        assert f"read again {gap} poses later reads " in note and " mm more (" in note
        measured = float(note.split(" poses later reads ")[1].split(" mm")[0])
        errors = float(note.split(" mm more (")[1].split(" standard errors")[0])
        assert errors > SIGNIFICANCE
        assert measured == pytest.approx(rate * gap, abs=3 * measured / errors)  # within 3 standard errors


def test_a_drift_is_found_from_the_replicates_that_were_read(truth):
    """A fifth of the drifting sensor's readings missing: its drift from the others, the others' as before."""
    data = drifted(simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=1e-3, rng=1))
    sensors = data.sensors.copy()
    sensors[np.random.default_rng(3).random(data.count) < 0.2, 0] = np.nan  # bb1
    notes = drift_notes(truth, dataclasses.replace(data, sensors=sensors))
    assert [note.split()[0] for note in notes] == ["bb1", "bb3"]
    assert notes[1] == drift_notes(truth, data)[1]  # bb3, read everywhere
    measured = float(notes[0].split(" poses later reads ")[1].split(" mm")[0])
    errors = float(notes[0].split(" mm more (")[1].split(" standard errors")[0])
    assert measured == pytest.approx(RATE * 120, abs=3 * measured / errors)  # 120 poses apart, as above


def test_a_sensor_drifting_down_reads_less_and_a_tracker_axis_is_named(truth):
    poses = paper_sequence(truth)
    tracked = truth.replace(trackers=(Tracker("lt", "point", np.zeros(6), [0.0, 0.0, 50.0], sigma=(1e-3,)),))
    data = simulate(tracked, poses, noise_encoder=1e-3, noise_sensor=1e-3, noise_tracker=(1e-3, 0.0), rng=2)
    readings = data.trackers["lt"].copy()
    readings[:, 2] -= 1e-4 * np.arange(data.count)
    data = drifted(dataclasses.replace(data, trackers={"lt": readings}), per_sensor=np.array([0.0, -1.0, 0.0]))
    notes = drift_notes(tracked, data)
    assert [note.split()[0] for note in notes] == ["bb2", "lt.z"]
    assert all(" mm less (" in note for note in notes)


def test_a_wild_reading_neither_makes_nor_hides_a_drift(truth):
    data = simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=1e-3, rng=3)
    sensors = data.sensors.copy()
    sensors[200, 1] += 5.0  # bb2 at a late pose: 5 mm off, in a replicate set
    assert drift_notes(truth, dataclasses.replace(data, sensors=sensors)) == []
    sensors[200, 0] += 5.0
    assert [note.split()[0] for note in drift_notes(truth, drifted(dataclasses.replace(data, sensors=sensors)))] == [
        "bb1", "bb3"]


def test_the_calibration_says_so_where_its_residuals_cannot(truth, caplog):
    """7 um of drift over the session moves joints by ~2.6 std at chi2/dof 0.9: only the replicates see it."""
    start = example_geometry("start")
    data = simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=1e-3, rng=1)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = calibrate(start, drifted(data), free="base,platform")
    assert result.converged and result.chi2_per_dof < 1.5
    assert "bb1 readings drift with the order of the poses" in result.message
    assert "bb1 readings drift" in caplog.text
    assert "drift" not in calibrate(start, data, free="base,platform").message
