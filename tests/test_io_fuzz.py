"""Fuzz tests of the readers: any input gives a result or a HexcalError, never another exception."""

import copy
import json

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hexcal import Geometry, GeometryError, HexcalError, Measurements
from hexcal.io import geometry_from_dict, load_geometry, load_measurements, save_measurements
from test_io import (
    HEADER,
    MOCAP,
    ROW,
    assert_same_measurements,
    full_geometry,
    full_geometry_dict,
    random_measurements,
)

FUZZ = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=7) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def geometry():
    return full_geometry()


def _loads_or_project_error(load, path, *args):
    try:
        return load(path, *args)
    except HexcalError:
        return None


@FUZZ
@given(text=st.text(), suffix=st.sampled_from([".toml", ".json", ".txt"]))
def test_geometry_reader_on_arbitrary_text(workdir, text, suffix):
    path = workdir / f"geometry{suffix}"
    path.write_text(text, encoding="utf-8")
    _loads_or_project_error(load_geometry, path)


@FUZZ
@given(data=st.binary(), suffix=st.sampled_from([".toml", ".json", ".txt"]))
def test_geometry_reader_on_arbitrary_bytes(workdir, data, suffix):
    path = workdir / f"geometry{suffix}"
    path.write_bytes(data)
    _loads_or_project_error(load_geometry, path)


def _geometry_text_near_valid():
    """A valid TOML geometry with a random slice replaced by random text."""
    valid = tomli_w.dumps(full_geometry_dict())
    return st.tuples(st.integers(0, len(valid)), st.integers(0, 40), st.text(max_size=20)).map(
        lambda cut: valid[:cut[0]] + cut[2] + valid[cut[0] + cut[1]:])


@FUZZ
@given(text=_geometry_text_near_valid())
def test_geometry_reader_on_damaged_valid_text(workdir, text):
    path = workdir / "geometry.toml"
    path.write_text(text, encoding="utf-8")
    _loads_or_project_error(load_geometry, path)


def _containers(node, path=()):
    """Every (container, key) in a parsed document: where a value can be deleted or replaced."""
    keys = node.keys() if isinstance(node, dict) else range(len(node))
    for key in keys:
        yield node, key
        if isinstance(node[key], dict | list) and node[key]:
            yield from _containers(node[key], (*path, key))


@FUZZ
@given(choice=st.integers(min_value=0), delete=st.booleans(), value=JSON_VALUES)
def test_one_random_mutation_of_a_valid_geometry_gives_only_geometry_errors(choice, delete, value):
    data = copy.deepcopy(full_geometry_dict())
    places = list(_containers(data))
    container, key = places[choice % len(places)]
    if delete:
        del container[key]
    else:
        container[key] = value
    try:
        assert isinstance(geometry_from_dict(data, "start.json"), Geometry)
    except GeometryError as error:
        assert str(error).startswith("start.json")


@FUZZ
@given(value=JSON_VALUES, key=st.text(max_size=8))
def test_random_top_level_documents_give_only_geometry_errors(workdir, value, key):
    path = workdir / "geometry.json"
    path.write_text(json.dumps({key: value, "units": "mm"}))
    with pytest.raises(GeometryError):
        load_geometry(path)


@FUZZ
@given(text=st.text())
def test_measurement_reader_on_arbitrary_text(workdir, geometry, text):
    path = workdir / "data.csv"
    path.write_text(text, encoding="utf-8")
    _loads_or_project_error(load_measurements, path, geometry)


@FUZZ
@given(data=st.binary())
def test_measurement_reader_on_arbitrary_bytes(workdir, geometry, data):
    path = workdir / "data.csv"
    path.write_bytes(data)
    _loads_or_project_error(load_measurements, path, geometry)


CELLS = st.text(alphabet='0123456789.,-+eE naNiIf#"\'\n\r\t\x00x', max_size=60)


@FUZZ
@given(rows=st.lists(CELLS, max_size=6), extra=st.sampled_from(["", ",lt.x,lt.y,lt.z", f",{MOCAP}", ",x,y"]))
def test_measurement_reader_on_random_rows_after_a_valid_header(workdir, geometry, rows, extra):
    path = workdir / "data.csv"
    path.write_text("\n".join([HEADER + extra, ROW + ",0" * extra.count(","), *rows]), encoding="utf-8")
    result = _loads_or_project_error(load_measurements, path, geometry)
    assert result is None or isinstance(result, Measurements)


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(8, 12))
def test_measurement_round_trip_for_random_data(workdir, geometry, seed, count):
    data = random_measurements(geometry, count=count, seed=seed)
    save_measurements(data, geometry, workdir / "round.csv")
    assert_same_measurements(load_measurements(workdir / "round.csv", geometry), data)
