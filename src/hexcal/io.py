"""File formats and their validation: geometry files, measurement files, JSON outputs. No math.

Geometry files (TOML, or the same structure as JSON)
----------------------------------------------------
``units`` (required: a wrong unit would silently ruin a calibration), ``name`` (optional), exactly six
``[[limb]]`` tables (``base``, ``platform``: 3 numbers; ``offset``: a number; optional ``stroke``:
``[min, max]``), ``[[sensor]]`` tables (``name``, ``platform``, ``base``, optional ``sigma``, optional
``kind`` = ``"distance"`` (default) | ``"displacement"`` and, for a displacement sensor, ``zero``), an optional
``[encoder]`` table (``scale``: 6 numbers, ``sigma``) and ``[[tracker]]`` tables (``name``, ``kind`` =
``"pose"`` | ``"point"``, ``frame``: 6 numbers, ``tool`` (pose: 6 numbers) or ``point`` (point: 3
numbers), optional ``sigma``: ``[length, degrees]`` for a pose tracker, ``length`` or ``[length]`` for a
point tracker), and the optional limits of pose design and planning: ``max_joint_angle`` (degrees:
the largest angle the joints allow between a limb and the base or platform normal) and
``leg_diameter`` (no two leg axes closer). Reading is strict: an unknown or missing key, a wrong
count, a non-number (TOML ``true`` is not a number) is a :class:`~hexcal.errors.GeometryError`
naming the file, table and key, and in a TOML file the line (``start.toml, line 23: [[limb]] 3: ...``).

An optional ``[tolerance]`` table gives the drawing's tolerances, per group or parameter name
(``base = 0.5``, ``"limb1.base.z" = 0.1``; a key whose parameters are lengths and angles, such as
``tracker-frames``, takes ``[length, degrees]``); see :mod:`hexcal.model.priors`.

Lengths are in ``units`` everywhere. Angles (tracker ``frame`` and ``tool`` orientations, the pose
tracker's orientation sigma, angle tolerances) are degrees in files and radians in memory.

Measurement files (CSV)
-----------------------
A header row (the first line that is neither blank nor a ``#`` comment), then one row per pose:
``l1`` .. ``l6`` (encoder readings, required), one column per distance sensor (named as in the
geometry), optional ``pose`` (label), optional true pose ``x, y, z, alpha_deg, beta_deg, gamma_deg``
(degrees in the file, radians in :attr:`Measurements.true_poses`), and per tracker ``name.x, name.y,
name.z`` plus, for a pose tracker, ``name.qx, name.qy, name.qz, name.qw`` (unit quaternion, scalar last).
An empty, ``nan`` or ``NA`` (``N/A``, any case) cell is a missing reading, except for encoders, which must
be present. Column names are case-sensitive (a missing ``l1`` beside an ``L1`` says so). A tracker
reading is all its cells or none. Other columns are ignored with one warning. Every problem is a
:class:`~hexcal.errors.DataError` naming the file, the line (1-based, comments counted) and the column.

Writing
-------
Every writer goes through :func:`write_bytes_atomic`: a temporary file in the target's directory, then
``os.replace``, so an output is complete or absent. Floats are written with ``repr`` precision, so
write -> read gives bit-identical arrays.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import re
import shutil
import tempfile
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import tomli_w

from .errors import DataError, GeometryError, GeometryPlace, UsageError
from .geometry import LIMBS, SENSOR_KINDS, Geometry, Tracker, file_degrees, file_pose
from .measurements import Measurements
from .progress import Progress

__all__ = [
    "GEOMETRY_FORMATS",
    "check_distinct_inputs",
    "check_outputs",
    "geometry_format",
    "geometry_from_dict",
    "geometry_to_dict",
    "load_geometry",
    "load_measurements",
    "load_summary_rms",
    "save_geometry",
    "save_measurements",
    "staged_directory",
    "tolerances_from_file",
    "toml_text",
    "write_bytes_atomic",
    "write_json",
    "write_text_atomic",
]

logger = logging.getLogger("hexcal")

_TOP_KEYS = ("units", "name", "limb", "sensor", "encoder", "tracker", "tolerance", "max_joint_angle",
             "leg_diameter")
_LIMB_KEYS = ("base", "platform", "offset", "stroke")
_SENSOR_KEYS = ("name", "platform", "base", "sigma", "kind", "zero")
_ENCODER_KEYS = ("scale", "sigma")
_TRACKER_ANY_KEYS = ("name", "kind", "frame", "tool", "point", "sigma")
_TRACKER_KEYS = {"pose": ("name", "kind", "frame", "tool", "sigma"),
                 "point": ("name", "kind", "frame", "point", "sigma")}

_ENCODER_COLUMNS = tuple(f"l{i}" for i in range(1, LIMBS + 1))
_TRUE_POSE_COLUMNS = ("x", "y", "z", "alpha_deg", "beta_deg", "gamma_deg")
_TRACKER_AXES = {"pose": ("x", "y", "z", "qx", "qy", "qz", "qw"), "point": ("x", "y", "z")}
_RESERVED_COLUMNS = frozenset(("pose", *_ENCODER_COLUMNS, *_TRUE_POSE_COLUMNS))
#: Instrument names become CSV column names: no separators, quotes, dots, comment marks or spaces.
_COLUMN_NAME = re.compile(r'[^\s,".#]+')
_QUATERNION_TOLERANCE = 1e-6


# --------------------------------------------------------------------------------------------------
# Reading files


def _read_text(path, error: type[Exception]) -> str:
    """The UTF-8 text of ``path`` (a byte-order mark is dropped), or ``error`` naming the path."""
    try:
        data = Path(path).read_bytes()
    except OSError as failure:
        raise error(f"{path}: cannot read: {failure.strerror or failure}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as failure:
        line = data[:failure.start].count(b"\n") + 1
        raise error(f"{path}, line {line}: not UTF-8 text ({failure.reason})") from None


def _reject_duplicate_keys(pairs: list[tuple[str, object]]) -> dict:
    keys = [key for key, _ in pairs]
    repeated = next((key for key in keys if keys.count(key) > 1), None)
    if repeated is not None:
        raise ValueError(f"duplicate key {repeated!r}")
    return dict(pairs)


def _parse_json(text: str) -> object:
    return json.loads(text, object_pairs_hook=_reject_duplicate_keys)


def _parse_geometry_text(text: str, source: str) -> object:
    """The parsed document: TOML for ``.toml``, JSON for ``.json``, else whichever parses."""
    suffix = Path(source).suffix.lower()
    parsers = {".toml": [("TOML", tomllib.loads)], ".json": [("JSON", _parse_json)]}.get(
        suffix, [("TOML", tomllib.loads), ("JSON", _parse_json)])
    failures = []
    for kind, parse in parsers:
        try:
            return parse(text)
        except (ValueError, RecursionError) as failure:  # TOMLDecodeError, JSONDecodeError, huge ints
            reason = "too deeply nested" if isinstance(failure, RecursionError) else str(failure)
            failures.append(f"invalid {kind}: {reason}")
    raise GeometryError(f"{source}: {'; '.join(failures)}")


# --------------------------------------------------------------------------------------------------
# Geometry: dict <-> Geometry


def _show(value) -> str:
    """A short rendering of a parsed value for messages, in the file's vocabulary."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:40] + "...")
    if isinstance(value, list):
        if len(value) <= 6 and not any(isinstance(v, list | dict) for v in value):
            return "[" + ", ".join(_show(v) for v in value) + "]"
        return f"a list of {len(value)} values"
    if isinstance(value, dict):
        return "a table"
    return f"a {type(value).__name__}"


