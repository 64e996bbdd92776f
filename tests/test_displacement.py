"""Displacement sensors (draw-wire, LVDT, dial gauge): a length less an unknown zero.

The zero is one parameter per displacement sensor (group ``sensor-zeros``, names ``bb1.zero``). Checked
here: the geometry's layout and validation, the file round trip, the reading model against the plain
distance, noise-free recovery of joints and zeros by both solvers, the mirror twin, and that a sensor
declared with the wrong kind shows in the residuals of that sensor. The model's analytic Jacobian
column for the zero is checked against finite differences in ``test_calibration_model.py``.
"""

import logging

import numpy as np
import pytest

from hexcal import io
from hexcal.analysis import analyze
from hexcal.calibration import calibrate
from hexcal.calibration.mirror import mirror_twin
from hexcal.design import design_poses
from hexcal.errors import GeometryError
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.kinematics import encoder_readings, sensor_distances, sensor_readings
from hexcal.simulation import paper_sequence, perturb, random_poses, simulate
from hexcal.validate import validate

MM = 1e-6  # the recovery tolerance, mm
GAUGE_TRAVEL = 5.0  # what the sensors read at the zero pose, mm


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")  # the paper sequence repeats its poses


def with_displacement(geometry, kinds, travel=GAUGE_TRAVEL):
    """``geometry`` with the given sensor kinds; each displacement sensor reads ``travel`` at the zero pose."""
    lengths = np.linalg.norm(geometry.sensor_platform_points - geometry.sensor_base_points, axis=1)
    zeros = np.where(np.array(kinds) == "displacement", lengths - travel, 0.0)
    return geometry.replace(sensor_kinds=tuple(kinds), sensor_zeros=zeros)


@pytest.fixture(scope="module")
def gauges():
    """The Free-Hex with three dial gauges (zeros of about 108 mm) and its noise-free paper sequence."""
    truth = with_displacement(example_geometry("reference"), ["displacement"] * 3)
    return truth, simulate(truth, paper_sequence(truth))


def gauge_start(truth, offsets=(3.0, -2.0, 1.0)):
    """The paper's Table 2 start, with zeros a few mm off."""
    start = example_geometry("start")
    return start.replace(sensor_kinds=truth.sensor_kinds, sensor_zeros=truth.sensor_zeros + np.array(offsets))


def test_layout_names_groups_and_vector():
    geometry = with_displacement(example_geometry(), ["displacement", "distance", "displacement"])
    layout = geometry.layout
    zeros = layout.indices(["sensor-zeros"])
    assert [layout.names[k] for k in zeros] == ["bb1.zero", "bb3.zero"]
    assert len(layout) == len(example_geometry().layout) + 2
    np.testing.assert_array_equal(pack(geometry, "sensor-zeros"), geometry.sensor_zeros[[0, 2]])
    moved = unpack(geometry, [10.0, 20.0], "sensor-zeros")
    np.testing.assert_array_equal(moved.sensor_zeros, [10.0, 0.0, 20.0])
    np.testing.assert_array_equal(pack(moved, "base"), pack(geometry, "base"))
    assert example_geometry().layout.indices(["sensor-zeros"]).size == 0


