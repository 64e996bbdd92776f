"""Several sessions with per-session tracker frames: an instrument set up again between data files.

The robot's geometry (joints, offsets, scales, sensors, tools on the platform) is shared by all
sessions; with per-session tracker frames each session ``k`` has its own frame for every tracker.
Rather than teaching every solver about sessions, the problem is expanded into an ordinary one:

* the working geometry has, for each tracker ``mocap``, one copy per session: ``mocap`` (session 1),
  ``mocap~2``, ``mocap~3`` ... (:data:`~hexcal.calibration.trackers.SESSION_SEPARATOR`), each with its
  own frame parameters (``mocap~2.frame.x`` ...); the copies share the tool of ``mocap``
  (:func:`~hexcal.calibration.trackers.tracker_rows`), so their own tool parameters are never free;
* the working data give each copy the readings of its session's rows only (NaN elsewhere).

Layout, frame conventions, rank and covariance then apply unchanged. :meth:`SessionFrames.merge`
folds the result back: the geometry keeps the first session's frames under the original names, the
residuals are those of the original readings, and ``session_frames`` in the summary lists every
session's frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..geometry import Geometry, Tracker, pack
from ..measurements import Measurements
from .result import CalibrationResult
from .trackers import SESSION_SEPARATOR

__all__ = ["PER_SESSION_GROUPS", "SessionCalibrationResult", "SessionFrames", "check_per_session",
           "original_name", "split_tracker_frames"]

#: Parameter groups that can be given one value per session.
PER_SESSION_GROUPS = ("tracker-frames",)


def check_per_session(per_session, geometry: Geometry, free: tuple[str, ...]) -> tuple[str, ...]:
    """Validate the ``per_session`` groups of :func:`hexcal.calibrate` (canonical tuple, maybe empty)."""
    if isinstance(per_session, str):
        per_session = [g.strip() for g in per_session.split(",") if g.strip()]
    groups = tuple(per_session or ())
    unknown = [g for g in groups if g not in PER_SESSION_GROUPS]
    if unknown:
        raise UsageError(f"per-session group {unknown[0]!r}: only {', '.join(PER_SESSION_GROUPS)} can differ "
                         "between sessions (the robot is the same)")
    if groups and not geometry.trackers:
        raise UsageError("per-session tracker frames: the geometry has no trackers")
    missing = [g for g in groups if g not in free]
    if missing:
        raise UsageError(f"per-session group {missing[0]!r} must also be free (add it to --free)")
    return groups


def _copy_name(name: str, session: int) -> str:
    """The name of a tracker's copy for 0-based ``session`` (the first session keeps the name)."""
    return name if session == 0 else f"{name}{SESSION_SEPARATOR}{session + 1}"


@dataclass(frozen=True, eq=False)
class SessionCalibrationResult(CalibrationResult):
    """A :class:`CalibrationResult` of several sessions with their own tracker frames.

    Attributes
    ----------
    session_geometries : tuple of Geometry
        The calibrated geometry as seen in each session: the shared robot with that session's tracker
        frames under the original tracker names (``geometry`` is the first of them).
    expanded : Geometry
        The working geometry with one tracker copy per session (``mocap~2`` ...), in which
        ``parameter_names`` and ``covariance`` are expressed.
    """

    session_geometries: tuple[Geometry, ...] = ()
    expanded: Geometry | None = None

    @property
    def parameters(self) -> np.ndarray:
        """The calibrated values of the free parameters (``parameter_names`` order)."""
        layout = self.expanded.layout
        return pack(self.expanded)[[layout.index(n) for n in self.parameter_names]]