@dataclass(frozen=True)
class _Table:
    """A table of a geometry file being read: how messages name it, and where it is.

    ``label`` goes in front of every message about the table (``start.toml: [[limb]] 3``); ``place``
    (its key None) is the table for the reader to find the line of (:func:`_place_line`).
    """

    label: str
    place: GeometryPlace

    def __str__(self) -> str:
        return self.label

    def error(self, message: str, key: str | None = None) -> GeometryError:
        """A GeometryError ``label: message`` about the table's ``key`` (None: the table)."""
        return GeometryError(f"{self.label}: {message}", replace(self.place, key=key))


def _check_table(value, where: _Table, keys: tuple[str, ...], required: tuple[str, ...]) -> dict:
    """``value`` if it is a table with only ``keys`` and every ``required`` key, else GeometryError."""
    if not isinstance(value, dict):
        raise where.error(f"expected a table, got {_show(value)}")
    unknown = [key for key in value if key not in keys]
    if unknown:
        raise where.error(f"unknown key {unknown[0]!r} (expected {', '.join(keys)})", unknown[0])
    missing = [key for key in required if key not in value]
    if missing:
        raise where.error(f"missing key {missing[0]!r}")
    return value


def _tables(data: dict, key: str, where: _Table) -> list:
    """The array of tables ``[[key]]`` of the top level (empty when absent)."""
    value = data.get(key, [])
    if not isinstance(value, list):
        raise where.error(f"key {key!r}: expected an array of tables [[{key}]], got {_show(value)}", key)
    return value


def _as_number(value, where: _Table, key: str, item: int | None = None) -> float:
    """``value`` (of ``key``, or its 1-based ``item``) as a finite float, else GeometryError."""
    what = f"key {key!r}" if item is None else f"key {key!r}, item {item}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise where.error(f"{what}: expected a number, got {_show(value)}", key)
    try:
        number = float(value)
    except OverflowError:
        raise where.error(f"{what}: number too large", key) from None
    if not math.isfinite(number):
        raise where.error(f"{what}: expected a finite number, got {number}", key)
    return number


def _numbers(table: dict, key: str, count: int, where: _Table) -> list[float]:
    """The list of ``count`` finite numbers at ``key`` of ``table`` (``where`` names the table)."""
    value = table[key]
    if not isinstance(value, list) or len(value) != count:
        noun = "number" if count == 1 else "numbers"
        raise where.error(f"key {key!r}: expected a list of {count} {noun}, got {_show(value)}", key)
    return [_as_number(item, where, key, k) for k, item in enumerate(value, start=1)]


def _number(table: dict, key: str, where: _Table) -> float:
    return _as_number(table[key], where, key)


def _sigmas(table: dict, count: int | None, where: _Table) -> list[float]:
    """A table's ``sigma``: one positive number (``count`` None) or a list of ``count``, as written."""
    values = [_number(table, "sigma", where)] if count is None else _numbers(table, "sigma", count, where)
    if min(values) <= 0:
        noun = "a positive number" if count is None else f"a list of {count} positive numbers"
        raise where.error(f"key 'sigma': expected {noun}, got {_show(table['sigma'])}", "sigma")
    return values


def _string(table: dict, key: str, where: _Table) -> str:
    value = table[key]
    if not isinstance(value, str):
        raise where.error(f"key {key!r}: expected a string, got {_show(value)}", key)
    return value


def _instrument_name(table: dict, where: _Table) -> str:
    """A sensor's or tracker's name, checked to be usable as (the stem of) a data column name."""
    name = _string(table, "name", where)
    if not _COLUMN_NAME.fullmatch(name) or name in _RESERVED_COLUMNS:
        reserved = ", ".join(sorted(_RESERVED_COLUMNS))
        raise where.error(f"key 'name': {name!r} cannot name a data column (no spaces, commas, quotes, "
                          f"dots or '#', and none of {reserved})", "name")
    return name


@contextlib.contextmanager
def _prefixed(source: str):
    """Re-raise the GeometryError of a Geometry or Tracker constructor with the file name in front."""
    try:
        yield
    except GeometryError as error:
        if not source:
            raise
        raise error.prefixed(source) from None