def test_readings_are_the_distance_less_the_zero(rng):
    geometry = with_displacement(example_geometry(), ["displacement", "distance", "displacement"])
    poses = random_poses(geometry, 20, rng)
    expected = sensor_distances(geometry, poses) - [geometry.sensor_zeros[0], 0.0, geometry.sensor_zeros[2]]
    np.testing.assert_allclose(sensor_readings(geometry, poses), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(simulate(geometry, poses).sensors, expected, rtol=0, atol=1e-12)
    assert np.all(np.abs(sensor_readings(geometry, np.zeros(6))[[0, 2]] - GAUGE_TRAVEL) < 1e-9)


@pytest.mark.parametrize("changes, expected", [
    ({"sensor_kinds": ("dial", "distance", "distance")}, "kind: expected one of distance, displacement"),
    ({"sensor_kinds": ("distance",)}, "sensor kinds: expected 3"),
    ({"sensor_zeros": [1.0, 0.0, 0.0]}, "only a displacement sensor has a zero"),
    ({"sensor_kinds": ("displacement",) * 3, "sensor_zeros": [np.nan, 0, 0]}, "sensor zeros: non-finite"),
])
def test_bad_kinds_and_zeros_are_refused(changes, expected):
    with pytest.raises(GeometryError, match=expected):
        example_geometry().replace(**changes)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_file_round_trip_is_exact(tmp_path, suffix):
    geometry = with_displacement(example_geometry(), ["displacement", "distance", "displacement"])
    geometry = geometry.replace(sensor_zeros=geometry.sensor_zeros + np.array([0.1, 0.0, -1e-7]))
    path = tmp_path / f"gauges{suffix}"
    io.save_geometry(geometry, path)
    back = io.load_geometry(path)
    assert back.sensor_kinds == geometry.sensor_kinds
    np.testing.assert_array_equal(back.sensor_zeros, geometry.sensor_zeros)
    np.testing.assert_array_equal(pack(back), pack(geometry))
    written = io.geometry_to_dict(geometry)["sensor"]
    assert [("kind" in s, "zero" in s) for s in written] == [(True, True), (False, False), (True, True)]


@pytest.mark.parametrize("entry, expected", [
    ('kind = "lvdt"', "[[sensor]] 1: key 'kind': expected 'distance' or 'displacement', got 'lvdt'"),
    ("zero = 3.0", "[[sensor]] 1: key 'zero': only a displacement sensor has a zero"),
    ('kind = "displacement"\nzero = "3"', "[[sensor]] 1: key 'zero': expected a number"),
])
def test_bad_sensor_entries_in_files_are_named(tmp_path, entry, expected):
    path = tmp_path / "start.toml"
    io.save_geometry(example_geometry(), path)
    lines = path.read_text().splitlines()
    first = lines.index("[[sensor]]")
    path.write_text("\n".join(lines[:first + 1] + entry.splitlines() + lines[first + 1:]) + "\n")
    with pytest.raises(GeometryError) as caught:
        io.load_geometry(path)
    key = expected.split("key '")[1].split("'")[0]
    line = first + 2 + next(k for k, text in enumerate(entry.splitlines()) if text.startswith(key))
    assert str(caught.value).startswith(f"{path}, line {line}: ")  # the entry's own line
    assert expected in str(caught.value)


@pytest.mark.parametrize("method", ["ml", "paper"])
@pytest.mark.parametrize("free", ["base,sensor-zeros", "base,platform,sensor-zeros"])
def test_noise_free_recovery_of_joints_and_zeros(gauges, method, free):
    truth, data = gauges
    start = gauge_start(truth)
    result = calibrate(start, data, free=free, method=method)
    assert result.converged, result.message
    assert result.rank == len(result.parameter_names)
    assert {"bb1.zero", "bb2.zero", "bb3.zero"} <= set(result.parameter_names)
    assert np.max(np.abs(result.geometry.sensor_zeros - truth.sensor_zeros)) < MM
    assert np.max(np.abs(result.geometry.base_joints - truth.base_joints)) < MM
    assert np.max(np.abs(result.geometry.platform_joints - truth.platform_joints)) < MM


def test_recovery_with_free_frames_and_mixed_kinds(large_hexapod, rng):
    """Sensor points and targets free beside the zeros: the frame conventions leave the zeros alone."""
    truth = with_displacement(large_hexapod, ["displacement", "distance"] * 3, travel=50.0)
    data = simulate(truth, random_poses(truth, 80, rng=3))
    free = "base,platform,offsets,sensors,targets,sensor-zeros"
    start = perturb(truth, free, 20.0, rng)
    result = calibrate(start, data, free=free, frame="start")
    assert result.converged, result.message
    assert result.rank == len(result.parameter_names) - 12
    assert np.max(np.abs(result.geometry.sensor_zeros - truth.sensor_zeros)) < MM
    validation = validate(result.geometry, simulate(truth, random_poses(truth, 10, rng=4)))
    assert max(validation.readings[name]["rms"] for name in truth.sensor_names) < MM


def test_validate_registers_gauges_set_up_again(gauges):
    """A later session whose gauges were zeroed elsewhere: --register fits the zeros, nothing else."""
    truth, _ = gauges
    later_truth = truth.replace(sensor_zeros=truth.sensor_zeros + np.array([0.4, -0.3, 0.2]))
    later = simulate(later_truth, random_poses(truth, 30, rng=5))
    plain = validate(truth, later)
    assert plain.readings["bb1"]["rms"] > 0.1
    registered = validate(truth, later, register=True)
    assert max(registered.readings[name]["rms"] for name in truth.sensor_names) < MM
    np.testing.assert_allclose(registered.geometry.sensor_zeros, later_truth.sensor_zeros, atol=MM)
    np.testing.assert_array_equal(registered.geometry.base_joints, truth.base_joints)


def test_analyze_and_design_know_the_zeros(gauges):
    truth, data = gauges
    analysis = analyze(truth, data.true_poses, "base,sensor-zeros", data=data)
    assert analysis.identifiable == 21
    assert {"bb1.zero", "bb2.zero", "bb3.zero"} <= set(analysis.std_by_name())
    designed = design_poses(truth, 30, free="base,sensor-zeros", rng=1, candidates=300)
    assert designed.poses.shape == (30, 6)


def test_the_analysis_verdict_compares_the_zeros_with_the_other_lengths(gauges):
    # one gauge a thousand times noisier than the others: its zero is the least certain length, far above
    # the offsets (the verdict compares like with like, the zeros being lengths)
    truth, data = gauges
    noisy = truth.replace(sensor_sigmas=np.array([1.0, 0.001, 0.001]), encoder_sigma=0.001)
    analysis = analyze(noisy, data.true_poses, "offsets,sensor-zeros", data=data)
    std = analysis.std_by_name()
    assert max(std, key=std.get) == "bb1.zero"
    assert std["bb1.zero"] > 3.0 * np.median(list(std.values()))
    assert f"bb1.zero poorly determined (±{std['bb1.zero']:.2g} mm)" in analysis.verdict()


def test_mirror_twin_explains_displacement_readings(gauges):
    truth, data = gauges
    twin, twin_poses = mirror_twin(truth, data.true_poses, "base,platform,sensor-zeros")
    np.testing.assert_array_equal(twin.sensor_zeros, truth.sensor_zeros)
    np.testing.assert_allclose(encoder_readings(twin, twin_poses), data.encoders, atol=1e-9)
    np.testing.assert_allclose(sensor_readings(twin, twin_poses), data.sensors, atol=1e-9)


def worst_sensor(result, geometry):
    """The sensor with the largest residual rms in the result's per-equation statistics."""
    statistics = result.summary()["residuals"]
    return max(geometry.sensor_names, key=lambda name: statistics[name]["rms"])


@pytest.mark.parametrize("gauge", ["s2", "s5"])
def test_a_displacement_sensor_declared_as_distance_shows_in_its_residuals(large_hexapod, gauge):
    """One draw-wire sensor of six (zero about 25 mm) declared as a ball-bar: its residuals are the largest."""
    kinds = ["displacement" if name == gauge else "distance" for name in large_hexapod.sensor_names]
    truth = with_displacement(large_hexapod, kinds, travel=400.0)
    data = simulate(truth, random_poses(truth, 80, rng=3))
    declared = truth.replace(sensor_kinds=None, sensor_zeros=None)
    # with the instruments' noise stated (estimated from the data, it would grow to absorb the misfit)
    result = calibrate(declared, data, free="base", sigma_encoder=0.001, sigma_sensor=0.001)
    assert worst_sensor(result, truth) == gauge
    assert result.chi2_per_dof > 1e4  # far above the stated 1 µm noise


def test_a_distance_sensor_declared_as_displacement_finds_a_zero_of_zero():
    """The reverse costs nothing but redundancy: the zero comes out 0."""
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth))
    declared = example_geometry("start").replace(sensor_kinds=("displacement",) * 3, sensor_zeros=[0.5, -0.5, 0.2])
    result = calibrate(declared, data, free="base,sensor-zeros")
    assert result.converged, result.message
    assert np.max(np.abs(result.geometry.sensor_zeros)) < MM


