"""Do the readings' sizes fit the geometry's units? Checked before any solving.

A data file in m or inches used with a geometry in mm (or the reverse) is read without complaint and
ruins a calibration. Each kind of reading has a size the geometry predicts; the readings are compared
with it, and when they are far off (more than :data:`NATURAL` times) while another length unit brings
them close (within :data:`CLOSE` times), the data are refused, naming that unit:

* **limbs** (encoders that read lengths, scale about 1): the leg lengths ``o_i + scale_i l_i`` against
  the leg lengths at the zero pose, and the readings against their strokes where known. Encoders with
  another scale read revolutions or counts: their size says nothing about the file's length unit.
* **distance sensors**: the readings against the sensors' lengths at the zero pose. Displacement
  sensors read a length less an unknown zero: small readings are normal, they are not checked.
* **trackers**: the measured positions against the position predicted at the zero pose (or the
  robot's size, when that is smaller: a tracker whose frame sits at the base origin).

One distance sensor whose readings are far below its length while the others fit is likely a
displacement sensor declared as a distance: :func:`displacement_hints` names it.
"""

from __future__ import annotations

import numpy as np

from .errors import DataError
from .geometry import LENGTH_UNITS, Geometry
from .kinematics import sensor_distances
from .measurements import Measurements
from .medians import column_medians, median
from .model.trackers import tracker_readings

__all__ = ["check_encoder_units", "check_units", "displacement_hints"]

#: Readings within this factor of their predicted size fit the geometry's units.
NATURAL = 10.0
#: A unit explains the readings when it brings them within this factor of their predicted size.
CLOSE = 3.0
#: Millimetres per unit of every length unit a data file may be in.
_DATA_UNITS = {**LENGTH_UNITS, "in": 25.4}
#: Encoders whose scale is this close to 1 read lengths in the data file's unit.
_LENGTH_SCALE = 0.1


def _likely_unit(ratio_at, geometry: Geometry) -> str | None:
    """The data unit that explains the readings, or None when they fit the geometry's units (or nothing does).

    ``ratio_at(factor)`` is the readings' size over their predicted size once multiplied by ``factor``
    (a data unit converted to the geometry's).
    """
    ratio = ratio_at(1.0)
    if not np.isfinite(ratio) or ratio <= 0 or 1.0 / NATURAL <= ratio <= NATURAL:
        return None
    for unit, millimetres in _DATA_UNITS.items():
        factor = millimetres / geometry.millimetres_per_unit  # data unit -> geometry unit
        if unit != geometry.units and 1.0 / CLOSE <= ratio_at(factor) <= CLOSE:
            return unit
    return None


def _proportional(ratio: float):
    """``ratio_at`` of readings whose predicted size does not depend on them (sensors, trackers)."""
    return lambda factor: ratio * factor


def _refuse(source: str, what: str, unit: str, median: float, expected: str, geometry: Geometry,
            remedy: str = "") -> None:
    prefix = f"{source}: " if source else ""
    raise DataError(f"{prefix}{what} look like {unit} (median {median:.6g}{expected}) while the geometry is in "
                    f"{geometry.units}: convert them to {geometry.units}{remedy}")


def _length_limbs(geometry: Geometry) -> np.ndarray:
    """Limbs whose encoders read lengths (scale about 1) and whose zero-pose leg has a length."""
    legs = np.linalg.norm(geometry.platform_joints - geometry.base_joints, axis=1)
    return np.flatnonzero((np.abs(geometry.encoder_scale - 1.0) < _LENGTH_SCALE) & (legs > 1e-9 * geometry.size))


def check_encoder_units(geometry: Geometry, encoders, source: str = "") -> None:
    """Refuse encoder readings whose size fits another length unit than the geometry's.

    Parameters
    ----------
    geometry : Geometry
    encoders : array_like, shape (n, 6)
        Encoder readings, encoder units.
    source : str
        The file they come from, for the message.

    Raises
    ------
    DataError
        One line naming the likely unit.

    Examples
    --------
    >>> from hexcal.simulation import symmetric_hexapod
    >>> g = symmetric_hexapod(0.6, 0.35, 0.8, units="m", stroke=0.3)  # reads 0.15 m at the zero pose
    >>> check_encoder_units(g, np.full((3, 6), 0.15), "data.csv")
    >>> check_encoder_units(g, np.full((3, 6), 150.0), "data.csv")
    Traceback (most recent call last):
    ...
    hexcal.errors.DataError: data.csv: limb readings look like mm (median 150) while the geometry is in m: ...
    """
    encoders = np.atleast_2d(np.asarray(encoders, dtype=float))
    limbs = _length_limbs(geometry)
    if not limbs.size or not encoders.size:
        return
    readings = encoders[:, limbs]
    legs = np.linalg.norm(geometry.platform_joints - geometry.base_joints, axis=1)[limbs]
    typical = float(median(readings))
    offsets, scale = geometry.offsets[limbs], geometry.encoder_scale[limbs]
    unit = _likely_unit(lambda factor: float(median(np.abs(offsets + scale * factor * readings) / legs)), geometry)
    if unit is None:
        unit = _stroke_unit(geometry, limbs, readings)
    if unit is not None:
        _refuse(source, "limb readings", unit, typical, "", geometry, f" (or the geometry to {unit})")


