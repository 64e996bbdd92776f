"""Missing readings: an empty or nan sensor cell leaves that equation out; too few readings is an error."""

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hexcal import DataError, calibrate
from hexcal.cli import main
from hexcal.geometry import pack
from hexcal.io import load_measurements, save_geometry, save_measurements
from hexcal.measurements import Measurements
from hexcal.simulation import paper_sequence, simulate

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _drop(data, fraction, rng):
    """``data`` with ``fraction`` of the sensor cells set to NaN (missing), and the mask of them."""
    mask = rng.random(data.sensors.shape) < fraction
    return replace(data, sensors=np.where(mask, np.nan, data.sensors)), mask


@pytest.mark.parametrize("loss", ["linear", "huber", "cauchy"])
def test_twenty_percent_missing_recovers_truth(freehex, freehex_start, freehex_paper_data, loss):
    data, mask = _drop(freehex_paper_data, 0.2, np.random.default_rng(11))
    assert 0.17 < mask.mean() < 0.23
    result = calibrate(freehex_start, data, free="base,platform", loss=loss)
    assert result.converged, result.message
    assert np.abs(result.geometry.base_joints - freehex.base_joints).max() < 1e-6
    assert np.abs(result.geometry.platform_joints - freehex.platform_joints).max() < 1e-6
    sensor_columns = [k for k, kind in enumerate(result.row_kinds) if kind == "sensor"]
    assert np.array_equal(np.isnan(result.residuals[:, sensor_columns]), mask)
    assert result.residual_statistics()[freehex.sensor_names[0]]["count"] == int(np.sum(~mask[:, 0]))


def test_missing_cell_is_left_out_not_zero(freehex, freehex_start, freehex_paper_data):
    """A wrong reading moves the result; the same reading marked missing does not."""
    sensors = freehex_paper_data.sensors.copy()
    sensors[5:40, 1] += 0.2
    wrong = calibrate(freehex_start, replace(freehex_paper_data, sensors=sensors), free="base")
    sensors[5:40, 1] = np.nan
    missing = calibrate(freehex_start, replace(freehex_paper_data, sensors=sensors), free="base")
    assert missing.converged, missing.message
    assert np.abs(missing.geometry.base_joints - freehex.base_joints).max() < 1e-6
    assert np.abs(wrong.geometry.base_joints - freehex.base_joints).max() > 1e-3


def test_missing_cells_from_file(tmp_path, freehex, freehex_start, freehex_paper_data):
    """Empty and ``nan`` cells in a CSV file both read as missing and calibrate like NaN in memory."""
    save_measurements(freehex_paper_data, freehex, tmp_path / "full.csv")
    lines = (tmp_path / "full.csv").read_text().splitlines()
    header = lines[0].split(",")
    column = header.index(freehex.sensor_names[2])
    for row in range(1, len(lines), 3):
        cells = lines[row].split(",")
        cells[column] = "" if row % 2 else "nan"
        lines[row] = ",".join(cells)
    (tmp_path / "holes.csv").write_text("\n".join(lines) + "\n")
    data = load_measurements(tmp_path / "holes.csv", freehex)
    expected = np.zeros(freehex_paper_data.count, dtype=bool)
    expected[0::3] = True
    assert np.array_equal(np.isnan(data.sensors[:, 2]), expected)
    assert not np.isnan(data.sensors[:, :2]).any()
    result = calibrate(freehex_start, data, free="base")
    assert result.converged
    assert np.abs(result.geometry.base_joints - freehex.base_joints).max() < 1e-6


def test_sensor_without_any_reading(freehex, freehex_start, freehex_paper_data, caplog):
    """With one of the three sensors silent, the base joints lose one direction: said, not hidden."""
    sensors = freehex_paper_data.sensors.copy()
    sensors[:, 0] = np.nan
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = calibrate(freehex_start, replace(freehex_paper_data, sensors=sensors), free="base")
    name = freehex.sensor_names[0]
    assert any(f"sensor {name} has no readings" in r.getMessage() for r in caplog.records)
    assert result.converged, result.message
    assert name not in result.residual_statistics()
    assert result.rank == 17 and len(result.undetermined) == 1
    assert {e["parameter"] for e in result.undetermined[0]} <= {f"limb{i}.base.z" for i in range(1, 7)}
    # what the data do determine fits them exactly
    assert np.nanmax(np.abs(result.residuals)) < 1e-8


