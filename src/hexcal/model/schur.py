"""Eliminating the poses: the Schur complement of the errors-in-variables normal equations.

With the poses ``q_k`` unknown beside the parameters ``p``, the weighted residuals of pose ``k`` are
``r_k(q_k, p)`` with Jacobians ``A_k = dr_k/dq_k`` (m x 6) and ``P_k = dr_k/dp`` (m x c). Each pose
couples only to itself, so the Gauss-Newton normal equations have the arrow shape

    [ U    W_1 ... W_n ] [dp  ]     [ g_p ]          U   = sum_k P_k^T P_k,   g_p = sum_k P_k^T r_k
    [ W_1^T V_1        ] [dq_1]  = -[ g_1 ]          W_k = P_k^T A_k,         V_k = A_k^T A_k
    [  ...       ...   ] [ ...]     [ ... ]          g_k = A_k^T r_k
    [ W_n^T        V_n ] [dq_n]     [ g_n ]

and eliminating every ``dq_k = -V_k^{-1} (g_k + W_k^T dp)`` leaves a system of the size of ``p``:

    H dp = -b,    H = U - sum_k W_k V_k^{-1} W_k^T,    b = g_p - sum_k W_k V_k^{-1} g_k.

``H`` is also the Fisher information of ``p`` with the poses as nuisance parameters: its inverse is
the covariance of the errors-in-variables estimate. The cost is linear in the number of poses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .evaluation import ParameterJacobian

__all__ = ["ReducedSystem", "block_normals", "reduce_poses"]


@dataclass(frozen=True)
class ReducedSystem:
    """The normal equations with the poses eliminated.

    Attributes
    ----------
    information : numpy.ndarray, shape (c, c)
        ``H``.
    gradient : numpy.ndarray, shape (c,)
        ``b`` (zero vector when no residuals were given).
    inverse_factor : numpy.ndarray, shape (n, 6, 6)
        ``F_k`` with ``F_k F_k^T = V_k^{-1}``.
    whitened_pose_jacobian : numpy.ndarray, shape (n, m, 6)
        ``A_k F_k``: orthonormal columns spanning the residual changes the pose can make.
    residuals : numpy.ndarray, shape (n, m)
        The weighted ``r_k``.
    parameter_jacobian : ParameterJacobian
        The weighted ``P_k``.
    """

    information: np.ndarray
    gradient: np.ndarray
    inverse_factor: np.ndarray
    whitened_pose_jacobian: np.ndarray
    residuals: np.ndarray
    parameter_jacobian: ParameterJacobian

    def with_residuals(self, residuals: np.ndarray) -> ReducedSystem:
        """The same system for other weighted residuals ``r_k`` (n, m): only ``b`` (and the pose steps) change."""
        return replace(self, gradient=_projected_gradient(self.parameter_jacobian, self.whitened_pose_jacobian,
                                                          residuals), residuals=residuals)

    def pose_steps(self, parameter_step: np.ndarray, residual_change: np.ndarray | None = None) -> np.ndarray:
        """``dq_k = -V_k^{-1} (g_k + W_k^T dp) = -F_k (A_k F_k)^T (r_k + P_k dp)`` per pose, shape (n, 6).

        ``residual_change``: ``P_k dp`` (n, m) when the caller has it already.
        """
        if residual_change is None:
            residual_change = self.parameter_jacobian.apply(parameter_step)
        target = self.residuals + residual_change
        whitened = np.einsum("nmi,nm->ni", self.whitened_pose_jacobian, target)
        return -np.einsum("nij,nj->ni", self.inverse_factor, whitened)


def reduce_poses(pose_jacobian: np.ndarray, parameter_jacobian: ParameterJacobian | np.ndarray,
                 residuals: np.ndarray | None = None, regularization: float = 1e-14,
                 information: bool = True) -> ReducedSystem:
    """Eliminate the poses from weighted Gauss-Newton normal equations.

    Parameters
    ----------
    pose_jacobian : numpy.ndarray, shape (n, m, 6)
        ``A_k``, rows already weighted (divided by their sigma; zero for missing readings).
    parameter_jacobian : ParameterJacobian or numpy.ndarray of shape (n, m, c)
        ``P_k``, weighted the same way.
    residuals : numpy.ndarray, shape (n, m), optional
        Weighted residuals ``r_k``.
    regularization : float
        Each ``V_k``'s diagonal is multiplied by ``1 + regularization``, so that a pose at a
        singularity (or a degenerate start) still gives a finite step; small enough not to blur
        the exact null directions of the frames.
    information : bool
        False: the pose factors alone, ``H`` left None (for a caller that has it already; ``H`` is
        most of the cost).

    Returns
    -------
    ReducedSystem

    Notes
    -----
    With ``F_k F_k^T = V_k^{-1}`` and ``Y_k = A_k F_k``, the pose block's share of the Schur complement
    is ``W_k V_k^{-1} W_k^T = (Y_k^T P_k)^T (Y_k^T P_k)``, and ``b = sum_k P_k^T (r_k - Y_k Y_k^T r_k)``:
    the parameters see the residuals with the part a pose can absorb projected out. ``Y_k^T P_k`` is
    a (6, m) matrix times the entries of ``P_k`` (:meth:`ParameterJacobian.left_gram`), so the cost is
    linear in the poses and in the entries, not in ``m`` times the parameters.
    """
    if isinstance(parameter_jacobian, np.ndarray):
        parameter_jacobian = ParameterJacobian.from_dense(parameter_jacobian)
    count, rows, _ = parameter_jacobian.shape
    normal_poses = block_normals(pose_jacobian)  # V_k
    diagonal = normal_poses.reshape(count, 36)[:, ::7]  # a view of the six diagonals
    diagonal += regularization * diagonal + np.finfo(float).tiny
    gradient = None
    if residuals is None:  # b is zero: nothing to project
        residuals, gradient = np.zeros((count, rows)), np.zeros(parameter_jacobian.shape[2])
    factor = _inverse_factor(normal_poses)
    whitened = pose_jacobian @ factor  # Y_k
    schur = None
    if information:
        schur = parameter_jacobian.normal() - parameter_jacobian.left_gram(np.swapaxes(whitened, 1, 2))
        schur = 0.5 * (schur + schur.T)
    if gradient is None:
        gradient = _projected_gradient(parameter_jacobian, whitened, residuals)
    return ReducedSystem(information=schur, gradient=gradient, inverse_factor=factor,
                         whitened_pose_jacobian=whitened, residuals=residuals, parameter_jacobian=parameter_jacobian)


def _projected_gradient(parameter_jacobian: ParameterJacobian, whitened: np.ndarray, residuals: np.ndarray):
    """``b = sum_k P_k^T (r_k - Y_k Y_k^T r_k)``, shape (c,): the residuals a pose cannot absorb, seen by ``p``."""
    absorbed = np.einsum("nmi,ni->nm", whitened, np.einsum("nmi,nm->ni", whitened, residuals))
    return parameter_jacobian.transpose_apply(residuals - absorbed)


def block_normals(jacobian: np.ndarray) -> np.ndarray:
    """``J_k^T J_k`` for every block of ``jacobian`` (n, m, q), shape (n, q, q).

    The transposes are made contiguous first: numpy's batched matmul of a strided view is
    several times slower than the copy and the product together.
    """
    return np.ascontiguousarray(np.swapaxes(jacobian, 1, 2)) @ jacobian


def _inverse_factor(normal_poses: np.ndarray) -> np.ndarray:
    """``F_k`` with ``F_k F_k^T = V_k^{-1}`` for every block, shape (n, 6, 6).

    ``F_k = L_k^{-T}`` from the Cholesky factor ``V_k = L_k L_k^T`` (:func:`_cholesky_inverses`). When a
    block is so near singular that rounding makes it indefinite, every block takes ``U_k diag(lambda^-1/2)``
    from its eigen-decomposition instead, the directions of non-positive eigenvalues left out (a
    pseudo-inverse: the pose is not moved along a direction the readings cannot see).
    """
    inverses = _cholesky_inverses(normal_poses)
    if inverses is not None:
        # contiguous: the batched products with F that follow are several times slower on a strided view
        return np.ascontiguousarray(np.moveaxis(np.swapaxes(inverses, 0, 1), -1, 0))
    values, vectors = np.linalg.eigh(normal_poses)
    with np.errstate(divide="ignore"):
        scales = np.where(values > 0, 1.0 / np.sqrt(np.where(values > 0, values, 1.0)), 0.0)
    return vectors * scales[:, None, :]


def _cholesky_inverses(matrices: np.ndarray) -> np.ndarray | None:
    """``L_k^{-1}`` of the Cholesky factors ``L_k L_k^T = V_k`` of symmetric blocks (n, s, s), as (s, s, n).

    Vectorised over the blocks: each factor and inverse entry is one operation on ``n`` numbers, in a
    layout where each entry is contiguous over the blocks. For thousands of 6 x 6 blocks this is three
    times faster than ``numpy.linalg.cholesky`` (one LAPACK call per block) followed by the inversion.
    None when a pivot is not positive (a block indefinite, or NaN), as where ``numpy.linalg.cholesky``
    raises.
    """
    size, count = matrices.shape[-1], len(matrices)
    # (s, s, n), column by column: columns[j, i] is V_ij (i >= j; the rest is never read), overwritten by L_ij.
    # Column-major, so that the part of a column each operation takes is one contiguous (s - j, n) block,
    # which numpy runs as one loop (a strided one as s - j loops; the inverse's rows below are contiguous too)
    columns = np.empty((size, size, count))
    for j in range(size):
        columns[j, j:] = matrices[:, j:, j].T
    reciprocal = np.empty((size, count))  # 1 / L_jj
    scratch = np.empty((size, count))  # the products, written in place of a new temporary each
    for j in range(size):  # column j of L: (V_ij - sum_k<j L_ik L_jk) / L_jj, i >= j, one operation per k
        column = columns[j, j:]
        for k in range(j):
            column -= np.multiply(columns[k, j:], columns[k, j], out=scratch[j:])
        if not np.all(column[0] > 0):
            return None
        np.sqrt(column[0], out=column[0])
        np.divide(1.0, column[0], out=reciprocal[j])
        column[1:] *= reciprocal[j]
    inverse = np.zeros_like(columns)  # row i of L^-1: -(sum_k<i L_ik (L^-1)_k,:i) / L_ii, one operation per k
    for i in range(size):
        row = inverse[i, :i]
        for k in range(i):
            row -= np.multiply(columns[k, i], inverse[k, :i], out=scratch[:i])
        row *= reciprocal[i]
        inverse[i, i] = reciprocal[i]
    return inverse
