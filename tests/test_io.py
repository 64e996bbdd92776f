"""Tests of hexcal.io: geometry and measurement files, atomic writes, output checks."""

import copy
import json
import logging
import math
import os
import re
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from hexcal import DataError, GeometryError, Measurements, UsageError
from hexcal.io import (
    check_distinct_inputs,
    check_outputs,
    geometry_format,
    geometry_from_dict,
    geometry_to_dict,
    load_geometry,
    load_measurements,
    save_geometry,
    save_measurements,
    staged_directory,
    toml_text,
    write_bytes_atomic,
    write_json,
    write_text_atomic,
)

SHARED_DATA = Path("/work/shared/data")
PACKAGED = resources.files("hexcal") / "data"


def reference_geometry():
    return load_geometry(PACKAGED / "freehex_reference.toml")


def full_geometry_dict() -> dict:
    """The Free-Hex reference with every optional field set: strokes, sigmas, scale, trackers, tolerances."""
    data = geometry_to_dict(reference_geometry())
    data["limb"][2]["stroke"] = [-5.25, 61.0]
    del data["limb"][4]["stroke"]
    data["sensor"][0]["sigma"] = 0.001
    data["sensor"][2]["sigma"] = 0.0025
    data["encoder"] = {"scale": [75.69, 71.2, 72.3, 70.8, 70.6, 71.3], "sigma": 0.01}
    data["tracker"] = [
        {"name": "mocap", "kind": "pose", "frame": [10.0, -20.0, 5.5, 1.5, -2.25, 90.0],
         "tool": [0.0, 0.0, 250.0, 0.0, 180.0, -45.0], "sigma": [0.3, 0.05]},
        {"name": "lt", "kind": "point", "frame": [1000.0, 0.0, 0.0, 0.0, 0.0, 12.345],
         "point": [0.0, 0.1, 250.0], "sigma": 0.02},
    ]
    data["tolerance"] = {"base": 0.5, "limb1.base.z": 0.1, "tracker-frames": [2.0, 0.1], "mocap.frame.gamma": 0.05}
    data["max_joint_angle"] = 40.0
    data["leg_diameter"] = 25.5
    return data


def full_geometry():
    return geometry_from_dict(full_geometry_dict(), "full")


def assert_same_geometry(first, second):
    for attribute in ("base_joints", "platform_joints", "offsets", "sensor_platform_points",
                      "sensor_base_points", "encoder_scale"):
        assert np.array_equal(getattr(first, attribute), getattr(second, attribute)), attribute
    assert np.array_equal(first.strokes, second.strokes, equal_nan=True)
    assert np.array_equal(first.sensor_sigmas, second.sensor_sigmas, equal_nan=True)
    assert (first.units, first.name, first.sensor_names, first.encoder_sigma) == \
        (second.units, second.name, second.sensor_names, second.encoder_sigma)
    assert first.tolerances == second.tolerances
    assert (first.max_joint_angle, first.leg_diameter) == (second.max_joint_angle, second.leg_diameter)
    assert len(first.trackers) == len(second.trackers)
    for a, b in zip(first.trackers, second.trackers, strict=True):
        assert (a.name, a.kind, a.sigma) == (b.name, b.kind, b.sigma)
        assert np.array_equal(a.frame, b.frame) and np.array_equal(a.tool, b.tool)


# --------------------------------------------------------------------------------------------------
# Geometry files


@pytest.mark.parametrize("suffix", [".toml", ".json", ".JSON"])
def test_geometry_round_trip_is_exact(tmp_path, suffix):
    geometry = full_geometry()
    path = tmp_path / f"calibrated{suffix}"
    save_geometry(geometry, path, header="calibrated by hexcal\nmethod ml")
    assert_same_geometry(load_geometry(path), geometry)
    assert geometry_to_dict(load_geometry(path)) == full_geometry_dict()


def test_geometry_round_trip_of_computed_values(tmp_path):
    rng = np.random.default_rng(3)
    geometry = full_geometry()
    geometry = geometry.replace(base_joints=geometry.base_joints + rng.normal(size=(6, 3)) / 3,
                                offsets=geometry.offsets * (1 + rng.normal(size=6) * 1e-7))
    save_geometry(geometry, tmp_path / "g.toml")
    assert_same_geometry(load_geometry(tmp_path / "g.toml"), geometry)


def test_saved_files_have_their_format(tmp_path):
    save_geometry(full_geometry(), tmp_path / "g.json", header="ignored in JSON")
    save_geometry(full_geometry(), tmp_path / "g.toml", header="first\nsecond")
    assert json.loads((tmp_path / "g.json").read_text())["units"] == "mm"
    lines = (tmp_path / "g.toml").read_text().splitlines()
    assert lines[:2] == ["# first", "# second"]


@pytest.mark.parametrize("name", ["result.yaml", "result.geo", "result", "result.toml.bak"])
def test_a_geometry_file_whose_suffix_names_no_format_is_refused(tmp_path, name):
    with pytest.raises(UsageError, match=r"written as TOML \(.toml\) or JSON \(.json\)"):
        save_geometry(full_geometry(), tmp_path / name)
    assert list(tmp_path.iterdir()) == []
    assert geometry_format(tmp_path / "a.Toml") == "TOML"


