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
lengths cannot be reached exactly (a poor geometry estimate) instead of wandering off. Near the
solution, a pose of a large batch reuses the factors of its last Newton step (chord steps), which
converge at the rate that step gained for a fifth of a Newton step's work.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

from .errors import UsageError
from .geometry import Geometry
from .progress import Progress
from .rotation import rotation_matrix, rotation_rows, wrap_angles

__all__ = [
    "FKResult",
    "FKStatus",
    "encoder_readings",
    "fitted_start",
    "forward_kinematics",
    "leg_jacobian",
    "leg_lengths",
    "paired_distances",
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
    if count <= DISTANCE_BLOCK:
        return _block_distances(platform_points, base_points, poses, jacobian)
    # block by block: each block's (b, k) temporaries stay in the processor's cache, the numbers are the same
    distances = np.empty((count, points))
    if jacobian:
        pose_jacobian, rotation = np.empty((count, points, 6)), np.empty((count, 3, 3))
    for first in range(0, count, DISTANCE_BLOCK):
        block = slice(first, first + DISTANCE_BLOCK)
        part = _block_distances(platform_points, base_points, poses[block], jacobian)
        if jacobian:
            distances[block], _, pose_jacobian[block], rotation[block] = part
        else:
            distances[block] = part
    return (distances, pose_jacobian[..., :3], pose_jacobian, rotation) if jacobian else distances


#: Poses per block of :func:`point_distances`: a block's temporaries then stay in the processor's cache
#: (the Jacobian of 9 distances at 24,100 poses: 28 -> 14 ms at 1024 or 2048, 22 ms at 4096).
DISTANCE_BLOCK = 1024


def _block_distances(platform_points: np.ndarray, base_points: np.ndarray, poses: np.ndarray, jacobian: bool):
    """:func:`point_distances` of one block of poses (float arrays)."""
    count, points = len(poses), len(platform_points)
    rotation = rotation_matrix(poses[:, 3:])
    # Work on contiguous (n, k) arrays, one per vector component: one (3n, 3) @ (3, k) product instead
    # of n small ones, its rows in component order (numpy runs an operation on a strided (n, k) view
    # as n loops over k numbers; the Jacobian at 24,100 poses: 19 -> 16 ms)
    rotated = (np.swapaxes(rotation, 0, 1).reshape(3 * count, 3) @ platform_points.T).reshape(3, count, points)
    return _rotated_distances(rotated, base_points.T[:, None, :], poses, rotation, jacobian)


def _rotated_distances(rotated: np.ndarray, base: np.ndarray, poses: np.ndarray, rotation: np.ndarray,
                       jacobian: bool):
    """Distances (n, k) from the rotated platform points ``R p`` (3, n, k) and the base points (3, *) that
    broadcast with them, at ``poses`` (n, 6) with ``rotation`` (n, 3, 3); with ``jacobian`` as
    :func:`point_distances` returns them."""
    count, points = rotated.shape[1:]
    rx, ry, rz = rotated
    vx, vy, vz = (poses[:, a, None] + rotated[a] - base[a] for a in range(3))
    distances = np.sqrt(vx * vx + vy * vy + vz * vz)
    if not jacobian:
        return distances
    with np.errstate(invalid="ignore", divide="ignore"):
        inverse = 1.0 / distances
    ux, uy, uz = vx * inverse, vy * inverse, vz * inverse
    pose_jacobian = np.empty((count, points, 6))
    directions = pose_jacobian[..., :3]
    directions[..., 0], directions[..., 1], directions[..., 2] = ux, uy, uz
    pose_jacobian[..., 3], pose_jacobian[..., 4], pose_jacobian[..., 5] = _angular_columns(
        ry * uz - rz * uy, rz * ux - rx * uz, rx * uy - ry * ux, poses[:, 3, None], poses[:, 4, None])
    return distances, directions, pose_jacobian, rotation


def paired_distances(platform_points, base_points, poses, jacobian: bool = False):
    """:func:`point_distances` with a set of points per pose: the distances of set ``i`` at pose ``i`` only.

    Parameters
    ----------
    platform_points : array_like, shape (n, k, 3)
        Points fixed to the platform, platform frame, a set per pose.
    base_points : array_like, shape (n, k, 3)
        Points fixed to the base, base frame, a set per pose.
    poses : array_like, shape (n, 6)
    jacobian : bool

    Returns
    -------
    As :func:`point_distances` (distances (n, k) and, with ``jacobian``, directions (n, k, 3), pose
    Jacobian (n, k, 6), rotations (n, 3, 3)); row ``i`` is :func:`point_distances` of set ``i`` at pose ``i``.

    Examples
    --------
    >>> paired_distances([[[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]]], np.zeros((2, 1, 3)), np.zeros((2, 6)))
    array([[1.],
           [1.]])
    """
    platform_points = np.asarray(platform_points, dtype=float)
    base_points = np.asarray(base_points, dtype=float)
    poses = np.asarray(poses, dtype=float)
    rotation = rotation_matrix(poses[:, 3:])
    rotated = np.einsum("nab,nkb->ank", rotation, platform_points)
    return _rotated_distances(rotated, np.moveaxis(base_points, -1, 0), poses, rotation, jacobian)


def _angular_columns(moment_x, moment_y, moment_z, alpha, beta):
    """The angular columns ``E^T ((R p) x u)`` of a distance's pose Jacobian, written out.

    ``E`` is :func:`hexcal.rotation.angular_velocity_matrix` (its gamma column ``R e_z`` depends on
    alpha and beta only); the moments ``(R p) x u`` come as three arrays of one shape, with which the
    angles ``alpha``, ``beta`` broadcast. Returns the d/d alpha, d/d beta and d/d gamma arrays.
    """
    cos_alpha, sin_alpha, cos_beta, sin_beta = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta)
    return (cos_beta * moment_x - sin_beta * moment_z, moment_y,
            cos_alpha * (sin_beta * moment_x + cos_beta * moment_z) - sin_alpha * moment_y)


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
    >>> from hexcal.examples import example_geometry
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
    >>> from hexcal.examples import example_geometry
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
    >>> from hexcal.examples import example_geometry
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
        Solutions (lengths in the geometry's units, angles in radians, each in (-pi, pi]); NaN rows
        for singular poses.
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


#: A pose not solved whose leg Jacobian's condition number exceeds this at its last iterate is SINGULAR.
_SINGULAR_CONDITION = 1e12
_MAX_DAMPING = 1e12
#: A pose whose cost falls by less than the fraction :data:`_STALL_GAIN` over :data:`_STALL_STEPS` accepted
#: steps is creeping towards a least-squares pose that misses the lengths (Gauss-Newton slows to a crawl
#: there, its Jacobian turning singular): it is UNREACHABLE, and goes on towards that pose while
#: iterations are left. Newton on reachable lengths gains orders of magnitude in as many steps.
_STALL_STEPS = 5
_STALL_GAIN = 0.01
#: A pose whose largest leg error is not at least halved over the ``give_up`` iterations of a check, or whose
#: step fails to lower its cost, while still above this many tolerances, is given up (ITERATION_LIMIT) when the
#: caller asks (``give_up``).
_GIVE_UP_FLOOR = 1e3
#: In a batch of :data:`BATCHED_SOLVE` poses or more, a pose whose Newton step takes its largest leg error
#: below this fraction of the robot's size is at rounding level (where a quadratically converging step
#: from within the tolerance lands, ~1e-16 of the size): it stops without the polish, unless the factors
#: of that step are at hand (:class:`_Factors`), which make the polish a cheap chord step. Smaller batches
#: polish every pose, as they did before (their results, and the calibrations built on them, bit for bit).
_POLISHED = 1e-14
#: A pose that a batched Newton step takes within this many tolerances, its largest leg error multiplied
#: by :data:`_CHORD_GAIN` or less, goes on by chord steps with that step's factors while each gains as
#: much: near the solution a chord step gains about what the Newton step before it gained (Newton's
#: error e -> c e^2, the chord's e -> c e_factored e), at a fifth of a Newton step's cost; one chord step
#: then takes the pose within the tolerance. Newton steps that gain less (further off) go on.
_CHORD_START = 1e3
_CHORD_GAIN = 1e-4
#: Gauss-Newton passes of the height fit in :func:`fitted_start`.
_HEIGHT_PASSES = 3
#: :func:`fitted_start` puts the platform below the base only when the zero pose has it there clearly:
#: its joints' mean height under the base joints' more than this fraction of the legs' mean length at
#: the zero pose (the legs sloping down by ~15 degrees or more: a hanging robot whose zero pose is one it
#: works at). A zero pose in or near the base plane is a convention of the frames, not a working pose.
_HANGING_SLOPE = 0.25


class _LegEquations:
    """The six leg equations ``|h + R m_i - f_i| - L_i`` of forward kinematics, poses last.

    Every array has the poses on its last axis (poses (6, n), residuals (6, n), Jacobians (6 legs, 6, n)),
    so each operation runs over contiguous rows of n numbers, and the rotated platform joints of all
    poses are one (18, 9) @ (9, n) product. The Jacobian is taken in twist coordinates,
    ``d length_i = u_i . dh + ((R m_i) x u_i) . omega`` with ``omega`` the platform's small rotation
    (base frame): no angle enters it, and a step in ``omega`` becomes a step in the angles by
    ``E^{-1}`` (:func:`_pose_steps`). A Newton step is the same in either coordinates.
    """

    def __init__(self, geometry: Geometry):
        self.base = geometry.base_joints[:, :, None]
        #: ``geometry.size`` (taken once: it costs ~10 us) and the largest leg error at rounding level
        #: (:data:`_POLISHED`), length units
        self.size = geometry.size
        self.rounding = _POLISHED * self.size
        mixing = np.zeros((len(geometry.platform_joints), 3, 3, 3))
        for axis in range(3):
            mixing[:, axis, axis, :] = geometry.platform_joints  # rotated[l, a] = sum_b R[a, b] m[l, b]
        self.mixing = mixing.reshape(-1, 9)

    def residuals(self, poses: np.ndarray, targets: np.ndarray):
        """Leg-length errors (6, n) at ``poses`` (6, n), and the parts :meth:`jacobian` takes."""
        count = poses.shape[1]
        # contiguous (9, n): the product below then runs at full speed (a transposed view is ~5x slower)
        rotation = rotation_rows(poses[3:])
        rotated = (self.mixing @ rotation).reshape(len(self.base), 3, count)
        vectors = rotated + poses[None, :3]
        vectors -= self.base
        lengths = np.sqrt(np.sum(vectors * vectors, axis=1))
        return lengths - targets, (rotated, vectors, lengths)

    @staticmethod
    def jacobian(parts, chosen: np.ndarray | None = None) -> np.ndarray:
        """``d length / d (h, omega)`` (6, 6, m) of the poses ``chosen`` (all when None) of :meth:`residuals`."""
        rotated, vectors, lengths = parts if chosen is None else (_columns(part, chosen) for part in parts)
        jacobian = np.empty((len(lengths), 6, lengths.shape[1]))
        with np.errstate(invalid="ignore", divide="ignore"):
            units = np.divide(vectors, lengths[:, None], out=jacobian[:, :3])
        for axis, (first, second) in enumerate(((1, 2), (2, 0), (0, 1))):  # (R m) x u
            np.multiply(rotated[:, first], units[:, second], out=jacobian[:, 3 + axis])
            jacobian[:, 3 + axis] -= rotated[:, second] * units[:, first]
        return jacobian


def _columns(array: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """The poses ``chosen`` (a mask or indices) of a poses-last ``array``, as a C-contiguous array.

    ``array[..., chosen]`` would give the poses-first memory layout (numpy puts an advanced index's axis
    first in memory), on which every later operation runs strided: the elimination at 4,096 poses is
    three times slower on it.
    """
    if chosen.dtype == bool:
        return array.compress(chosen, axis=-1)
    return array.take(chosen, axis=-1)


def _pose_steps(twists: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Pose steps (6, m) from steps ``(dh, omega)`` (6, m) at ``angles`` (3, m): ``d angles = E^{-1} omega``.

    ``E`` (:func:`hexcal.rotation.angular_velocity_matrix`) inverted in closed form; it is singular
    only at alpha = +-90 degrees, where the angles themselves are.
    """
    cos_alpha, sin_alpha = np.cos(angles[0]), np.sin(angles[0])
    cos_beta, sin_beta = np.cos(angles[1]), np.sin(angles[1])
    steps = np.empty_like(twists)
    steps[:3] = twists[:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        gamma = (sin_beta * twists[3] + cos_beta * twists[5]) / cos_alpha
    steps[3] = cos_beta * twists[3] - sin_beta * twists[5]
    steps[4] = twists[4] + sin_alpha * gamma
    steps[5] = gamma
    return steps


#: From this many poses on, the 6 x 6 systems of a Newton step are solved by batched elimination
#: (:func:`_eliminate`); below it by one LAPACK call per system, which costs less than the ~80 array
#: operations of the elimination there (measured: equal at ~600 poses, elimination 1.4x faster at 1024).
BATCHED_SOLVE = 640


def _damped_steps(jacobian: np.ndarray, residual: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """Steps ``-(S^T S + damping diag(S^T S))^{-1} S^T g``, poses last: S (6, 6, m), g and result (6, m).

    The damped normal matrix is symmetric positive definite, which Gaussian elimination solves stably
    without row exchanges: from :data:`BATCHED_SOLVE` poses on, all at once (:func:`_eliminate`).
    """
    if len(damping) < BATCHED_SOLVE:
        return _pivoted_damped_steps(jacobian.transpose(2, 0, 1), residual.T, damping).T
    normal = np.einsum("lin,ljn->ijn", jacobian, jacobian)
    diagonal = np.einsum("iin->in", normal)  # a view: the damping is added in place
    # a floor on the diagonal keeps the system solvable when a column of S vanishes
    floor = 1e-12 * np.max(diagonal, axis=0)
    diagonal += damping * np.maximum(diagonal, floor)
    gradient = np.einsum("lin,ln->in", jacobian, residual)
    with np.errstate(all="ignore"):
        return -_eliminate(normal, gradient)[0]


def _pivoted_damped_steps(jacobian: np.ndarray, residual: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """:func:`_damped_steps` by LAPACK, poses first: S (m, 6, 6), g and result (m, 6)."""
    normal = np.matmul(jacobian.transpose(0, 2, 1), jacobian)
    diagonal = np.einsum("nii->ni", normal)  # a view: the damping is added in place
    floor = 1e-12 * diagonal.max(axis=1, keepdims=True)
    diagonal += damping[:, None] * np.maximum(diagonal, floor)
    gradient = np.einsum("nki,nk->ni", jacobian, residual)
    with np.errstate(all="ignore"):
        return -np.linalg.solve(normal, gradient[..., None])[..., 0]


def _pivot_order(matrix: np.ndarray) -> np.ndarray:
    """The row order (6,) that Gaussian elimination with partial pivoting gives one 6 x 6 ``matrix``."""
    work, order = matrix.copy(), np.arange(len(matrix))
    for k in range(len(matrix)):
        pivot = k + int(np.argmax(np.abs(work[k:, k])))
        work[[k, pivot]], order[[k, pivot]] = work[[pivot, k]], order[[pivot, k]]
        if work[k, k] != 0:
            work[k + 1:] -= np.outer(work[k + 1:, k] / work[k, k], work[k])
    return order


def _eliminate(matrices: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` with ``A x = b`` by Gaussian elimination in the given row order, poses last: A (6, 6, m), b (6, m).

    Both arguments are overwritten: ``right`` by ``x``, ``matrices`` by its factors ``A = L U``, the
    multipliers of ``L`` (unit diagonal) in its strict lower triangle and ``U`` in the rest, with which
    :func:`_substitute` solves further systems. Each operation runs over all poses at once, which makes
    this three times faster than a LAPACK call per 6 x 6 system; without row exchanges it is accurate
    only where the order suits the system, which the largest multiplier tells (with row exchanges no
    multiplier exceeds 1). Returns ``x`` (6, m) and that multiplier (m,).
    """
    size = len(matrices)
    largest = np.zeros(matrices.shape[-1])
    for k in range(size - 1):
        for row in range(k + 1, size):  # row by row: the temporaries stay small (all rows at once is slower)
            factor = np.divide(matrices[row, k], matrices[k, k], out=matrices[row, k])
            np.maximum(largest, np.abs(factor), out=largest)
            matrices[row, k + 1:] -= factor * matrices[k, k + 1:]
            right[row] -= factor * right[k]
    return _back_substitute(matrices, right), largest


def _substitute(factors: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``x`` with ``L U x = b`` from the factors (6, 6, m) that :func:`_eliminate` leaves, poses last;
    ``right`` (6, m) is overwritten by ``x`` and returned."""
    for k in range(len(factors) - 1):
        for row in range(k + 1, len(factors)):
            right[row] -= factors[row, k] * right[k]
    return _back_substitute(factors, right)


def _back_substitute(factors: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``x`` with ``U x = b`` for the upper triangle of ``factors`` (6, 6, m); ``right`` (6, m) becomes ``x``."""
    size = len(factors)
    for k in range(size - 1, -1, -1):
        if k < size - 1:
            right[k] -= np.einsum("jn,jn->n", factors[k, k + 1:], right[k + 1:])
        right[k] /= factors[k, k]
    return right


#: Largest multiplier accepted in :func:`_eliminate`: it bounds the growth of rounding errors by
#: ``(1 + 4)^5``, which leaves a Newton step accurate to ~1e-12; a system beyond it is solved by LAPACK.
_LARGEST_MULTIPLIER = 4.0


@dataclass
class _Factors:
    """The factors ``S = P^T L U`` that :func:`_eliminate` left of a batch of leg Jacobians, poses last.

    ``lu`` (6, 6, m) holds ``L`` and ``U``, ``order`` (6,) the shared row order ``P``; ``valid`` (m,)
    says which systems they solve (the others were solved again by LAPACK).
    """

    lu: np.ndarray
    order: np.ndarray
    valid: np.ndarray

    def subset(self, chosen: np.ndarray) -> _Factors:
        """The factors of the systems ``chosen`` (a mask or indices) only."""
        return _Factors(_columns(self.lu, chosen), self.order, self.valid[chosen])

    def steps(self, residual: np.ndarray) -> np.ndarray:
        """Steps ``-S^{-1} g`` (6, m) for residuals ``g`` (6, m) of the valid systems (all assumed valid)."""
        with np.errstate(all="ignore"):
            return _substitute(self.lu, -residual[self.order])


def _newton_steps(jacobian: np.ndarray, residual: np.ndarray,
                  rank: np.ndarray | None = None) -> tuple[np.ndarray, _Factors | None]:
    """Newton steps ``x = -S^{-1} g``, poses last: S (6, 6, m), g (6, m), result (6, m); and their factors.

    From :data:`BATCHED_SOLVE` poses on: the poses of a batch have similar leg Jacobians, so the row
    order that partial pivoting picks for one of them (the first finite one, in the order ``rank``
    (m,) gives, where given: the poses' order in the batch, which :meth:`_Working.keep` changes) serves
    all, and every system is eliminated in
    that order at once (:func:`_eliminate`); a system it does not suit (a multiplier above
    :data:`_LARGEST_MULTIPLIER`, or a zero pivot) is solved again by LAPACK, with row exchanges, as all
    are below that count. A singular S gives the pseudo-inverse step (or a non-finite one). The
    factors (:class:`_Factors`) are returned where the systems were eliminated, None below that count.
    """
    if residual.shape[1] < BATCHED_SOLVE:
        return _pivoted_steps(jacobian, residual), None
    lead = 0 if rank is None else int(np.argmin(rank))
    finite = [lead] if np.all(np.isfinite(jacobian[..., lead])) else np.flatnonzero(
        np.all(np.isfinite(jacobian), axis=(0, 1)))
    if len(finite) > 1 and rank is not None:
        finite = [finite[np.argmin(rank[finite])]]
    order = _pivot_order(jacobian[..., finite[0]]) if len(finite) else np.arange(len(jacobian))
    lu = jacobian[order]
    with np.errstate(all="ignore"):
        steps, multiplier = _eliminate(lu, -residual[order])
    valid = (multiplier <= _LARGEST_MULTIPLIER) & np.all(np.isfinite(steps), axis=0)
    if not valid.all():
        doubtful = np.flatnonzero(~valid)
        steps[:, doubtful] = _pivoted_steps(jacobian[..., doubtful], residual[:, doubtful])
    return steps, _Factors(lu, order, valid)


def _pivoted_steps(jacobian: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """:func:`_newton_steps` by LAPACK (row exchanges), the pseudo-inverse when some S is exactly singular."""
    blocks, right = jacobian.transpose(2, 0, 1), residual.T
    with np.errstate(all="ignore"):
        try:
            return -np.linalg.solve(blocks, right[..., None])[..., 0].T
        except np.linalg.LinAlgError:  # some S exactly singular: those poses need damping
            return -np.einsum("nij,nj->in", np.linalg.pinv(blocks), right)


def _steps(jacobian: np.ndarray, residual: np.ndarray, damping: np.ndarray,
           rank: np.ndarray) -> tuple[np.ndarray, _Factors | None]:
    """Newton steps ``-S^{-1} g`` where undamped, damped least-squares steps elsewhere.

    ``jacobian`` (6, 6, m) in twist coordinates, ``residual`` (6, m), ``rank`` (m,) as in
    :func:`_newton_steps`; returns the steps (6, m) and, when all were Newton steps, their factors as
    :func:`_newton_steps` gives them (else None).
    """
    plain = damping == 0
    if not plain.any():
        return _damped_steps(jacobian, residual, damping), None
    if plain.all():
        return _newton_steps(jacobian, residual, rank)
    steps = np.empty_like(residual)
    steps[:, plain] = _newton_steps(_columns(jacobian, plain), _columns(residual, plain), rank[plain])[0]
    steps[:, ~plain] = _damped_steps(_columns(jacobian, ~plain), _columns(residual, ~plain), damping[~plain])
    return steps, None


def _first_step(equations: _LegEquations, targets: np.ndarray, poses: np.ndarray):
    """Poses, residuals and Jacobians after a shared first Newton step when all poses start equal.

    From one common start every pose has the same leg Jacobian, so the first Newton step of all of
    them costs one 6 x 6 factorisation; a pose for which that step does not lower the residual stays
    where it was. Returns ``(poses, residual, jacobian, shared)``, poses last; ``shared`` says whether
    the step was taken (it counts as each pose's first iteration).
    """
    poses = poses.copy()
    if poses.shape[1] < 2 or np.any(poses != poses[:, :1]):
        residual, parts = equations.residuals(poses, targets)
        return poses, residual, equations.jacobian(parts), False
    start_residual, start_parts = equations.residuals(poses[:, :1], targets[:, :1])
    shared = equations.jacobian(start_parts)[..., 0]
    residual_at_start = start_residual + targets[:, :1] - targets
    if not np.all(np.isfinite(shared)) or np.linalg.cond(shared) > _SINGULAR_CONDITION:
        return poses, residual_at_start, np.repeat(shared[..., None], poses.shape[1], axis=2), False
    trial = poses + _pose_steps(-np.linalg.solve(shared, residual_at_start), poses[3:])
    residual, parts = equations.residuals(trial, targets)
    # a pose the start already fits keeps the (zero) step, so that all usually share the fast path
    better = np.sum(residual**2, axis=0) <= np.sum(residual_at_start**2, axis=0)
    if better.all():
        return trial, residual, equations.jacobian(parts), True
    jacobian = np.repeat(shared[..., None], poses.shape[1], axis=2)
    chosen = np.flatnonzero(better)
    poses[:, chosen], jacobian[..., chosen] = trial[:, chosen], equations.jacobian(parts, chosen)
    residual[:, ~better] = residual_at_start[:, ~better]
    return poses, residual, jacobian, True


def _singular(jacobian: np.ndarray) -> np.ndarray:
    """Mask (m,) of the leg Jacobians (6, 6, m) that are singular (not finite, or condition above the limit)."""
    blocks = jacobian.transpose(2, 0, 1)
    finite = np.isfinite(blocks).all(axis=(1, 2))
    condition = np.full(len(blocks), np.inf)
    if finite.any():  # (numpy's cond of no matrices still costs ~14 us; most calls have none)
        condition[finite] = np.linalg.cond(blocks[finite])
    return condition > _SINGULAR_CONDITION


class _Working:
    """The poses :func:`_solve_batch` still iterates, poses last, with their state; shrunk as poses finish."""

    def __init__(self, index, targets, poses, residual, jacobian):
        """The arrays given become the state (:meth:`keep` writes into them), ``targets`` excepted."""
        self.index, self.poses, self.residual, self.jacobian = index, poses, residual, jacobian
        self.targets = targets.copy()
        self.cost = np.sum(residual**2, axis=0)
        self.largest = np.max(np.abs(residual), axis=0)
        self.window_cost = self.cost.copy()
        self.damping = np.zeros(index.size)
        self.accepted_steps = np.zeros(index.size, dtype=int)
        self.creeping = np.zeros(index.size, dtype=bool)
        self.checked_largest = self.largest.copy()
        #: the poses (a mask) whose next step is a chord step: the factors ``factors`` (of all poses, used
        #: where ``chord``) of an earlier batched Newton step instead of a Jacobian formed and eliminated
        self.chord = np.zeros(index.size, dtype=bool)
        self.factors: _Factors | None = None

    def keep(self, kept: np.ndarray) -> None:
        """Keep the poses ``kept`` (a mask) only.

        When few leave, the last poses kept move into their places and the arrays end there (views
        whose rows stay contiguous), instead of copying every array: the poses change order, which
        ``index`` follows.
        """
        names = ["index", "targets", "poses", "residual", "jacobian", "cost", "largest", "window_cost",
                 "damping", "accepted_steps", "creeping", "checked_largest", "chord"]
        arrays = [getattr(self, name) for name in names]
        if self.factors is not None:
            arrays += [self.factors.lu, self.factors.valid]
        remaining = np.count_nonzero(kept)
        if 4 * (kept.size - remaining) > kept.size:
            arrays = [_columns(array, kept) for array in arrays]
        else:
            holes = np.flatnonzero(~kept[:remaining])
            moved = remaining + np.flatnonzero(kept[remaining:])
            for array in arrays:
                array[..., holes] = array[..., moved]
            arrays = [array[..., :remaining] for array in arrays]
        for name, array in zip(names, arrays, strict=False):
            setattr(self, name, array)
        if self.factors is not None:
            self.factors = _Factors(arrays[-2], self.factors.order, arrays[-1])


def _solve_batch(equations: _LegEquations, targets: np.ndarray, poses: np.ndarray, tolerance: float,
                 max_iterations: int, least_squares: bool = True, on_solved=None, give_up: int | None = None):
    """Damped Newton on every pose at once, poses last (targets, poses (6, n)).

    A pose whose residual is within ``tolerance`` takes one more (polishing) step, which brings a
    quadratically converging Newton iteration to rounding level, and then stops. A pose that a Newton
    step eliminated in a batch (:func:`_newton_steps`) took within the tolerance, or within
    :data:`_CHORD_START` tolerances while gaining :data:`_CHORD_GAIN`, goes on by chord steps: that
    step's factors again, while each gains as much (a chord step converges at the rate the Newton step
    gained; polished so, a pose's leg errors end below ~1e-14 of the robot's size, as with a Newton
    step); see also :data:`_POLISHED`. The poses that stop
    leave the working arrays (:class:`_Working`), so every operation runs on the poses that go on, and
    the Jacobian is formed only at the accepted poses that go on. A pose found creeping (unreachable)
    goes on towards its least-squares pose while iterations are left, or, without ``least_squares``,
    stops there. ``on_solved``, where given, is called with the indices (m,) and final poses (6, m) of
    the poses that converge as they leave (not those that converge on the last iteration). With
    ``give_up``, a pose whose step fails to lower its cost, or whose largest leg error has not been halved
    over the last ``give_up`` iterations (checked every ``give_up`` iterations), while still above
    :data:`_GIVE_UP_FLOOR` tolerances stops
    with ITERATION_LIMIT at fewer than ``max_iterations`` iterations (no singular test).

    Returns
    -------
    poses (6, n), status (n,), residuals (n,), iterations (n,)
    """
    count = poses.shape[1]
    rounding = equations.rounding if count >= BATCHED_SOLVE else -np.inf  # see _POLISHED
    poses, residual, jacobian, shared = _first_step(equations, targets, poses)
    largest = np.max(np.abs(residual), axis=0)
    status = np.full(count, FKStatus.ITERATION_LIMIT, dtype=int)
    iterations = np.full(count, int(shared))
    finite = np.all(np.isfinite(residual), axis=0)
    # a pose whose residual is not finite never starts: it keeps its Jacobian for the singular test
    stuck = np.flatnonzero(~finite)
    stuck_jacobian = jacobian[..., stuck]
    if finite.all():
        work = _Working(np.arange(count), targets, poses.copy(), residual, jacobian)
    else:
        work = _Working(np.flatnonzero(finite), *(_columns(part, finite) for part in (targets, poses, residual,
                                                                                      jacobian)))
    for done in range(int(shared) + 1, max_iterations + 1):  # done: the iterations of the poses that go on
        if work.index.size == 0:
            break
        within = work.largest <= tolerance
        previous = work.largest.copy()
        chord = work.chord
        if not chord.any():
            twists, factors = _steps(work.jacobian, work.residual, work.damping, work.index)
        elif chord.all():
            twists, factors = work.factors.steps(work.residual), work.factors
        else:
            twists, factors = np.empty_like(work.residual), work.factors
            twists[:, chord] = factors.subset(chord).steps(_columns(work.residual, chord))
            rest = np.flatnonzero(~chord)
            twists[:, rest], new = _steps(_columns(work.jacobian, rest), _columns(work.residual, rest),
                                          work.damping[rest], work.index[rest])
            factors = _Factors(factors.lu, factors.order, chord.copy())
            if new is not None and np.array_equal(new.order, factors.order):  # as good as always
                factors.lu[..., rest], factors.valid[rest] = new.lu, new.valid
        # a singular S gives no Newton step: the pose stays, which counts as a failed step (damped next)
        trial = work.poses + _pose_steps(np.where(np.isfinite(twists), twists, 0.0), work.poses[3:])
        trial_residual, trial_parts = equations.residuals(trial, work.targets)
        trial_cost = (trial_residual**2).sum(axis=0)
        better = np.isfinite(trial_cost) & (trial_cost < work.cost)
        # a step that gains nothing measurable means the least-squares pose has been reached
        stationary = better & ~within & (work.cost - trial_cost <= 1e-15 * work.cost)
        if better.all():
            work.poses, work.residual, work.cost = trial, trial_residual, trial_cost
            work.largest = np.abs(trial_residual).max(axis=0)
            work.damping /= 10.0
        else:
            np.copyto(work.poses, trial, where=better)
            np.copyto(work.residual, trial_residual, where=better)
            np.copyto(work.cost, trial_cost, where=better)
            np.copyto(work.largest, np.abs(trial_residual).max(axis=0), where=better)
            work.damping = np.where(better, work.damping / 10.0, np.maximum(work.damping * 10.0, 1e-6))
        work.damping[work.damping < 1e-9] = 0.0
        work.accepted_steps += better
        checked = better & (work.accepted_steps % _STALL_STEPS == 0)
        work.creeping |= checked & (work.cost > (1.0 - _STALL_GAIN) * work.window_cost) & (work.largest > tolerance)
        np.copyto(work.window_cost, work.cost, where=checked)
        limited = ~within & ((work.damping >= _MAX_DAMPING) | (work.creeping & (not least_squares)))
        stagnant = np.zeros_like(within)
        if give_up is not None:
            # a rejected step far from the lengths: the damping that follows takes several iterations to
            # find a step that lowers the cost, and Newton's convergence is lost with it
            stagnant = ~better & ~within & ~limited & (work.largest > _GIVE_UP_FLOOR * tolerance)
            if done % give_up == 0:
                stagnant |= ~within & ~limited & (work.largest > 0.5 * work.checked_largest) & (
                    work.largest > _GIVE_UP_FLOOR * tolerance)
                work.checked_largest = work.largest.copy()
        # a pose this step took within the tolerance is polished next with the factors of this step, and
        # one it took near enough goes on with them (see above); one that has none (solved by LAPACK) and
        # is at rounding level already has converged without a polish
        if factors is None:
            # LAPACK's steps (a small batch, or damping): no chord step follows (work.chord stays all
            # False), and a pose at rounding level (never in a small batch) has converged without the polish
            converged = within | (better & (work.largest <= rounding))
            leaving = converged | stationary | limited | stagnant
            lost = None
        else:
            arrived = better & ~within & (work.largest <= tolerance)
            near = better & ~within & (work.largest <= _CHORD_START * tolerance) & (
                work.largest <= _CHORD_GAIN * previous)
            factored = (arrived | near) & factors.valid
            converged = within | (arrived & (work.largest <= rounding) & ~factored)
            leaving = converged | stationary | limited | stagnant
            # a batch that mixes chord and Newton steps copies its arrays apart, which costs more than the
            # chord steps save unless most take them: the poses near (not within) go on by Newton steps then
            if 2 * np.count_nonzero(factored & ~leaving) < np.count_nonzero(~leaving):
                factored &= arrived
            # a chord step that failed leaves its pose without the Jacobian there: formed again below
            lost = chord & ~better & ~leaving
            work.chord = factored & ~leaving
            work.factors = factors if work.chord.any() else None
        # the Jacobian at the accepted poses that go on (not by chord steps), and at the unsolved that
        # stop (for the singular test); formed for all at once when most need it (a rejected step keeps
        # the Jacobian it had)
        formed = better & (~leaving | ~converged) & ~work.chord
        if 2 * np.count_nonzero(formed) > formed.size:
            jacobian = equations.jacobian(trial_parts)
            if not better.all():
                np.copyto(jacobian, work.jacobian, where=~better)
            work.jacobian = jacobian
        elif formed.any():
            work.jacobian[..., formed] = equations.jacobian(trial_parts, np.flatnonzero(formed))
        if lost is not None and lost.any():
            lost = np.flatnonzero(lost)
            work.jacobian[..., lost] = equations.jacobian(equations.residuals(
                _columns(work.poses, lost), _columns(work.targets, lost))[1])
        if leaving.any():
            gone = work.index[leaving]
            poses[:, gone], largest[gone], iterations[gone] = work.poses[:, leaving], work.largest[leaving], done
            status[gone] = np.where(converged[leaving], FKStatus.CONVERGED,
                                    np.where(stagnant[leaving], FKStatus.ITERATION_LIMIT, FKStatus.UNREACHABLE))
            if on_solved is not None and converged.any():
                on_solved(work.index[converged], work.poses[:, converged])
            unsolved = leaving & ~converged & ~stagnant
            if unsolved.any():
                singular = work.index[unsolved][_singular(work.jacobian[..., unsolved])]
                status[singular], poses[:, singular] = FKStatus.SINGULAR, np.nan
            work.keep(~leaving)
    left = work.index
    poses[:, left], largest[left], iterations[left] = work.poses, work.largest, max_iterations
    # a pose whose last allowed step brought it within the tolerance has converged too; a creeping pose
    # goes on towards its least-squares pose while iterations are left: it is unreachable
    status[left] = np.where(work.largest <= tolerance, FKStatus.CONVERGED,
                            np.where(work.creeping, FKStatus.UNREACHABLE, FKStatus.ITERATION_LIMIT))
    unsolved = status[left] != FKStatus.CONVERGED
    singular = np.concatenate([left[unsolved][_singular(work.jacobian[..., unsolved])],
                               stuck[_singular(stuck_jacobian)]])
    status[singular], poses[:, singular] = FKStatus.SINGULAR, np.nan
    return poses, status, largest, iterations


#: Poses solved together: the arrays of a block stay in the processor's cache (measured 25% faster at
#: 24,100 poses than all at once).
FK_BLOCK = 4096


def _solve_blocks(equations: _LegEquations, targets: np.ndarray, poses: np.ndarray, tolerance: float,
                  max_iterations: int, least_squares: bool, progress: Progress | None = None, on_solved=None,
                  give_up: int | None = None):
    """:func:`_solve_batch` over blocks of :data:`FK_BLOCK` poses, results joined; ``progress`` is told
    the poses solved after each block, ``on_solved`` the indices (over all blocks) and ``give_up`` as in
    :func:`_solve_batch`."""
    count = poses.shape[1]
    if count <= FK_BLOCK:
        return _solve_batch(equations, targets, poses, tolerance, max_iterations, least_squares, on_solved, give_up)
    blocks = []
    for first in range(0, count, FK_BLOCK):
        report = None if on_solved is None else (
            lambda index, solved, first=first: on_solved(index + first, solved))
        blocks.append(_solve_batch(equations, targets[:, first:first + FK_BLOCK], poses[:, first:first + FK_BLOCK],
                                   tolerance, max_iterations, least_squares, report, give_up))
        if progress is not None:
            progress.set(min(first + FK_BLOCK, count))
    return tuple(np.concatenate(parts, axis=-1) for parts in zip(*blocks, strict=True))


#: glibc hands the top of its heap back to the system whenever more than twice the largest block it has
#: mapped and freed again lies free there; FK of a large batch allocates and frees some MB of arrays an
#: iteration, which then fault in again page by page (24,100 poses: ~26 MB, ~14 ms of system time a
#: call, a fifth of its time). Freeing one mapped block of this many bytes raises that threshold for the
#: rest of the process (glibc's dynamic mmap and trim thresholds, mallopt(3)); elsewhere it costs a map.
_HEAP_BLOCK = 16 * 2**20


@functools.cache
def _keep_heap() -> None:
    """Allocate and free one :data:`_HEAP_BLOCK` array, once a process (the block is never touched)."""
    np.empty(_HEAP_BLOCK // 8)


def fitted_start(geometry: Geometry, readings, candidates=None) -> np.ndarray:
    """Start poses for forward kinematics that fit the leg lengths, not the zero pose blindly.

    Per pose, the one of these that meets the six leg lengths best (least sum of squared errors):

    * the zero pose;
    * the platform moved straight along z, unrotated, to the height that best fits the lengths: the
      mean of the heights at which each leg alone fits (``|m_i - f_i + z e_z| = L_i``), refined by a
      few Gauss-Newton passes on z. The legs alone cannot tell this height from its mirror image
      through the base plane, so the side is chosen physically: the side of the base where a pose's
      candidate (a tracker's reading) has the platform joints, where there is one; otherwise above the
      base (+z, where a platform normally is), unless the zero pose clearly hangs the platform below
      (:data:`_HANGING_SLOPE`). A zero pose in or a few mm either side of the base plane (singular,
      on a robot that works hundreds of millimetres up) therefore starts above;
    * ``candidates``, e.g. the poses a pose tracker read, where given.

    Parameters
    ----------
    geometry : Geometry
    readings : array_like, shape (n, 6)
        Encoder readings, encoder units.
    candidates : array_like, shape (n, 6), optional
        Other start poses; rows with a NaN are left out.

    Returns
    -------
    numpy.ndarray, shape (n, 6)

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> np.round(fitted_start(g, encoder_readings(g, [0.0, 0.0, 12.0, 0.0, 0.0, 0.0])), 6)
    array([[ 0.,  0., 12.,  0.,  0.,  0.]])
    """
    readings = np.atleast_2d(np.asarray(readings, dtype=float))
    targets = geometry.offsets + geometry.encoder_scale * readings  # (n, 6)
    count = len(targets)
    legs = geometry.platform_joints - geometry.base_joints
    radial, rise = np.sum(legs[:, :2] ** 2, axis=1), legs[:, 2]
    hanging = np.mean(rise) < -_HANGING_SLOPE * np.mean(np.linalg.norm(legs, axis=1))
    side = np.full(count, -1.0 if hanging else 1.0)
    options = [np.zeros((count, 6)), np.zeros((count, 6))]
    if candidates is not None:
        given = np.broadcast_to(np.asarray(candidates, dtype=float), (count, 6))
        known = np.all(np.isfinite(given), axis=1)
        options.append(np.where(known[:, None], given, 0.0))
        # the height of the platform joints' centroid over the base joints' at each candidate
        above = (given[known, :3] + rotation_matrix(given[known, 3:]) @ geometry.platform_joints.mean(axis=0)
                 - geometry.base_joints.mean(axis=0))[:, 2]
        side[known] = np.where(above >= 0, 1.0, -1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        heights = np.mean(side[:, None] * np.sqrt(np.maximum(targets**2 - radial, 0.0)) - rise, axis=1)

        def height_errors(height):
            lengths = np.sqrt(radial + (rise + height[:, None]) ** 2)
            return lengths - targets, (rise + height[:, None]) / lengths

        for _ in range(_HEIGHT_PASSES):
            errors, slopes = height_errors(heights)
            heights = heights - np.sum(errors * slopes, axis=1) / np.maximum(np.sum(slopes**2, axis=1), 1e-12)
    options[1][:, 2] = np.where(np.isfinite(heights), heights, 0.0)
    equations = _LegEquations(geometry)
    costs = [np.sum(equations.residuals(np.ascontiguousarray(option.T), targets.T)[0] ** 2, axis=0)
             for option in options]
    best = np.argmin(np.where(np.isfinite(costs), costs, np.inf), axis=0)
    return np.stack(options)[best, np.arange(count)]


def forward_kinematics(geometry: Geometry, readings, initial=None, *, sequence: bool = False,
                       tolerance: float | None = None, max_iterations: int = 50,
                       least_squares: bool = True, retry_if=None, on_solved=None,
                       give_up: int | None = None) -> FKResult:
    """Forward kinematics (Fig. 2): platform poses from encoder readings, all poses at once.

    Parameters
    ----------
    geometry : Geometry
    readings : array_like, shape (n, 6) or (6,)
        Encoder readings ``l_i`` in encoder units.
    initial : array_like, shape (6,) or (n, 6), optional
        Starting pose(s); a row with a NaN starts at its :func:`fitted_start`. When omitted, every pose
        starts at the fitted start of the median readings (the leg lengths decide where the platform
        is, not the zero pose blindly: a robot whose zero pose is singular is solved too), and a pose
        that fails from there is retried from its own fitted start.
    sequence : bool
        Treat the poses as a motion sequence: a pose that fails from ``initial`` is retried from the
        solution of the nearest earlier pose that converged (repeated while that helps).
    tolerance : float, optional
        Largest accepted leg-length error, length units. Default ``1e-10 * geometry.size``; a
        pose within it takes one more Newton (or, in a large batch, chord) step, so the returned error
        is usually at rounding level.
    max_iterations : int
        Newton iterations per attempt.
    least_squares : bool
        Take a pose found unreachable (its cost creeping down, see :data:`_STALL_STEPS`) on towards its
        least-squares pose while iterations are left (default), or stop it where it was found so: far
        cheaper when the geometry is far off, for a caller that uses the converged poses only.
    retry_if : callable, optional
        With ``sequence``: called with the :class:`FKResult` of the first attempt when some pose failed
        that an earlier one could restart; the retries are made only when it returns True (a caller
        that can already tell the result is of no use, e.g. by a bound on what the poses solved cost,
        saves them). The retries only add converged poses.
    on_solved : callable, optional
        Called as ``on_solved(rows, poses)`` while the first attempt runs, each time some poses converge
        (rows (m,) of ``readings``, their final poses (m, 6)); the poses that converge on the last
        iteration are not reported. A caller that can tell from these that the result is of no use
        raises an exception of its own, which stops the solve and propagates.
    give_up : int, optional
        Stop a pose whose step fails to lower its cost, or whose largest leg error has not been halved
        over the last ``give_up`` iterations (checked every ``give_up`` iterations), while above
        ``1000 * tolerance``: its status is then ITERATION_LIMIT with fewer than ``max_iterations``
        iterations (a pose that reaches the limit has exactly that many). Some such poses would still
        converge (after the damping that a failed step raises has found a step that lowers the cost);
        for a caller that can tell when the poses given up do not matter (the paper method's trial
        steps). Default: none.

    Returns
    -------
    FKResult
        Per-pose solution and status; the method never raises for a pose it cannot solve.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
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
    if max_iterations < 1:
        raise UsageError(f"max_iterations: expected >= 1, got {max_iterations}")
    if give_up is not None and give_up < 1:
        raise UsageError(f"give_up: expected >= 1 iterations, got {give_up}")
    equations = _LegEquations(geometry)
    tolerance = 1e-10 * equations.size if tolerance is None else float(tolerance)
    if not tolerance > 0:
        raise UsageError(f"tolerance: expected a positive length, got {tolerance}")
    # one start for all poses when none is given: the fitted start of the median readings (all poses
    # then share their first Newton step); a pose that fails from it is retried from its own
    fitted = initial is None
    if fitted:
        start = np.repeat(fitted_start(geometry, np.median(readings, axis=0)).T, count, axis=1)  # (6, n)
    else:
        initial = np.broadcast_to(np.asarray(initial, dtype=float), (count, 6))
        unknown = ~np.all(np.isfinite(initial), axis=1)
        start = initial.copy()
        if np.any(unknown):
            start[unknown] = fitted_start(geometry, readings[unknown])
        start = np.ascontiguousarray(start.T)
    if count >= BATCHED_SOLVE:
        _keep_heap()
    # poses last from the start: on (n, 6) arrays each operation runs n loops over 6 numbers
    targets = geometry.offsets[:, None] + geometry.encoder_scale[:, None] * np.ascontiguousarray(readings.T)
    with Progress("forward kinematics", count, "poses") as progress:
        report = None if on_solved is None else (
            lambda rows, solved: on_solved(rows, np.concatenate([solved[:3], wrap_angles(solved[3:])]).T))
        poses, status, residuals, iterations = _solve_blocks(equations, targets, start, tolerance, max_iterations,
                                                             least_squares, progress, report, give_up)
    failed = np.flatnonzero(status != FKStatus.CONVERGED)
    if fitted and failed.size:
        own = np.ascontiguousarray(fitted_start(geometry, readings[failed]).T)
        new = _solve_blocks(equations, targets[:, failed], own, tolerance, max_iterations, least_squares,
                            give_up=give_up)
        improved = (new[1] == FKStatus.CONVERGED) | (new[2] < residuals[failed])
        chosen = failed[improved]
        poses[:, chosen], status[chosen] = new[0][:, improved], new[1][improved]
        residuals[chosen] = new[2][improved]
        iterations[chosen] += new[3][improved]
    first = True
    while sequence:
        failed = np.flatnonzero(status != FKStatus.CONVERGED)
        good = np.flatnonzero(status == FKStatus.CONVERGED)
        if failed.size == 0 or good.size == 0:
            break
        earlier = np.searchsorted(good, failed) - 1
        retry = failed[earlier >= 0]
        if retry.size == 0:
            break
        if first and retry_if is not None and not retry_if(
                _result(poses.copy(), status.copy(), residuals.copy(), iterations.copy())):
            break
        first = False
        new = _solve_blocks(equations, targets[:, retry], poses[:, good[earlier[earlier >= 0]]], tolerance,
                            max_iterations, least_squares, give_up=give_up)
        improved = new[1] == FKStatus.CONVERGED
        if not np.any(improved):
            break
        chosen = retry[improved]
        poses[:, chosen], status[chosen] = new[0][:, improved], new[1][improved]
        residuals[chosen] = new[2][improved]
        iterations[chosen] += new[3][improved]
    return _result(poses, status, residuals, iterations)


def _result(poses: np.ndarray, status: np.ndarray, residuals: np.ndarray, iterations: np.ndarray) -> FKResult:
    """The FKResult of :func:`_solve_blocks` arrays, poses (6, n) wrapped in place."""
    # Newton may turn the platform by whole turns on the way (far from the start, unreachable readings);
    # wrap_angles leaves the angles in range as they are, so only the others are passed (it takes ~50 ns
    # an angle)
    angles = poses[3:]
    outside = np.flatnonzero(~np.all((angles > -np.pi) & (angles <= np.pi), axis=0))
    if outside.size:
        angles[:, outside] = wrap_angles(angles[:, outside])
    return FKResult(poses=np.ascontiguousarray(poses.T), status=status, residuals=residuals, iterations=iterations)