def _pose_from_file(values) -> np.ndarray:
    """``(x, y, z, alpha, beta, gamma)`` with angles in degrees -> the same with angles in radians."""
    pose = np.array(values, dtype=float)
    pose[..., 3:] = np.radians(pose[..., 3:])
    return pose


def _read_limb(table: dict, where: _Table) -> tuple[list[float], list[float], float, list[float]]:
    _check_table(table, where, _LIMB_KEYS, ("base", "platform", "offset"))
    stroke = _numbers(table, "stroke", 2, where) if "stroke" in table else [math.nan, math.nan]
    return (_numbers(table, "base", 3, where), _numbers(table, "platform", 3, where),
            _number(table, "offset", where), stroke)


def _read_sensor(table: dict, where: _Table) -> tuple[str, list[float], list[float], float, str, float]:
    """``(name, platform point, target, sigma (NaN: not stated), kind, zero)`` of one ``[[sensor]]``."""
    _check_table(table, where, _SENSOR_KEYS, ("name", "platform", "base"))
    sigma = _sigmas(table, None, where)[0] if "sigma" in table else math.nan
    kind = _string(table, "kind", where) if "kind" in table else "distance"
    if kind not in SENSOR_KINDS:
        raise where.error(f"key 'kind': expected {' or '.join(map(repr, SENSOR_KINDS))}, got {kind!r}", "kind")
    if "zero" in table and kind != "displacement":
        raise where.error("key 'zero': only a displacement sensor has a zero (kind = \"displacement\")", "zero")
    zero = _number(table, "zero", where) if "zero" in table else 0.0
    return (_instrument_name(table, where), _numbers(table, "platform", 3, where),
            _numbers(table, "base", 3, where), sigma, kind, zero)


def _read_encoder(table, where: _Table) -> tuple[list[float] | None, float | None]:
    _check_table(table, where, _ENCODER_KEYS, ())
    scale = _numbers(table, "scale", LIMBS, where) if "scale" in table else None
    sigma = _sigmas(table, None, where)[0] if "sigma" in table else None
    return scale, sigma


def _read_tracker_sigma(table: dict, kind: str, where: _Table) -> tuple[float, ...] | None:
    """``(length,)`` or ``(length, radians)``; the file gives the orientation sigma in degrees."""
    if "sigma" not in table:
        return None
    if kind == "point":
        return tuple(_sigmas(table, 1 if isinstance(table["sigma"], list) else None, where))
    length, degrees = _sigmas(table, 2, where)
    return length, float(np.radians(degrees))


def _read_tracker(table, where: _Table, source: str) -> Tracker:
    _check_table(table, where, _TRACKER_ANY_KEYS, ("kind",))
    kind = _string(table, "kind", where)
    if kind not in _TRACKER_KEYS:
        raise where.error(f"key 'kind': expected 'pose' or 'point', got {kind!r}", "kind")
    tool_key = "tool" if kind == "pose" else "point"
    _check_table(table, where, _TRACKER_KEYS[kind], ("name", "frame", tool_key))
    name = _instrument_name(table, where)
    frame = _pose_from_file(_numbers(table, "frame", 6, where))
    if kind == "pose":
        tool = _pose_from_file(_numbers(table, "tool", 6, where))
    else:
        tool = np.array(_numbers(table, "point", 3, where))
    sigma = _read_tracker_sigma(table, kind, where)
    with _prefixed(source):
        return Tracker(name=name, kind=kind, frame=frame, tool=tool, sigma=sigma)


def geometry_from_dict(data: dict, source: str = "") -> Geometry:
    """Build a Geometry from the structure of a geometry file (see the module docstring).

    Parameters
    ----------
    data : dict
        As parsed from TOML or JSON: lengths in ``data["units"]``, tracker angles in degrees.
    source : str
        The file name, put in front of every message.

    Returns
    -------
    Geometry
        Tracker frames and tools with angles in radians.

    Raises
    ------
    GeometryError
        Naming the file, the table (``[[limb]] 3``) and the key at fault.
    """
    top = _Table(source or "geometry", GeometryPlace())
    prefix = f"{source}: " if source else ""

    def table(name: str, index: int | None = None) -> _Table:
        header = f"[{name}]" if index is None else f"[[{name}]] {index}"
        return _Table(f"{prefix}{header}", GeometryPlace(name, index))

    _check_table(data, top, _TOP_KEYS, ("units", "limb"))
    units = _string(data, "units", top)
    name = _string(data, "name", top) if "name" in data else ""
    limbs = _tables(data, "limb", top)
    if len(limbs) != LIMBS:
        raise GeometryError(f"{top}: expected exactly {LIMBS} [[limb]] tables, got {len(limbs)}")
    base, platform, offsets, strokes = zip(
        *(_read_limb(t, table("limb", i)) for i, t in enumerate(limbs, start=1)), strict=True)
    sensors = [_read_sensor(t, table("sensor", i))
               for i, t in enumerate(_tables(data, "sensor", top), start=1)]
    sensor_names, sensor_points, target_points, sensor_sigmas, sensor_kinds, sensor_zeros = (
        zip(*sensors, strict=True) if sensors else ((), np.zeros((0, 3)), np.zeros((0, 3)), (), (), ()))
    scale, encoder_sigma = _read_encoder(data.get("encoder", {}), table("encoder"))
    trackers = tuple(_read_tracker(t, table("tracker", i), source)
                     for i, t in enumerate(_tables(data, "tracker", top), start=1))
    max_joint_angle, leg_diameter = (_number(data, key, top) if key in data else None
                                     for key in ("max_joint_angle", "leg_diameter"))
    if max_joint_angle is not None and not 0 < max_joint_angle < 180:
        raise top.error(f"key 'max_joint_angle': expected degrees between 0 and 180, got {max_joint_angle}",
                        "max_joint_angle")
    with _prefixed(source):
        geometry = Geometry(base_joints=base, platform_joints=platform, offsets=offsets,
                            sensor_names=sensor_names, sensor_platform_points=sensor_points,
                            sensor_base_points=target_points, encoder_scale=scale, strokes=strokes,
                            trackers=trackers, units=units, name=name, encoder_sigma=encoder_sigma,
                            sensor_sigmas=np.array(sensor_sigmas, dtype=float), sensor_kinds=sensor_kinds,
                            sensor_zeros=np.array(sensor_zeros, dtype=float),
                            max_joint_angle=None if max_joint_angle is None else math.radians(max_joint_angle),
                            leg_diameter=leg_diameter)
    if "tolerance" not in data:
        return geometry
    tolerances = _tolerance_entries(geometry, data["tolerance"], table("tolerance"))
    try:
        return geometry.replace(tolerances=tolerances)
    except GeometryError as error:
        raise error.prefixed(f"{prefix}[tolerance]") from None


