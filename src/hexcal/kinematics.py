"""Inverse and forward kinematics, batched over poses, and the pose Jacobians S and B.

Inverse kinematics is closed form (Eqs. 2.2, 2.3, 3.1): for a platform point ``p`` (platform frame)
and a base point ``b`` (base frame) the distance at pose ``q = (h, angles)`` is
``d = |h + R p - b|``, and its derivative with respect to the pose is the row

    dd/dq = [v^T,  v^T (dR/dalpha) p,  v^T (dR/dbeta) p,  v^T (dR/dgamma) p],   v = (h + R p - b) / d.

With ``p = m_i, b = f_i`` this is row ``i`` of the leg Jacobian S (Eq. 2.4); with ``p = s_j,
b = t_j`` it is the sensor Jacobian B (Eq. 3.4). One function, :func:`point_distances`, serves both.

The angular columns are computed as ``E^T ((R p) x v)`` with ``E`` the Euler-rate to angular
velocity matrix (:func:`hexcal.rotation.angular_velocity_matrix`), which equals the paper's
``v^T (dR/d angle) p`` and costs far less than forming the three derivative matrices.

Forward kinematics (Fig. 2) solves ``|h + R m_i - f_i| = o_i + scale_i l_i`` for the pose by a
damped Newton iteration (Levenberg-Marquardt on the six leg equations), all poses at once. With zero
damping a step is the paper's Newton step ``dq = -S^{-1} g``; damping is raised only for a pose whose
step failed to reduce its residual, which makes the solver return the least-squares pose when the
lengths cannot be reached exactly (a poor geometry estimate) instead of wandering off.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from .errors import UsageError
from .geometry import Geometry
from .rotation import angular_velocity_matrix, rotation_matrix

__all__ = [
    "FKResult",
    "FKStatus",
    "encoder_readings",
    "forward_kinematics",
    "leg_jacobian",
    "leg_lengths",
    "point_distances",
    "sensor_distances",
    "sensor_jacobian",
    "sensor_readings",
]


def _as_poses(poses) -> tuple[np.ndarray, bool]:
    """Poses as an (n, 6) float array, and whether a single (6,) pose was given."""
    poses = np.asarray(poses, dtype=float)
    single = poses.ndim == 1
    poses = np.atleast_2d(poses)
    if poses.ndim != 2 or poses.shape[1] != 6:
        raise UsageError(f"poses: expected shape (n, 6) or (6,), got {np.shape(poses)}")
    return poses, single


def point_distances(platform_points, base_points, poses, jacobian: bool = False):
    """Distances between platform points and base points over poses, optionally with their Jacobian.

    Parameters
    ----------
    platform_points : array_like, shape (k, 3)
        Points fixed to the platform, platform frame.
    base_points : array_like, shape (k, 3)
        Points fixed to the base, base frame.
    poses : array_like, shape (n, 6)
        Platform poses, lengths in the points' units, angles in radians.
    jacobian : bool
        Also return unit vectors and the derivative of each distance with respect to the pose.

    Returns
    -------
    distances : numpy.ndarray, shape (n, k)
    directions : numpy.ndarray, shape (n, k, 3)
        Unit vectors from base point to platform point, base frame (only with ``jacobian``).
    pose_jacobian : numpy.ndarray, shape (n, k, 6)
        ``d distance / d pose`` (only with ``jacobian``).
    rotation : numpy.ndarray, shape (n, 3, 3)
        The platform rotations (only with ``jacobian``).

    Examples
    --------
    >>> point_distances([[0.0, 0.0, 1.0]], [[0.0, 0.0, 0.0]], [[0, 0, 2.0, 0, 0, 0]])
    array([[3.]])
    """
    platform_points = np.asarray(platform_points, dtype=float)
    base_points = np.asarray(base_points, dtype=float)
    poses = np.asarray(poses, dtype=float)
    count, points = len(poses), len(platform_points)
    rotation = rotation_matrix(poses[:, 3:])
    # Work on (n, k) arrays, one per vector component: contiguous, and one (3n, 3) @ (3, k) product
    # instead of n small ones.
    rotated = (rotation.reshape(3 * count, 3) @ platform_points.T).reshape(count, 3, points)
    vx, vy, vz = (poses[:, a, None] + rotated[:, a] - base_points[None, :, a] for a in range(3))
    distances = np.sqrt(vx * vx + vy * vy + vz * vz)
    if not jacobian:
        return distances
    with np.errstate(invalid="ignore", divide="ignore"):
        inverse = 1.0 / distances
    ux, uy, uz = vx * inverse, vy * inverse, vz * inverse
    rx, ry, rz = rotated[:, 0], rotated[:, 1], rotated[:, 2]
    pose_jacobian = np.empty((count, points, 6))
    directions = pose_jacobian[..., :3]
    directions[..., 0], directions[..., 1], directions[..., 2] = ux, uy, uz
    # angular columns E^T ((R p) x u), see rotation.angular_velocity_matrix
    moments = np.empty((count, points, 3))
    moments[..., 0], moments[..., 1], moments[..., 2] = ry * uz - rz * uy, rz * ux - rx * uz, rx * uy - ry * ux
    pose_jacobian[..., 3:] = moments @ angular_velocity_matrix(poses[:, 3:])
    return distances, directions, pose_jacobian, rotation


def leg_lengths(geometry: Geometry, poses) -> np.ndarray:
    """Limb lengths ``|h + R m_i - f_i|`` (Eq. 2.2).

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6) or (6,)

    Returns
    -------
    numpy.ndarray, shape (n, 6) or (6,)
        In the geometry's length units.

    Examples
    --------
    >>> from hexcal.simulation import example_geometry
    >>> g = example_geometry()
    >>> bool(np.allclose(leg_lengths(g, np.zeros(6)), g.offsets + 30.0))
    True
    """
    poses, single = _as_poses(poses)
    lengths = point_distances(geometry.platform_joints, geometry.base_joints, poses)
    return lengths[0] if single else lengths


def encoder_readings(geometry: Geometry, poses) -> np.ndarray:
    """Inverse kinematics: the encoder readings ``l_i = (length_i - o_i) / scale_i`` at each pose.

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6) or (6,)

    Returns
    -------
    numpy.ndarray, shape (n, 6) or (6,)
        In encoder units (the geometry's length units when the scale is 1).

    Examples
    --------
    >>> from hexcal.simulation import example_geometry
    >>> np.round(encoder_readings(example_geometry(), np.zeros(6)), 6)
    array([30., 30., 30., 30., 30., 30.])
    """
    return (leg_lengths(geometry, poses) - geometry.offsets) / geometry.encoder_scale


def sensor_distances(geometry: Geometry, poses) -> np.ndarray:
    """Distance-sensor readings ``|h + R s_j - t_j|`` (Eq. 3.1).

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6) or (6,)

    Returns
    -------
    numpy.ndarray, shape (n, n_r) or (n_r,)
        In the geometry's length units.
    """
    poses, single = _as_poses(poses)
    distances = point_distances(geometry.sensor_platform_points, geometry.sensor_base_points, poses)
    return distances[0] if single else distances


def sensor_readings(geometry: Geometry, poses) -> np.ndarray:
    """What the sensors read: ``|h + R s_j - t_j| - zero_j`` (the distance for a distance sensor).

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6) or (6,)

    Returns
    -------
    numpy.ndarray, shape (n, n_r) or (n_r,)
        In the geometry's length units.

    Examples
    --------
    >>> from hexcal.simulation import example_geometry
    >>> g = example_geometry()
    >>> dial = g.replace(sensor_kinds=("displacement", "distance", "distance"), sensor_zeros=[120.0, 0, 0])
    >>> bool(np.isclose(sensor_distances(g, np.zeros(6))[0] - sensor_readings(dial, np.zeros(6))[0], 120.0))
    True
    """
    return sensor_distances(geometry, poses) - geometry.sensor_zeros


def leg_jacobian(geometry: Geometry, poses) -> np.ndarray:
    """The leg Jacobian S (Eq. 2.4): ``d length_i / d pose``.

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6) or (6,)

    Returns
    -------
    numpy.ndarray, shape (n, 6, 6) or (6, 6)
        Rows are limbs; columns ``x, y, z`` (length / length) and ``alpha, beta, gamma``
        (length / radian).
    """
    poses, single = _as_poses(poses)
    _, _, jacobian, _ = point_distances(geometry.platform_joints, geometry.base_joints, poses, jacobian=True)
    return jacobian[0] if single else jacobian


def sensor_jacobian(geometry: Geometry, poses) -> np.ndarray:
    """The sensor Jacobian B (Eq. 3.4): ``d reading_j / d pose``.

    Returns
    -------
    numpy.ndarray, shape (n, n_r, 6) or (n_r, 6)
    """
    poses, single = _as_poses(poses)
    _, _, jacobian, _ = point_distances(geometry.sensor_platform_points, geometry.sensor_base_points,
                                        poses, jacobian=True)
    return jacobian[0] if single else jacobian


class FKStatus(enum.IntEnum):
    """Outcome of forward kinematics for one pose."""

    CONVERGED = 0
    """The leg lengths are matched to the tolerance."""
    UNREACHABLE = 1
    """No pose matches the lengths exactly; the least-squares pose is returned."""
    SINGULAR = 2
    """The leg Jacobian is singular at the solution; the pose is NaN."""
    ITERATION_LIMIT = 3
    """The iteration limit was reached first; the last iterate is returned."""


@dataclass(frozen=True)
class FKResult:
    """Forward kinematics of many poses.

    Attributes
    ----------
    poses : numpy.ndarray, shape (n, 6)
        Solutions (lengths in the geometry's units, angles in radians); NaN rows for singular poses.
    status : numpy.ndarray of FKStatus values, shape (n,)
    residuals : numpy.ndarray, shape (n,)
        Largest absolute leg-length error at the returned pose, length units.
    iterations : numpy.ndarray, shape (n,)
    """

    poses: np.ndarray
    status: np.ndarray
    residuals: np.ndarray
    iterations: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        """Boolean mask (n,) of poses that matched the lengths."""
        return self.status == FKStatus.CONVERGED

    @property
    def all_converged(self) -> bool:
        return bool(np.all(self.converged))

    def describe(self) -> str:
        """A one-line count of each status, e.g. ``'241 converged'``."""
        counts = [(s, int(np.sum(self.status == s))) for s in FKStatus]
        return ", ".join(f"{count} {s.name.lower().replace('_', ' ')}" for s, count in counts if count)


_SINGULAR_CONDITION = 1e12
_MAX_DAMPING = 1e12


def _leg_residuals(geometry: Geometry, poses: np.ndarray, targets: np.ndarray):
    lengths, _, jacobian, _ = point_distances(geometry.platform_joints, geometry.base_joints, poses,
                                              jacobian=True)
    return lengths - targets, jacobian


def _newton_steps(jacobian: np.ndarray, residual: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """Steps ``-(S^T S + damping diag(S^T S))^{-1} S^T g``; plain Newton ``-S^{-1} g`` where undamped."""
    steps = np.full(residual.shape, np.nan)
    plain = damping == 0
    if np.any(plain):
        with np.errstate(all="ignore"):
            try:
                steps[plain] = -np.linalg.solve(jacobian[plain], residual[plain][..., None])[..., 0]
            except np.linalg.LinAlgError:  # some S exactly singular: those poses need damping
                steps[plain] = -np.einsum("nij,nj->ni", np.linalg.pinv(jacobian[plain]), residual[plain])
    damped = ~plain
    if np.any(damped):
        s, g = jacobian[damped], residual[damped]
        normal = np.matmul(np.swapaxes(s, 1, 2), s)
        diagonal = np.diagonal(normal, axis1=1, axis2=2)
        # a floor on the diagonal keeps the system solvable when a column of S vanishes
        floor = 1e-12 * np.max(diagonal, axis=1, keepdims=True)
        normal[:, np.arange(6), np.arange(6)] += damping[damped, None] * np.maximum(diagonal, floor)
        gradient = np.einsum("nki,nk->ni", s, g)
        with np.errstate(all="ignore"):
            steps[damped] = -np.linalg.solve(normal, gradient[..., None])[..., 0]
    return steps


def _first_step(geometry, targets, poses):
    """Residuals and Jacobians at the poses, after a shared first Newton step when they all start equal.

    From one common start every pose has the same leg Jacobian, so the first Newton step of all of
    them costs one 6 x 6 solve; a pose for which that step does not lower the residual stays where
    it was. ``poses`` is updated in place. The last value returned says whether the shared step was
    taken (it counts as each pose's first iteration).
    """
    if len(poses) < 2 or np.any(poses != poses[0]):
        return (*_leg_residuals(geometry, poses, targets), False)
    start_residual, start_jacobian = _leg_residuals(geometry, poses[:1], targets[:1])
    shared_jacobian = start_jacobian[0]
    start_lengths = start_residual[0] + targets[0]
    residual_at_start = start_lengths - targets
    if not np.all(np.isfinite(shared_jacobian)) or np.linalg.cond(shared_jacobian) > _SINGULAR_CONDITION:
        return residual_at_start, np.broadcast_to(shared_jacobian, (len(poses), 6, 6)).copy(), False
    trial = poses - np.linalg.solve(shared_jacobian, residual_at_start.T).T
    residual, jacobian = _leg_residuals(geometry, trial, targets)
    better = np.sum(residual**2, axis=1) < np.sum(residual_at_start**2, axis=1)
    poses[better] = trial[better]
    residual[~better] = residual_at_start[~better]
    jacobian[~better] = shared_jacobian
    return residual, jacobian, True


def _solve_batch(geometry, targets, poses, tolerance, max_iterations):
    """Damped Newton on every pose at once; returns poses, status, residuals, iterations.

    A pose whose residual is within ``tolerance`` takes one more (polishing) step, which brings a
    quadratically converging Newton iteration to rounding level, and then stops.
    """
    count = len(poses)
    poses = poses.copy()
    residual, jacobian, shared = _first_step(geometry, targets, poses)
    cost = np.sum(residual**2, axis=1)
    damping = np.zeros(count)
    status = np.full(count, FKStatus.ITERATION_LIMIT, dtype=int)
    iterations = np.full(count, int(shared))
    active = np.all(np.isfinite(residual), axis=1)
    for _ in range(max_iterations - int(shared)):
        index = np.flatnonzero(active)
        if index.size == 0:
            break
        iterations[index] += 1
        within = np.max(np.abs(residual[index]), axis=1) <= tolerance
        steps = _newton_steps(jacobian[index], residual[index], damping[index])
        trial = poses[index] + steps
        trial_residual, trial_jacobian = _leg_residuals(geometry, trial, targets[index])
        trial_cost = np.sum(trial_residual**2, axis=1)
        better = np.isfinite(trial_cost) & (trial_cost < cost[index])
        # a step that gains nothing measurable means the least-squares pose has been reached
        stationary = better & ~within & (cost[index] - trial_cost <= 1e-15 * cost[index])
        accepted = index[better]
        poses[accepted] = trial[better]
        residual[accepted] = trial_residual[better]
        jacobian[accepted] = trial_jacobian[better]
        cost[accepted] = trial_cost[better]
        damping[accepted] /= 10.0
        damping[accepted[damping[accepted] < 1e-9]] = 0.0
        rejected = index[~better]
        damping[rejected] = np.maximum(damping[rejected] * 10.0, 1e-6)
        status[index[within]] = FKStatus.CONVERGED
        status[index[stationary]] = FKStatus.UNREACHABLE
        status[index[~within & (damping[index] >= _MAX_DAMPING)]] = FKStatus.UNREACHABLE
        active[index[status[index] != FKStatus.ITERATION_LIMIT]] = False
    # a pose whose last allowed step brought it within the tolerance has converged too
    late = (status == FKStatus.ITERATION_LIMIT) & (np.max(np.abs(residual), axis=1) <= tolerance)
    status[late] = FKStatus.CONVERGED
    unsolved = np.flatnonzero(status != FKStatus.CONVERGED)
    finite = np.all(np.isfinite(jacobian[unsolved]), axis=(1, 2))
    condition = np.full(unsolved.size, np.inf)
    condition[finite] = np.linalg.cond(jacobian[unsolved[finite]])
    singular = unsolved[condition > _SINGULAR_CONDITION]
    status[singular] = FKStatus.SINGULAR
    poses[singular] = np.nan
    return poses, status, np.max(np.abs(residual), axis=1), iterations


def forward_kinematics(geometry: Geometry, readings, initial=None, *, sequence: bool = False,
                       tolerance: float | None = None, max_iterations: int = 50) -> FKResult:
    """Forward kinematics (Fig. 2): platform poses from encoder readings, all poses at once.

    Parameters
    ----------
    geometry : Geometry
    readings : array_like, shape (n, 6) or (6,)
        Encoder readings ``l_i`` in encoder units.
    initial : array_like, shape (6,) or (n, 6), optional
        Starting pose(s); the zero pose when omitted.
    sequence : bool
        Treat the poses as a motion sequence: a pose that fails from ``initial`` is retried from the
        solution of the nearest earlier pose that converged (repeated while that helps).
    tolerance : float, optional
        Largest accepted leg-length error, length units. Default ``1e-10 * geometry.size``; a
        pose within it takes one more Newton step, so the returned error is usually at rounding
        level.
    max_iterations : int
        Newton iterations per attempt.

    Returns
    -------
    FKResult
        Per-pose solution and status; the method never raises for a pose it cannot solve.

    Examples
    --------
    >>> from hexcal.simulation import example_geometry
    >>> from hexcal.kinematics import encoder_readings
    >>> g = example_geometry()
    >>> pose = np.array([1.0, -2.0, 3.0, 0.01, 0.02, -0.03])
    >>> result = forward_kinematics(g, encoder_readings(g, pose))
    >>> bool(np.allclose(result.poses[0], pose, atol=1e-9)), result.describe()
    (True, '1 converged')
    """
    readings = np.asarray(readings, dtype=float)
    readings = np.atleast_2d(readings)
    if readings.ndim != 2 or readings.shape[1] != 6:
        raise UsageError(f"readings: expected shape (n, 6) or (6,), got {np.shape(readings)}")
    if not np.all(np.isfinite(readings)):
        row = int(np.argwhere(~np.isfinite(readings))[0, 0])
        raise UsageError(f"readings: non-finite encoder reading in row {row + 1}")
    count = len(readings)
    if initial is None:
        initial = np.zeros((count, 6))
    initial = np.broadcast_to(np.asarray(initial, dtype=float), (count, 6))
    if max_iterations < 1:
        raise UsageError(f"max_iterations: expected >= 1, got {max_iterations}")
    tolerance = 1e-10 * geometry.size if tolerance is None else float(tolerance)
    if not tolerance > 0:
        raise UsageError(f"tolerance: expected a positive length, got {tolerance}")
    targets = geometry.offsets + geometry.encoder_scale * readings
    poses, status, residuals, iterations = _solve_batch(geometry, targets, initial, tolerance, max_iterations)
    while sequence:
        failed = np.flatnonzero(status != FKStatus.CONVERGED)
        good = np.flatnonzero(status == FKStatus.CONVERGED)
        if failed.size == 0 or good.size == 0:
            break
        earlier = np.searchsorted(good, failed) - 1
        retry = failed[earlier >= 0]
        if retry.size == 0:
            break
        starts = poses[good[earlier[earlier >= 0]]]
        new = _solve_batch(geometry, targets[retry], starts, tolerance, max_iterations)
        improved = new[1] == FKStatus.CONVERGED
        if not np.any(improved):
            break
        chosen = retry[improved]
        poses[chosen], status[chosen] = new[0][improved], new[1][improved]
        residuals[chosen] = new[2][improved]
        iterations[chosen] += new[3][improved]
    return FKResult(poses=poses, status=status, residuals=residuals, iterations=iterations)
