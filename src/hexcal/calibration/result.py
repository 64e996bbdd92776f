"""The calibration result: geometry, status, residuals, rank, covariance, summary.

:func:`finish` is shared by every method: it moves the converged solution into the frame convention,
evaluates residuals and the errors-in-variables information at the solution (with the convention's
six held coordinates per free frame removed) and packs it all into a :class:`CalibrationResult`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..geometry import Geometry, pack
from ..model.evaluation import RowLayout, chi2_per_dof, column_map, evaluate
from ..model.information import convention_information, information_spectrum
from ..model.priors import prior_summary
from ..model.uncertainty import describe_direction
from .gross import kind_spreads, merge_outliers
from .problem import CalibrationProblem, Fit, Status

__all__ = [
    "CalibrationResult",
    "NamedParameters",
    "finish",
    "residual_statistics",
]

logger = logging.getLogger("hexcal")

class NamedParameters(np.ndarray):
    """One value per free parameter: a 1-D float array that a parameter's name also indexes.

    Integer, slice and mask indexing, arithmetic and numpy functions behave as on a plain array and
    return plain arrays; a string key (``"limb1.platform.x"``, a session copy ``"limb1.base.x~2"``)
    returns that parameter's value as a float, in parameter units (mm, radians for angles) like the
    array itself. ``names`` gives the order.

    Examples
    --------
    >>> std = NamedParameters([0.5, 0.25], ("limb1.base.x", "limb1.base.x~2"))
    >>> std["limb1.base.x~2"], float(std[0]), "limb1.base.x" in std, type(2 * std).__name__
    (0.25, 0.5, True, 'ndarray')
    >>> std["limb1.base.y"]
    Traceback (most recent call last):
    ...
    KeyError: "'limb1.base.y' is not a free parameter (free: limb1.base.x, limb1.base.x~2)"
    """

    names: tuple[str, ...]

    def __new__(cls, values, names) -> NamedParameters:
        array = np.array(values, dtype=float).view(cls)
        if array.shape != (len(names),):
            raise ValueError(f"{len(names)} names for values of shape {array.shape}")
        array.names = tuple(names)
        return array

    def __array_finalize__(self, source) -> None:
        self.names = getattr(source, "names", ())

    def __array_wrap__(self, result, context=None, return_scalar=False):
        plain = np.asarray(result)
        return plain[()] if return_scalar else plain

    def __getitem__(self, key):
        if isinstance(key, str):
            try:
                return float(np.asarray(self)[self.names.index(key)])
            except ValueError:
                shown = ", ".join(self.names[:8]) + (", ..." if len(self.names) > 8 else "")
                raise KeyError(f"{key!r} is not a free parameter (free: {shown})") from None
        return np.asarray(self)[key]

    def __contains__(self, key) -> bool:
        if isinstance(key, str):
            return key in self.names
        return np.asarray(self).__contains__(key)

    def keys(self) -> tuple[str, ...]:
        """The parameter names, in order (so ``dict(result.std)`` works too)."""
        return self.names


#: A reading is flagged as an outlier beyond this many (robust) standard deviations.
OUTLIER_THRESHOLD = 5.0

#: Above this chi2/dof (residuals 10 times the stated noise) a converged fit is reported as suspect.
INCONSISTENT_CHI2 = 100.0


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """What a calibration found.

    Attributes
    ----------
    geometry : Geometry
        The calibrated geometry, in the frames given by ``frame``.
    start : Geometry
        The start estimate.
    converged : bool
    status : Status
        ``"converged"``, ``"iteration-limit"``, ``"stalled"``, ``"fk-failed"``, ``"diverged"``,
        ``"misfit"`` (a string enum: compares equal to these strings).
    message : str
        Why it stopped, in words.
    method : str
    free : tuple of str
        Free parameter groups and single parameters, as asked for (canonical order).
    parameter_names : tuple of str
        Names of the free parameters (covariance order).
    iterations : int
    history : numpy.ndarray
        Cost (half the sum of squared weighted residuals) at the start and after each iteration; with
        ``ml``, of every start it tried in the order they ran (a restart shows as a jump).
    poses : numpy.ndarray, shape (n, 6)
        Estimated pose of each data row (stacked sessions), in the result's frames.
    residuals : numpy.ndarray, shape (n, m)
        Predicted minus measured reading per row and equation (``row_names``), length units
        (radians for tracker orientations); NaN where the reading was missing.
    row_names : tuple of str
    row_kinds : tuple of str
        ``"encoder"``, ``"sensor"``, ``"tracker-position"``, ``"tracker-orientation"`` per equation.
    sigmas : numpy.ndarray, shape (m,)
        The noise assumed for each equation.
    rank : int
        Numerical rank of the free set (before any frame convention).
    singular_values : numpy.ndarray
        Square roots of the scaled information eigenvalues, descending.
    unidentifiable : list of list of dict
        One entry per direction of the free set the data cannot see (``len(free) - rank`` of them,
        e.g. the 6 + 6 frame directions of the full set): its dominant parameters and coefficients.
    undetermined : list of list of dict
        The same for what is still undetermined after the frame convention (normally nothing).
    covariance : numpy.ndarray, shape (c, c)
        Of the free parameters in the result's frames, parameter units (zero rows for held ones).
    frame : str
        How the frames the data cannot see were fixed.
    held : tuple of str
        Parameters fixed by the frame convention.
    seconds : float
    labels : tuple of str
        Pose label of each row.
    chi2_per_dof : float
        Sum of squared normalized residuals over the degrees of freedom (readings minus pose
        coordinates minus identifiable parameters): about 1 when the stated sigmas are right and the
        fit is the right one; far above 1 for a wrong local minimum or sigmas too small.
    outliers : list of dict
        ``{"pose", "sensor", "residual", "normalized"}`` per flagged reading.
    fixed : tuple of str
        Groups and single parameters of ``free`` held at the start estimate's values.
    priors : dict
        Per free parameter with a prior (a tolerance): ``{"tolerance", "std", "share"}`` in file
        units, ``share`` the prior's part of its posterior information (:func:`prior_summary`).
    """

    geometry: Geometry
    start: Geometry
    converged: bool
    status: Status
    message: str
    method: str
    free: tuple[str, ...]
    parameter_names: tuple[str, ...]
    iterations: int
    history: np.ndarray
    poses: np.ndarray
    residuals: np.ndarray
    row_names: tuple[str, ...]
    row_kinds: tuple[str, ...]
    sigmas: np.ndarray
    rank: int
    singular_values: np.ndarray
    unidentifiable: list
    undetermined: list
    covariance: np.ndarray
    frame: str
    held: tuple[str, ...]
    seconds: float
    labels: tuple[str, ...]
    outliers: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    chi2_per_dof: float = float("nan")
    fixed: tuple[str, ...] = ()
    priors: dict = field(default_factory=dict)

    @property
    def free_groups(self) -> tuple[str, ...]:
        """The groups all of whose parameters were calibrated (what frame alignments look at)."""
        layout = self.start.layout
        names = set(self.parameter_names)
        return layout.complete_groups([k for k, n in enumerate(layout.names) if n in names])

    @property
    def std(self) -> NamedParameters:
        """Standard deviation of each free parameter, parameter units (radians for angles).

        An array in ``parameter_names`` order that the names index too: ``result.std["limb1.base.x~2"]``
        (:meth:`std_by_name` gives the file units, degrees for angles).
        """
        return NamedParameters(np.sqrt(np.clip(np.diag(self.covariance), 0.0, None)), self.parameter_names)

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the free parameters (zero rows for held parameters)."""
        std = self.std
        with np.errstate(invalid="ignore", divide="ignore"):
            matrix = self.covariance / std[:, None] / std[None, :]
        return np.nan_to_num(matrix)

    @property
    def parameters(self) -> np.ndarray:
        """The calibrated values of the free parameters."""
        layout = self.geometry.layout
        return pack(self.geometry)[[layout.index(n) for n in self.parameter_names]]

    def std_by_name(self) -> dict[str, float]:
        """``{name: sigma}`` in file units (length units; degrees for angles)."""
        return self.start.layout.file_values(self.parameter_names, self.std)

    def residual_statistics(self) -> dict[str, dict[str, float]]:
        """Per equation (``l1``, ``bb1``, ...): rms and largest absolute residual, and count."""
        return residual_statistics(self.residuals, self.row_names, self.row_kinds)["residuals"]

    def summary(self) -> dict:
        """The summary JSON object (SPEC "Summary JSON", extended)."""
        statistics = residual_statistics(self.residuals, self.row_names, self.row_kinds)
        return {
            "converged": self.converged,
            "status": str(self.status),
            "message": self.message,
            "method": self.method,
            "free": list(self.free),
            **({"fixed": list(self.fixed)} if self.fixed else {}),
            **({"priors": self.priors} if self.priors else {}),
            "iterations": self.iterations,
            "parameters": len(self.parameter_names),
            "identifiable": self.rank,
            "unidentifiable": self.unidentifiable,
            "undetermined": self.undetermined,
            "rms_residual": statistics["rms_residual"],
            "max_residual": statistics["max_residual"],
            "seconds": self.seconds,
            "chi2_per_dof": self.chi2_per_dof,
            "frame": self.frame,
            "held": list(self.held),
            "units": self.geometry.units,
            "poses": len(self.poses),
            "std": self.std_by_name(),
            "outliers": self.outliers,
            "residuals": statistics["residuals"],
            "cost_history": [float(c) for c in self.history],
            "sigmas": {n: float(s) for n, s in zip(self.row_names, self.sigmas, strict=True)},
            **self.extra,
        }