def test_toml_is_written_compactly_one_vector_a_line(tmp_path):
    path = tmp_path / "g.toml"
    save_geometry(full_geometry(), path)
    text = path.read_text()
    assert tomllib.loads(text) == full_geometry_dict()
    assert "base = [" in text and "],\n" not in text
    assert len(text.splitlines()) < len(tomli_w.dumps(full_geometry_dict()).splitlines()) / 2
    # no longer than the hand-written packaged file it was read from, comments aside
    save_geometry(reference_geometry(), path)
    written = path.read_text().splitlines()
    shipped = [line for line in (PACKAGED / "freehex_reference.toml").read_text().splitlines()
               if not line.startswith("#")]
    assert len(written) <= len(shipped)


def test_toml_text_reads_back_nested_and_quoted_values():
    data = {"units": "mm", "name": 'a "quoted" name \\ with \u00b5 and \x7f', "weights": [[1.0, 2.0], [3.5e-12, -0.0]],
            "encoder": {"sigma": 1e-300, "scale": [1.0] * 6}, "odd key": True,
            "limb": [{"base": [0.1, 0.2, 0.3], "extra": {"a": 1}}] * 2}
    assert tomllib.loads(toml_text(data)) == data


def test_optional_entries_are_written_only_when_present():
    data = geometry_to_dict(load_geometry(SHARED_DATA / "freehex_table1_reference.toml"))
    assert set(data) == {"units", "name", "limb", "sensor"}
    assert all(set(limb) == {"base", "platform", "offset"} for limb in data["limb"])
    assert all("sigma" not in sensor for sensor in data["sensor"])
    only_sigma = full_geometry_dict()
    del only_sigma["encoder"]["scale"]
    assert geometry_to_dict(geometry_from_dict(only_sigma))["encoder"] == {"sigma": 0.01}


def test_angles_are_degrees_in_files_and_radians_in_memory():
    mocap, lt = full_geometry().trackers
    assert mocap.frame[3:].tolist() == [math.radians(1.5), math.radians(-2.25), math.pi / 2]
    assert mocap.frame[:3].tolist() == [10.0, -20.0, 5.5]
    assert mocap.tool[4] == math.pi
    assert mocap.sigma == (0.3, math.radians(0.05))
    assert lt.sigma == (0.02,)
    assert lt.frame[5] == math.radians(12.345)
    assert lt.tool.tolist() == [0.0, 0.1, 250.0]


def test_pose_limits_are_degrees_in_files_and_radians_in_memory():
    geometry = full_geometry()
    assert geometry.max_joint_angle == math.radians(40.0) and geometry.leg_diameter == 25.5


def test_point_tracker_sigma_may_be_a_list():
    data = full_geometry_dict()
    data["tracker"][1]["sigma"] = [0.5]
    assert geometry_from_dict(data).trackers[1].sigma == (0.5,)


@pytest.mark.parametrize(("packaged", "shared"), [
    ("freehex_reference.toml", "freehex_table1_reference.toml"),
    ("freehex_start.toml", "freehex_table2_initial.toml"),
])
def test_packaged_free_hex_files_match_the_shared_tables(packaged, shared):
    ours, theirs = load_geometry(PACKAGED / packaged), load_geometry(SHARED_DATA / shared)
    assert_same_geometry(ours.replace(strokes=None), theirs)
    assert np.array_equal(ours.strokes, np.tile([0.0, 60.0], (6, 1)))


def test_packaged_free_hex_values():
    reference, start = reference_geometry(), load_geometry(PACKAGED / "freehex_start.toml")
    assert reference.base_joints[0].tolist() == [-120.47, -71.189, 28.396]
    assert reference.platform_joints[5].tolist() == [20.525, -92.762, 212.683]
    assert start.base_joints[2].tolist() == [-24.0, 135.3893, 0.0]
    assert reference.offsets[0] == 180.709562
    assert reference.sensor_names == ("bb1", "bb2", "bb3")
    assert start.sensor_base_points[0].tolist() == [0.01, -79.863, 15.877]
    assert reference.units == "mm"


def _set(path, value):
    """A mutation of the geometry dict: set the value at ``path`` (keys and list indices)."""
    def mutate(data):
        for key in path[:-1]:
            data = data[key]
        data[path[-1]] = value
    return mutate


def _delete(path):
    def mutate(data):
        for key in path[:-1]:
            data = data[key]
        del data[path[-1]]
    return mutate


