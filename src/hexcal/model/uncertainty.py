"""Rank, unidentifiable directions and covariance from the reduced information matrix.

Parameters come in mixed units (lengths, dimensionless scales, radians), so every decision is taken on
the information matrix scaled to unit diagonal, ``Hs = D^{-1/2} H D^{-1/2}``: its eigenvalues are
unit-free. A direction is unidentifiable when its eigenvalue is below ``RANK_TOLERANCE`` times the
largest: the data then constrain it more than ten orders of magnitude less than the best one (a
singular value ratio of 1e-6 to 1e-7 in the weighted Jacobian).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Spectrum", "covariance", "covariance_factor", "spectrum"]

RANK_TOLERANCE = 1e-12


@dataclass(frozen=True)
class Spectrum:
    """Eigen-decomposition of the scaled information matrix.

    Attributes
    ----------
    scale : numpy.ndarray, shape (c,)
        ``sqrt(diag(H))`` (floored), the unit of each scaled coordinate.
    values : numpy.ndarray, shape (c,)
        Eigenvalues of the scaled matrix, descending.
    vectors : numpy.ndarray, shape (c, c)
        Matching eigenvectors (columns), scaled coordinates.
    rank : int
    """

    scale: np.ndarray
    values: np.ndarray
    vectors: np.ndarray
    rank: int

    @property
    def null_directions(self) -> np.ndarray:
        """Unidentifiable directions in parameter units, unit-normalised columns (c, c - rank)."""
        directions = self.vectors[:, self.rank:] / self.scale[:, None]
        return directions / np.linalg.norm(directions, axis=0, keepdims=True)

    def solve(self, gradient: np.ndarray, damping: float = 0.0) -> np.ndarray:
        """The minimum-norm solution of ``(H + damping D) x = -gradient`` on the identifiable subspace."""
        kept = self.vectors[:, :self.rank]
        scaled = -(kept @ ((kept.T @ (gradient / self.scale)) / (self.values[:self.rank] + damping)))
        return scaled / self.scale

    def scaled(self, factor: float) -> Spectrum:
        """The spectrum of ``factor**2 H`` (every row weight multiplied by ``factor``): only the scale changes.

        Exact where a new decomposition would differ in rounding, amplified along the ill-conditioned
        directions.
        """
        return Spectrum(scale=self.scale * factor, values=self.values, vectors=self.vectors, rank=self.rank)

    @property
    def condition(self) -> float:
        """Ratio of the largest to the smallest kept singular value of the scaled weighted Jacobian."""
        return float(np.sqrt(self.values[0] / self.values[self.rank - 1])) if self.rank else np.inf


def spectrum(information: np.ndarray, tolerance: float = RANK_TOLERANCE) -> Spectrum:
    """Scaled eigen-decomposition and numerical rank of an information matrix (c, c)."""
    diagonal = np.clip(np.diag(information), 0.0, None)
    # the floor must stay a normal number: tiny * 1e-30 underflows to 0, and an all-zero matrix
    # (nothing the data can see) then gave 0 / 0 and a LinAlgError in eigh
    floor = max(float(diagonal.max(initial=0.0)) * 1e-30, np.finfo(float).tiny)
    scale = np.sqrt(np.maximum(diagonal, floor))
    scaled = information / scale[:, None] / scale[None, :]
    values, vectors = np.linalg.eigh(0.5 * (scaled + scaled.T))
    values, vectors = values[::-1], vectors[:, ::-1]
    largest = max(float(values[0]), 0.0) if values.size else 0.0
    rank = int(np.sum(values > tolerance * largest)) if largest > 0 else 0
    # a parameter no reading depends on (e.g. the points of a sensor without readings) has an exactly
    # zero row and column: its component in every kept eigenvector is zero, and the rounding noise
    # eigh leaves there, divided by the floored scale, gave steps of kilometres
    vectors[diagonal < floor, :rank] = 0.0
    return Spectrum(scale=scale, values=values, vectors=vectors, rank=rank)


def covariance(information_spectrum: Spectrum) -> np.ndarray:
    """Pseudo-inverse of the information matrix on its identifiable subspace, parameter units (c, c).

    Along unidentifiable directions the variance is reported as zero by this matrix; callers must
    say that those directions are not determined (see :attr:`Spectrum.null_directions`).
    """
    kept = information_spectrum.vectors[:, :information_spectrum.rank]
    scaled = kept @ (kept.T / information_spectrum.values[:information_spectrum.rank, None])
    return scaled / information_spectrum.scale[:, None] / information_spectrum.scale[None, :]


def covariance_factor(information_spectrum: Spectrum) -> np.ndarray:
    """``L`` with ``L L^T`` the :func:`covariance`, parameter units, shape (c, rank).

    For products with the covariance over many poses: ``P_k L`` per pose, then sums of squares, in
    place of ``P_k H^+ P_k^T``.
    """
    rank = information_spectrum.rank
    kept = information_spectrum.vectors[:, :rank] / np.sqrt(information_spectrum.values[:rank])
    return kept / information_spectrum.scale[:, None]


def describe_direction(direction: np.ndarray, names, count: int = 6, threshold: float = 0.1) -> list[dict]:
    """The dominant parameters of one direction: ``[{"parameter": name, "coefficient": c}, ...]``."""
    order = np.argsort(-np.abs(direction))
    largest = abs(direction[order[0]])
    entries = []
    for index in order[:count]:
        if abs(direction[index]) < threshold * largest:
            break
        entries.append({"parameter": names[index], "coefficient": round(float(direction[index]), 4)})
    return entries