def residual_statistics(residuals: np.ndarray, row_names, row_kinds) -> dict:
    """``rms_residual``, ``max_residual`` (length rows) and per equation ``residuals`` (rms, max, count).

    ``residuals`` (n, m), NaN where a reading is missing; length units (radians for orientations).
    """
    lengths = [k for k, kind in enumerate(row_kinds) if kind != "tracker-orientation"]
    values = residuals[:, lengths]
    values = values[~np.isnan(values)]
    per_row = {}
    for k, name in enumerate(row_names):
        column = residuals[:, k]
        column = column[~np.isnan(column)]
        if column.size:
            per_row[name] = {"rms": float(np.sqrt(np.mean(column**2))),
                             "max": float(np.max(np.abs(column))), "count": int(column.size)}
    return {"rms_residual": float(np.sqrt(np.mean(values**2))) if values.size else 0.0,
            "max_residual": float(np.max(np.abs(values))) if values.size else 0.0,
            "residuals": per_row}


def _flag_outliers(residuals: np.ndarray, sigmas: np.ndarray, names, labels, kinds, lines=None) -> list[dict]:
    """Readings whose normalized residual exceeds OUTLIER_THRESHOLD robust standard deviations.

    The spread is estimated per kind of equation (encoders, sensors, ...) by the median absolute
    deviation, never below the stated sigma, so a stated sigma that is too small does not flag
    every reading.
    """
    normalized = residuals / sigmas
    spreads = kind_spreads(normalized, kinds)
    flagged = []
    for kind in sorted(set(kinds)):
        columns = [k for k, value in enumerate(kinds) if value == kind]
        if np.isnan(spreads[columns[0]]):  # no reading of this kind
            continue
        block = normalized[:, columns]
        rows, cols = np.nonzero(np.abs(np.nan_to_num(block)) > OUTLIER_THRESHOLD * spreads[columns[0]])
        for row, col in zip(rows, cols, strict=True):
            column = columns[col]
            flagged.append({"pose": labels[row], "line": None if lines is None else lines[row], "sensor": names[column],
                            "residual": float(residuals[row, column]),
                            "normalized": float(normalized[row, column])})
    return flagged