BAD_GEOMETRIES = [
    (_set(("limb", 2, "bse"), [0, 0, 0]),
     "[[limb]] 3: unknown key 'bse' (expected base, platform, offset, stroke)"),
    (_delete(("limb", 5)), "expected exactly 6 [[limb]] tables, got 5"),
    (_set(("limb",), {"base": [0, 0, 0]}), "key 'limb': expected an array of tables"),
    (_set(("limb", 1), 3), "[[limb]] 2: expected a table, got 3"),
    (_delete(("units",)), "missing key 'units'"),
    (_set(("units",), "cm"), "units: expected one of mm, m, um, got 'cm'"),
    (_set(("units",), 1), "key 'units': expected a string, got 1"),
    (_set(("name",), ["x"]), "key 'name': expected a string"),
    (_set(("foo",), 1), "unknown key 'foo' (expected units, name, limb, sensor, encoder, tracker, tolerance, "
                        "max_joint_angle, leg_diameter)"),
    (_set(("tolerance",), 3), "[tolerance]: expected a table, got 3"),
    (_set(("tolerance", "limb1.base.zz"), 0.1),
     "[tolerance]: unknown parameter group 'limb1.base.zz' (nor a parameter of this geometry); did you mean "
     "'limb1.base.z'?"),
    (_set(("tolerance", "base"), -0.5),
     "[tolerance]: key 'base': expected a positive number or [length, degrees], got -0.5"),
    (_set(("tolerance", "tracker-frames"), [2.0, -1.0]),
     "[tolerance]: key 'tracker-frames': expected a positive number or [length, degrees], got [2.0, -1.0]"),
    (_set(("tolerance", "base"), "0.5"), "[tolerance]: key 'base': expected a number, got '0.5'"),
    (_set(("tolerance", "tracker-frames"), 0.5),
     "tolerance.tracker-frames: the group has lengths and angles: give [length, degrees]"),
    (_set(("max_joint_angle",), 200.0), "key 'max_joint_angle': expected degrees between 0 and 180, got 200"),
    (_set(("max_joint_angle",), "40"), "key 'max_joint_angle': expected a number, got '40'"),
    (_set(("leg_diameter",), -3.0), "leg_diameter: expected a positive number (length units), got -3.0"),
    (_set(("limb", 0, "offset"), True), "[[limb]] 1: key 'offset': expected a number, got true"),
    (_set(("limb", 0, "offset"), "180"), "[[limb]] 1: key 'offset': expected a number, got '180'"),
    (_set(("limb", 1, "base"), [1.0, 2.0]),
     "[[limb]] 2: key 'base': expected a list of 3 numbers, got [1.0, 2.0]"),
    (_set(("limb", 1, "base"), 1.0), "[[limb]] 2: key 'base': expected a list of 3 numbers"),
    (_set(("limb", 1, "platform", 1), False),
     "[[limb]] 2: key 'platform', item 2: expected a number, got false"),
    (_delete(("limb", 3, "platform")), "[[limb]] 4: missing key 'platform'"),
    (_set(("limb", 0, "stroke"), [60.0, 0.0]), "limb 1 stroke: expected [min, max] with min < max"),
    (_set(("limb", 0, "stroke"), [0.0, 1.0, 2.0]), "[[limb]] 1: key 'stroke': expected a list of 2 numbers"),
    (_set(("sensor", 1, "targt"), [0, 0, 0]),
     "[[sensor]] 2: unknown key 'targt' (expected name, platform, base, sigma, kind, zero)"),
    (_delete(("sensor", 0, "name")), "[[sensor]] 1: missing key 'name'"),
    (_set(("sensor", 0, "name"), "b b"), "[[sensor]] 1: key 'name': 'b b' cannot name a data column"),
    (_set(("sensor", 0, "name"), "l3"), "[[sensor]] 1: key 'name': 'l3' cannot name a data column"),
    (_set(("sensor", 1, "name"), "bb1"), "repeated: bb1"),
    (_set(("sensor", 2, "sigma"), 0), "[[sensor]] 3: key 'sigma': expected a positive number, got 0"),
    (lambda data: data.update(sensor=[], tracker=[]), "at least one distance sensor or tracker"),
    (_set(("encoder", "scale"), [1.0] * 5), "[encoder]: key 'scale': expected a list of 6 numbers"),
    (_set(("encoder", "scale", 3), 0.0), "encoder scale: limb 4 has scale 0"),
    (_set(("encoder", "sigma"), -1.0), "[encoder]: key 'sigma': expected a positive number, got -1.0"),
    (_set(("encoder", "offset"), 1.0), "[encoder]: unknown key 'offset' (expected scale, sigma)"),
    (_set(("encoder",), [1.0]), "[encoder]: expected a table"),
    (_set(("tracker", 0, "kind"), "laser"),
     "[[tracker]] 1: key 'kind': expected 'pose' or 'point', got 'laser'"),
    (_delete(("tracker", 0, "kind")), "[[tracker]] 1: missing key 'kind'"),
    (_set(("tracker", 0, "point"), [0, 0, 0]),
     "[[tracker]] 1: unknown key 'point' (expected name, kind, frame, tool, sigma)"),
    (_set(("tracker", 1, "tool"), [0] * 6),
     "[[tracker]] 2: unknown key 'tool' (expected name, kind, frame, point"),
    (_set(("tracker", 1, "color"), "red"), "[[tracker]] 2: unknown key 'color'"),
    (_delete(("tracker", 1, "frame")), "[[tracker]] 2: missing key 'frame'"),
    (_delete(("tracker", 0, "tool")), "[[tracker]] 1: missing key 'tool'"),
    (_set(("tracker", 0, "frame"), [0.0] * 3), "[[tracker]] 1: key 'frame': expected a list of 6 numbers"),
    (_set(("tracker", 1, "point", 0), "x"), "[[tracker]] 2: key 'point', item 1: expected a number"),
    (_set(("tracker", 0, "sigma"), [0.3]), "[[tracker]] 1: key 'sigma': expected a list of 2 numbers"),
    (_set(("tracker", 0, "sigma"), [0.3, -1.0]),
     "[[tracker]] 1: key 'sigma': expected a list of 2 positive numbers, got [0.3, -1.0]"),
    (_set(("tracker", 1, "sigma"), -2), "[[tracker]] 2: key 'sigma': expected a positive number, got -2"),
    (_set(("tracker", 1, "sigma"), [0.3, 0.1]), "[[tracker]] 2: key 'sigma': expected a list of 1 number"),
    (_set(("tracker", 1, "name"), "bb2"), "repeated: bb2"),
    (_set(("tracker", 1, "name"), "lt.x"), "[[tracker]] 2: key 'name': 'lt.x' cannot name a data column"),
]


