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

from dataclasses import dataclass

import numpy as np

__all__ = ["ReducedSystem", "reduce_poses"]


@dataclass(frozen=True)
class ReducedSystem:
    """The normal equations with the poses eliminated.

    Attributes
    ----------
    information : numpy.ndarray, shape (c, c)
        ``H``.
    gradient : numpy.ndarray, shape (c,)
        ``b`` (zero vector when no residuals were given).
    pose_gain : numpy.ndarray, shape (n, 6, c)
        ``V_k^{-1} W_k^T``: how each pose follows a parameter step.
    pose_offset : numpy.ndarray, shape (n, 6)
        ``V_k^{-1} g_k``.
    """

    information: np.ndarray
    gradient: np.ndarray
    pose_gain: np.ndarray
    pose_offset: np.ndarray

    def pose_steps(self, parameter_step: np.ndarray) -> np.ndarray:
        """``dq_k = -V_k^{-1} (g_k + W_k^T dp)`` for every pose, shape (n, 6)."""
        return -(self.pose_offset + self.pose_gain @ parameter_step)


def reduce_poses(pose_jacobian: np.ndarray, parameter_jacobian: np.ndarray,
                 residuals: np.ndarray | None = None, regularization: float = 1e-14) -> ReducedSystem:
    """Eliminate the poses from weighted Gauss-Newton normal equations.

    Parameters
    ----------
    pose_jacobian : numpy.ndarray, shape (n, m, 6)
        ``A_k``, rows already weighted (divided by their sigma; zero for missing readings).
    parameter_jacobian : numpy.ndarray, shape (n, m, c)
        ``P_k``, weighted the same way.
    residuals : numpy.ndarray, shape (n, m), optional
        Weighted residuals ``r_k``.
    regularization : float
        Each ``V_k``'s diagonal is multiplied by ``1 + regularization``, so that a pose at a
        singularity (or a degenerate start) still gives a finite step; small enough not to blur
        the exact null directions of the frames.

    Returns
    -------
    ReducedSystem
    """
    count, rows, width = parameter_jacobian.shape
    normal_poses = np.matmul(np.swapaxes(pose_jacobian, 1, 2), pose_jacobian)  # V_k
    diagonal = np.einsum("nii->ni", normal_poses)
    normal_poses[:, np.arange(6), np.arange(6)] += regularization * diagonal + np.finfo(float).tiny
    coupling = np.matmul(np.swapaxes(pose_jacobian, 1, 2), parameter_jacobian)  # W_k^T, (n, 6, c)
    flat = parameter_jacobian.reshape(count * rows, width)
    information = flat.T @ flat
    if residuals is None:
        residuals = np.zeros((count, rows))
        gradient = np.zeros(width)
    else:
        gradient = flat.T @ residuals.reshape(-1)
    pose_gradient = np.einsum("nmi,nm->ni", pose_jacobian, residuals)
    stacked = np.concatenate([coupling, pose_gradient[..., None]], axis=2)
    # explicit inverses: for many 6 x 6 blocks, inv + matmul is several times faster than solve
    solved = np.linalg.inv(normal_poses) @ stacked
    pose_gain, pose_offset = solved[..., :width], solved[..., width]
    information = information - coupling.reshape(count * 6, width).T @ pose_gain.reshape(count * 6, width)
    gradient = gradient - coupling.reshape(count * 6, width).T @ pose_offset.reshape(-1)
    information = 0.5 * (information + information.T)
    return ReducedSystem(information=information, gradient=gradient, pose_gain=pose_gain,
                         pose_offset=pose_offset)
