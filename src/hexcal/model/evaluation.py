"""The measurement model shared by every calibration method: residual rows and their Jacobians.

At pose ``k`` the readings give one residual row per equation, in length units:

* limb ``i`` (rows ``l1 .. l6``):  ``|h + R m_i - f_i| - o_i - scale_i l_i``         (Eq. 2.2)
* sensor ``j``:                   ``|h + R s_j - t_j| - zero_j - r_j``               (Eq. 3.1, 3.2)
  (``zero_j`` is 0 for a distance sensor, a parameter for a displacement sensor)
* trackers: see :mod:`hexcal.model.trackers`.

A reading that is missing (NaN) gives a row of zeros and is masked out. Each row depends on the pose
(6 columns, the "pose Jacobian") and on a few geometry parameters (the "parameter Jacobian"):

* limb ``i``:   ``d/d f_i = -u_i``, ``d/d m_i = R^T u_i``, ``d/d o_i = -1``, ``d/d scale_i = -l_i``
* sensor ``j``: ``d/d t_j = -v_j``, ``d/d s_j = R^T v_j``, ``d/d zero_j = -1`` (displacement sensors)

with ``u_i``, ``v_j`` the unit vectors along the limb and the sensor (base frame). The parameter
Jacobian is returned only for the requested columns (the free parameters), by its nonzero entries
(:class:`ParameterJacobian`): a limb row touches at most 8 parameters and a sensor row 6, the same
ones at every pose, so the entries take ``(n, E)`` numbers where the dense ``(n, rows, columns)``
array would take 5-10 times more (and its products as many more operations).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property, lru_cache

import numpy as np

from ..errors import DataError, UsageError
from ..geometry import LIMBS, Geometry, ParameterLayout
from ..kinematics import point_distances
from ..measurements import Measurements
from .rows import RowLayout
from .sessions import SessionGeometry, session_rows, session_slices
from .trackers import tracker_rows

__all__ = ["Evaluation", "ParameterJacobian", "RowLayout", "evaluate", "row_sigmas", "stack_sessions"]

#: Poses per block where a product over all poses would need a large temporary array.
POSE_BLOCK = 1024

#: Default reading noise in millimetres (1 µm: a double ball-bar, a good linear encoder).
DEFAULT_SIGMA_MM = 0.001
#: Default orientation sigma of a tracker (radians) where nothing is stated and nothing estimated.
DEFAULT_ORIENTATION_SIGMA = float(np.radians(0.01))


@dataclass(frozen=True)
class Evaluation:
    """Residuals and Jacobians of all pose blocks.

    Attributes
    ----------
    residuals : numpy.ndarray, shape (n, m)
        Unweighted residuals (predicted minus measured), length units (radians for tracker
        orientation rows); 0 where the reading is missing.
    valid : numpy.ndarray of bool, shape (n, m)
        False where the reading is missing.
    pose_jacobian : numpy.ndarray, shape (n, m, 6)
    parameters : ParameterJacobian
        Derivatives with respect to the requested parameter columns, by nonzero entries.
    """

    residuals: np.ndarray
    valid: np.ndarray
    pose_jacobian: np.ndarray | None
    parameters: ParameterJacobian | None

    def with_poses_from(self, other: Evaluation, chosen: np.ndarray) -> Evaluation:
        """This evaluation with the blocks of the ``chosen`` poses (bool, (n,)) taken from ``other``.

        Both must evaluate the same readings with the same geometry and columns (at other poses), or
        this one without parameter entries: the result then has none unless every pose is chosen.
        """
        if np.all(chosen):
            return other
        if not np.any(chosen):
            return self

        def pick(mine, theirs):
            if mine is None:
                return None
            return np.where(chosen.reshape((-1,) + (1,) * (mine.ndim - 1)), theirs, mine)

        parameters = self.parameters
        if parameters is not None:
            parameters = replace(parameters, values=pick(parameters.values, other.parameters.values))
        return Evaluation(residuals=pick(self.residuals, other.residuals), valid=pick(self.valid, other.valid),
                          pose_jacobian=pick(self.pose_jacobian, other.pose_jacobian), parameters=parameters)

    @property
    def parameter_jacobian(self) -> np.ndarray | None:
        """The parameter Jacobian as a dense array, shape (n, m, c)."""
        return None if self.parameters is None else self.parameters.dense()


@dataclass(frozen=True, eq=False)
class ParameterJacobian:
    """The parameter Jacobian of every pose block, stored by its nonzero entries.

    Entry ``e`` is the derivative of residual row ``rows[e]`` by parameter column ``columns[e]``; it
    has one value per pose. The (row, column) pairs are distinct and the same at every pose (a
    reading that is missing at a pose has value 0 there). Every product the solvers need is formed
    over entries (a few BLAS calls on the ``(n, E)`` values) and then summed into parameter columns,
    never through the dense ``(n, m, c)`` array.

    Attributes
    ----------
    values : numpy.ndarray, shape (n, E)
    rows : numpy.ndarray of int, shape (E,)
        Residual row (in the pose block) of each entry.
    columns : numpy.ndarray of int, shape (E,)
        Parameter column of each entry.
    shape : tuple of int
        ``(n, m, c)``: poses, rows per pose block, parameter columns.
    groups : tuple of (slice or numpy.ndarray, numpy.ndarray), optional
        ``(poses, entries)``: groups of poses (a slice or an index array) (together every pose once) outside of whose
        ``entries`` the values are zero, e.g. the sessions of several layouts, each with its own copy of
        the per-session parameters (:mod:`hexcal.model.sessions`). The products are formed group
        by group over its own entries only, so a pose costs what it costs in a single session. None:
        one group of every pose and entry.
    """

    values: np.ndarray
    rows: np.ndarray
    columns: np.ndarray
    shape: tuple[int, int, int]
    groups: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None

    @classmethod
    def from_dense(cls, dense: np.ndarray) -> ParameterJacobian:
        """Every entry of a dense ``(n, m, c)`` Jacobian (zeros included)."""
        count, height, width = dense.shape
        rows, columns = np.divmod(np.arange(height * width), width)
        return cls(values=dense.reshape(count, height * width), rows=rows, columns=columns, shape=dense.shape)

    def dense(self, poses: slice = slice(None)) -> np.ndarray:
        """The dense array of the ``poses`` (all by default), shape (n, m, c)."""
        values = self.values[poses]
        array = np.zeros((len(values), *self.shape[1:]))
        array[:, self.rows, self.columns] = values
        return array

    @cached_property
    def _row_matrix(self) -> np.ndarray:
        """(E, m), 1 where entry e lies in row m."""
        matrix = np.zeros((len(self.rows), self.shape[1]))
        matrix[np.arange(len(self.rows)), self.rows] = 1.0
        return matrix

    def _to_columns(self, by_entry: np.ndarray) -> np.ndarray:
        """Sum a vector (E,) or matrix (E, E) over entries into parameter columns: (c,) or (c, c)."""
        width = self.shape[2]
        if by_entry.ndim == 1:
            return np.bincount(self.columns, weights=by_entry, minlength=width)
        pairs = (self.columns[:, None] * width + self.columns[None, :]).ravel()
        return np.bincount(pairs, weights=by_entry.ravel(), minlength=width * width).reshape(width, width)

    def scaled(self, weights: np.ndarray) -> ParameterJacobian:
        """Every row multiplied by its weight, ``weights`` (n, m)."""
        scaled = np.take(weights, self.rows, axis=1)  # (n, E), then multiplied in place: one array, not two
        scaled *= self.values
        return replace(self, values=scaled)

    def _group_parts(self):
        """``(poses, part)`` per pose group: the group's poses and its own entries (see ``groups``)."""
        for poses, entries in self.groups:
            values = self.values[poses][:, entries]
            yield poses, ParameterJacobian(values=values, rows=self.rows[entries], columns=self.columns[entries],
                                           shape=(len(values), self.shape[1], self.shape[2]))

    def apply(self, step: np.ndarray) -> np.ndarray:
        """``P_k dp`` for every pose, shape (n, m), from a parameter step (c,)."""
        return (self.values * step[self.columns]) @ self._row_matrix

    def left_gram(self, matrices: np.ndarray) -> np.ndarray:
        """``sum_k (X_k P_k)^T (X_k P_k)``, shape (c, c), from ``matrices`` X (n, q, m).

        Summed over blocks of :data:`POSE_BLOCK` poses: the ``(poses, q, E)`` products of all poses at
        once would take tens of megabytes at 24,100 poses, memory the allocator maps and unmaps anew
        at every call (measured 30% slower than the blocks). Each entry's column of ``X_k`` is picked by
        ``numpy.take`` (the numbers a product with the 0/1 matrix of the entries' rows gives, for finite
        ``X``, and at 24,100 poses, 36 parameters, 24 -> 22 ms; fancy indexing of the strided ``X``: 35 ms).
        """
        if self.groups is not None:
            return sum(part.left_gram(matrices[poses]) for poses, part in self._group_parts())
        count = len(matrices)
        gram = np.zeros((len(self.rows), len(self.rows)))
        for first in range(0, count, POSE_BLOCK):
            block = slice(first, first + POSE_BLOCK)
            products = np.take(matrices[block], self.rows, axis=2)  # (b, q, E): X_k's column of each entry's row
            products *= self.values[block, None, :]
            products = products.reshape(-1, len(self.rows))
            gram += products.T @ products
        return self._to_columns(gram)

    def normal(self) -> np.ndarray:
        """``sum_k P_k^T P_k``, shape (c, c).

        Entries ``e`` and ``f`` meet in ``P_k^T P_k`` only when they lie in the same row.
        """
        if self.groups is not None:
            return sum(part.normal() for _, part in self._group_parts())
        products = self.values.T @ self.values
        products *= self.rows[:, None] == self.rows[None, :]
        return self._to_columns(products)

    def transpose_apply(self, residuals: np.ndarray) -> np.ndarray:
        """``sum_k P_k^T r_k``, shape (c,), from residuals (n, m).

        Every entry's sum over the poses with every row, ``values^T r`` (E, m), is one BLAS product
        (``m`` times the products needed, three times faster at 24,100 poses than gathering each entry's
        row first); each entry keeps its own row's.
        """
        return self._to_columns((self.values.T @ residuals)[np.arange(len(self.rows)), self.rows])


