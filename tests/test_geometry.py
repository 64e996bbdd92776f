"""Geometry validation, parameter layout, pack/unpack and degeneracy warnings."""

import itertools

import numpy as np
import pytest

from hexcal.errors import GeometryError, GeometryPlace, UsageError
from hexcal.geometry import GROUPS, Geometry, Tracker, degeneracy_warnings, pack, parse_groups, unpack


@pytest.fixture(scope="module")
def with_trackers(freehex):
    trackers = (Tracker("mocap", "pose", [1, 2, 3, 0.1, 0.2, 0.3], [0, 0, 250, 0, 0, 0]),
                Tracker("lt", "point", [0, 0, 0, 0, 0, 0], [0.0, 0.0, 250.0]))
    return freehex.replace(trackers=trackers, encoder_scale=np.linspace(1.0, 2.0, 6))


@pytest.mark.parametrize(("changes", "message"), [
    ({"base_joints": np.zeros((5, 3))}, "base joints: expected shape (6, 3), got (5, 3)"),
    ({"platform_joints": np.zeros(18)}, "platform joints: expected shape (6, 3)"),
    ({"offsets": [1.0, 2.0]}, "offsets: expected shape (6,)"),
    ({"offsets": [1.0, 2.0, np.nan, 4.0, 5.0, 6.0]}, "offsets: non-finite value at index (2,)"),
    ({"base_joints": [[0, 0, "a"]] * 6}, "base joints: expected numbers"),
    ({"sensor_names": ("bb1", "bb1", "bb3")}, "repeated: bb1"),
    ({"sensor_names": ("bb1", "", "bb3")}, "sensor names must be non-empty strings"),
    ({"sensor_base_points": np.zeros((2, 3))}, "sensor base points: expected shape (3, 3)"),
    ({"strokes": [[0.0, 60.0]] * 5 + [[60.0, 0.0]]}, "limb 6 stroke: expected [min, max] with min < max"),
    ({"strokes": [[0.0, np.nan]] * 6}, "limb 1 stroke"),
    ({"strokes": np.zeros((6, 3))}, "strokes: expected shape (6, 2)"),
    ({"sensor_names": (), "sensor_platform_points": np.zeros((0, 3)), "sensor_base_points": np.zeros((0, 3))},
     "a geometry needs at least one distance sensor or tracker"),
    ({"units": "inch"}, "units: expected one of mm, m, um, got 'inch'"),
    ({"encoder_scale": [1, 1, 0, 1, 1, 1]}, "encoder scale: limb 3 has scale 0"),
    ({"encoder_sigma": -1.0}, "encoder sigma: expected a positive number"),
])
def test_validation_errors_name_the_problem(freehex, changes, message):
    with pytest.raises(GeometryError) as error:
        freehex.replace(**changes)
    assert message in str(error.value)


@pytest.mark.parametrize(("changes", "place"), [
    ({"sensor_names": ("bb1", "bb1", "bb3")}, GeometryPlace(name="bb1", key="name", occurrence=2)),
    ({"strokes": [[0.0, 60.0]] * 5 + [[60.0, 0.0]]}, GeometryPlace("limb", 6, key="stroke")),
    ({"units": "inch"}, GeometryPlace(key="units")),
    ({"encoder_scale": [1, 1, 0, 1, 1, 1]}, GeometryPlace("encoder", key="scale")),
    ({"sensor_sigmas": [np.nan, -1.0, 0.002]}, GeometryPlace("sensor", name="bb2", key="sigma")),
    ({"sensor_kinds": ("distance", "gauge", "distance")}, GeometryPlace("sensor", name="bb2", key="kind")),
    ({"offsets": [1.0, 2.0]}, None),  # the six limbs together: no one table
])
def test_validation_errors_carry_the_table_and_key_they_are_about(freehex, changes, place):
    """The place a file reader turns into a line (``io.load_geometry``), given by the constructor itself."""
    with pytest.raises(GeometryError) as error:
        freehex.replace(**changes)
    assert error.value.place == place


def test_arrays_are_read_only(freehex):
    with pytest.raises(ValueError, match="read-only"):
        freehex.base_joints[0, 0] = 1.0


def test_tracker_validation():
    with pytest.raises(GeometryError, match="kind must be 'pose' or 'point'"):
        Tracker("t", "laser", np.zeros(6), np.zeros(3))
    with pytest.raises(GeometryError, match="tracker 't' point: expected shape"):
        Tracker("t", "point", np.zeros(6), np.zeros(6))