def finish(problem: CalibrationProblem, fit: Fit, geometry: Geometry, poses: np.ndarray, seconds: float,
           extra: dict | None = None, gross: list[dict] = ()) -> CalibrationResult:
    """Apply the frame convention and compute everything a result reports.

    Parameters
    ----------
    problem : CalibrationProblem
        Its ``fix`` gives the frame convention; with a ``prior`` the covariance is the posterior one,
        while the rank and the unidentifiable directions are the data's.
    fit : Fit
        The solver's: status, message, iterations, history and row weights (None: ``1 / sigmas``
        where a reading exists); its ``evaluation`` and ``analysis`` (evaluation with all free columns
        and information spectrum, data only) are taken to be at ``geometry`` and ``poses``, and reused
        (the analysis only when there is no prior).
    geometry : Geometry
        The solution (the fit's parameters, or their mirror image).
    poses : numpy.ndarray, shape (n, 6)
        Its poses.
    seconds : float
    extra : dict, optional
        More summary keys (default: the fit's).
    gross : list of dict
        Gross readings found before the fit (:func:`~hexcal.calibration.gross.gross_readings` at the start
        geometry): they head ``outliers`` (marked ``gross``).
    """
    start, data, free_indices, sigmas = problem.start, problem.data, problem.free_indices, problem.sigmas
    names = problem.names
    analysis = fit.analysis if problem.prior is None else None
    evaluation = analysis[0] if analysis is not None else fit.evaluation
    if evaluation is None:
        evaluation = evaluate(geometry, poses, data, column_map(geometry, free_indices), session=problem.session)
    weights = evaluation.valid / sigmas if fit.weights is None else fit.weights
    rank_spectrum = information_spectrum(evaluation, weights) if analysis is None else analysis[1]
    convention = convention_information(start, geometry, poses, data, free_indices, weights, problem.fix,
                                        problem.session, unmoved=(evaluation, rank_spectrum),
                                        prior_precision=None if problem.prior is None else problem.prior.precision)
    final, final_poses, held, frame = convention.geometry, convention.poses, convention.held, convention.frame
    full_covariance = convention.covariance
    unidentifiable = [describe_direction(d, names) for d in rank_spectrum.null_directions.T]
    kept_names = [n for n in names if n not in held]
    undetermined = [describe_direction(d, kept_names) for d in convention.undetermined.T]
    evaluation = convention.evaluation
    residuals = np.where(evaluation.valid, evaluation.residuals, np.nan)
    row_layout = RowLayout.of(start)
    # a wild reading the fit's pose took up hides from its residuals: the start's screen names it first
    gross = [{**entry, "normalized": float(entry["residual"] / sigmas[row_layout.names.index(entry["sensor"])])}
             for entry in gross]  # in the final sigmas, as the other outliers
    outliers = merge_outliers(gross, _flag_outliers(residuals, sigmas, row_layout.names, data.labels,
                                                    row_layout.kinds, data.lines))
    chi2 = chi2_per_dof(evaluation, sigmas, rank_spectrum.rank)
    message = fit.message
    if chi2 > INCONSISTENT_CHI2 and fit.converged:
        warning = (f"the residuals are {np.sqrt(chi2):.3g} times the stated noise (chi2/dof {chi2:.3g}): "
                   "a wrong local minimum (start too far off?) or sigmas too small")
        logger.warning("calibration converged, but %s", warning)
        message += "; warning: " + warning
    return CalibrationResult(
        geometry=final, start=start, converged=fit.converged, status=fit.status, message=message,
        method=problem.method, free=problem.free, fixed=problem.fixed, parameter_names=names,
        iterations=fit.iterations, history=np.asarray(fit.history, dtype=float), poses=final_poses,
        residuals=residuals, row_names=row_layout.names, row_kinds=row_layout.kinds, sigmas=sigmas,
        rank=rank_spectrum.rank, singular_values=np.sqrt(np.clip(rank_spectrum.values, 0.0, None)),
        unidentifiable=unidentifiable, undetermined=undetermined, covariance=full_covariance, frame=frame, held=held,
        seconds=seconds, labels=data.labels, outliers=outliers, extra=fit.extra if extra is None else extra,
        chi2_per_dof=chi2, priors=prior_summary(start.layout, names, problem.prior, full_covariance))