@dataclass(frozen=True, eq=False)
class SessionFrames:
    """A geometry and data expanded to one copy of every tracker per session.

    Attributes
    ----------
    original : Geometry
    geometry : Geometry
        The working geometry: tracker ``t`` of the original becomes ``count`` consecutive trackers.
    data : Measurements
        The stacked readings, each copy holding only its session's rows.
    session : numpy.ndarray of int, shape (n,)
        0-based session of each row.
    count : int
        Number of sessions.
    """

    original: Geometry
    geometry: Geometry
    data: Measurements
    session: np.ndarray
    count: int

    def free_indices(self, original: np.ndarray) -> np.ndarray:
        """Full-layout indices in the working geometry of the parameters free in the original.

        ``original``: full-layout indices in the original geometry. A free tracker frame parameter
        is free in every session's copy; the copies' tools are never free (they share the tool).
        """
        layout = self.geometry.layout
        selected = {self.original.layout.names[k] for k in original}
        return np.array([k for k, name in enumerate(layout.names) if original_name(name) in selected
                         and not (layout.groups[k] == "tracker-tools" and SESSION_SEPARATOR in name)], dtype=int)

    def synchronized(self, geometry: Geometry) -> Geometry:
        """A working geometry whose copies carry the shared tool of their first-session tracker."""
        by_name = {t.name: t for t in geometry.trackers}
        trackers = tuple(dataclasses.replace(t, tool=by_name[t.name.split(SESSION_SEPARATOR)[0]].tool)
                         for t in geometry.trackers)
        return geometry.replace(trackers=trackers)

    def session_geometry(self, geometry: Geometry, session: int) -> Geometry:
        """The original geometry's layout with ``session``'s tracker frames (from a working geometry)."""
        by_name = {t.name: t for t in geometry.trackers}
        trackers = tuple(dataclasses.replace(by_name[t.name], frame=by_name[_copy_name(t.name, session)].frame)
                         for t in self.original.trackers)
        return geometry.replace(trackers=trackers)

    def merge(self, result: CalibrationResult) -> SessionCalibrationResult:
        """``result`` of the working problem expressed for the original geometry (see the module)."""
        geometries = tuple(self.session_geometry(result.geometry, k) for k in range(self.count))
        row_names = list(result.row_names)
        original_rows = [n for n in row_names if SESSION_SEPARATOR not in n.split(".")[0]]
        residuals = np.full((len(result.poses), len(original_rows)), np.nan)
        for column, name in enumerate(original_rows):
            stem, _, axis = name.partition(".")
            for k in range(self.count):
                copy = row_names.index(f"{_copy_name(stem, k)}.{axis}") if axis else row_names.index(name)
                rows = self.session == k
                residuals[rows, column] = result.residuals[rows, copy]
        keep = [row_names.index(n) for n in original_rows]
        outliers = [dict(o, sensor=original_name(o["sensor"])) for o in result.outliers]
        frames = {t.name: [_file_pose(g.trackers[i].frame) for g in geometries]
                  for i, t in enumerate(self.original.trackers)}
        extra = dict(result.extra, per_session=["tracker-frames"], sessions=self.count, session_frames=frames)
        fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(CalibrationResult)}
        fields.update(geometry=geometries[0], start=self.original, residuals=residuals,
                      row_names=tuple(original_rows), row_kinds=tuple(result.row_kinds[k] for k in keep),
                      sigmas=result.sigmas[keep], outliers=outliers, extra=extra)
        return SessionCalibrationResult(**fields, session_geometries=geometries, expanded=result.geometry)


def original_name(name: str) -> str:
    """The name of a copy's row or parameter in the original: ``mocap~2.x`` -> ``mocap.x``."""
    stem, _, axis = name.partition(".")
    return f"{stem.split(SESSION_SEPARATOR)[0]}.{axis}" if axis else name


def _file_pose(pose: np.ndarray) -> list[float]:
    """A pose as written in files: lengths, then angles in degrees."""
    return [*map(float, pose[:3]), *map(float, np.degrees(pose[3:]))]


def split_tracker_frames(geometry: Geometry, data: Measurements, session: np.ndarray, count: int) -> SessionFrames:
    """Expand ``geometry`` and the stacked ``data`` to one tracker copy per session.

    Parameters
    ----------
    geometry : Geometry
        The start estimate; every session's frame starts at its tracker's frame.
    data : Measurements
        All sessions' rows stacked (:func:`hexcal.calibration.model.stack_sessions`).
    session : numpy.ndarray of int, shape (n,)
        0-based session of each row.
    count : int
        Number of sessions.

    Returns
    -------
    SessionFrames

    Examples
    --------
    >>> from hexcal.geometry import Tracker
    >>> from hexcal.simulation import example_geometry
    >>> g = example_geometry().replace(trackers=(Tracker("lt", "point", np.zeros(6), [0, 0, 100.0]),))
    >>> data = Measurements(encoders=np.zeros((3, 6)), sensors=np.ones((3, 3)), trackers={"lt": np.ones((3, 3))})
    >>> expanded = split_tracker_frames(g, data, np.array([0, 1, 1]), 2)
    >>> [t.name for t in expanded.geometry.trackers], expanded.data.trackers["lt~2"][:, 0].tolist()
    (['lt', 'lt~2'], [nan, 1.0, 1.0])
    """
    session = np.asarray(session, dtype=int)
    trackers: list[Tracker] = []
    readings = {}
    taken = {t.name for t in geometry.trackers} | set(geometry.sensor_names)
    for tracker in geometry.trackers:
        values = data.trackers.get(tracker.name)
        for k in range(count):
            name = _copy_name(tracker.name, k)
            if k and name in taken:
                raise UsageError(f"per-session tracker frames: the copy {name!r} of tracker {tracker.name!r} "
                                 "would clash with an instrument of that name; rename it")
            trackers.append(dataclasses.replace(tracker, name=name))
            if values is not None:
                readings[name] = np.where((session == k)[:, None], values, np.nan)
    working = geometry.replace(trackers=tuple(trackers))
    expanded = Measurements(encoders=data.encoders, sensors=data.sensors, trackers=readings, labels=data.labels,
                            source=data.source, lines=data.lines)
    return SessionFrames(original=geometry, geometry=working, data=expanded, session=session, count=count)
