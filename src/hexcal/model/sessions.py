"""Several sessions in one calibration, any parameter group with one value per session.

A session is one data set. Sessions share the robot; some of its parameter groups may differ from one
session to the next: ``tracker-frames`` when an instrument was set up again, ``base`` (and ``targets``)
when a reconfigurable hexapod's feet were put down elsewhere (a new *layout*), any other group when it
changed. Rather than teaching every solver about sessions, the problem is expanded into an ordinary one
over a :class:`SessionGeometry`:

* its own fields are the first session's geometry; its parameter layout is that geometry's, followed by
  one copy of every per-session parameter for each later session, named with the session
  (``limb1.base.x~2``, ``mocap.frame.gamma~3``; :data:`~hexcal.geometry.SESSION_SEPARATOR`), in the
  same groups, so that ``layout.indices(["base"])`` frees every session's base joints;
* :func:`hexcal.model.evaluation.evaluate` evaluates each session's rows with that session's geometry
  (:meth:`SessionGeometry.session_geometry`) and joins the pieces; the parameter Jacobian keeps, per
  session, only the entries of that session's copies (``ParameterJacobian.groups``), so the Schur
  reduction costs per pose what it costs in one session and the whole fit stays linear in the poses;
* the frames the data cannot see: when every base-frame quantity of a session (base joints, targets,
  tracker frames, whichever the geometry has) is free *and* per session, each session's base frame is
  invisible on its own (6 directions per session) and the convention fixes each session's frame by
  its own joints; when one of them is shared, a single rigid motion of all sessions together is
  invisible (6 directions) and the first session's joints fix it. The platform side likewise.

:func:`hexcal.calibration.sessions.merge` folds the solvers' working result back: ``geometry`` is the
first session's, ``session_geometries`` every session's, the parameter names and covariance those of the
expanded layout, and the summary lists every layout's residuals and per-session parameters.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import GeometryError, UsageError
from ..geometry import SESSION_SEPARATOR, Geometry, ParameterLayout, pack, parameter_layout, parse_groups, split_items
from ..measurements import Measurements

__all__ = [
    "LIMB_GROUPS",
    "SessionGeometry",
    "check_layouts",
    "check_per_session",
    "layout_geometry",
    "original_name",
    "session_rows",
    "session_slices",
    "session_starts",
]

logger = logging.getLogger("hexcal")

#: Groups whose change moves the limbs: forward kinematics of a session needs that session's geometry.
LIMB_GROUPS = ("base", "platform", "offsets", "scale")

def check_per_session(per_session, geometry: Geometry, free: tuple[str, ...]) -> tuple[str, ...]:
    """Validate the ``per_session`` groups of :func:`hexcal.calibrate` (canonical tuple, maybe empty).

    Each must be a parameter group of ``geometry`` that is also free.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> check_per_session("base", example_geometry(), ("base", "platform"))
    ('base',)
    """
    if isinstance(per_session, str):
        per_session = split_items(per_session)
    if not per_session:
        return ()
    groups = parse_groups(per_session)
    empty = [g for g in groups if geometry.layout.indices([g]).size == 0]
    if empty:
        raise UsageError(f"per-session group {empty[0]!r} has no parameters in this geometry "
                         f"({geometry.sensor_count} sensors, {len(geometry.trackers)} trackers)")
    missing = [g for g in groups if g not in free]
    if missing:
        raise UsageError(f"per-session group {missing[0]!r} must also be free (add it to --free): "
                         "a value per session is a value to calibrate")
    return groups


def original_name(name: str) -> str:
    """The name in one session's layout of a later session's copy: ``limb1.base.x~2`` -> ``limb1.base.x``.

    Examples
    --------
    >>> original_name("mocap.frame.gamma~3"), original_name("limb1.offset")
    ('mocap.frame.gamma', 'limb1.offset')
    """
    return name.split(SESSION_SEPARATOR)[0]


def session_slices(session: np.ndarray, count: int) -> list[slice | np.ndarray]:
    """The rows of each of ``count`` sessions, from the 0-based session of each row.

    A slice where the session's rows are consecutive (as :func:`~hexcal.model.evaluation.stack_sessions`
    stacks them: indexing by a slice is a view, no copy), else an index array.
    """
    session = np.asarray(session, dtype=int)
    rows = []
    for k in range(count):
        mine = np.flatnonzero(session == k)
        consecutive = mine.size and mine[-1] - mine[0] + 1 == mine.size
        rows.append(slice(int(mine[0]), int(mine[-1]) + 1) if consecutive else mine)
    return rows


def _plain(geometry: Geometry, checked: bool, kind: type = Geometry, **more):
    """The :class:`Geometry` fields of ``geometry`` (and ``more``) as a ``kind`` (``checked``: validated again)."""
    fields = {f.name: getattr(geometry, f.name) for f in dataclasses.fields(Geometry)}
    if checked:
        return kind(**fields, **more)
    plain = object.__new__(kind)
    plain.__dict__.update(fields, **more)
    return plain


#: The cached properties of a :class:`SessionGeometry` that depend on its structure only (not on values).
_STRUCTURE = ("layout", "one_session_layout", "per_session_indices", "session_positions")


@dataclass(frozen=True, eq=False)
class SessionGeometry(Geometry):
    """A geometry of several sessions: the first session's fields, plus the later sessions' copies.

    Attributes
    ----------
    per_session : tuple of str
        The groups with one value per session.
    copies : tuple of numpy.ndarray
        One per later session (2, 3, ...): the values of the ``per_session`` groups,
        ``pack(that_session's_geometry, per_session)`` (parameter units).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> moved = g.replace(base_joints=g.base_joints + 5.0)
    >>> both = SessionGeometry.from_sessions([g, moved], ("base",))
    >>> both.layout.names[-1], float(both.session_geometry(1).base_joints[0, 0] - g.base_joints[0, 0])
    ('limb6.base.z~2', 5.0)
    """

    per_session: tuple[str, ...] = ()
    copies: tuple[np.ndarray, ...] = ()

    @classmethod
    def from_sessions(cls, geometries, per_session, *, checked: bool = True) -> SessionGeometry:
        """The geometry of several sessions from each session's own (shared groups from the first)."""
        first = geometries[0]
        copies = tuple(pack(g, per_session) for g in geometries[1:])
        return cls._build(first, tuple(per_session), copies, checked)

    @classmethod
    def _build(cls, first: Geometry, per_session: tuple[str, ...], copies: tuple[np.ndarray, ...],
               checked: bool, like: SessionGeometry | None = None) -> SessionGeometry:
        built = _plain(first, checked, cls, per_session=per_session, copies=copies)
        if like is not None and not checked:  # the same structure: keep the worked-out layouts
            built.__dict__.update({k: like.__dict__[k] for k in _STRUCTURE if k in like.__dict__})
        return built

    @property
    def count(self) -> int:
        """Number of sessions."""
        return 1 + len(self.copies)

    @cached_property
    def one_session_layout(self) -> ParameterLayout:
        """The layout of one session's geometry (:meth:`session_geometry`)."""
        return parameter_layout(self)

    @cached_property
    def per_session_indices(self) -> np.ndarray:
        """Positions of the per-session parameters in :attr:`one_session_layout`."""
        return self.one_session_layout.indices(self.per_session)

    @cached_property
    def layout(self) -> ParameterLayout:
        """The first session's layout, then each later session's copies (``name~k``)."""
        first = self.one_session_layout
        indices = self.per_session_indices
        names, groups, kinds = list(first.names), list(first.groups), list(first.kinds)
        for k in range(2, self.count + 1):
            names += [f"{first.names[i]}{SESSION_SEPARATOR}{k}" for i in indices]
            groups += [first.groups[i] for i in indices]
            kinds += [first.kinds[i] for i in indices]
        return ParameterLayout(names=tuple(names), groups=tuple(groups), kinds=tuple(kinds),
                               length_unit=first.length_unit)

    @cached_property
    def session_positions(self) -> tuple[np.ndarray, ...]:
        """Per session, the position in this layout of each parameter of a one-session layout."""
        size, indices = len(self.one_session_layout), self.per_session_indices
        columns = []
        for k in range(self.count):
            position = np.arange(size)
            if k:
                position[indices] = size + (k - 1) * len(indices) + np.arange(len(indices))
            columns.append(position)
        return tuple(columns)

    def _parameter_vector(self) -> np.ndarray:
        return np.concatenate([super()._parameter_vector(), *self.copies])

    def _with_parameter_vector(self, full: np.ndarray, checked: bool) -> SessionGeometry:
        size, width = len(self.one_session_layout), len(self.per_session_indices)
        first = _plain(self, checked=False)._with_parameter_vector(full[:size], checked)
        copies = tuple(full[size + k * width:size + (k + 1) * width].copy() for k in range(len(self.copies)))
        return SessionGeometry._build(first, self.per_session, copies, checked, like=self)

    def session_geometry(self, session: int, checked: bool = False) -> Geometry:
        """The plain geometry of 0-based ``session`` (``checked``: validated like a new geometry)."""
        first = _plain(self, checked=checked and session == 0)
        first.__dict__["layout"] = self.one_session_layout  # the same for every session: worked out once
        if session == 0:
            return first
        return first._with_parameter_vector(self._parameter_vector()[self.session_positions[session]], checked)

    def split(self, checked: bool = True) -> tuple[Geometry, ...]:
        """Every session's plain geometry, in order."""
        return tuple(self.session_geometry(k, checked) for k in range(self.count))

    def expanded_indices(self, original: np.ndarray) -> np.ndarray:
        """Positions in this layout of the parameters at ``original`` (a one-session layout's), in every session.

        A parameter of a per-session group is there once per session; a shared one once.
        """
        original = np.asarray(original, dtype=int)
        return np.unique(np.concatenate([positions[original] for positions in self.session_positions]))

    def session_columns(self, columns: np.ndarray, session: int) -> np.ndarray:
        """A column map of this layout (:func:`~hexcal.model.evaluation.column_map`) for one session's."""
        return np.asarray(columns)[self.session_positions[session]]


def layout_geometry(starts, count: int, per_session: tuple[str, ...], *, names=None) -> Geometry:
    """The working start of ``count`` sessions from one start or one per session.

    Parameters
    ----------
    starts : sequence of Geometry
        One start (every session starts there) or one per session.
    count : int
        Number of sessions.
    per_session : tuple of str
        Groups with one value per session (may be empty: then the first start serves every session).
    names : sequence of str, optional
        What to call each start in messages (default ``start 1``, ``start 2`` ...).

    Returns
    -------
    Geometry
        A :class:`SessionGeometry` when there are per-session groups and several sessions, else the
        first start. Groups that are not per session take the first start's values; where another
        start disagrees, a warning says so and names the largest difference.
    """
    starts = list(starts)
    names = list(names) if names is not None else [f"start {k + 1}" for k in range(len(starts))]
    geometries = session_starts(starts, count)
    first = starts[0]
    check_layouts(starts, names)
    shared = np.setdiff1d(np.arange(len(first.layout)), first.layout.indices(per_session) if per_session else [])
    for name, other in zip(names[1:], starts[1:], strict=True):
        difference = np.abs(pack(other) - pack(first))[shared]
        if difference.size and difference.max() > 1e-9 * max(first.size, 1.0):
            worst = shared[int(np.argmax(difference))]
            logger.warning("%s differs from %s in parameters that are not per session (largest: %s by %.6g %s); "
                           "the values of %s are used for them", name, names[0], first.layout.names[worst],
                           float(difference.max()), first.units, names[0])
    if not per_session or count == 1:
        return first
    return SessionGeometry.from_sessions(geometries, per_session)


def as_starts(geometry) -> list[Geometry]:
    """One start geometry or one per session, as a list (a UsageError naming ``geometry`` otherwise).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> len(as_starts(example_geometry())), len(as_starts([example_geometry()] * 2))
    (1, 2)
    >>> as_starts("start.toml")
    Traceback (most recent call last):
    ...
    hexcal.errors.UsageError: geometry: expected a Geometry (hexcal.load_geometry), or one per session, got str
    """
    starts = [geometry] if isinstance(geometry, Geometry) else geometry
    if isinstance(starts, str) or not isinstance(starts, Sequence):
        starts = [starts]
    stray = [type(start).__name__ for start in starts if not isinstance(start, Geometry)]
    if stray:
        raise UsageError(f"geometry: expected a Geometry (hexcal.load_geometry), or one per session, got {stray[0]}")
    return list(starts)


def session_starts(starts, count: int) -> list:
    """The start of each of ``count`` sessions from one start for every session, or one per session."""
    starts = list(starts)
    if len(starts) not in (1, count):
        raise UsageError(f"{len(starts)} start geometries for {count} data sets: give one, or one per data set")
    return starts if len(starts) == count else starts * count


def check_layouts(starts, names) -> None:
    """Refuse start geometries of several layouts that differ in more than values.

    Layouts share units, sensors and trackers (the six limbs every geometry has); ``names`` says
    what to call each start in the message (e.g. its file).
    """
    for name, other in zip(names[1:], starts[1:], strict=True):
        _check_compatible(starts[0], other, names[0], name)


def _check_compatible(first: Geometry, other: Geometry, first_name: str, name: str) -> None:
    """Layouts must share units, sensors and trackers: only values may differ."""
    if other.units != first.units:
        raise GeometryError(f"{name}: units {other.units!r}, but {first_name} has {first.units!r}; "
                            "every layout's geometry must use the same units")
    if other.sensor_names != first.sensor_names:
        raise GeometryError(f"{name}: sensors {', '.join(other.sensor_names) or 'none'}, but {first_name} has "
                            f"{', '.join(first.sensor_names) or 'none'}; every layout must have the same sensors")
    kinds = [(t.name, t.kind) for t in other.trackers]
    if kinds != [(t.name, t.kind) for t in first.trackers]:
        raise GeometryError(f"{name}: trackers {', '.join(f'{n} ({k})' for n, k in kinds) or 'none'} differ from "
                            f"those of {first_name}; every layout must have the same trackers")


def session_rows(data: Measurements, rows: slice | np.ndarray) -> Measurements:
    """The readings of ``rows`` (one session's, :func:`session_slices`) without validating them again."""
    part = object.__new__(Measurements)
    part.__dict__.update(data.__dict__, encoders=data.encoders[rows], sensors=data.sensors[rows],
                         trackers={k: v[rows] for k, v in data.trackers.items()},
                         labels=data.labels[rows] if isinstance(rows, slice) else tuple(data.labels[k] for k in rows),
                         true_poses=None, lines=None)
    return part