def stack_sessions(sessions: list[Measurements]) -> tuple[Measurements, np.ndarray]:
    """One Measurements holding the rows of several sessions, and the session index of each row."""
    if len(sessions) == 1:
        return sessions[0], np.zeros(sessions[0].count, dtype=int)
    names = set(sessions[0].trackers)
    if any(set(s.trackers) != names for s in sessions):
        raise DataError("sessions have different tracker columns")
    stacked = Measurements(
        encoders=np.concatenate([s.encoders for s in sessions]),
        sensors=np.concatenate([s.sensors for s in sessions]),
        trackers={name: np.concatenate([s.trackers[name] for s in sessions]) for name in names},
        labels=tuple(f"{s.source or k + 1}:{label}" for k, s in enumerate(sessions) for label in s.labels),
        source=", ".join(s.source for s in sessions),
        # each row's line in its own file (the label names the file)
        lines=None if any(s.lines is None for s in sessions) else tuple(n for s in sessions for n in s.lines))
    session = np.concatenate([np.full(s.count, k) for k, s in enumerate(sessions)])
    return stacked, session


def row_sigmas(geometry: Geometry, sigma_encoder: float | None = None,
               sigma_sensor: float | None = None, sigma_tracker: tuple[float, float] | None = None
               ) -> np.ndarray:
    """Standard deviation of each residual row (m,), length units (radians for orientations).

    Precedence: the explicit argument, then the value stated in the geometry, then 1 µm for lengths
    (0.01 degree for tracker orientations).
    """
    default = DEFAULT_SIGMA_MM / geometry.millimetres_per_unit

    def positive(value, what):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise UsageError(f"{what}: expected a positive number, got {value}")
        return value

    positive(sigma_encoder, "sigma of the encoders")
    positive(sigma_sensor, "sigma of the distance sensors")
    encoder = sigma_encoder or geometry.encoder_sigma or default
    sigmas = [np.full(LIMBS, encoder)]
    stated = geometry.sensor_sigmas
    sensors = np.where(np.isnan(stated), default, stated) if sigma_sensor is None else np.full(len(stated),
                                                                                              sigma_sensor)
    sigmas.append(sensors)
    for tracker in geometry.trackers:
        position, orientation = default, DEFAULT_ORIENTATION_SIGMA
        if tracker.sigma is not None:
            position = tracker.sigma[0]
            orientation = tracker.sigma[1] if len(tracker.sigma) > 1 else orientation
        if sigma_tracker is not None:
            position = positive(sigma_tracker[0], "sigma of the tracker positions")
            if len(sigma_tracker) > 1:
                orientation = positive(sigma_tracker[1], "sigma of the tracker orientations")
        sigmas.append(np.full(3, position))
        if tracker.kind == "pose":
            sigmas.append(np.full(3, orientation))
    return np.concatenate(sigmas)


