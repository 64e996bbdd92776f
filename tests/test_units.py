"""The units check: readings whose size fits another length unit are refused before any solving.

Every case converts correct data (simulated with the geometry's units) into another unit and expects
the refusal to name that unit; the same data in the right units, the shipped example, a robot read in
revolutions and displacement sensors must pass.
"""

import logging
from pathlib import Path

import numpy as np
import pytest

from hexcal import io
from hexcal.analysis import analyze
from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.diagnostics import diagnose
from hexcal.errors import DataError
from hexcal.examples import example_geometry
from hexcal.geometry import Tracker
from hexcal.measurements import Measurements
from hexcal.simulation import paper_sequence, random_poses, simulate, symmetric_hexapod
from hexcal.units import check_encoder_units, check_units
from hexcal.validate import validate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
#: Millimetres per unit of the units data may be given in.
TO_MM = {"mm": 1.0, "m": 1000.0, "um": 0.001, "in": 25.4}


def in_unit(data, geometry, unit, encoders=True, sensors=True, trackers=True):
    """``data`` (in the geometry's units) with the chosen readings re-expressed in ``unit``."""
    factor = geometry.millimetres_per_unit / TO_MM[unit]

    def scaled(readings):
        positions = np.array(readings)
        positions[:, :3] *= factor
        return positions

    return Measurements(encoders=data.encoders * factor if encoders else data.encoders,
                        sensors=data.sensors * factor if sensors else data.sensors,
                        trackers={name: scaled(values) if trackers else values
                                  for name, values in data.trackers.items()},
                        labels=data.labels, source="data/x.csv")


def absolute_encoders(geometry):
    """``geometry`` whose encoders read the whole leg length (offsets 0), as many industrial hexapods do."""
    return geometry.replace(offsets=np.zeros(6), strokes=geometry.strokes + geometry.offsets[:, None])


@pytest.fixture(scope="module")
def freehex_case():
    truth = example_geometry()
    return truth, simulate(truth, paper_sequence(truth))


def revolution_robot():
    """A 1 m-class robot read in revolutions (70 mm each) with a motion-capture system, mm."""
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    scale = np.linspace(69.0, 71.0, 6)
    mocap = Tracker("mocap", "pose", [1500.0, -800.0, 300.0, 0.0, 0.0, 0.3], [0.0, 0.0, 40.0, 0.0, 0.0, 0.0])
    return geometry.without_sensors(encoder_scale=scale, strokes=geometry.strokes / scale[:, None], trackers=(mocap,))


@pytest.mark.parametrize("unit", ["m", "in", "um"])
def test_sensor_readings_in_another_unit_are_refused(freehex_case, unit):
    truth, data = freehex_case
    with pytest.raises(DataError) as caught:
        check_units(truth, in_unit(data, truth, unit, encoders=False))
    message = str(caught.value)
    assert message.startswith(f"data/x.csv: sensor readings look like {unit} (median ")
    assert "while the geometry is in mm" in message
    assert "\n" not in message
    # the whole file in that unit: the encoders tell first where they can (their offsets hide m and inches)
    expected = "limb" if unit == "um" else "sensor"
    with pytest.raises(DataError, match=f"data/x.csv: {expected} readings look like {unit} "):
        check_units(truth, in_unit(data, truth, unit))


@pytest.mark.parametrize("unit", ["m", "in"])
def test_absolute_encoders_in_another_unit_are_refused(freehex_case, unit):
    truth, data = freehex_case
    geometry = absolute_encoders(truth)
    readings = data.encoders + truth.offsets
    with pytest.raises(DataError, match=f"data/x.csv: limb readings look like {unit} .* geometry is in mm"):
        check_encoder_units(geometry, readings * truth.millimetres_per_unit / TO_MM[unit], "data/x.csv")
    check_encoder_units(geometry, readings, "data/x.csv")


def test_encoders_beyond_their_strokes_name_the_unit():
    """A geometry in m, readings in mm: both the leg lengths and the strokes say mm."""
    geometry = symmetric_hexapod(0.6, 0.35, 0.8, units="m", stroke=0.3, rng=7)
    data = simulate(geometry, random_poses(geometry, 20, rng=1))
    check_units(geometry, data)
    with pytest.raises(DataError, match=r"limb readings look like mm .* geometry is in m"):
        check_units(geometry, in_unit(data, geometry, "mm"))
    # the strokes alone (offsets so long that the leg lengths hardly change) also tell
    long_offsets = geometry.replace(offsets=geometry.offsets * 50)
    with pytest.raises(DataError, match="limb readings look like mm"):
        check_encoder_units(long_offsets, data.encoders * 1000)