def test_sensor_without_readings_makes_its_points_unidentifiable(freehex, freehex_start, freehex_paper_data):
    """Freeing the points of a sensor that never read anything: reported, not silently 'calibrated'."""
    sensors = freehex_paper_data.sensors.copy()
    sensors[:, 0] = np.nan
    result = calibrate(freehex_start, replace(freehex_paper_data, sensors=sensors), free="base,sensors")
    name = freehex.sensor_names[0]
    assert result.rank < len(result.parameter_names)
    named = {entry["parameter"] for direction in result.unidentifiable for entry in direction}
    assert any(parameter.startswith(f"{name}.platform") for parameter in named)
    # its points stay at the start estimate
    assert np.array_equal(result.geometry.sensor_platform_points[0], freehex_start.sensor_platform_points[0])


def test_too_few_readings_gives_the_counts(freehex, freehex_start):
    data = simulate(freehex, paper_sequence(freehex, steps=1, repeats=1)[:3])
    with pytest.raises(DataError) as error:
        calibrate(freehex_start, data, free="base,platform")
    message = str(error.value)
    # 3 poses: 18 encoder + 9 sensor equations for 36 parameters + 18 pose coordinates
    for count in ("27", "18 encoder", "9 sensor", "54 unknowns", "36 parameters", "3 poses"):
        assert count in message, message


def test_too_few_after_removing_missing(freehex, freehex_start):
    """Missing cells do not count: enough rows, too few actual readings."""
    data = simulate(freehex, paper_sequence(freehex, steps=1, repeats=1))  # 13 poses, 39 sensor cells
    calibrate(freehex_start, data, free="base,platform")  # 39 >= 36: allowed
    sensors = data.sensors.copy()
    sensors[:4] = np.nan
    with pytest.raises(DataError, match="27 sensor"):
        calibrate(freehex_start, replace(data, sensors=sensors), free="base,platform")


def test_cli_too_few_readings_exit_2(tmp_path, freehex, freehex_start, capsys):
    save_geometry(freehex_start, tmp_path / "start.toml")
    save_measurements(simulate(freehex, paper_sequence(freehex, steps=1, repeats=1)[:3]), freehex,
                      tmp_path / "few.csv")
    code = main(["calibrate", str(tmp_path / "start.toml"), str(tmp_path / "few.csv"), "--free", "base,platform",
                 "-o", str(tmp_path / "out.toml"), "--summary", str(tmp_path / "summary.json")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("hexcal: error: too few readings") and err.count("\n") == 1
    assert "54 unknowns" in err
    assert not (tmp_path / "out.toml").exists() and not (tmp_path / "summary.json").exists()


@pytest.mark.parametrize("row", [10, 120, 240])
def test_one_blank_reading_does_not_slow_the_fit(freehex_start, row):
    """One blank bb2 cell at the end of a motor's travel (of 723 sensor readings), Table 2 start.

    It used to send the Levenberg-Marquardt path into a curved valley where it crawled: 48-64
    iterations instead of 9 for the same fit (the geodesic acceleration follows the valley).
    """
    data = load_measurements(EXAMPLES / "freehex_paper.csv", freehex_start)
    complete = calibrate(freehex_start, data, free="base,platform")
    sensors = np.array(data.sensors)
    sensors[row, 1] = np.nan
    blank = calibrate(freehex_start, Measurements(encoders=data.encoders, sensors=sensors, labels=data.labels),
                      free="base,platform")
    assert complete.converged and blank.converged
    assert blank.iterations <= 1.5 * complete.iterations, (blank.iterations, complete.iterations)
    # the same fit: the one reading moves the joints by far less than their std
    difference = pack(blank.geometry) - pack(complete.geometry)
    assert np.all(np.abs(difference[blank.geometry.layout.indices(["base", "platform"])]) < complete.std)