def test_layout_names_follow_the_spec(freehex):
    layout = freehex.layout
    assert len(layout) == 18 + 18 + 6 + 6 + 9 + 9
    assert layout.names[layout.index("limb3.base.x")] == "limb3.base.x"
    assert layout.index("limb3.base.x") == 6
    assert layout.index("limb1.platform.x") == 18
    assert layout.index("limb3.platform.z") == 18 + 8
    assert layout.index("limb1.offset") == 36
    assert layout.index("limb2.scale") == 43
    assert layout.index("bb1.platform.y") == 49
    assert layout.index("bb1.base.x") == 57
    assert layout.names[-1] == "bb3.base.z"
    groups = ("base", "platform", "offsets", "sensors", "targets")
    sizes = {group: len(layout.indices(group)) for group in groups}
    assert sizes == {"base": 18, "platform": 18, "offsets": 6, "sensors": 9, "targets": 9}
    with pytest.raises(UsageError, match=r"unknown parameter 'limb7\.base\.x'"):
        layout.index("limb7.base.x")


def test_tracker_layout_names(with_trackers):
    names = with_trackers.layout.names
    assert "mocap.frame.gamma" in names and "mocap.tool.z" in names and "lt.point.y" in names
    assert len(with_trackers.layout.indices("tracker-frames")) == 12
    assert len(with_trackers.layout.indices("tracker-tools")) == 9


def test_parse_groups():
    assert parse_groups("targets, base") == ("base", "targets")
    with pytest.raises(UsageError, match="unknown parameter group 'legs'"):
        parse_groups("base,legs")
    with pytest.raises(UsageError, match="no parameter group"):
        parse_groups("")


@pytest.mark.parametrize("size", range(1, len(GROUPS) + 1))
def test_pack_unpack_round_trip_for_every_subset(with_trackers, size):
    full = pack(with_trackers)
    for groups in itertools.combinations(GROUPS, size):
        values = pack(with_trackers, groups)
        index = with_trackers.layout.indices(groups)
        np.testing.assert_array_equal(values, full[index])
        moved = unpack(with_trackers, values + 0.25, groups)
        expected = full.copy()
        expected[index] += 0.25
        np.testing.assert_array_equal(pack(moved), expected, err_msg=str(groups))
        np.testing.assert_array_equal(pack(unpack(with_trackers, values, groups)), full)


def test_unpack_puts_values_in_the_named_places(with_trackers):
    layout = with_trackers.layout
    values = pack(with_trackers).copy()
    for name, value in (("limb3.base.x", 1.5), ("limb2.platform.z", 2.5), ("limb4.offset", 3.5),
                        ("limb5.scale", 4.5), ("bb2.platform.y", 5.5), ("bb3.base.x", 6.5),
                        ("mocap.frame.beta", 0.7), ("lt.point.y", 8.5), ("mocap.tool.x", 9.5)):
        values[layout.index(name)] = value
    g = unpack(with_trackers, values)
    assert g.base_joints[2, 0] == 1.5 and g.platform_joints[1, 2] == 2.5 and g.offsets[3] == 3.5
    assert g.encoder_scale[4] == 4.5 and g.sensor_platform_points[1, 1] == 5.5
    assert g.sensor_base_points[2, 0] == 6.5
    assert g.trackers[0].frame[4] == 0.7 and g.trackers[1].tool[1] == 8.5 and g.trackers[0].tool[0] == 9.5


def test_unpack_rejects_wrong_length(freehex):
    with pytest.raises(UsageError, match="expected 18 values"):
        unpack(freehex, np.zeros(17), "base")


def test_no_degeneracy_in_example_robots(freehex, freehex_start, large_hexapod):
    assert degeneracy_warnings(freehex) == []
    assert degeneracy_warnings(large_hexapod) == []


def test_degeneracy_warnings_find_coincident_joints_and_collinear_targets(freehex):
    platform = freehex.platform_joints.copy()
    platform[4] = platform[2]
    assert degeneracy_warnings(freehex.replace(platform_joints=platform)) == [
        "platform joints of limbs 3 and 5 coincide"]
    targets = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 1.0], [20.0, 10.0, 2.0]])
    assert degeneracy_warnings(freehex.replace(sensor_base_points=targets)) == ["all targets lie on one line"]
    sensors = freehex.sensor_platform_points.copy()
    sensors[1] = sensors[0]
    assert degeneracy_warnings(freehex.replace(sensor_platform_points=sensors)) == [
        "sensor points of sensors bb1 and bb2 coincide"]


def test_geometry_needs_no_strokes():
    angles = np.radians(np.arange(6) * 60.0)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(6)], axis=1)
    g = Geometry(base_joints=200 * ring, platform_joints=100 * ring + [0, 0, 150], offsets=np.full(6, 150.0),
                 sensor_names=("s",), sensor_platform_points=[[0, 0, 150]], sensor_base_points=[[0, 0, 0]])
    assert np.all(np.isnan(g.strokes))
    np.testing.assert_array_equal(g.encoder_scale, np.ones(6))