def tolerances_from_file(geometry: Geometry, table, where: str) -> dict[str, tuple[float, ...]]:
    """Tolerances as written in files (``{key: number or [length, degrees]}``) with angles in radians.

    A single number for a key whose parameters are all angles is in degrees. ``where`` names the
    source in the GeometryError of a bad entry (``start.toml: [tolerance]``, ``--prior``).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> tolerances_from_file(example_geometry(), {"base": 0.5}, "--prior")
    {'base': (0.5,)}
    """
    return _tolerance_entries(geometry, table, _Table(where, GeometryPlace("tolerance")))


def _tolerance_entries(geometry: Geometry, table, where: _Table) -> dict[str, tuple[float, ...]]:
    """:func:`tolerances_from_file`, its errors about ``where``'s keys."""
    if not isinstance(table, dict):
        raise where.error(f"expected a table, got {_show(table)}")
    entries = {}
    for key, value in table.items():
        numbers = _numbers(table, key, 2, where) if isinstance(value, list) else [_as_number(value, where, key)]
        if min(numbers) <= 0:
            raise where.error(f"key {key!r}: expected a positive number or [length, degrees], got {_show(value)}",
                              key)
        angular = _angular_kinds(geometry, key, where)
        if len(numbers) == 2:
            numbers[1] = math.radians(numbers[1])
        elif angular == {True}:
            numbers[0] = math.radians(numbers[0])
        entries[key] = tuple(numbers)
    return entries


def _angular_kinds(geometry: Geometry, key: str, where: _Table) -> set[bool]:
    """Whether the parameters of a tolerance key are angles: ``{False}``, ``{True}`` or both."""
    try:
        indices = geometry.layout.indices([key])
    except UsageError as error:
        raise where.error(str(error), key) from None
    return {bool(angular) for angular in geometry.layout.angular[indices]}


def _tolerances_to_dict(geometry: Geometry) -> dict:
    """The ``[tolerance]`` table of ``geometry``: one number per key, ``[length, degrees]`` for mixed keys."""
    table = {}
    for key, (length, angle) in geometry.tolerances:
        kinds = _angular_kinds(geometry, key, "tolerance")
        if kinds == {False, True}:
            table[key] = [length, float(file_degrees(angle))]
        else:
            table[key] = float(file_degrees(angle)) if kinds == {True} else length
    return table


def _tracker_to_dict(tracker: Tracker) -> dict:
    entry = {"name": tracker.name, "kind": tracker.kind, "frame": file_pose(tracker.frame)}
    if tracker.kind == "pose":
        entry["tool"] = file_pose(tracker.tool)
        if tracker.sigma is not None:
            entry["sigma"] = [tracker.sigma[0], float(file_degrees(tracker.sigma[1]))]
    else:
        entry["point"] = tracker.tool.tolist()
        if tracker.sigma is not None:
            entry["sigma"] = tracker.sigma[0]
    return entry


def geometry_to_dict(geometry: Geometry) -> dict:
    """The structure of a geometry file for ``geometry``: plain floats, tracker angles in degrees.

    Optional entries are written only when they carry information: ``name`` when non-empty,
    ``stroke`` when known, sensor ``sigma`` when stated, ``kind`` and ``zero`` for displacement
    sensors, ``[encoder]`` ``scale`` when not all 1 and ``sigma`` when stated, trackers and tolerances when
    there are any, ``max_joint_angle`` and ``leg_diameter`` when stated.
    """
    data: dict = {"units": geometry.units}
    if geometry.name:
        data["name"] = geometry.name
    if geometry.max_joint_angle is not None:
        data["max_joint_angle"] = math.degrees(geometry.max_joint_angle)
    if geometry.leg_diameter is not None:
        data["leg_diameter"] = geometry.leg_diameter
    data["limb"] = []
    for i in range(LIMBS):
        limb = {"base": geometry.base_joints[i].tolist(), "platform": geometry.platform_joints[i].tolist(),
                "offset": float(geometry.offsets[i])}
        if not np.isnan(geometry.strokes[i, 0]):
            limb["stroke"] = geometry.strokes[i].tolist()
        data["limb"].append(limb)
    sensors = []
    for j, name in enumerate(geometry.sensor_names):
        sensor = {"name": name, "platform": geometry.sensor_platform_points[j].tolist(),
                  "base": geometry.sensor_base_points[j].tolist()}
        if not np.isnan(geometry.sensor_sigmas[j]):
            sensor["sigma"] = float(geometry.sensor_sigmas[j])
        if geometry.sensor_kinds[j] == "displacement":
            sensor["kind"] = "displacement"
            sensor["zero"] = float(geometry.sensor_zeros[j])
        sensors.append(sensor)
    if sensors:
        data["sensor"] = sensors
    encoder = {}
    if np.any(geometry.encoder_scale != 1):
        encoder["scale"] = geometry.encoder_scale.tolist()
    if geometry.encoder_sigma is not None:
        encoder["sigma"] = geometry.encoder_sigma
    if encoder:
        data["encoder"] = encoder
    if geometry.trackers:
        data["tracker"] = [_tracker_to_dict(t) for t in geometry.trackers]
    if geometry.tolerances:
        data["tolerance"] = _tolerances_to_dict(geometry)
    return data