@lru_cache(maxsize=64)
def _entry_plan(layout: ParameterLayout, sensor_count: int, displacement_key: bytes, columns_key: bytes) -> tuple:
    """Which limb and sensor entries the requested columns keep, worked out once per free set.

    Returns ``(group, rows, columns, kept)`` per group with a requested column: the entries' rows in
    the pose block and parameter columns, and the positions kept among the group's values (None: all).
    """
    columns = np.frombuffer(columns_key, dtype=np.int64)
    displacement_sensors = np.frombuffer(displacement_key, dtype=np.int64)
    point_rows = {"limbs": np.repeat(np.arange(LIMBS), 3), "sensors": LIMBS + np.repeat(np.arange(sensor_count), 3)}
    group_rows = {"base": point_rows["limbs"], "platform": point_rows["limbs"], "offsets": np.arange(LIMBS),
                  "scale": np.arange(LIMBS), "sensors": point_rows["sensors"], "targets": point_rows["sensors"],
                  "sensor-zeros": LIMBS + displacement_sensors}
    plan = []
    for group, rows in group_rows.items():
        indices = layout.indices([group])
        wanted = columns[indices] >= 0
        if np.any(wanted):
            kept = None if wanted.all() else np.flatnonzero(wanted)
            plan.append((group, rows[wanted], columns[indices][wanted], kept))
    return tuple(plan)