def test_tracker_positions_in_another_unit_are_refused():
    robot = revolution_robot()
    data = simulate(robot, random_poses(robot, 20, rng=2))
    check_units(robot, data)  # revolutions are not lengths: their size is not checked against mm
    with pytest.raises(DataError, match=r"tracker positions look like m .* geometry is in mm"):
        check_units(robot, in_unit(data, robot, "m", encoders=False))


def test_right_units_pass_everywhere(freehex_case, large_hexapod):
    truth, data = freehex_case
    check_units(truth, data)
    check_units(absolute_encoders(truth), Measurements(encoders=data.encoders + truth.offsets, sensors=data.sensors))
    for units, factor in (("mm", 1.0), ("m", 1e-3), ("um", 1e3)):
        robot = symmetric_hexapod(600 * factor, 350 * factor, 800 * factor, units=units, stroke=300 * factor, rng=7)
        check_units(robot, simulate(robot, random_poses(robot, 20, rng=3)))
    # encoders reading 0 at the zero pose, small steps about it (no strokes): small readings are normal
    zeroed = symmetric_hexapod(600.0, 350.0, 800.0, sensors=6, rng=7)
    check_units(zeroed, simulate(zeroed, paper_sequence(zeroed, step=0.1)))


@pytest.mark.parametrize("geometry, data", [("freehex_start.toml", "freehex_paper.csv"),
                                            ("reallike_start.toml", "reallike_session1.csv"),
                                            ("reallike_truth.toml", "reallike_session2.csv")])
def test_shipped_examples_pass(geometry, data):
    """The Free-Hex (mm, ball-bars) and the real-like robot (revolutions, motion capture)."""
    start = io.load_geometry(EXAMPLES / geometry)
    check_units(start, io.load_measurements(EXAMPLES / data, start))


def test_displacement_sensors_are_not_checked(freehex_case):
    truth, _ = freehex_case
    lengths = np.linalg.norm(truth.sensor_platform_points - truth.sensor_base_points, axis=1)
    gauges = truth.replace(sensor_kinds=("displacement",) * 3, sensor_zeros=lengths - 0.5)
    check_units(gauges, simulate(gauges, paper_sequence(gauges)))


def test_a_single_short_sensor_is_a_displacement_hint_not_a_unit(freehex_case):
    truth, data = freehex_case
    sensors = data.sensors.copy()
    sensors[:, 2] -= 105.0  # bb3 is a dial gauge reading about 8 mm
    gauge = Measurements(encoders=data.encoders, sensors=sensors, source="data/x.csv")
    check_units(truth, gauge)
    hints = [f.message for f in diagnose(truth, gauge) if "displacement sensor" in f.message]
    assert len(hints) == 1 and hints[0].startswith("data/x.csv: sensor bb3 reads 8")


def test_calibrate_analyze_and_validate_refuse_before_solving(freehex_case, caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")
    truth, data = freehex_case
    metres = in_unit(data, truth, "m")
    for run in (lambda: calibrate(truth, metres, free="base"),
                lambda: analyze(truth, data.true_poses, "base", data=metres),
                lambda: validate(truth, metres)):
        with pytest.raises(DataError, match="sensor readings look like m"):
            run()


def test_command_line_exits_2_with_one_line(tmp_path, freehex_case, capsys):
    truth, data = freehex_case
    geometry_file, data_file = tmp_path / "freehex.toml", tmp_path / "metres.csv"
    io.save_geometry(absolute_encoders(truth), geometry_file)
    metres = Measurements(encoders=(data.encoders + truth.offsets) / 1000, sensors=data.sensors / 1000)
    io.save_measurements(metres, truth, data_file)
    capsys.readouterr()
    for command in (["calibrate", str(geometry_file), str(data_file), "--free", "base", "-o", str(tmp_path / "c.toml")],
                    ["validate", str(geometry_file), str(data_file)],
                    ["analyze", str(geometry_file), str(data_file), "--free", "base"],
                    ["fk", str(geometry_file), "--input", str(data_file), "-o", str(tmp_path / "poses.csv")]):
        assert main(command) == 2, command
        error = capsys.readouterr().err.strip()
        assert error.count("\n") == 0 and "look like m (median 0." in error and "geometry is in mm" in error, error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["freehex.toml", "metres.csv"]

