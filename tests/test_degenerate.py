"""Degenerate set-ups are diagnosed before solving, saying what and where; never a quiet wrong answer."""

import json
import logging
from dataclasses import replace

import numpy as np
import pytest

from hexcal import DataError, calibrate
from hexcal.cli import main
from hexcal.diagnostics import diagnose
from hexcal.io import load_measurements, save_geometry, save_measurements
from hexcal.measurements import Measurements
from hexcal.simulation import paper_sequence, simulate

SIGMA = 1e-3


@pytest.fixture(scope="module")
def labelled(freehex):
    """37 poses of the paper sequence, labelled P0..P36, noise 1 um."""
    poses = paper_sequence(freehex, steps=3, repeats=1)
    return simulate(freehex, poses, noise_encoder=SIGMA, noise_sensor=SIGMA, rng=2,
                    labels=[f"P{k}" for k in range(len(poses))])


@pytest.fixture(scope="module")
def sequence(freehex):
    """121 poses of the paper sequence, noise 1 um."""
    return simulate(freehex, paper_sequence(freehex, repeats=1), noise_encoder=SIGMA, noise_sensor=SIGMA, rng=4)


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def _calibrate(start, data, **options):
    options.setdefault("free", "base,platform")
    return calibrate(start, data, sigma_encoder=SIGMA, sigma_sensor=SIGMA, **options)


def test_coincident_base_joints_in_start_warn_and_ml_converges(freehex_start, sequence, caplog):
    joints = freehex_start.base_joints.copy()
    joints[1] = joints[0]
    start = replace(freehex_start, base_joints=joints)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = _calibrate(start, sequence)
    assert "start geometry: base joints of limbs 1 and 2 coincide" in _warnings(caplog)
    assert result.converged, result.message
    reference = _calibrate(freehex_start, sequence)
    std = reference.std
    assert np.max(np.abs(result.parameters - reference.parameters)[std > 0] / std[std > 0]) < 1e-3


def test_collinear_targets_warn(freehex_start, labelled, caplog):
    targets = freehex_start.sensor_base_points.copy()
    targets[1] = targets[0] + 0.3 * (targets[2] - targets[0])
    start = replace(freehex_start, sensor_base_points=targets)
    assert any("targets lie on one line" in f.message for f in diagnose(start, labelled))
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        _calibrate(start, labelled, free="base")
    assert any("targets lie on one line" in m for m in _warnings(caplog))


def test_duplicate_poses_warn_naming_them(freehex, freehex_start, labelled, caplog):
    rows = [*range(labelled.count), 4, 9]
    data = Measurements(encoders=labelled.encoders[rows], sensors=labelled.sensors[rows], trackers={},
                        labels=(*labelled.labels, "again4", "again9"))
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = _calibrate(freehex_start, data, free="base")
    assert result.converged
    [message] = [m for m in _warnings(caplog) if "every reading repeats exactly" in m]
    assert "P4" in message and "P9" in message and "P5" not in message
    assert "a row given twice?" in message


def test_replicated_poses_are_information_not_a_warning(freehex, freehex_start, caplog):
    # the paper's sequence commands every pose twice: the encoders repeat, the ball-bars read anew
    poses = paper_sequence(freehex, steps=3, repeats=2)
    data = simulate(freehex, poses, noise_sensor=SIGMA, rng=5)
    assert np.unique(data.encoders, axis=0).shape[0] < data.count
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = _calibrate(freehex_start, data, free="base")
    assert result.converged
    assert not [m for m in _warnings(caplog) if "repeat" in m or "same encoder" in m]
    [info] = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO and "replicates" in r.getMessage()]
    assert "measure repeatability" in info and "2 times" in info


def test_readings_outside_strokes_name_pose_line_and_limb(tmp_path, freehex, freehex_start, labelled, caplog):
    encoders = labelled.encoders.copy()
    encoders[5, 0] = 75.0
    encoders[9, 3] = -2.0
    save_measurements(replace(labelled, encoders=encoders), freehex, tmp_path / "data.csv")
    data = load_measurements(tmp_path / "data.csv", freehex_start)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        _calibrate(freehex_start, data, free="base")
    messages = [m for m in _warnings(caplog) if "stroke" in m]
    assert len(messages) == 2
    assert "pose P5 (line 7)" in messages[0] and "encoder l1" in messages[0] and "75" in messages[0]
    assert "pose P9 (line 11)" in messages[1] and "encoder l4" in messages[1]
    assert all(str(tmp_path / "data.csv") in m for m in messages)


def test_non_finite_sensor_reading_in_memory_is_an_error_naming_pose_and_sensor(freehex_start, labelled):
    sensors = labelled.sensors.copy()
    sensors[3, 1] = np.inf
    with pytest.raises(DataError, match=rf"pose P3: sensor {freehex_start.sensor_names[1]} reads inf"):
        _calibrate(freehex_start, replace(labelled, sensors=sensors), free="base")


def test_non_finite_encoder_in_memory_is_an_error_naming_row_and_column(labelled):
    encoders = labelled.encoders.copy()
    encoders[4, 2] = np.nan
    with pytest.raises(DataError, match="row 5, column l3"):
        replace(labelled, encoders=encoders)