def _in_metres(geometry):
    """The same robot in metres, every length field divided by 1000 (angles and encoder scales kept)."""
    def moved(pose):
        return np.concatenate([np.asarray(pose[:3]) / 1000.0, pose[3:]])

    trackers = tuple(Tracker(t.name, t.kind, moved(t.frame), moved(t.tool) if t.kind == "pose" else t.tool / 1000.0)
                     for t in geometry.trackers)
    return geometry.replace(units="m", base_joints=geometry.base_joints / 1000.0,
                            platform_joints=geometry.platform_joints / 1000.0, offsets=geometry.offsets / 1000.0,
                            sensor_platform_points=geometry.sensor_platform_points / 1000.0,
                            sensor_base_points=geometry.sensor_base_points / 1000.0,
                            sensor_zeros=geometry.sensor_zeros / 1000.0, trackers=trackers)


@pytest.fixture(scope="module")
def every_kind(with_trackers):
    """Trackers of both kinds, encoder scales and one displacement sensor: every group present, no zero value."""
    geometry = with_trackers.replace(sensor_kinds=("distance", "displacement", "distance"),
                                     sensor_zeros=[0.0, 40.0, 0.0])
    values = pack(geometry)
    return unpack(geometry, np.where(values == 0.0, 0.05, values))


def test_layout_kinds_follow_the_units(every_kind):
    """A length parameter scales with the length unit; an angle or an encoder scale does not."""
    layout = every_kind.layout
    assert set(layout.groups) == set(GROUPS)
    assert np.all(pack(every_kind) != 0.0)
    ratio = pack(_in_metres(every_kind)) / pack(every_kind)
    measured = np.isclose(ratio, 1e-3, rtol=1e-12)
    assert np.array_equal(measured, np.array(layout.kinds) == "length")
    np.testing.assert_allclose(ratio[~measured], 1.0, rtol=1e-12)
    assert {layout.kind(n) for n in layout.names if not measured[layout.index(n)]} == {"angle", "scale"}
    assert np.array_equal(layout.angular, [layout.kind(n) == "angle" for n in layout.names])
    assert np.array_equal(layout.angular[layout.indices(["scale"])], np.zeros(6, dtype=bool))


def test_layout_units_and_file_values(every_kind):
    layout = _in_metres(every_kind).layout
    assert layout.length_unit == "m"
    assert [layout.unit(n) for n in ("limb2.offset", "mocap.tool.beta", "limb2.scale", "bb2.zero")] == \
        ["m", "rad", "", "m"]
    assert layout.unit("mocap.frame.alpha", angles="deg") == "deg"
    assert layout.file_value("mocap.frame.alpha", np.pi / 6) == pytest.approx(30.0)
    assert layout.file_value("limb1.base.x", 0.25) == 0.25
    for name in layout.names:
        assert layout.from_file_value(name, layout.file_value(name, 0.3)) == pytest.approx(0.3, rel=1e-15)
    with pytest.raises(UsageError, match=r"unknown parameter 'limb7\.offset'"):
        layout.kind("limb7.offset")


def test_session_copies_keep_their_kind(every_kind):
    from hexcal.model.sessions import SessionGeometry

    both = SessionGeometry.from_sessions([every_kind, every_kind], ("scale", "tracker-frames"))
    layout = both.layout
    assert layout.kind("mocap.frame.gamma~2") == "angle" and layout.kind("mocap.frame.x~2") == "length"
    assert layout.kind("limb4.scale~2") == "scale" and layout.length_unit == every_kind.units
    original = every_kind.layout
    assert all(layout.kind(n) == original.kind(n.split("~")[0]) for n in layout.names)


def _value_named(geometry, name):
    """The number parameter ``name`` stands for, read from the geometry's attributes by the name alone."""
    owner, *rest = name.split(".")
    axis = ("x", "y", "z", "alpha", "beta", "gamma").index(rest[-1]) if rest[-1] not in ("offset", "scale",
                                                                                         "zero") else None
    if owner.startswith("limb"):
        limb = int(owner[4:]) - 1
        if rest[0] in ("offset", "scale"):
            return (geometry.offsets if rest[0] == "offset" else geometry.encoder_scale)[limb]
        return (geometry.base_joints if rest[0] == "base" else geometry.platform_joints)[limb, axis]
    if owner in geometry.sensor_names:
        sensor = geometry.sensor_names.index(owner)
        if rest[0] == "zero":
            return geometry.sensor_zeros[sensor]
        return (geometry.sensor_base_points if rest[0] == "base" else geometry.sensor_platform_points)[sensor, axis]
    tracker = next(t for t in geometry.trackers if t.name == owner)
    return (tracker.frame if rest[0] == "frame" else tracker.tool)[axis]


def test_pack_layout_and_unpack_agree_on_every_parameter(every_kind):
    names = every_kind.layout.names
    values = pack(every_kind)
    assert [_value_named(every_kind, name) for name in names] == values.tolist()
    for k, name in enumerate(names):
        moved = values.copy()
        moved[k] += 0.125
        assert [_value_named(unpack(every_kind, moved), other) for other in names] == moved.tolist(), name
