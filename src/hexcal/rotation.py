"""The pose convention: pose vectors, rotation matrices and their derivatives.

A pose is ``q = (x, y, z, alpha, beta, gamma)``: the position ``h`` of the platform frame's origin in
the base frame and the orientation ``R = Ry(beta) @ Rx(alpha) @ Rz(gamma)`` (rotate about Z by gamma
first, then about X by alpha, then about Y by beta, all about fixed axes). This is
``scipy.spatial.transform.Rotation.from_euler("zxy", [gamma, alpha, beta])``. Angles are radians here;
files and the command line use degrees.

It also holds the generic SO(3) helpers the Jacobians need: the cross-product matrix :func:`skew` and
the inverse right Jacobian :func:`inverse_right_jacobian`.

Everything is batched: angles of shape ``(..., 3)`` ordered ``(alpha, beta, gamma)`` give matrices of
shape ``(..., 3, 3)``.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = [
    "angles_from_matrix",
    "angular_velocity_matrix",
    "compose_poses",
    "inverse_right_jacobian",
    "invert_poses",
    "rotation_derivatives",
    "rotation_matrix",
    "rotation_rows",
    "skew",
    "split_pose",
    "wrap_angles",
]


def _closed_form(angles, derivatives: bool):
    """``R = Ry(beta) Rx(alpha) Rz(gamma)`` multiplied out, and optionally its three derivatives.

    Written element by element: for many small matrices this is several times faster than
    building the elementary rotations and multiplying them.
    """
    angles = np.asarray(angles, dtype=float)
    ca, sa = np.cos(angles[..., 0]), np.sin(angles[..., 0])
    cb, sb = np.cos(angles[..., 1]), np.sin(angles[..., 1])
    cg, sg = np.cos(angles[..., 2]), np.sin(angles[..., 2])
    rotation = np.empty((*angles.shape[:-1], 3, 3))
    _fill_entries(np.moveaxis(rotation.reshape(*angles.shape[:-1], 9), -1, 0), ca, sa, cb, sb, cg, sg)
    if not derivatives:
        return rotation
    sa_sg, sa_cg = sa * sg, sa * cg
    d = np.zeros((*angles.shape[:-1], 3, 3, 3))
    # d/d alpha
    d[..., 0, 0, 0] = sb * ca * sg
    d[..., 0, 0, 1] = sb * ca * cg
    d[..., 0, 0, 2] = -sb * sa
    d[..., 0, 1, 0] = -sa_sg
    d[..., 0, 1, 1] = -sa_cg
    d[..., 0, 1, 2] = -ca
    d[..., 0, 2, 0] = cb * ca * sg
    d[..., 0, 2, 1] = cb * ca * cg
    d[..., 0, 2, 2] = -cb * sa
    # d/d beta: row 0 of R becomes row 2, row 2 becomes minus row 0, row 1 vanishes
    d[..., 1, 0, :] = rotation[..., 2, :]
    d[..., 1, 2, :] = -rotation[..., 0, :]
    # d/d gamma: column 0 of R becomes column 1, column 1 becomes minus column 0
    d[..., 2, :, 0] = rotation[..., :, 1]
    d[..., 2, :, 1] = -rotation[..., :, 0]
    return rotation, d


def _fill_entries(entries: np.ndarray, ca, sa, cb, sb, cg, sg) -> None:
    """Write the nine entries of ``R`` (row by row) into ``entries[0..8]`` from the angles' cosines and sines.

    Each entry is computed in its place (``out=``) with one scratch array for the second products:
    the same operations in the same order as the expressions written out, without their temporaries.
    """
    sa_sg, sa_cg = sa * sg, sa * cg
    product = np.empty_like(sa_sg)
    entries = [entries[k, ...] for k in range(9)]  # arrays (``entries[k]`` of one matrix is a scalar)
    np.add(np.multiply(cb, cg, out=entries[0]), np.multiply(sb, sa_sg, out=product), out=entries[0])
    np.subtract(np.multiply(sb, sa_cg, out=entries[1]), np.multiply(cb, sg, out=product), out=entries[1])
    np.multiply(sb, ca, out=entries[2])
    np.multiply(ca, sg, out=entries[3])
    np.multiply(ca, cg, out=entries[4])
    np.negative(sa, out=entries[5])
    np.subtract(np.multiply(cb, sa_sg, out=entries[6]), np.multiply(sb, cg, out=product), out=entries[6])
    np.add(np.multiply(sb, sg, out=entries[7]), np.multiply(cb, sa_cg, out=product), out=entries[7])
    np.multiply(cb, ca, out=entries[8])


def rotation_rows(angles) -> np.ndarray:
    """Rotation matrices of many poses with the poses last: the layout of batched code over contiguous rows.

    Parameters
    ----------
    angles : array_like, shape (3, n)
        ``alpha``, ``beta``, ``gamma`` rows, radians.

    Returns
    -------
    numpy.ndarray, shape (9, n)
        Row ``3 a + b`` holds ``R[a, b]``: ``rotation_matrix(angles.T).reshape(n, 9).T``, bit for bit.

    Examples
    --------
    >>> import numpy as np
    >>> angles = np.array([[0.1, -0.2], [0.3, 0.0], [0.5, 1.0]])
    >>> bool(np.array_equal(rotation_rows(angles), rotation_matrix(angles.T).reshape(2, 9).T))
    True
    """
    angles = np.asarray(angles, dtype=float)
    rows = np.empty((9, angles.shape[1]))
    # the cosines and sines of all angles in one call each (one loop, not three)
    (ca, cb, cg), (sa, sb, sg) = np.cos(angles), np.sin(angles)
    _fill_entries(rows, ca, sa, cb, sb, cg, sg)
    return rows


def rotation_matrix(angles) -> np.ndarray:
    """Rotation matrices ``R = Ry(beta) Rx(alpha) Rz(gamma)``.

    Parameters
    ----------
    angles : array_like, shape (..., 3)
        ``(alpha, beta, gamma)`` in radians.

    Returns
    -------
    numpy.ndarray, shape (..., 3, 3)
        Maps platform-frame vectors to base-frame vectors.

    Examples
    --------
    >>> import numpy as np
    >>> np.round(rotation_matrix([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 12)
    array([0., 1., 0.])
    """
    return _closed_form(angles, derivatives=False)


def rotation_derivatives(angles) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices and their partial derivatives with respect to the three angles.

    Parameters
    ----------
    angles : array_like, shape (..., 3)
        ``(alpha, beta, gamma)`` in radians.

    Returns
    -------
    rotation : numpy.ndarray, shape (..., 3, 3)
    derivatives : numpy.ndarray, shape (..., 3, 3, 3)
        ``derivatives[..., a, :, :]`` is ``dR / d angle_a`` for ``a`` = alpha, beta, gamma.

    Examples
    --------
    >>> rotation, derivatives = rotation_derivatives([0.1, 0.2, 0.3])
    >>> derivatives.shape
    (3, 3, 3)
    """
    return _closed_form(angles, derivatives=True)


def angular_velocity_matrix(angles) -> np.ndarray:
    """The matrix ``E`` with ``omega = E @ (d alpha, d beta, d gamma)``: base-frame angular velocity.

    From ``R = Ry Rx Rz``: ``omega = beta' e_y + alpha' Ry e_x + gamma' Ry Rx e_z``, and
    ``Ry Rx e_z = R e_z``. A point ``p`` fixed to the platform then moves by
    ``d(R p) = omega x (R p)``, so ``v . d(R p) / d angles = E^T ((R p) x v)``: the angular columns
    of the Jacobians S and B without forming ``dR / d angle``.

    Parameters
    ----------
    angles : array_like, shape (..., 3)
        ``(alpha, beta, gamma)`` in radians.

    Returns
    -------
    numpy.ndarray, shape (..., 3, 3)
        Columns: the angular velocity per unit rate of alpha, beta and gamma.

    Examples
    --------
    >>> import numpy as np
    >>> bool(np.allclose(angular_velocity_matrix([0.0, 0.0, 0.0]), np.eye(3)))  # at zero: the unit axes
    True
    >>> angular_velocity_matrix([np.pi / 2, 0.0, 0.0])[:, 2].round(12) + 0.0  # gamma's axis after alpha = 90 deg
    array([ 0., -1.,  0.])
    """
    angles = np.asarray(angles, dtype=float)
    ca, sa = np.cos(angles[..., 0]), np.sin(angles[..., 0])
    cb, sb = np.cos(angles[..., 1]), np.sin(angles[..., 1])
    matrix = np.zeros((*angles.shape[:-1], 3, 3))
    matrix[..., 0, 0] = cb
    matrix[..., 2, 0] = -sb
    matrix[..., 1, 1] = 1.0
    matrix[..., 0, 2] = sb * ca
    matrix[..., 1, 2] = -sa
    matrix[..., 2, 2] = cb * ca
    return matrix


def angles_from_matrix(rotation) -> np.ndarray:
    """Inverse of :func:`rotation_matrix`: angles ``(alpha, beta, gamma)`` in radians, shape (..., 3).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(angles_from_matrix(rotation_matrix([0.1, -0.2, 0.3])), 12)
    array([ 0.1, -0.2,  0.3])
    """
    from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

    rotation = np.asarray(rotation, dtype=float)
    with warnings.catch_warnings():
        # at beta = +-90 degrees alpha and gamma share one axis; scipy then picks gamma = 0, which is
        # a valid answer, and its "gimbal lock" warning means nothing to the caller
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        zxy = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_euler("zxy")
    return zxy[:, [1, 2, 0]].reshape((*rotation.shape[:-2], 3))


def wrap_angles(angles) -> np.ndarray:
    """Angles (radians, any shape) moved by whole turns into (-pi, pi]: the same rotations.

    Angles already in the range are returned bit for bit (``pi - (pi - a)`` would round them).

    Examples
    --------
    >>> import numpy as np
    >>> np.degrees(wrap_angles(np.radians([930.9, -180.0, 180.0, 10.0]))).round(6)
    array([-149.1,  180. ,  180. ,   10. ])
    """
    angles = np.asarray(angles, dtype=float)
    inside = (angles > -np.pi) & (angles <= np.pi)
    return np.where(inside, angles, np.pi - np.mod(np.pi - angles, 2 * np.pi))


def split_pose(poses) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation of poses.

    Parameters
    ----------
    poses : array_like, shape (..., 6)
        ``(x, y, z, alpha, beta, gamma)``: lengths in the geometry's units, angles in radians.

    Returns
    -------
    position : numpy.ndarray, shape (..., 3)
    rotation : numpy.ndarray, shape (..., 3, 3)
    """
    poses = np.asarray(poses, dtype=float)
    return poses[..., :3], rotation_matrix(poses[..., 3:])


def compose_poses(first, second) -> np.ndarray:
    """The pose of frame C in frame A, given B in A (``first``) and C in B (``second``), shape (..., 6)."""
    position_1, rotation_1 = split_pose(first)
    position_2, rotation_2 = split_pose(second)
    position = position_1 + np.einsum("...ij,...j->...i", rotation_1, position_2)
    return np.concatenate([position, angles_from_matrix(rotation_1 @ rotation_2)], axis=-1)


def invert_poses(poses) -> np.ndarray:
    """The pose of frame A in frame B, given B in A, shape (..., 6)."""
    position, rotation = split_pose(poses)
    rotation_t = np.swapaxes(rotation, -1, -2)
    inverse_position = -np.einsum("...ij,...j->...i", rotation_t, position)
    return np.concatenate([inverse_position, angles_from_matrix(rotation_t)], axis=-1)


def skew(vectors: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]x`` (``[v]x w = v x w``), shape (..., 3, 3)."""
    vectors = np.asarray(vectors, dtype=float)
    matrix = np.zeros((*vectors.shape[:-1], 3, 3))
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    matrix[..., 0, 1], matrix[..., 0, 2] = -z, y
    matrix[..., 1, 0], matrix[..., 1, 2] = z, -x
    matrix[..., 2, 0], matrix[..., 2, 1] = -y, x
    return matrix


def inverse_right_jacobian(rotation_vectors: np.ndarray) -> np.ndarray:
    """The inverse right Jacobian ``J_r^{-1}(phi)`` of SO(3), shape (..., 3, 3).

    It maps a small body-frame rotation onto the change of a rotation vector:
    ``exp(phi) exp(d theta) = exp(phi + J_r^{-1}(phi) d theta)`` to first order.

    Parameters
    ----------
    rotation_vectors : numpy.ndarray, shape (..., 3)
        ``phi`` in radians, ``|phi| < pi``.

    Notes
    -----
    ``J_r^{-1}(phi) = I + [phi]x / 2 + (1 / theta^2 - (1 + cos theta) / (2 theta sin theta)) [phi]x^2``
    with ``theta = |phi|``; the coefficient tends to 1/12 as theta -> 0 (series used below 1e-4 rad).

    Examples
    --------
    >>> import numpy as np
    >>> bool(np.allclose(inverse_right_jacobian(np.zeros(3)), np.eye(3)))
    True
    """
    phi = np.asarray(rotation_vectors, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe))
    coefficient = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, exact)
    matrix = skew(phi)
    return np.eye(3) + 0.5 * matrix + coefficient[..., None, None] * (matrix @ matrix)