@pytest.mark.parametrize(("mutate", "expected"), BAD_GEOMETRIES)
@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_bad_geometry_files_are_named_errors(tmp_path, mutate, expected, suffix):
    data = full_geometry_dict()
    mutate(data)
    path = tmp_path / f"start{suffix}"
    path.write_text(tomli_w.dumps(data) if suffix == ".toml" else json.dumps(data))
    with pytest.raises(GeometryError) as caught:
        load_geometry(path)
    message = str(caught.value)
    assert expected in message
    assert message.count(str(path)) == 1, message
    if suffix == ".json" or any(whole in expected for whole in NO_ONE_LINE):
        assert message.startswith(f"{path}: "), message
        return
    _assert_names_its_line(path.read_text(), message, str(path))


#: Errors about the whole file, that no one line holds.
NO_ONE_LINE = ("expected exactly 6", "missing key 'units'", "at least one distance sensor")


def _assert_names_its_line(text: str, message: str, source: str) -> None:
    """``source, line N: ...`` where line N holds the key the message names (or a repeated name), else the
    header of the table it names, counted independently: the k-th ``[[limb]]`` for ``[[limb]] k``."""
    found = re.match(re.escape(source) + r", line (\d+): (.*)", message)
    assert found, message
    number, body = int(found[1]), found[2]
    lines = text.splitlines()
    line = lines[number - 1].strip()
    array = re.match(r"\[\[(\w+)\]\] (\d+): ", body) or re.match(r"(limb) (\d) stroke", body)
    table = re.match(r"\[\[?(\w+)\]\]?", body)
    if array and not line.startswith(f"{array[1]} ="):  # the line lies in the k-th table of that array
        headers = [k for k, text_line in enumerate(lines[:number], start=1) if text_line.strip() == f"[[{array[1]}]]"]
        assert len(headers) == int(array[2]), (message, line)
    key = re.search(r"(?<!missing )key '([^']+)'", body)
    repeated = re.search(r"repeated: (\S+)", body)
    # messages that name a key in their own words
    worded = next((found.groups()[0] if found.groups() else key for fragment, key in WORDED_KEYS.items()
                   if (found := re.match(fragment, body))), None)
    if repeated:  # the second table with the name
        assert line.replace(" ", "") == f'name="{repeated[1]}"', (message, line)
        assert [text_line.replace(" ", "") for text_line in lines[:number]].count(line.replace(" ", "")) == 2
    elif key:  # the key, or a table written where the key's value was expected
        assert re.match(rf"\"?{re.escape(key[1])}\"? *=", line) or line.strip("[]") == key[1], (message, line)
    elif worded:
        assert re.match(rf"\"?{re.escape(worded)}\"? *=", line), (message, line)
    elif table and line.startswith(f"{table[1]} ="):  # the table written as a value
        pass
    else:
        assert line.startswith("["), (message, line)


#: The key a message (its start) is about: the Geometry constructor's, or the tolerance group named.
WORDED_KEYS = {r"limb \d stroke": "stroke", "encoder scale": "scale", "units:": "units",
               "leg_diameter:": "leg_diameter", r"\[tolerance\]: unknown parameter group '([^']+)'": None}


BAD_GEOMETRY_TEXTS = [
    ("start.toml", 'units = "mm"\nname = \n', ["start.toml: invalid TOML", "line 2"]),
    ("start.toml", 'units = "mm"\n[[limb]]\nbase = [1, 2, 3]\nbase = [1, 2, 3]\n',
     ["invalid TOML", "line 4"]),
    ("start.json", '{"units": "mm",\n "limb": [}', ["start.json: invalid JSON", "line 2 column"]),
    ("start.json", '{"units": "mm", "units": "m"}', ["start.json: invalid JSON: duplicate key 'units'"]),
    ("start.json", '[1, 2]', ["start.json: expected a table, got [1, 2]"]),
    ("start.json", '"mm"', ["start.json: expected a table"]),
    ("start.json", "[" * 100000, ["start.json: invalid JSON: too deeply nested"]),
    ("start.json", '{"units": "mm", "limb": [{"offset": NaN}]}', ["expected exactly 6"]),
    ("start.json", '{"units": "mm", "limb": [{"base": [1e999, 0, 0]}]}', ["expected exactly 6"]),
    ("start.json", json.dumps({"units": "mm", "x": 1}), ["start.json: unknown key 'x'"]),
    ("start.txt", "units = [\n", ["start.txt: invalid TOML", "invalid JSON"]),
    ("start.toml", 'units = "mm"\n\xff\n', ["start.toml, line 2: not UTF-8"]),
]


