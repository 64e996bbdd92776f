"""Measurements: what was read at each pose of one session (encoders, distance sensors, trackers).

A :class:`Measurements` holds the readings of one data file. Missing sensor or tracker readings are
NaN (that equation is left out of a calibration); encoder readings are always present.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import DataError, UsageError
from .geometry import Geometry

__all__ = ["Measurements", "as_sessions", "require_readings"]


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class Measurements:
    """Readings taken at ``n`` poses.

    Attributes
    ----------
    encoders : numpy.ndarray, shape (n, 6)
        Encoder readings ``l_1 .. l_6`` (encoder units), all finite.
    sensors : numpy.ndarray, shape (n, n_r)
        Distance-sensor readings (length units), columns in the geometry's sensor order; NaN = missing.
    trackers : dict of str to numpy.ndarray
        Per tracker name: ``(n, 7)`` ``x, y, z, qx, qy, qz, qw`` for a pose tracker (position in length
        units in the tracker's frame, unit quaternion scalar last), ``(n, 3)`` for a point tracker;
        NaN = missing.
    labels : tuple of str, length n
        Pose labels (the data's ``pose`` column, or the 1-based row number).
    true_poses : numpy.ndarray, shape (n, 6), optional
        The true poses when known (simulated data), lengths in length units, angles in radians.
    source : str
        Where the readings came from (a file path), for messages.
    lines : tuple of int, optional
        The file line of each row, for messages.

    Examples
    --------
    >>> import numpy as np
    >>> data = Measurements(encoders=np.zeros((2, 6)), sensors=np.ones((2, 1)))
    >>> data.count, data.labels
    (2, ('1', '2'))
    """

    encoders: np.ndarray
    sensors: np.ndarray
    trackers: dict[str, np.ndarray] = field(default_factory=dict)
    labels: tuple[str, ...] | None = None
    true_poses: np.ndarray | None = None
    source: str = ""
    lines: tuple[int, ...] | None = None

    def __post_init__(self):
        setter = object.__setattr__
        where = f"{self.source}: " if self.source else ""
        encoders = np.array(self.encoders, dtype=float)
        if encoders.ndim != 2 or encoders.shape[1] != 6:
            raise DataError(f"{where}encoder readings: expected shape (n, 6), got {encoders.shape}")
        bad = np.argwhere(~np.isfinite(encoders))
        if bad.size:
            row, limb = bad[0]
            raise DataError(f"{where}row {row + 1}, column l{limb + 1}: encoder reading is not finite")
        count = len(encoders)
        setter(self, "encoders", _readonly(encoders))
        sensors = np.array(self.sensors, dtype=float)
        if sensors.ndim != 2 or sensors.shape[0] != count:
            raise DataError(f"{where}sensor readings: expected shape ({count}, n_r), got {sensors.shape}")
        setter(self, "sensors", _readonly(sensors))
        trackers = {}
        for name, values in dict(self.trackers).items():
            values = np.array(values, dtype=float)
            if values.ndim != 2 or values.shape[0] != count or values.shape[1] not in (3, 7):
                raise DataError(f"{where}tracker {name!r}: expected shape ({count}, 3 or 7), got {values.shape}")
            trackers[name] = _readonly(values)
        setter(self, "trackers", trackers)
        labels = tuple(str(k + 1) for k in range(count)) if self.labels is None else tuple(map(str, self.labels))
        if len(labels) != count:
            raise DataError(f"{where}labels: expected {count}, got {len(labels)}")
        setter(self, "labels", labels)
        if self.true_poses is not None:
            true_poses = np.array(self.true_poses, dtype=float)
            if true_poses.shape != (count, 6):
                raise DataError(f"{where}true poses: expected shape ({count}, 6), got {true_poses.shape}")
            setter(self, "true_poses", _readonly(true_poses))
        if self.lines is not None and len(self.lines) != count:
            raise DataError(f"{where}lines: expected {count}, got {len(self.lines)}")

    @property
    def count(self) -> int:
        """Number of poses ``n``."""
        return len(self.encoders)

    def subset(self, rows) -> Measurements:
        """The readings of some rows only (an index array or boolean mask), labels kept."""
        rows = np.arange(self.count)[rows]
        return Measurements(
            encoders=self.encoders[rows], sensors=self.sensors[rows],
            trackers={k: v[rows] for k, v in self.trackers.items()},
            labels=tuple(self.labels[k] for k in rows),
            true_poses=None if self.true_poses is None else self.true_poses[rows],
            source=self.source,
            lines=None if self.lines is None else tuple(self.lines[k] for k in rows))

    def check_matches(self, geometry: Geometry) -> None:
        """Raise DataError unless the columns match the geometry's sensors and trackers."""
        where = f"{self.source}: " if self.source else ""
        if self.sensors.shape[1] != geometry.sensor_count:
            raise DataError(f"{where}{self.sensors.shape[1]} sensor columns, but the geometry has "
                            f"{geometry.sensor_count} sensors ({', '.join(geometry.sensor_names)})")
        for tracker in geometry.trackers:
            width = 7 if tracker.kind == "pose" else 3
            values = self.trackers.get(tracker.name)
            if values is None:
                continue
            if values.shape[1] != width:
                raise DataError(f"{where}tracker {tracker.name!r} is a {tracker.kind} tracker: expected "
                                f"{width} columns, got {values.shape[1]}")
        unknown = sorted(set(self.trackers) - {t.name for t in geometry.trackers})
        if unknown:
            raise DataError(f"{where}readings for unknown tracker(s): {', '.join(unknown)}")


def as_sessions(data: Measurements | Sequence[Measurements]) -> list[Measurements]:
    """One data set or several sessions, as a list of sessions (a DataError when there is none, a
    UsageError naming ``data`` when one is not Measurements).

    Examples
    --------
    >>> data = Measurements(encoders=np.zeros((2, 6)), sensors=np.zeros((2, 0)))
    >>> len(as_sessions(data)), len(as_sessions([data, data]))
    (1, 2)
    >>> as_sessions([])
    Traceback (most recent call last):
    ...
    hexcal.errors.DataError: no measurements given
    >>> as_sessions(np.zeros((2, 9)))
    Traceback (most recent call last):
    ...
    hexcal.errors.UsageError: data: expected Measurements (hexcal.load_measurements), or one per session, got ndarray
    """
    sessions = [data] if isinstance(data, Measurements) else data
    if isinstance(sessions, str) or not isinstance(sessions, Sequence):
        sessions = [sessions]
    stray = [type(session).__name__ for session in sessions if not isinstance(session, Measurements)]
    if stray:
        raise UsageError(f"data: expected Measurements (hexcal.load_measurements), or one per session, got "
                         f"{stray[0]}")
    sessions = list(sessions)
    if not sessions:
        raise DataError("no measurements given")
    return sessions


def require_readings(data: Measurements) -> int:
    """The number of sensor and tracker equations of ``data``; a DataError when there is none.

    Examples
    --------
    >>> data = Measurements(encoders=np.zeros((2, 6)), sensors=np.array([[1.0], [np.nan]]))
    >>> require_readings(data)
    1
    >>> plan = Measurements(encoders=np.zeros((2, 6)), sensors=np.full((2, 1), np.nan), source="p.csv")
    >>> require_readings(plan)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    hexcal.errors.DataError: p.csv: no sensor or tracker reading at all, only encoder readings (every sensor ...
    """
    equations = int(np.sum(~np.isnan(data.sensors))) + sum(
        int(np.sum(~np.isnan(v[:, 0]))) * (6 if v.shape[1] == 7 else 3) for v in data.trackers.values())
    if equations == 0:
        raise DataError(f"{data.source or 'data'}: no sensor or tracker reading at all, only encoder readings "
                        "(every sensor cell is empty: a plan from design or plan, still to be measured? fill "
                        "in the readings taken at its poses)")
    return equations