def _limb_and_sensor_entries(geometry: Geometry, directions: np.ndarray, platform_directions: np.ndarray,
                             encoders: np.ndarray, missing: np.ndarray, columns: np.ndarray):
    """The requested parameter-Jacobian entries of the limb and sensor rows, as ``(rows, columns, values)``.

    ``values`` are (n, k) blocks; only groups with a requested column are computed. ``missing`` (n,
    6 + n_r) marks the readings whose entries are 0 (``directions`` are 0 there already).
    """
    count = len(directions)
    sources = {
        "base": lambda: -directions[:, :LIMBS].reshape(count, 3 * LIMBS),
        "platform": lambda: platform_directions[:, :LIMBS].reshape(count, 3 * LIMBS),
        "offsets": lambda: np.full((count, LIMBS), -1.0),
        "scale": lambda: -encoders,
        "sensors": lambda: platform_directions[:, LIMBS:].reshape(count, 3 * geometry.sensor_count),
        "targets": lambda: -directions[:, LIMBS:].reshape(count, 3 * geometry.sensor_count),
        "sensor-zeros": lambda: np.where(missing[:, LIMBS + geometry.displacement_sensors], 0.0, -1.0),
    }
    plan = _entry_plan(geometry.layout, geometry.sensor_count,
                       geometry.displacement_sensors.astype(np.int64).tobytes(),
                       np.asarray(columns, dtype=np.int64).tobytes())
    for group, rows, group_columns, kept in plan:
        values = sources[group]()
        yield rows, group_columns, values if kept is None else values[:, kept]


def _requested(rows: np.ndarray, indices: np.ndarray, values: np.ndarray, columns: np.ndarray):
    """Entries ``(rows, full-layout indices, values (n, k))`` cut to the requested columns."""
    wanted = columns[indices] >= 0
    return rows[wanted], columns[indices][wanted], values[:, wanted]