@pytest.mark.parametrize("cell", ["inf", "-inf", "1e999"])
def test_non_finite_cell_in_file_names_line_and_column(tmp_path, freehex, labelled, cell):
    save_measurements(labelled, freehex, tmp_path / "data.csv")
    lines = (tmp_path / "data.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[6].split(",")
    cells[header.index(freehex.sensor_names[2])] = cell
    lines[6] = ",".join(cells)
    (tmp_path / "data.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"line 7, column {freehex.sensor_names[2]}: .*not finite"):
        load_measurements(tmp_path / "data.csv", freehex)


@pytest.mark.parametrize("value", [0.0, -12.5])
def test_non_positive_distance_is_an_error(freehex_start, labelled, value):
    sensors = labelled.sensors.copy()
    sensors[[2, 8], 0] = value
    with pytest.raises(DataError) as error:
        _calibrate(freehex_start, replace(labelled, sensors=sensors), free="base")
    message = str(error.value)
    assert "poses P2, P8" in message and freehex_start.sensor_names[0] in message and "positive" in message


def test_unreachable_pose_with_start_geometry_is_listed(freehex_start, labelled, caplog):
    encoders = labelled.encoders.copy()
    encoders[5, 0] += 150.0  # limb 1 far longer than the others allow
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = _calibrate(freehex_start, replace(labelled, encoders=encoders), free="base", loss="huber")
    [message] = [m for m in _warnings(caplog) if m.startswith("forward kinematics with the start geometry")]
    assert "pose P5" in message and "36 converged" in message
    # a gross encoder error this large is beyond the robust fit (its pose starts in a wrong basin):
    # it must then not claim success without naming the reading
    assert not result.converged or any(o["pose"] == "P5" and o["sensor"] == "l1" for o in result.outliers)


def test_encoder_gross_error_is_flagged_with_robust_loss(freehex_start, labelled):
    """The pose is flagged; which of its readings is blamed is not always identifiable (a pose has
    only three redundant equations: here a 5 mm l1 error costs less as errors in the three sensors)."""
    encoders = labelled.encoders.copy()
    encoders[5, 0] += 5.0
    reference = _calibrate(freehex_start, labelled, free="base")
    result = _calibrate(freehex_start, replace(labelled, encoders=encoders), free="base", loss="cauchy")
    assert result.converged, result.message
    assert result.outliers and {o["pose"] for o in result.outliers} == {"P5"}
    assert np.max(np.abs(result.parameters - reference.parameters) / reference.std) < 1.0


def test_singular_start_is_listed_and_stall_is_reported(freehex_start, labelled, caplog):
    """All platform joints at one point: FK is singular everywhere; the solver says it stalled."""
    joints = np.repeat(freehex_start.platform_joints.mean(axis=0, keepdims=True), 6, axis=0)
    start = replace(freehex_start, platform_joints=joints)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = _calibrate(start, labelled, max_iterations=5)
    messages = _warnings(caplog)
    assert "start geometry: platform joints of limbs 1 and 6 coincide" in messages
    [fk] = [m for m in messages if m.startswith("forward kinematics")]
    assert "37 singular" in fk and "P0" in fk
    assert not result.converged
    assert result.status in ("stalled", "iteration-limit")
    assert ("no step reduces the cost" in result.message) or ("iteration limit" in result.message)


def test_iteration_limit_says_so(freehex_start, labelled):
    result = _calibrate(freehex_start, labelled, max_iterations=2)
    assert not result.converged and result.status == "iteration-limit"
    assert "iteration limit 2 reached" in result.message
    assert result.summary()["converged"] is False


def test_cli_not_converged_exits_1_without_geometry(tmp_path, freehex, freehex_start, labelled, capsys):
    joints = np.repeat(freehex_start.platform_joints.mean(axis=0, keepdims=True), 6, axis=0)
    save_geometry(replace(freehex_start, platform_joints=joints), tmp_path / "start.toml")
    save_measurements(labelled, freehex, tmp_path / "data.csv")
    code = main(["calibrate", str(tmp_path / "start.toml"), str(tmp_path / "data.csv"), "--free", "base,platform",
                 "-o", str(tmp_path / "out.toml"), "--summary", str(tmp_path / "summary.json"),
                 "--max-iterations", "5"])
    assert code == 1
    captured = capsys.readouterr()
    assert "NOT converged" in captured.out and "Traceback" not in captured.err
    assert "singular" in captured.err
    assert not (tmp_path / "out.toml").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["converged"] is False and summary["message"]


def test_cli_rank_deficiency_is_reported(tmp_path, freehex, freehex_start, labelled, capsys):
    """One sensor never read: the base joints lose a direction, and the output says which."""
    sensors = labelled.sensors.copy()
    sensors[:, 0] = np.nan
    save_geometry(freehex_start, tmp_path / "start.toml")
    save_measurements(replace(labelled, sensors=sensors), freehex, tmp_path / "data.csv")
    code = main(["calibrate", str(tmp_path / "start.toml"), str(tmp_path / "data.csv"), "--free", "base",
                 "-o", str(tmp_path / "out.toml"), "--summary", str(tmp_path / "summary.json")])
    captured = capsys.readouterr()
    assert code == 0
    assert "remain undetermined" in captured.out and ".base.z" in captured.out
    assert f"sensor {freehex.sensor_names[0]} has no readings" in captured.err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["identifiable"] == 17 and len(summary["undetermined"]) == 1


def test_repeated_rows_are_those_numpy_unique_finds():
    # independent route: numpy.unique over the rows as records; NaN equal to NaN, -0 to +0, and many
    # rows sharing few values (so that groups of every size occur)
    from hexcal.diagnostics import _repeated_rows

    rng = np.random.default_rng(7)
    values = rng.integers(0, 3, size=(400, 4)).astype(float)
    values[rng.random(values.shape) < 0.1] = np.nan
    values[rng.random(values.shape) < 0.1] = -0.0
    for rows in (values, values[:1], values[:0], np.unique(np.nan_to_num(values, nan=9.0), axis=0)):
        _, first, counts = np.unique(np.where(np.isnan(rows), np.inf, rows), axis=0, return_index=True,
                                     return_counts=True)
        found, largest = _repeated_rows(rows)
        np.testing.assert_array_equal(found, np.sort(first[counts > 1]))
        assert largest == int(counts.max(initial=0))