def test_command_line_simulate_calibrate_with_gauges(tmp_path, gauges, capsys):
    """The files carry kind and zero; simulate reads the gauges, calibrate writes the zeros back."""
    from hexcal.cli import main

    truth, _ = gauges
    truth_file, start_file = tmp_path / "truth.toml", tmp_path / "start.toml"
    io.save_geometry(truth, truth_file)
    io.save_geometry(gauge_start(truth), start_file)
    data_file, calibrated_file = tmp_path / "gauges.csv", tmp_path / "calibrated.toml"
    assert main(["simulate", str(truth_file), "-o", str(data_file)]) == 0
    data = io.load_measurements(data_file, truth)
    assert np.all(np.abs(data.sensors[0] - GAUGE_TRAVEL) < 1e-9)  # the zero pose comes first
    assert main(["calibrate", str(start_file), str(data_file), "--free", "base,platform,sensor-zeros",
                 "-o", str(calibrated_file)]) == 0
    calibrated = io.load_geometry(calibrated_file)
    assert calibrated.sensor_kinds == ("displacement",) * 3
    assert np.max(np.abs(calibrated.sensor_zeros - truth.sensor_zeros)) < MM


def test_unknown_zeros_start_where_the_readings_put_them(gauges):
    """Zeros left at 0 (unknown): the solvers start from distance less reading at the start poses."""
    from hexcal.calibration import _zeros_from_readings

    truth, data = gauges
    unknown = truth.replace(sensor_zeros=np.zeros(3))
    started = _zeros_from_readings(unknown, data, data.true_poses, truth.layout.indices(["sensor-zeros"]))
    np.testing.assert_allclose(started.sensor_zeros, truth.sensor_zeros, atol=1e-9)
    kept = _zeros_from_readings(unknown, data, data.true_poses, truth.layout.indices(["base"]))
    np.testing.assert_array_equal(kept.sensor_zeros, 0.0)  # not free: not moved
    result = calibrate(gauge_start(truth, offsets=-truth.sensor_zeros), data, free="base,platform,sensor-zeros",
                       sigma_encoder=0.001, sigma_sensor=0.001)
    assert result.converged, result.message
    assert result.iterations < 120  # measured 89; from the zeros left at 0: 181
    assert np.max(np.abs(result.geometry.sensor_zeros - truth.sensor_zeros)) < MM