@pytest.mark.parametrize(("name", "text", "expected"), BAD_GEOMETRY_TEXTS)
def test_bad_geometry_texts_are_named_errors(tmp_path, name, text, expected):
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8") if "\xff" not in text else text.encode("latin-1"))
    with pytest.raises(GeometryError) as caught:
        load_geometry(path)
    assert all(part in str(caught.value) for part in expected), str(caught.value)


@pytest.mark.parametrize(("value", "expected"), [
    ("nan", "expected a finite number, got nan"),
    ("inf", "expected a finite number, got inf"),
    ("1" + "0" * 400, "number too large"),
])
def test_non_finite_and_huge_numbers_are_rejected(tmp_path, value, expected):
    text = tomli_w.dumps(full_geometry_dict()).replace("offset = 180.709562", f"offset = {value}", 1)
    assert text != tomli_w.dumps(full_geometry_dict())
    (tmp_path / "start.toml").write_text(text)
    with pytest.raises(GeometryError, match=r"start\.toml, line \d+: \[\[limb\]\] 1: key 'offset': " + expected):
        load_geometry(tmp_path / "start.toml")


def test_missing_geometry_file_is_named(tmp_path):
    with pytest.raises(GeometryError, match=re.escape("nothere.toml: cannot read")):
        load_geometry(tmp_path / "nothere.toml")
    with pytest.raises(GeometryError, match=re.escape("cannot read")):
        load_geometry(tmp_path)


def test_geometry_from_dict_without_source():
    data = full_geometry_dict()
    data["limb"][0]["bse"] = 1
    with pytest.raises(GeometryError, match=r"^\[\[limb\]\] 1: unknown key 'bse'"):
        geometry_from_dict(data)


# --------------------------------------------------------------------------------------------------
# Measurement files


def random_measurements(geometry, count=25, seed=0, true_poses=True) -> Measurements:
    rng = np.random.default_rng(seed)
    sensors = rng.uniform(0, 50, (count, geometry.sensor_count))
    sensors[rng.random(sensors.shape) < 0.2] = np.nan
    quaternions = rng.normal(size=(count, 4))
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    mocap = np.concatenate([rng.normal(size=(count, 3)) * 100, quaternions], axis=1)
    mocap[3] = np.nan
    lt = rng.normal(size=(count, 3)) * 300
    lt[[0, 7]] = np.nan
    labels = [f"p{k}" for k in range(count)]
    labels[:4] = ["a,b", '#3', 'say "hi"', "é ünïcode"]
    angles = np.radians(rng.uniform(-20, 20, (count, 3)))
    poses = np.concatenate([rng.normal(size=(count, 3)), angles], axis=1)
    trackers = {"mocap": mocap, "lt": lt} if geometry.trackers else {}
    return Measurements(encoders=rng.uniform(0, 60, (count, 6)), sensors=sensors, trackers=trackers,
                        labels=tuple(labels), true_poses=poses if true_poses else None)


def assert_same_measurements(first, second):
    assert np.array_equal(first.encoders, second.encoders)
    assert np.array_equal(first.sensors, second.sensors, equal_nan=True)
    assert first.trackers.keys() == second.trackers.keys()
    for name, values in first.trackers.items():
        assert np.array_equal(values, second.trackers[name], equal_nan=True), name
    assert first.labels == second.labels
    if first.true_poses is None:
        assert second.true_poses is None
    else:
        assert np.array_equal(first.true_poses, second.true_poses)


@pytest.mark.parametrize("with_trackers", [True, False])
@pytest.mark.parametrize("true_poses", [True, False])
def test_measurements_round_trip_is_exact(tmp_path, with_trackers, true_poses):
    geometry = full_geometry() if with_trackers else reference_geometry()
    data = random_measurements(geometry, seed=int(with_trackers), true_poses=true_poses)
    path = tmp_path / "data.csv"
    save_measurements(data, geometry, path)
    loaded = load_measurements(path, geometry)
    assert_same_measurements(loaded, data)
    assert loaded.source == str(path)
    assert loaded.lines == tuple(range(2, data.count + 2))


def test_saved_measurement_header(tmp_path):
    geometry = full_geometry()
    save_measurements(random_measurements(geometry, count=8), geometry, tmp_path / "data.csv")
    header = (tmp_path / "data.csv").read_text().splitlines()[0]
    assert header == ("pose,l1,l2,l3,l4,l5,l6,bb1,bb2,bb3,mocap.x,mocap.y,mocap.z,mocap.qx,mocap.qy,"
                      "mocap.qz,mocap.qw,lt.x,lt.y,lt.z,x,y,z,alpha_deg,beta_deg,gamma_deg")


def test_save_measurements_writes_missing_trackers_as_empty(tmp_path):
    geometry = full_geometry()
    data = random_measurements(reference_geometry(), count=8)
    save_measurements(data, geometry, tmp_path / "data.csv")
    loaded = load_measurements(tmp_path / "data.csv", geometry)
    assert loaded.trackers["mocap"].shape == (8, 7) and np.all(np.isnan(loaded.trackers["lt"]))


