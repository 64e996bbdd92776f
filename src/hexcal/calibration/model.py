"""The measurement model shared by every calibration method: residual rows and their Jacobians.

At pose ``k`` the readings give one residual row per equation, in length units:

* limb ``i`` (rows ``l1 .. l6``):  ``|h + R m_i - f_i| - o_i - scale_i l_i``         (Eq. 2.2)
* distance sensor ``j``:          ``|h + R s_j - t_j| - r_j``                        (Eq. 3.1, 3.2)
* trackers: see :mod:`hexcal.calibration.trackers`.

A reading that is missing (NaN) gives a row of zeros and is masked out. Each row depends on the pose
(6 columns, the "pose Jacobian") and on a few geometry parameters (the "parameter Jacobian"):

* limb ``i``:   ``d/d f_i = -u_i``, ``d/d m_i = R^T u_i``, ``d/d o_i = -1``, ``d/d scale_i = -l_i``
* sensor ``j``: ``d/d t_j = -v_j``, ``d/d s_j = R^T v_j``

with ``u_i``, ``v_j`` the unit vectors along the limb and the sensor (base frame). The parameter
Jacobian is returned only for the requested columns (the free parameters), as a dense
``(n, rows, columns)`` array: each row touches at most 8 columns, but the methods need the dense
products ``J^T J`` per pose block anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError, UsageError
from ..geometry import LIMBS, Geometry
from ..kinematics import point_distances
from ..measurements import Measurements

__all__ = ["Evaluation", "RowLayout", "evaluate", "row_sigmas", "stack_sessions"]

#: Default reading noise in millimetres (1 µm: a double ball-bar, a good linear encoder).
DEFAULT_SIGMA_MM = 0.001


@dataclass(frozen=True)
class RowLayout:
    """Which residual row of a pose block belongs to which reading.

    Attributes
    ----------
    names : tuple of str
        ``l1 .. l6``, then sensor names, then tracker components (``mocap.x`` ...).
    kinds : tuple of str
        ``"encoder"``, ``"sensor"``, ``"tracker-position"`` or ``"tracker-orientation"`` per row.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]

    @classmethod
    def of(cls, geometry: Geometry) -> RowLayout:
        names = [f"l{i}" for i in range(1, LIMBS + 1)] + list(geometry.sensor_names)
        kinds = ["encoder"] * LIMBS + ["sensor"] * geometry.sensor_count
        for tracker in geometry.trackers:
            names += [f"{tracker.name}.{a}" for a in "xyz"]
            kinds += ["tracker-position"] * 3
            if tracker.kind == "pose":
                names += [f"{tracker.name}.r{a}" for a in "xyz"]
                kinds += ["tracker-orientation"] * 3
        return cls(names=tuple(names), kinds=tuple(kinds))

    def __len__(self) -> int:
        return len(self.names)

    def rows(self, kind: str) -> np.ndarray:
        """Indices of the rows of one kind."""
        return np.array([k for k, value in enumerate(self.kinds) if value == kind], dtype=int)

    @property
    def length_rows(self) -> np.ndarray:
        """Rows measured in length units (everything but tracker orientations)."""
        return np.array([k for k, value in enumerate(self.kinds) if value != "tracker-orientation"], int)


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
    parameter_jacobian : numpy.ndarray, shape (n, m, c)
        Derivatives with respect to the requested parameter columns.
    """

    residuals: np.ndarray
    valid: np.ndarray
    pose_jacobian: np.ndarray | None
    parameter_jacobian: np.ndarray | None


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
        source=", ".join(s.source for s in sessions))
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
        position, orientation = default, np.radians(0.01)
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


def _put(jacobian: np.ndarray, rows, columns: np.ndarray, values: np.ndarray) -> None:
    """Write derivatives for full-layout ``columns`` into the requested ones (skipping the rest).

    ``columns`` maps each full-layout index to its position in ``jacobian`` or -1.
    """
    keep = columns >= 0
    if np.any(keep):
        jacobian[:, rows, columns[keep]] = values[..., keep]


def _put_group(jacobian: np.ndarray, rows: np.ndarray, columns: np.ndarray, layout, group: str,
               values: np.ndarray) -> None:
    """Write one group's derivatives, ``values`` (n, len(rows), d), if that group is requested.

    A group requested as a whole takes one fancy-indexed assignment; part of a group (the free set
    less the coordinates a frame convention holds) is written element by element.
    """
    group_columns = columns[layout.indices([group])].reshape(len(rows), -1)
    wanted = group_columns >= 0
    if np.all(wanted):
        jacobian[:, rows[:, None], group_columns] = values
    elif np.any(wanted):
        row, column = np.nonzero(wanted)
        jacobian[:, rows[row], group_columns[row, column]] = values[:, row, column]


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
        Session index per row (for per-session tracker frames).

    Returns
    -------
    Evaluation
    """
    poses = np.asarray(poses, dtype=float)
    count = len(poses)
    layout = RowLayout.of(geometry)
    rows = len(layout)
    residuals = np.zeros((count, rows))
    valid = np.ones((count, rows), dtype=bool)
    want_parameters = jacobians and columns is not None
    pose_jacobian = np.zeros((count, rows, 6)) if jacobians else None
    width = int(columns.max(initial=-1)) + 1 if want_parameters else 0
    parameter_jacobian = np.zeros((count, rows, width)) if want_parameters else None
    full = geometry.layout
    scale = geometry.encoder_scale

    # limbs (Eq. 2.2) and distance sensors (Eq. 3.1) are both point-to-point distances: one pass
    n_r = geometry.sensor_count
    pairs = LIMBS + n_r
    limb_rows, sensor_rows = np.arange(LIMBS), np.arange(LIMBS, pairs)
    platform_points = np.concatenate([geometry.platform_joints, geometry.sensor_platform_points])
    base_points = np.concatenate([geometry.base_joints, geometry.sensor_base_points])
    measured = np.concatenate([geometry.offsets + scale * data.encoders, data.sensors], axis=1)
    missing = np.isnan(measured)  # encoder readings are never missing
    if jacobians:
        distances, directions, distance_pose_jacobian, rotation = point_distances(
            platform_points, base_points, poses, jacobian=True)
        directions = np.where(missing[..., None], 0.0, directions)
        pose_jacobian[:, :pairs] = np.where(missing[..., None], 0.0, distance_pose_jacobian)
    else:
        distances = point_distances(platform_points, base_points, poses)
    residuals[:, :pairs] = np.where(missing, 0.0, distances - np.where(missing, 0.0, measured))
    valid[:, :pairs] = ~missing
    if want_parameters:
        platform_directions = directions @ rotation  # rows R^T u_i, R^T v_j
        _put_group(parameter_jacobian, limb_rows, columns, full, "base", -directions[:, :LIMBS])
        _put_group(parameter_jacobian, limb_rows, columns, full, "platform", platform_directions[:, :LIMBS])
        _put_group(parameter_jacobian, limb_rows, columns, full, "offsets", np.full((count, LIMBS, 1), -1.0))
        _put_group(parameter_jacobian, limb_rows, columns, full, "scale", -data.encoders[..., None])
        if n_r:
            _put_group(parameter_jacobian, sensor_rows, columns, full, "sensors", platform_directions[:, LIMBS:])
            _put_group(parameter_jacobian, sensor_rows, columns, full, "targets", -directions[:, LIMBS:])

    if geometry.trackers:
        from .trackers import tracker_rows

        tracker_rows(geometry, poses, data, layout, columns if want_parameters else None, jacobians,
                     residuals, valid, pose_jacobian, parameter_jacobian, session)
    return Evaluation(residuals=residuals, valid=valid, pose_jacobian=pose_jacobian,
                      parameter_jacobian=parameter_jacobian)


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
    groups = np.array(geometry.layout.groups)[free_indices]
    names = np.array(geometry.layout.names)[free_indices]
    factors = np.ones(len(free_indices))
    factors[groups == "scale"] = max(float(np.max(np.abs(data.encoders))), 1.0)
    angular = np.array([n.rsplit(".", 1)[-1] in ("alpha", "beta", "gamma") for n in names], dtype=bool)
    factors[angular] = geometry.size
    return factors
