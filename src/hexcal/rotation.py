"""The pose convention: pose vectors, rotation matrices and their derivatives.

A pose is ``q = (x, y, z, alpha, beta, gamma)``: the position ``h`` of the platform frame's origin in
the base frame and the orientation ``R = Ry(beta) @ Rx(alpha) @ Rz(gamma)`` (rotate about Z by gamma
first, then about X by alpha, then about Y by beta, all about fixed axes). This is
``scipy.spatial.transform.Rotation.from_euler("zxy", [gamma, alpha, beta])``. Angles are radians here;
files and the command line use degrees.

Everything is batched: angles of shape ``(..., 3)`` ordered ``(alpha, beta, gamma)`` give matrices of
shape ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "angles_from_matrix",
    "compose_poses",
    "invert_poses",
    "rotation_derivatives",
    "rotation_matrix",
    "split_pose",
]


def _elementary(angles: np.ndarray):
    """Rotations about X, Y, Z by alpha, beta, gamma and their derivatives, each ``(..., 3, 3)``."""
    angles = np.asarray(angles, dtype=float)
    alpha, beta, gamma = angles[..., 0], angles[..., 1], angles[..., 2]
    shape = angles.shape[:-1] + (3, 3)
    ca, sa = np.cos(alpha), np.sin(alpha)
    cb, sb = np.cos(beta), np.sin(beta)
    cg, sg = np.cos(gamma), np.sin(gamma)
    zero, one = np.zeros_like(alpha), np.ones_like(alpha)

    def matrix(*rows):
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2).reshape(shape)

    rx = matrix((one, zero, zero), (zero, ca, -sa), (zero, sa, ca))
    ry = matrix((cb, zero, sb), (zero, one, zero), (-sb, zero, cb))
    rz = matrix((cg, -sg, zero), (sg, cg, zero), (zero, zero, one))
    drx = matrix((zero, zero, zero), (zero, -sa, -ca), (zero, ca, -sa))
    dry = matrix((-sb, zero, cb), (zero, zero, zero), (-cb, zero, -sb))
    drz = matrix((-sg, -cg, zero), (cg, -sg, zero), (zero, zero, zero))
    return rx, ry, rz, drx, dry, drz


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
    rx, ry, rz, *_ = _elementary(angles)
    return ry @ rx @ rz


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
    rx, ry, rz, drx, dry, drz = _elementary(angles)
    rotation = ry @ rx @ rz
    derivatives = np.stack([ry @ drx @ rz, dry @ rx @ rz, ry @ rx @ drz], axis=-3)
    return rotation, derivatives


def angles_from_matrix(rotation) -> np.ndarray:
    """Inverse of :func:`rotation_matrix`: angles ``(alpha, beta, gamma)`` in radians, shape (..., 3).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(angles_from_matrix(rotation_matrix([0.1, -0.2, 0.3])), 12)
    array([ 0.1, -0.2,  0.3])
    """
    rotation = np.asarray(rotation, dtype=float)
    zxy = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_euler("zxy")
    return zxy[:, [1, 2, 0]].reshape(rotation.shape[:-2] + (3,))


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