def _stroke_unit(geometry: Geometry, limbs: np.ndarray, readings: np.ndarray) -> str | None:
    """The unit that puts readings far outside their strokes back inside them, or None."""
    strokes = geometry.strokes[limbs]
    known = ~np.isnan(strokes[:, 0])
    if not known.any():
        return None
    low, high = strokes[known, 0], strokes[known, 1]
    values = readings[:, known]
    middle, half = 0.5 * (low + high), 0.5 * (high - low)
    # how many half-strokes the median reading lies from the stroke's middle, scaled by each unit
    distance = float(median(np.abs(median(values, axis=0) - middle) / half))
    if distance <= NATURAL:
        return None
    for unit, millimetres in _DATA_UNITS.items():
        factor = millimetres / geometry.millimetres_per_unit
        scaled = float(median(np.abs(median(values * factor, axis=0) - middle) / half))
        if unit != geometry.units and scaled <= 1.0:
            return unit
    return None


def _sensor_ratios(geometry: Geometry, data: Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Distance sensors with readings: their indices, median readings, zero-pose lengths and the ratios of the two."""
    lengths = sensor_distances(geometry, np.zeros(6))
    with np.errstate(all="ignore"):
        medians = column_medians(data.sensors)
    chosen = np.flatnonzero((np.array(geometry.sensor_kinds) == "distance") & (lengths > 1e-9 * geometry.size)
                            & np.isfinite(medians))
    return chosen, medians[chosen], lengths[chosen], medians[chosen] / lengths[chosen]


def _tracker_ratio(geometry: Geometry, data: Measurements) -> tuple[float, float]:
    """Median tracker position norm, and it over its predicted size (NaN without tracker readings)."""
    predicted = tracker_readings(geometry, np.zeros((1, 6)))
    measured, expected = [], []
    for tracker in geometry.trackers:
        readings = data.trackers.get(tracker.name)
        if readings is None:
            continue
        norms = np.linalg.norm(readings[:, :3], axis=1)
        norms = norms[np.isfinite(norms)]
        measured.append(norms)
        expected.append(np.full(norms.size, max(np.linalg.norm(predicted[tracker.name][0, :3]), geometry.size)))
    if not measured or not np.concatenate(measured).size:
        return float("nan"), float("nan")
    measured, expected = np.concatenate(measured), np.concatenate(expected)
    return float(median(measured)), float(median(measured / expected))


def check_units(geometry: Geometry, data: Measurements) -> None:
    """Refuse readings whose sizes fit another length unit than the geometry's (see the module notes).

    Parameters
    ----------
    geometry : Geometry
    data : Measurements
        Its ``source`` names the file in the message.

    Raises
    ------
    DataError
        One line naming which readings look like which unit.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> data = simulate(g, paper_sequence(g))
    >>> check_units(g, data)
    >>> metres = Measurements(encoders=data.encoders, sensors=data.sensors / 1000, source="m.csv")
    >>> check_units(g, metres)
    Traceback (most recent call last):
    ...
    hexcal.errors.DataError: m.csv: sensor readings look like m (median 0.11... where the sensors' ...
    """
    check_encoder_units(geometry, data.encoders, data.source)
    chosen, medians, lengths, ratios = _sensor_ratios(geometry, data)
    if chosen.size:
        unit = _likely_unit(_proportional(float(median(ratios))), geometry)
        if unit is not None:
            _refuse(data.source, "sensor readings", unit, float(np.median(medians)),
                    f" where the sensors' lengths at the zero pose are about {np.median(lengths):.4g}",
                    geometry, ", or declare displacement sensors (LVDT, dial gauge, draw-wire) with "
                              "kind = \"displacement\" in their [[sensor]] table")
    typical, ratio = _tracker_ratio(geometry, data)
    unit = _likely_unit(_proportional(ratio), geometry)
    if unit is not None:
        _refuse(data.source, "tracker positions", unit, typical, "", geometry)


def displacement_hints(geometry: Geometry, data: Measurements) -> list[str]:
    """Distance sensors that read far less than their length: displacement sensors declared as distances?

    Returns
    -------
    list of str
        One message per such sensor (empty when every distance sensor's readings fit its length).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> data = simulate(g, paper_sequence(g))
    >>> displacement_hints(g, data)
    []
    >>> gauge = data.sensors.copy(); gauge[:, 1] -= 108.0
    >>> [hint] = displacement_hints(g, Measurements(encoders=data.encoders, sensors=gauge))
    >>> hint[:71]
    'sensor bb2 reads 4.98 (median) where its length at the zero pose is 113'
    """
    chosen, medians, lengths, ratios = _sensor_ratios(geometry, data)
    return [f"sensor {geometry.sensor_names[j]} reads {median:.3g} (median) where its length at the zero pose is "
            f"{length:.3g}: a displacement sensor (kind = \"displacement\", with its zero in sensor-zeros)?"
            for j, median, length, ratio in zip(chosen, medians, lengths, ratios, strict=True)
            if abs(ratio) < 1.0 / NATURAL]