def load_summary_rms(path, units: str) -> float:
    """The ``prediction_rms`` of a calibration summary (``hexcal calibrate --summary``), checked.

    ``units`` are the geometry's: the summary must have been written in the same ones. A missing
    file, bad JSON, a missing or non-positive value or other units is a DataError naming the file.
    """
    source = str(path)
    text = _read_text(path, DataError)  # its error names the file already
    try:
        summary = _parse_json(text)
    except ValueError as error:
        raise DataError(f"{source}: not a JSON summary ({error})") from None
    value = summary.get("prediction_rms") if isinstance(summary, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise DataError(f"{source}: key 'prediction_rms': expected a positive number (a summary written by "
                        f"hexcal calibrate --summary), got {_show(value)}")
    if summary.get("units") != units:
        raise DataError(f"{source}: key 'units': the summary is in {summary.get('units')!r}, the geometry in "
                        f"{units!r}")
    return float(value)


@dataclass(frozen=True)
class _TomlPlaces:
    """Where a TOML text's tables and keys are: 1-based lines (see :func:`_toml_places`).

    ``tables`` maps ``(table, k)`` (``k`` the 1-based count of an array of tables, 1 for a table) to
    its header's line; ``keys`` maps ``(table, k, key)`` to the key's line (``(None, 0, key)`` at the
    top level); ``names`` lists ``(name value, (table, k))`` of the tables with a ``name``, in file order.
    """

    tables: dict
    keys: dict
    names: list


_TOML_HEADER = re.compile(r"\s*(\[\[?)\s*([A-Za-z0-9_-]+)\s*\]\]?")
_TOML_KEY = re.compile(r"""\s*("(?:[^"\\]|\\.)*"|'[^']*'|[A-Za-z0-9_.-]+)\s*=\s*(.*)""")


def _toml_places(text: str) -> _TomlPlaces:
    """The lines of a geometry file's tables and keys, by a scan of its text (tomllib gives no positions).

    Enough for the flat geometry files: ``[table]`` and ``[[array]]`` headers, ``key = value`` lines
    (bare or quoted keys); lines inside a multi-line array or inline table are skipped.
    """
    tables, keys, names = {}, {}, []
    counts: dict[str, int] = {}
    table, depth = None, 0
    for number, line in enumerate(text.splitlines(), start=1):
        code = line.split("#", 1)[0] if '"' not in line and "'" not in line else line
        if depth > 0:
            depth = max(depth + code.count("[") + code.count("{") - code.count("]") - code.count("}"), 0)
            continue
        header = _TOML_HEADER.match(code)
        if header and not _TOML_KEY.match(code):
            name = header.group(2)
            counts[name] = counts.get(name, 0) + 1 if header.group(1) == "[[" else 1
            table = (name, counts[name])
            tables.setdefault(table, number)
            continue
        entry = _TOML_KEY.match(code)
        if entry is None:
            continue
        key, value = entry.group(1).strip("\"'"), entry.group(2)
        place = (None, 0) if table is None else table
        keys.setdefault((*place, key), number)
        if key == "name" and table is not None:
            names.append((value.split("#", 1)[0].strip().strip("\"'"), table))
        depth = max(value.count("[") + value.count("{") - value.count("]") - value.count("}"), 0)
    return _TomlPlaces(tables, keys, names)


def _place_line(text: str, place: GeometryPlace | None) -> int | None:
    """The line of a geometry file ``text`` that an error about ``place`` is about.

    The key's line where the table has the key, else the table's header, else the top-level key that
    holds the table (``limb = [...]``, ``encoder = 3``); a top-level key may also have been written as
    a table (``[limb]`` for ``[[limb]]``). None where the place is not in the text, or there is no
    one place (six limbs expected).
    """
    if place is None:
        return None
    places = _toml_places(text)
    if place.name is not None:
        named = [table for value, table in places.names if value == place.name]
        if len(named) < place.occurrence:
            return None
        table = named[place.occurrence - 1]
    elif place.table is None:
        return places.keys.get((None, 0, place.key), places.tables.get((place.key, 1)))
    else:
        table = (place.table, place.index or 1)
    return places.keys.get((*table, place.key), places.tables.get(table, places.keys.get((None, 0, table[0]))))


def load_geometry(path) -> Geometry:
    """Read a geometry file: TOML (``.toml``), JSON (``.json``), else whichever of the two parses.

    Parameters
    ----------
    path : str or os.PathLike
        Lengths in the file's ``units``; tracker angles in degrees.

    Returns
    -------
    Geometry
        Angles in radians.

    Raises
    ------
    GeometryError
        For a missing or unreadable file, a syntax error (with line and column) or any invalid
        content, naming the file as given, the table and key at fault and, in a TOML file, their
        line (``start.toml, line 23: [[limb]] 3: key 'offset': ...``; :func:`_toml_places`).
    """
    source = str(path)
    text = _read_text(path, GeometryError)
    data = _parse_geometry_text(text, source)
    try:
        return geometry_from_dict(data, source)
    except GeometryError as error:
        message = str(error)
        line = _place_line(text, error.place) if _is_toml(source, text) else None
        if line is None or not message.startswith(f"{source}: "):
            raise
        raise GeometryError(f"{source}, line {line}: {message[len(source) + 2:]}", error.place) from None


def _is_toml(source: str, text: str) -> bool:
    """Whether the geometry file ``source`` was read as TOML (JSON files give no lines here)."""
    suffix = Path(source).suffix.lower()
    if suffix in (".toml", ".json"):
        return suffix == ".toml"
    try:
        tomllib.loads(text)
    except ValueError:
        return False
    return True


#: Geometry file formats by file suffix.
GEOMETRY_FORMATS = {".toml": "TOML", ".json": "JSON"}


def geometry_format(path) -> str:
    """``"TOML"`` or ``"JSON"``, the format a geometry file ``path`` is written in, from its suffix.

    Raises
    ------
    UsageError
        For any other suffix (``result.yaml``): the file would not be what its name says.

    Examples
    --------
    >>> geometry_format("out/calibrated.toml"), geometry_format("CALIBRATED.JSON")
    ('TOML', 'JSON')
    """
    suffix = Path(path).suffix.lower()
    if suffix not in GEOMETRY_FORMATS:
        named = f"suffix {suffix!r}" if suffix else "no suffix"
        raise UsageError(f"{path}: a geometry file is written as TOML (.toml) or JSON (.json); {named} "
                         "names neither")
    return GEOMETRY_FORMATS[suffix]


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_inline(value) -> str:
    """One TOML value on one line: arrays and tables inline, scalars as tomli-w writes them."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_inline(item) for item in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_inline(v)}" for k, v in value.items()) + " }"
    return tomli_w.dumps({"v": value})[len("v = "):].rstrip("\n")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else json.dumps(key)


def _is_table_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(item, dict) for item in value)


def toml_text(data: dict) -> str:
    """``data`` (a geometry file's structure) as compact TOML: one line per key, arrays on one line.

    Top-level keys first, then each table (``[encoder]``) and array of tables (``[[limb]]``), in
    ``data``'s order; tomllib reads back ``data`` exactly (floats with ``repr`` precision).

    Examples
    --------
    >>> print(toml_text({"units": "mm", "limb": [{"base": [1.0, -2.5, 0.0], "offset": 3.0}]}), end="")
    units = "mm"
    <BLANKLINE>
    [[limb]]
    base = [1.0, -2.5, 0.0]
    offset = 3.0
    """
    def entries(table: dict) -> list[str]:
        return [f"{_toml_key(key)} = {_toml_inline(value)}" for key, value in table.items()]

    lines = entries({k: v for k, v in data.items() if not (isinstance(v, dict) or _is_table_array(v))})
    for key, value in data.items():
        if isinstance(value, dict):
            lines += ["", f"[{_toml_key(key)}]", *entries(value)]
        elif _is_table_array(value):
            for table in value:
                lines += ["", f"[[{_toml_key(key)}]]", *entries(table)]
    return "\n".join(lines) + "\n"


def save_geometry(geometry: Geometry, path, header: str | None = None) -> None:
    """Write ``geometry`` as TOML (suffix ``.toml``) or JSON (``.json``, indent 2), atomically.

    TOML is written compactly, like a hand-written file: every vector on one line. ``header`` (TOML
    only; JSON has no comments) becomes comment lines ``# ...`` at the top. Floats are written with
    full precision: :func:`load_geometry` gives back identical arrays.

    Raises
    ------
    UsageError
        For a suffix that is neither (:func:`geometry_format`), or when the file cannot be written.
    """
    data = geometry_to_dict(geometry)
    if geometry_format(path) == "JSON":
        text = json.dumps(data, indent=2) + "\n"
    else:
        comments = "".join(f"# {line}".rstrip() + "\n" for line in (header or "").splitlines())
        text = comments + toml_text(data)
    write_text_atomic(path, text)


# --------------------------------------------------------------------------------------------------
# Measurements


def _csv_rows(text: str, source: str):
    """``(line_number, cells)`` of every line that is neither blank nor a ``#`` comment."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.startswith("#"):
            continue
        try:
            cells = next(csv.reader([line], skipinitialspace=True, strict=True))
        except csv.Error as error:
            raise DataError(f"{source}, line {number}: malformed CSV ({error})") from None
        yield number, cells


def _names(header: list[str]) -> list[str]:
    """Column names without surrounding whitespace."""
    return [cell.strip() for cell in header]


def _header_columns(header: list[str], line: int, source: str) -> dict[str, int]:
    """Column index by name; unnamed columns are left out."""
    index: dict[str, int] = {}
    for k, name in enumerate(_names(header)):
        if name in index:
            raise DataError(f"{source}, line {line}, column {name}: duplicate column name")
        if name:
            index[name] = k
    return index


def _column_group(columns: dict[str, int], names, what: str, where: str, required: bool):
    """Indices of all of ``names``; None when none is present and not ``required``; else DataError."""
    missing = [name for name in names if name not in columns]
    if not missing:
        return [columns[name] for name in names]
    if len(missing) == len(names) and not required:
        return None
    by_case = {column.casefold(): column for column in columns}
    hints = [f"{by_case[name.casefold()]!r} for {name}" for name in missing if name.casefold() in by_case]
    hint = f"; names are case-sensitive: the file has {', '.join(hints)}" if hints else ""
    if not hint and len(columns) == 1 and any(sep in next(iter(columns)) for sep in ";\t"):
        hint = "; the header is one column: columns are separated by commas, not semicolons or tabs"
    raise DataError(f"{where}: missing column(s) {', '.join(missing)} ({what}){hint}")


#: Cells that mean "no reading" besides an empty one and ``nan`` (any case), as spreadsheets and R write them.
MISSING_CELLS = frozenset(("na", "n/a"))


def _cell_value(cell: str, where: str, what: str, missing_ok: bool) -> float:
    """The number in ``cell``; NaN for an empty, ``nan`` or ``NA`` cell when ``missing_ok``; else DataError."""
    text = cell.strip()
    try:
        value = math.nan if not text or text.lower() in MISSING_CELLS else float(text)
    except ValueError:
        raise DataError(f"{where}: {what} {text!r} is not a number") from None
    if math.isnan(value):
        if missing_ok:
            return value
        raise DataError(f"{where}: {what} is missing" + (f" ({text!r})" if text else ""))
    if math.isinf(value):
        raise DataError(f"{where}: {what} {text!r} is not finite")
    return value


def _tracker_columns(tracker: Tracker) -> list[str]:
    return [f"{tracker.name}.{axis}" for axis in _TRACKER_AXES[tracker.kind]]


def _check_tracker_readings(name: str, values: np.ndarray, lines: list[int], source: str) -> None:
    """Each row of a tracker is complete or empty; a pose tracker's quaternion has norm 1."""
    missing = np.isnan(values)
    partial = np.flatnonzero(missing.any(axis=1) & ~missing.all(axis=1))
    if partial.size:
        raise DataError(f"{source}, line {lines[partial[0]]}: tracker {name}: some cells are empty; "
                        f"a reading is all its columns or none")
    if values.shape[1] == 7:
        norms = np.linalg.norm(values[:, 3:], axis=1)
        bad = np.flatnonzero(np.abs(norms - 1) > _QUATERNION_TOLERANCE)
        if bad.size:
            raise DataError(f"{source}, line {lines[bad[0]]}: tracker {name}: quaternion "
                            f"{name}.qx..{name}.qw has norm {norms[bad[0]]:.6g}, expected 1 "
                            f"(within {_QUATERNION_TOLERANCE})")


@dataclass(frozen=True)
class _CsvLayout:
    """Where each value of a measurement file is: ``fields`` are ``(cell index or None, what,
    missing allowed)`` in value-matrix order: encoders, sensors, trackers (``trackers`` gives each
    one's slice), then the true pose when ``true_pose``."""

    fields: list[tuple[int | None, str, bool]]
    trackers: dict[str, slice]
    true_pose: bool
    label_column: int | None


def _csv_layout(header: list[str], line: int, source: str, geometry: Geometry) -> _CsvLayout:
    """Match the header row with the columns ``geometry`` needs; warn about the unused ones."""
    where = f"{source}, line {line}"
    columns = _header_columns(header, line, source)
    required = [*_ENCODER_COLUMNS, *geometry.sensor_names]
    _column_group(columns, required, "encoder and sensor readings", where, required=True)
    fields = [(columns[name], "encoder reading", False) for name in _ENCODER_COLUMNS]
    fields += [(columns[name], "sensor reading", True) for name in geometry.sensor_names]
    used = {"pose", *required, *_TRUE_POSE_COLUMNS}
    trackers = {}
    for tracker in geometry.trackers:
        names = _tracker_columns(tracker)
        used.update(names)
        indices = _column_group(columns, names, f"tracker {tracker.name}", where, required=False)
        if indices is None:
            logger.warning("%s: no columns for tracker %s: all its readings are missing",
                           source, tracker.name)
            indices = [None] * len(names)
        trackers[tracker.name] = slice(len(fields), len(fields) + len(names))
        fields += [(k, "tracker reading", True) for k in indices]
    true_pose = _column_group(columns, _TRUE_POSE_COLUMNS, "true pose", where, required=False)
    fields += [(k, "true pose value", True) for k in true_pose or ()]
    ignored = [name or f"(column {k}, no name)" for k, name in enumerate(_names(header), start=1)
               if name not in used]
    if ignored:
        logger.warning("%s: ignoring column(s) not used with this geometry: %s", source, ", ".join(ignored))
    return _CsvLayout(fields, trackers, true_pose is not None, columns.get("pose"))


def load_measurements(path, geometry: Geometry) -> Measurements:
    """Read a measurement file (CSV) for ``geometry`` (see the module docstring for the columns).

    Parameters
    ----------
    path : str or os.PathLike
    geometry : Geometry
        Gives the sensor and tracker columns to read.

    Returns
    -------
    Measurements
        Encoders in encoder units, sensor and tracker positions in the geometry's units, tracker
        quaternions as read, true poses with angles in radians (degrees in the file); NaN = missing.
        ``labels`` from the ``pose`` column (the 1-based data row where a cell is empty or there is no
        such column), ``lines`` the file line of each row, ``source`` the path as given.

    Raises
    ------
    DataError
        Naming the file, the line and the column at fault.
    """
    source = str(path)
    text = _read_text(path, DataError)
    rows = _csv_rows(text, source)
    header_line, header = next(rows, (0, None))
    if header is None:
        raise DataError(f"{source}: no header row (the file is empty or holds only comments)")
    layout = _csv_layout(header, header_line, source, geometry)
    names = _names(header)
    values, labels, lines = [], [], []
    reading = Progress(f"reading {source}", text.count("\n") - header_line + 1, "lines")
    for line, cells in rows:
        if len(lines) % 1024 == 0:
            reading.set(line - header_line)
        if len(cells) != len(header):
            raise DataError(f"{source}, line {line}: expected {len(header)} cells (as in the header), "
                            f"got {len(cells)}")
        values.append([math.nan if k is None else
                       _cell_value(cells[k], f"{source}, line {line}, column {names[k]}", what, missing_ok)
                       for k, what, missing_ok in layout.fields])
        label = "" if layout.label_column is None else cells[layout.label_column].strip()
        labels.append(label or str(len(lines) + 1))
        lines.append(line)
    reading.set(reading.total)
    reading.close()
    if not lines:
        raise DataError(f"{source}: no data rows after the header on line {header_line}")
    values = np.array(values, dtype=float)
    trackers = {name: values[:, part] for name, part in layout.trackers.items()}
    for name, readings in trackers.items():
        _check_tracker_readings(name, readings, lines, source)
    return Measurements(
        encoders=values[:, :LIMBS], sensors=values[:, LIMBS:LIMBS + geometry.sensor_count],
        trackers=trackers, labels=tuple(labels),
        true_poses=_pose_from_file(values[:, -6:]) if layout.true_pose else None,
        source=source, lines=tuple(lines))


def _label_cell(label: str) -> str:
    """A label as a CSV cell, quoted when it holds a comma or quote or would start a comment line."""
    if any(c in label for c in "\r\n"):
        raise DataError(f"pose label {label!r} contains a line break; it cannot be written to CSV")
    if label.startswith("#") or label != label.strip() or any(c in label for c in ',"'):
        return '"' + label.replace('"', '""') + '"'
    return label


def _number_cells(values: np.ndarray) -> list[str]:
    return ["" if math.isnan(v) else repr(v) for v in values.tolist()]


def save_measurements(measurements: Measurements, geometry: Geometry, path) -> None:
    """Write ``measurements`` as a measurement file for ``geometry``, atomically.

    Columns ``pose, l1..l6``, the sensors, every tracker of the geometry (empty when there are no
    readings for it) and, when ``true_poses`` is set, ``x, y, z, alpha_deg, beta_deg, gamma_deg``
    (angles converted to degrees). NaN becomes an empty cell; floats are written with full precision,
    so :func:`load_measurements` gives back identical arrays.
    """
    measurements.check_matches(geometry)
    header = ["pose", *_ENCODER_COLUMNS, *geometry.sensor_names]
    blocks = [measurements.encoders, measurements.sensors]
    for tracker in geometry.trackers:
        header += _tracker_columns(tracker)
        width = len(_TRACKER_AXES[tracker.kind])
        blocks.append(measurements.trackers.get(tracker.name, np.full((measurements.count, width), np.nan)))
    if measurements.true_poses is not None:
        header += _TRUE_POSE_COLUMNS
        poses = np.array(measurements.true_poses)
        poses[:, 3:] = file_degrees(poses[:, 3:])
        blocks.append(poses)
    table = np.concatenate(blocks, axis=1)
    lines = [",".join(header)]
    lines += [",".join([_label_cell(label), *_number_cells(row)])
              for label, row in zip(measurements.labels, table, strict=True)]
    write_text_atomic(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------------
# Writing files


def _default_mode() -> int:
    """Permissions of a new file under the current umask (``mkstemp`` would leave 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and ``os.replace``.

    The file is complete or absent (an existing file is kept intact if writing fails), and no
    temporary file is left behind.

    Raises
    ------
    UsageError
        When the file cannot be written (missing directory, permissions, full disk ...).
    """
    target = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(target))
    try:
        handle, temporary = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(target)}.",
                                             suffix=".tmp")
    except OSError as error:
        raise UsageError(f"{path}: cannot write: {error.strerror or error}") from None
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, _default_mode())
        os.replace(temporary, target)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        if isinstance(error, OSError):
            raise UsageError(f"{path}: cannot write: {error.strerror or error}") from None
        raise


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, as :func:`write_bytes_atomic`."""
    write_bytes_atomic(path, text.encode("utf-8"))


@contextlib.contextmanager
def staged_directory(path):
    """Write the files of a directory all or none: into a staging directory, moved into ``path`` at the end.

    The staging directory is made at once (beside ``path``, in its nearest existing parent), so an
    unwritable place fails before any work. When the block ends normally, ``path`` is created (with
    its parents) and every file is moved into it; on an error or an interrupt the staging directory
    is removed with its files and ``path`` is left as it was.

    Yields
    ------
    pathlib.Path
        The directory to write the files into.

    Raises
    ------
    UsageError
        When the staging directory cannot be made.
    """
    target = Path(path).absolute()
    anchor = next(folder for folder in target.parents if folder.is_dir())
    try:
        staging = Path(tempfile.mkdtemp(dir=anchor, prefix=f".{target.name}.", suffix=".tmp"))
    except OSError as error:
        raise UsageError(f"{path}: cannot write: {error.strerror or error}") from None
    try:
        yield staging
        try:
            target.mkdir(parents=True, exist_ok=True)
            for item in sorted(staging.iterdir()):
                os.replace(item, target / item.name)
        except OSError as error:
            raise UsageError(f"{path}: cannot write: {error.strerror or error}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _json_ready(value):
    """``value`` with numpy scalars and arrays as Python objects and NaN/inf as None."""
    if isinstance(value, np.ndarray | np.generic):
        return _json_ready(value.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _json_ready(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(item) for item in value]
    return value


def write_json(path, obj) -> None:
    """Write ``obj`` as JSON (indent 2) atomically; numpy values converted, NaN and inf as null.

    Raises
    ------
    TypeError
        When ``obj`` holds something JSON cannot represent; nothing is written then.
    """
    text = json.dumps(_json_ready(obj), indent=2, allow_nan=False)
    write_text_atomic(path, text + "\n")


def _same_file(first, second) -> bool:
    try:
        return os.path.samefile(first, second)
    except OSError:  # one of them does not exist (yet)
        return os.path.realpath(first) == os.path.realpath(second)


def check_distinct_inputs(paths, what: str) -> None:
    """Raise UsageError when two of ``paths`` are the same file (compared as in :func:`check_outputs`).

    ``what`` names them in the message (``"data files"``): the same measurements given twice would
    count twice and shrink every standard deviation by sqrt(2).
    """
    paths = [path for path in paths if path is not None]
    for k, first in enumerate(paths):
        for second in paths[k + 1:]:
            if _same_file(first, second):
                same = f"{first}" if str(first) == str(second) else f"{first} and {second}"
                raise UsageError(f"{what}: {same} given twice (the same file; each counts as a separate "
                                 "set of readings)")


def check_outputs(outputs, inputs) -> None:
    """Raise UsageError if any output path is one of the input files, names a directory or lies in a
    missing one (None entries are ignored): checked before any work, so a late failure cannot leave
    some outputs written and not the others.

    Paths are compared as files (``os.path.samefile``: symlinks, hard links, different relative
    spellings), or by their resolved paths when one does not exist yet.
    """
    for output in outputs:
        for source in inputs:
            if output is not None and source is not None and _same_file(output, source):
                raise UsageError(f"refusing to overwrite input file {source} with the output {output}")
    for output in outputs:
        if output is None:
            continue
        if os.path.isdir(output):
            raise UsageError(f"{output}: cannot write: is a directory")
        directory = os.path.dirname(os.path.abspath(output))
        if not os.path.isdir(directory):
            raise UsageError(f"{output}: cannot write: directory {directory} does not exist")