def _entries(blocks, shape: tuple[int, int, int]) -> ParameterJacobian:
    """One :class:`ParameterJacobian` from ``(rows, columns, values)`` blocks."""
    blocks = list(blocks)
    if not blocks:
        return ParameterJacobian(values=np.zeros((shape[0], 0)), rows=np.zeros(0, int), columns=np.zeros(0, int),
                                 shape=shape)
    rows, columns, values = zip(*blocks, strict=True)
    return ParameterJacobian(values=np.concatenate(values, axis=1), rows=np.concatenate(rows),
                             columns=np.concatenate(columns), shape=shape)


def evaluate(geometry: Geometry, poses: np.ndarray, data: Measurements, columns: np.ndarray | None = None,
             jacobians: bool = True, session: np.ndarray | None = None) -> Evaluation:
    """Residual rows of every pose block and, optionally, their Jacobians.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
        One pose per data row, lengths in length units, angles radians.
    data : Measurements
        The readings (n rows), columns matching ``geometry``.
    columns : numpy.ndarray of int, shape (len(geometry.layout),), optional
        For each full-layout parameter its column in the returned parameter Jacobian, or -1 when
        not wanted. None: no parameter Jacobian.
    jacobians : bool
        Compute the pose Jacobian (and the parameter Jacobian when ``columns`` is given).
    session : numpy.ndarray of int, shape (n,), optional
        0-based session of each row; needed when ``geometry`` is a
        :class:`~hexcal.model.sessions.SessionGeometry` (each session evaluated with its own).

    Returns
    -------
    Evaluation
    """
    if isinstance(geometry, SessionGeometry):
        return evaluate_sessions(geometry, poses, data, columns, jacobians, session)
    poses = np.asarray(poses, dtype=float)
    count = len(poses)
    layout = RowLayout.of(geometry)
    rows = len(layout)
    want_parameters = jacobians and columns is not None
    scale = geometry.encoder_scale

    # limbs (Eq. 2.2) and distance sensors (Eq. 3.1) are both point-to-point distances: one pass
    pairs = LIMBS + geometry.sensor_count
    platform_points = np.concatenate([geometry.platform_joints, geometry.sensor_platform_points])
    base_points = np.concatenate([geometry.base_joints, geometry.sensor_base_points])
    measured = np.concatenate([geometry.offsets + scale * data.encoders, data.sensors + geometry.sensor_zeros],
                              axis=1)
    missing = np.isnan(measured)  # encoder readings are never missing
    any_missing = bool(missing.any())
    if jacobians:
        distances, directions, distance_pose_jacobian, rotation = point_distances(
            platform_points, base_points, poses, jacobian=True)
        if any_missing:
            distance_pose_jacobian = np.where(missing[..., None], 0.0, distance_pose_jacobian)
            directions = distance_pose_jacobian[..., :3]
    else:
        distances = point_distances(platform_points, base_points, poses)
    distance_residuals = distances - measured
    if any_missing:
        distance_residuals = np.where(missing, 0.0, distance_residuals)
    # without trackers the limb and sensor rows are all the rows: no copy into larger arrays
    residuals, valid, pose_jacobian = distance_residuals, ~missing, distance_pose_jacobian if jacobians else None
    if rows > pairs:
        residuals, valid = np.zeros((count, rows)), np.ones((count, rows), dtype=bool)
        residuals[:, :pairs], valid[:, :pairs] = distance_residuals, ~missing
        if jacobians:
            pose_jacobian = np.zeros((count, rows, 6))
            pose_jacobian[:, :pairs] = distance_pose_jacobian
    entries = []
    if want_parameters:
        platform_directions = directions @ rotation  # rows R^T u_i, R^T v_j
        entries.extend(_limb_and_sensor_entries(geometry, directions, platform_directions, data.encoders, missing,
                                                columns))

    if geometry.trackers:
        tracker_entries = []
        tracker_rows(geometry, poses, data, layout, want_parameters, jacobians, residuals, valid, pose_jacobian,
                     tracker_entries)
        entries.extend(_requested(*block, columns) for block in tracker_entries)
    parameters = None
    if want_parameters:
        parameters = _entries(entries, (count, rows, int(columns.max(initial=-1)) + 1))
    return Evaluation(residuals=residuals, valid=valid, pose_jacobian=pose_jacobian, parameters=parameters)


