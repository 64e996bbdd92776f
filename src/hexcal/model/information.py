"""The information of the free parameters, poses eliminated, and its covariance in the frame convention.

:func:`reduced_information` is the errors-in-variables information of an evaluation (the 6x6 pose blocks
eliminated, :mod:`hexcal.model.schur`); :func:`convention_information` moves a solution into the frames of
a :class:`~hexcal.model.frames.FrameFix` and gives the covariance there, the held coordinates left out
(or, for the ``"start"`` convention, restricted to the changes its rigid fit allows). A calibration's
result, the identifiability analysis and the pose design all use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Geometry
from ..measurements import Measurements
from .evaluation import Evaluation, column_map, evaluate
from .frames import FrameFix, apply_convention, fit_conditions
from .schur import reduce_poses
from .uncertainty import Spectrum, covariance, spectrum

__all__ = ["ConventionInformation", "convention_information", "information_spectrum", "reduced_information"]


def reduced_information(evaluation: Evaluation, weights: np.ndarray) -> np.ndarray:
    """The errors-in-variables information (poses eliminated) of an evaluation, (c, c).

    ``weights`` (n, m) multiply the rows (``1 / sigma`` where a reading exists, 0 where missing).
    """
    pose_jacobian = evaluation.pose_jacobian * weights[..., None]
    return reduce_poses(pose_jacobian, evaluation.parameters.scaled(weights)).information


def information_spectrum(evaluation: Evaluation, weights: np.ndarray) -> Spectrum:
    """Spectrum of :func:`reduced_information`."""
    return spectrum(reduced_information(evaluation, weights))


@dataclass(frozen=True, eq=False)
class ConventionInformation:
    """The free parameters' information once the frame convention is applied.

    Attributes
    ----------
    geometry : Geometry
        Moved into the convention's frames (unchanged when no frame is free).
    poses : numpy.ndarray, shape (n, 6)
        The poses in those frames.
    held : tuple of str
        Parameters held at zero by the convention (left out of the information).
    frame : str
        How the frames were fixed.
    evaluation : Evaluation
        At ``geometry`` and ``poses``, Jacobian columns of the kept (not held) free parameters.
    undetermined : numpy.ndarray, shape (c_kept, k)
        Directions of the kept parameters that neither the data nor the convention determine
        (normally none: ``k = 0``), unit columns, parameter units.
    covariance : numpy.ndarray, shape (c, c)
        Of all free parameters, parameter units; zero rows and columns for the held ones.
    """

    geometry: Geometry
    poses: np.ndarray
    held: tuple[str, ...]
    frame: str
    evaluation: Evaluation
    undetermined: np.ndarray
    covariance: np.ndarray


def convention_information(start: Geometry, geometry: Geometry, poses: np.ndarray, data: Measurements,
                           free_indices: np.ndarray, weights: np.ndarray, fix: FrameFix,
                           session: np.ndarray | None = None,
                           unmoved: tuple[Evaluation, Spectrum] | None = None,
                           prior_precision: np.ndarray | None = None) -> ConventionInformation:
    """Move ``geometry`` and ``poses`` into the convention of ``fix``; the covariance there.

    ``start`` is the reference of the ``"start"`` convention; ``weights`` as for
    :func:`information_spectrum`. ``unmoved``: the evaluation (all free columns) and spectrum at
    ``geometry`` and ``poses``, reused when no frame is free (nothing moves, nothing is held).
    ``prior_precision`` (c,): ``1 / tolerance²`` of each free parameter's prior (0 without), added to
    the information (:mod:`hexcal.model.priors`): the covariance is then the posterior one.
    """
    if unmoved is not None and not (fix.base_free or fix.platform_free) and prior_precision is None:
        evaluation, unmoved_spectrum = unmoved
        return ConventionInformation(geometry=geometry, poses=poses, held=(), frame=fix.describe(),
                                     evaluation=evaluation, undetermined=unmoved_spectrum.null_directions,
                                     covariance=covariance(unmoved_spectrum))
    layout = start.layout
    names = list(layout.names_of(free_indices))
    fitted = fix.convention == "start" and (fix.base_free or fix.platform_free)
    try:
        final, final_poses = apply_convention(geometry, poses, fix, start, session)
        held = fix.held
        frame = fix.describe()
    except ValueError as error:  # the convention's joints are degenerate in the result
        final, final_poses, held, fitted = geometry, poses, (), False
        frame = f"not fixed: {error}"
    kept = np.array([k for k, n in zip(free_indices, names, strict=True) if n not in held], dtype=int)
    evaluation = evaluate(final, final_poses, data, column_map(final, kept), session=session)
    information = reduced_information(evaluation, weights)
    if prior_precision is not None:
        information = information + np.diag([prior_precision[names.index(layout.names[k])] for k in kept])
    basis = None
    if fitted:
        # the "start" convention holds nothing: the parameters change only as its rigid fit allows
        # (orthonormal basis of the changes that meet its conditions, see hexcal.model.frames)
        conditions = fit_conditions(final, fix, list(layout.names_of(kept)))
        basis = np.linalg.svd(conditions, full_matrices=True)[0][:, conditions.shape[1]:]
        information = basis.T @ information @ basis
    kept_spectrum = spectrum(information)
    undetermined, kept_covariance = kept_spectrum.null_directions, covariance(kept_spectrum)
    if basis is not None:
        undetermined, kept_covariance = basis @ undetermined, basis @ kept_covariance @ basis.T
    full_covariance = np.zeros((len(names), len(names)))
    position = [names.index(layout.names[k]) for k in kept]
    full_covariance[np.ix_(position, position)] = kept_covariance
    return ConventionInformation(geometry=final, poses=final_poses, held=held, frame=frame,
                                 evaluation=evaluation, undetermined=undetermined, covariance=full_covariance)