def test_save_measurements_rejects_labels_with_line_breaks(tmp_path):
    data = Measurements(encoders=np.zeros((1, 6)), sensors=np.ones((1, 3)), labels=("a\nb",))
    with pytest.raises(DataError, match=re.escape("line break")):
        save_measurements(data, reference_geometry(), tmp_path / "data.csv")
    assert not list(tmp_path.iterdir())


HEADER = "pose,l1,l2,l3,l4,l5,l6,bb1,bb2,bb3"
ROW = "p1,1,2,3,4,5,6,10,11,12"


def test_reading_comments_whitespace_missing_cells_labels_and_degrees(tmp_path):
    text = ("# comment\n"
            " l1 , l2,l3,l4,l5,l6 ,bb1,bb2,bb3,x,y,z,alpha_deg,beta_deg,gamma_deg\n"
            "\n"
            "1,2,3,4,5,6,10,,NaN,0,0,100,90,-45,180\n"
            "# another comment\n"
            "1.5, 2.5,3,4,5,6,nan,11, 12 ,1,2,3,0,0,0\n")
    path = tmp_path / "data.csv"
    path.write_text(text)
    data = load_measurements(path, reference_geometry())
    assert data.labels == ("1", "2")
    assert data.lines == (4, 6)
    assert data.encoders[1, :2].tolist() == [1.5, 2.5]
    assert np.array_equal(data.sensors, [[10, np.nan, np.nan], [np.nan, 11, 12]], equal_nan=True)
    assert data.true_poses[0].tolist() == [0, 0, 100, math.pi / 2, -math.pi / 4, math.pi]