def column_map(geometry: Geometry, free_indices: np.ndarray) -> np.ndarray:
    """For each full-layout parameter its position among ``free_indices``, or -1."""
    columns = np.full(len(geometry.layout), -1, dtype=int)
    columns[free_indices] = np.arange(len(free_indices))
    return columns


def chi2_per_dof(evaluation: Evaluation, sigmas: np.ndarray, parameters: int) -> float:
    """Sum of squared normalized residuals over the degrees of freedom (NaN when there are none).

    The degrees of freedom are the readings less the pose coordinates (6 per row) less the
    ``parameters`` identified. About 1 when the sigmas are right and the fit is the right one.
    """
    normalized = np.where(evaluation.valid, evaluation.residuals / sigmas, 0.0)
    freedom = int(np.sum(evaluation.valid)) - 6 * len(normalized) - parameters
    return float(np.sum(normalized**2) / freedom) if freedom > 0 else float("nan")


def length_equivalents(geometry: Geometry, free_indices: np.ndarray, data: Measurements) -> np.ndarray:
    """Per free parameter, the length one unit of it moves a reading by (for step tolerances).

    1 for lengths; the largest encoder reading for an encoder scale; the robot's size for an angle
    (arc length). Shape (len(free_indices),).
    """
    kinds = np.array(geometry.layout.kinds)[free_indices]
    factors = np.ones(len(free_indices))
    factors[kinds == "scale"] = max(float(np.max(np.abs(data.encoders))), 1.0)
    factors[kinds == "angle"] = geometry.size
    return factors


def evaluate_sessions(geometry: SessionGeometry, poses: np.ndarray, data: Measurements,
                      columns: np.ndarray | None, jacobians: bool, session: np.ndarray | None) -> Evaluation:
    """:func:`evaluate` of a :class:`SessionGeometry`: each session with its own.

    The parameter Jacobian has the union of the sessions' entries, each session's poses nonzero only
    in its own (``ParameterJacobian.groups``).
    """
    if session is None:
        raise UsageError("a geometry of several sessions needs the session of every row")
    poses = np.asarray(poses, dtype=float)
    rows = session_slices(session, geometry.count)
    parts = [evaluate(geometry.session_geometry(k), poses[r], session_rows(data, r),
                      None if columns is None else geometry.session_columns(columns, k), jacobians)
             for k, r in enumerate(rows)]
    count, height = len(poses), parts[0].residuals.shape[1]

    stacked = all(isinstance(r, slice) for r in rows)  # the sessions one after the other (stack_sessions)

    def joined(arrays, dtype=float):
        if stacked:
            return np.concatenate(arrays)
        out = np.zeros((count, *arrays[0].shape[1:]), dtype=dtype)
        for r, array in zip(rows, arrays, strict=True):
            out[r] = array
        return out

    pose_jacobian = joined([p.pose_jacobian for p in parts]) if jacobians else None
    parameters = None
    if parts[0].parameters is not None:
        width = int(np.max(columns, initial=-1)) + 1  # each session's own evaluation stops at its last column
        keys = [p.parameters.rows * width + p.parameters.columns for p in parts]
        union = np.unique(np.concatenate(keys))
        values = np.zeros((count, len(union)))
        groups = []
        for r, part, key in zip(rows, parts, keys, strict=True):
            entries = np.searchsorted(union, key)
            values[(r, entries) if isinstance(r, slice) else np.ix_(r, entries)] = part.parameters.values
            groups.append((r, entries))
        entry_rows, entry_columns = np.divmod(union, width)
        parameters = ParameterJacobian(values=values, rows=entry_rows, columns=entry_columns,
                                       shape=(count, height, width), groups=tuple(groups))
    return Evaluation(residuals=joined([p.residuals for p in parts]),
                      valid=joined([p.valid for p in parts], dtype=bool), pose_jacobian=pose_jacobian,
                      parameters=parameters)