def test_na_cells_are_missing_readings(tmp_path):
    path = tmp_path / "data.csv"
    path.write_text(f"{HEADER}\n{ROW.replace(',10,', ',NA,')}\n{ROW.replace(',12', ',n/a')}\n"
                    f"{ROW.replace(',11,', ',nan,')}\n")
    data = load_measurements(path, reference_geometry())
    assert np.array_equal(np.isnan(data.sensors), [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    path.write_text(f"{HEADER}\n{ROW.replace(',3,', ',NA,')}\n")
    with pytest.raises(DataError, match=r"line 2, column l3: encoder reading is missing \('NA'\)"):
        load_measurements(path, reference_geometry())


def test_a_column_named_in_the_wrong_case_gets_a_hint(tmp_path):
    path = tmp_path / "data.csv"
    path.write_text(f"{HEADER.replace('l1', 'L1').replace('bb2', 'BB2')}\n{ROW}\n")
    with pytest.raises(DataError) as caught:
        load_measurements(path, reference_geometry())
    assert str(caught.value) == (f"{path}, line 1: missing column(s) l1, bb2 (encoder and sensor readings); "
                                 "names are case-sensitive: the file has 'L1' for l1, 'BB2' for bb2")


@pytest.mark.parametrize("separator", [";", "\t"])
def test_a_file_separated_by_semicolons_or_tabs_gets_a_hint(tmp_path, separator):
    path = tmp_path / "data.csv"
    path.write_text(f"{HEADER.replace(',', separator)}\n{ROW.replace(',', separator)}\n")
    with pytest.raises(DataError, match="the header is one column: columns are separated by commas, not "
                                        "semicolons or tabs"):
        load_measurements(path, reference_geometry())


def test_the_same_file_twice_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("data.csv").write_text("x")
    Path("other.csv").write_text("x")
    os.symlink("data.csv", "link.csv")
    check_distinct_inputs(["data.csv", "other.csv"], "data files")
    for twice in (["data.csv", "data.csv"], ["data.csv", str(tmp_path / "data.csv")], ["other.csv", "./other.csv"],
                  ["link.csv", "other.csv", "data.csv"]):
        with pytest.raises(UsageError, match=r"data files: .* given twice"):
            check_distinct_inputs(twice, "data files")


def test_empty_labels_fall_back_to_the_row_number(tmp_path):
    (tmp_path / "data.csv").write_text(f"{HEADER}\n{ROW}\n{ROW.replace('p1', '')}\n")
    assert load_measurements(tmp_path / "data.csv", reference_geometry()).labels == ("p1", "2")


def test_unknown_columns_give_exactly_one_warning(tmp_path, caplog):
    (tmp_path / "data.csv").write_text(f"{HEADER},temperature,operator,\n{ROW},21.5,bob,\n{ROW},21.6,bob,\n")
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        data = load_measurements(tmp_path / "data.csv", reference_geometry())
    assert data.count == 2
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1
    message = warnings[0].getMessage()
    assert "data.csv" in message and "temperature" in message and "operator" in message
    assert "column 13, no name" in message


def test_known_columns_give_no_warning(tmp_path, caplog):
    (tmp_path / "data.csv").write_text(f"{HEADER}\n{ROW}\n")
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        load_measurements(tmp_path / "data.csv", reference_geometry())
    assert not caplog.records


def test_absent_tracker_columns_mean_missing_readings(tmp_path, caplog):
    (tmp_path / "data.csv").write_text(f"{HEADER},lt.x,lt.y,lt.z\n{ROW},1,2,3\n")
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        data = load_measurements(tmp_path / "data.csv", full_geometry())
    assert data.trackers["lt"].tolist() == [[1, 2, 3]]
    assert data.trackers["mocap"].shape == (1, 7) and np.all(np.isnan(data.trackers["mocap"]))
    assert len(caplog.records) == 1 and "tracker mocap" in caplog.records[0].getMessage()


MOCAP = "mocap.x,mocap.y,mocap.z,mocap.qx,mocap.qy,mocap.qz,mocap.qw"
BAD_MEASUREMENTS = [
    ("", "data.csv: no header row"),
    ("# only a comment\n\n", "data.csv: no header row"),
    (f"{HEADER}\n", "data.csv: no data rows after the header on line 1"),
    (f"# c\n{HEADER}\n# c\n", "no data rows after the header on line 2"),
    (f"{HEADER.replace(',l3', '')}\n{ROW}\n", "data.csv, line 1: missing column(s) l3 "),
    (f"{HEADER.replace(',l3', '').replace(',bb2', '')}\n{ROW}\n", "missing column(s) l3, bb2 "),
    (f"# c\n{HEADER}\n{ROW.replace(',3,', ',abc,')}\n",
     "data.csv, line 3, column l3: encoder reading 'abc' is not a number"),
    (f"{HEADER}\n{ROW}\n{ROW.replace(',3,', ',,')}\n",
     "data.csv, line 3, column l3: encoder reading is missing"),
    (f"{HEADER}\n{ROW.replace(',3,', ',NAN,')}\n", "line 2, column l3: encoder reading is missing ('NAN')"),
    (f"{HEADER}\n{ROW.replace(',1,', ',1e999,')}\n",
     "line 2, column l1: encoder reading '1e999' is not finite"),
    (f"{HEADER}\n{ROW.replace(',10,', ',x,')}\n", "line 2, column bb1: sensor reading 'x' is not a number"),
    (f"{HEADER}\n{ROW.replace(',12', ',-inf')}\n", "line 2, column bb3: sensor reading '-inf' is not finite"),
    (f"{HEADER}\n{ROW}\n\n{ROW},7\n", "data.csv, line 4: expected 10 cells (as in the header), got 11"),
    (f"{HEADER}\n{ROW[:-3]}\n", "line 2: expected 10 cells"),
    (f"{HEADER},l1\n{ROW},1\n", "data.csv, line 1, column l1: duplicate column name"),
    (f"{HEADER},x,y\n{ROW},1,2\n", "line 1: missing column(s) z, alpha_deg, beta_deg, gamma_deg (true pose)"),
    (f"{HEADER}\n\"p\"1,1,2,3,4,5,6,10,11,12\n", "data.csv, line 2: malformed CSV"),
    (f"{HEADER}\n{ROW}\n\xff{ROW}\n", "data.csv, line 3: not UTF-8 text"),
    (f"{HEADER},lt.x,lt.z\n{ROW},1,2\n", "line 1: missing column(s) lt.y (tracker lt)"),
    (f"{HEADER},{MOCAP}\n{ROW},0,0,0,0,0,0,1\n{ROW},0,0,0,0,0.1,0,1\n",
     "data.csv, line 3: tracker mocap: quaternion mocap.qx..mocap.qw has norm 1.00499, expected 1 "),
    (f"{HEADER},{MOCAP}\n{ROW},0,0,0,0,0,0,\n", "line 2: tracker mocap: some cells are empty"),
    (f"{HEADER},{MOCAP}\n{ROW},0,0,0,0,0,0,one\n",
     "line 2, column mocap.qw: tracker reading 'one' is not a number"),
    (f"{HEADER},lt.x,lt.y,lt.z\n{ROW},1,,3\n", "line 2: tracker lt: some cells are empty"),
    (f"{HEADER},x,y,z,alpha_deg,beta_deg,gamma_deg\n{ROW},1,2,3,4,5,inf\n",
     "line 2, column gamma_deg: true pose value 'inf' is not finite"),
]


@pytest.mark.parametrize(("text", "expected"), BAD_MEASUREMENTS)
def test_bad_measurement_files_are_named_errors(tmp_path, text, expected):
    path = tmp_path / "data.csv"
    path.write_bytes(text.encode("latin-1" if "\xff" in text else "utf-8"))
    with pytest.raises(DataError) as caught:
        load_measurements(path, full_geometry())
    assert str(caught.value).startswith(str(path)), str(caught.value)
    assert expected in str(caught.value), str(caught.value)


def test_a_unit_quaternion_within_tolerance_is_accepted(tmp_path):
    (tmp_path / "data.csv").write_text(f"{HEADER},{MOCAP}\n{ROW},1,2,3,0,0,0.6,0.8000000005\n")
    data = load_measurements(tmp_path / "data.csv", full_geometry())
    assert data.trackers["mocap"][0].tolist() == [1, 2, 3, 0, 0, 0.6, 0.8000000005]


def test_missing_measurement_file_is_named(tmp_path):
    with pytest.raises(DataError, match=re.escape("nothere.csv: cannot read")):
        load_measurements(tmp_path / "nothere.csv", reference_geometry())


# --------------------------------------------------------------------------------------------------
# Atomic writes and output checks


def test_atomic_writes_replace_the_file_and_leave_no_temporary(tmp_path):
    path = tmp_path / "out.txt"
    write_text_atomic(path, "old")
    write_text_atomic(str(path), "new ✓")
    write_bytes_atomic(tmp_path / "raw.bin", b"\x00\xff")
    assert path.read_text(encoding="utf-8") == "new ✓"
    assert (tmp_path / "raw.bin").read_bytes() == b"\x00\xff"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt", "raw.bin"]
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_failed_serialization_keeps_the_old_file(tmp_path):
    path = tmp_path / "summary.json"
    write_json(path, {"converged": True})
    with pytest.raises(TypeError):
        write_json(path, {"converged": True, "bad": {1, 2}})
    assert json.loads(path.read_text()) == {"converged": True}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.toml"
    save_geometry(reference_geometry(), path)
    before = path.read_bytes()

    def broken_replace(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(UsageError, match=re.escape("out.toml: cannot write: No space left on device")):
        save_geometry(full_geometry(), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out.toml"]


def test_interrupted_write_removes_the_temporary(tmp_path, monkeypatch):
    def interrupted(source, target):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(tmp_path / "out.txt", "text")
    assert not list(tmp_path.iterdir())


def test_writing_into_a_missing_directory_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match=re.escape("cannot write")):
        write_text_atomic(tmp_path / "missing" / "out.txt", "text")


def test_write_json_converts_numpy_and_non_finite_values(tmp_path):
    write_json(tmp_path / "s.json", {"rms": np.float64(0.5), "n": np.int64(3), "std": np.array([1.0, np.nan]),
                                     "max": math.inf, "flag": np.bool_(True), "nested": [(np.float32(2),)]})
    text = (tmp_path / "s.json").read_text()
    assert json.loads(text) == {"rms": 0.5, "n": 3, "std": [1.0, None], "max": None, "flag": True,
                                "nested": [[2.0]]}
    assert text.startswith('{\n  "rms"')


def test_check_outputs_refuses_to_overwrite_an_input(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    Path("data.csv").write_text("x")
    refusal = re.escape("refusing to overwrite input file data.csv with the output")
    with pytest.raises(UsageError, match=refusal):
        check_outputs(["out.toml", "data.csv"], ["start.toml", "data.csv"])
    with pytest.raises(UsageError, match=re.escape("input file data.csv")):
        check_outputs(["sub/../data.csv"], ["data.csv"])
    with pytest.raises(UsageError, match=re.escape("input file data.csv")):
        check_outputs([tmp_path / "data.csv"], [None, "data.csv"])
    os.symlink(tmp_path / "data.csv", tmp_path / "link.csv")
    with pytest.raises(UsageError, match=re.escape("input file link.csv")):
        check_outputs(["data.csv"], ["link.csv"])


def test_check_outputs_accepts_distinct_and_new_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("data.csv").write_text("x")
    Path("sub").mkdir()
    check_outputs(["out.toml", None, "sub/new.json"], ["data.csv", None])
    with pytest.raises(UsageError, match=re.escape("sub: cannot write: is a directory")):
        check_outputs(["sub"], ["data.csv"])
    with pytest.raises(UsageError, match=re.escape("none/new.json: cannot write: directory")):
        check_outputs(["none/new.json"], ["data.csv"])
    check_outputs([], ["data.csv"])
    with pytest.raises(UsageError):
        check_outputs(["new/../new.csv"], ["new.csv"])


def test_copy_of_geometry_dict_is_not_mutated_by_reading():
    data = full_geometry_dict()
    kept = copy.deepcopy(data)
    geometry_from_dict(data)
    assert data == kept


def test_staged_directory_writes_all_files_or_none(tmp_path):
    target = tmp_path / "new" / "study"
    with staged_directory(target) as staging:
        (staging / "a.txt").write_text("a")
        (staging / "b.txt").write_text("b")
        assert not target.exists()
    assert sorted(p.name for p in target.iterdir()) == ["a.txt", "b.txt"]
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["study"]  # the staging directory is gone
    for failure in (ValueError("late"), KeyboardInterrupt()):
        with pytest.raises(type(failure)), staged_directory(target) as staging:
            (staging / "a.txt").write_text("changed")
            (staging / "c.txt").write_text("c")
            raise failure
        assert sorted(p.name for p in target.iterdir()) == ["a.txt", "b.txt"]
        assert (target / "a.txt").read_text() == "a"
        assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["study"]
    missing = tmp_path / "none"
    with pytest.raises(ValueError), staged_directory(missing / "deeper" / "study"):
        raise ValueError
    assert not missing.exists()




def test_a_calibration_summary_that_cannot_be_read_is_named_once(tmp_path):
    from hexcal.io import load_summary_rms

    missing = tmp_path / "nothere.json"
    with pytest.raises(DataError, match="^" + re.escape(f"{missing}: cannot read") + "[^(]*$"):
        load_summary_rms(missing, "mm")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataError, match="^" + re.escape(f"{tmp_path / 'bad.json'}: not a JSON summary (")):
        load_summary_rms(tmp_path / "bad.json", "mm")
