"""Does a calibration generalise? K-fold cross-validation over poses.

The poses are split into ``K`` folds; each fold is calibrated from the other folds' poses (the same
start, free set, noise and options as the full calibration), then the readings of its own poses are
predicted as ``hexcal validate`` predicts a later session (:func:`hexcal.validate.prediction_errors`):
the distance-sensor and tracker-position readings at the pose forward kinematics gives from the
encoders. The same prediction on the poses each fit was made from gives the in-sample rms; the ratio

    held-out rms / in-sample rms

is about 1 when the calibration generalises (measured: 1.00-1.04 on the paper's sequence with noise
only, :data:`GENERALISATION_RATIO` is the warning threshold) and well above 1 when the fit explains
its own poses better than new ones: too many parameters for the poses, or errors the model does not
have that the free parameters partly absorb.

Folds. Poses measured more than once (the paper's sequence runs twice; replicates have the same
encoder readings, :func:`hexcal.calibration.variance.replicate_sets`) fall in one fold together: otherwise a
held-out pose would have its twin among the fitted ones and the test would flatter the fit. The
distinct poses are dealt to the folds in turn (interleaved, in the order they were first measured):
every fold then samples the whole workspace, as a later session would, whereas contiguous blocks of
a sequence like the paper's (each motor alone in turn) would hold out a whole motor's motion, which
the other folds cannot identify at all. The assignment is deterministic.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .calibration import CalibrationResult, calibrate
from .calibration.variance import replicate_sets
from .errors import DataError, UsageError
from .geometry import Geometry
from .measurements import Measurements, as_sessions
from .model.evaluation import stack_sessions
from .progress import Progress
from .validate import prediction_errors

__all__ = ["GENERALISATION_RATIO", "CrossValidation", "cross_validate", "distinct_poses", "fold_of_rows",
           "generalisation_verdict", "prediction_rms", "verdict_lines"]

logger = logging.getLogger("hexcal")

#: Held-out rms over in-sample rms above which a calibration is said not to generalise (see the module).
GENERALISATION_RATIO = 1.5

def distinct_poses(geometry: Geometry, data: Measurements) -> np.ndarray:
    """The index of each row's distinct pose (replicates share one), shape (n,).

    Replicates are rows with the same encoder readings
    (:func:`hexcal.calibration.variance.replicate_sets`); distinct poses are numbered in the order
    they first appear. ``geometry`` is not used beyond checking the data against it.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> groups = distinct_poses(g, simulate(g, paper_sequence(g, steps=2), noise_encoder=1e-3, rng=1))
    >>> len(groups), int(groups.max()) + 1
    (49, 25)
    """
    data.check_matches(geometry)
    sets = replicate_sets(data.encoders)
    keys = np.where(sets >= 0, sets, sets.max(initial=-1) + 1 + np.arange(data.count))
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))  # number the distinct poses by first appearance
    return order[inverse.ravel()]


def fold_of_rows(geometry: Geometry, data: Measurements, folds: int) -> np.ndarray:
    """The fold (0 .. folds - 1) of every row: distinct poses dealt in turn, replicates together, (n,)."""
    groups = distinct_poses(geometry, data)
    distinct = int(groups.max()) + 1
    if folds > distinct:
        raise DataError(f"cross-validation: {folds} folds but only {distinct} distinct poses; use fewer folds")
    return groups % folds


def _length_errors(geometry: Geometry, data: Measurements, initial: np.ndarray | None = None) -> np.ndarray:
    """The finite sensor and tracker-position prediction errors at the FK poses, 1-D, length units.

    ``initial`` (n, 6): start poses for the forward kinematics (see :func:`hexcal.validate.prediction_errors`).
    """
    errors, kinds = prediction_errors(geometry, data, initial=initial)
    lengths = errors[:, [k for k, kind in enumerate(kinds) if kind in ("sensor", "tracker-position")]]
    return lengths[np.isfinite(lengths)]


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def prediction_rms(geometry: Geometry, data: Measurements | Sequence[Measurements],
                   session_geometries: Sequence[Geometry] = (), initial: np.ndarray | None = None) -> float:
    """rms of the sensor and tracker-position readings predicted at the FK poses minus the measured, length units.

    Orientation readings are left out (their unit differs); so are poses whose forward kinematics fails.
    ``session_geometries``: one geometry per data set (per-session tracker frames), else ``geometry``
    for all. ``initial`` (n, 6), all sessions' rows stacked: start poses for the forward kinematics
    (e.g. a calibration's ``poses``). NaN when nothing could be predicted.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import random_poses, simulate
    >>> g = example_geometry()
    >>> rms = prediction_rms(g, simulate(g, random_poses(g, 50, rng=1), noise_sensor=0.001, rng=1))
    >>> bool(0.0008 < rms < 0.0012)  # the sensors' noise
    True
    """
    sessions = [data] if isinstance(data, Measurements) else list(data)
    geometries = list(session_geometries) or [geometry] * len(sessions)
    offsets = np.concatenate([[0], np.cumsum([d.count for d in sessions])])
    starts = [None if initial is None else initial[offsets[k]:offsets[k + 1]] for k in range(len(sessions))]
    return _rms(np.concatenate([_length_errors(g, d, start)
                                for g, d, start in zip(geometries, sessions, starts, strict=True)]))


def _pooled(rms: Sequence[float], counts: Sequence[int]) -> float:
    """The rms of all values from per-part rms and counts."""
    rms, counts = np.asarray(rms, dtype=float), np.asarray(counts, dtype=float)
    kept = np.isfinite(rms) & (counts > 0)
    if not kept.any():
        return float("nan")
    return float(np.sqrt(np.sum(counts[kept] * rms[kept] ** 2) / np.sum(counts[kept])))


def generalisation_verdict(held_out: float, in_sample: float, what: str = "held-out") -> dict:
    """What the ratio of a held-out rms to the in-sample one says, as the summaries give it.

    Returns
    -------
    dict
        ``ratio``, ``threshold`` (:data:`GENERALISATION_RATIO`), ``generalises`` (bool) and ``warning``
        (why not, naming ``what`` was held out; None when it generalises).

    Examples
    --------
    >>> generalisation_verdict(1.1, 1.0)["generalises"], generalisation_verdict(2.0, 1.0)["ratio"]
    (True, 2.0)
    """
    ratio = held_out / in_sample if in_sample > 0 else float("inf") if held_out > 0 else float("nan")
    warning = None
    if ratio > GENERALISATION_RATIO:
        warning = (f"the {what} rms is {ratio:.3g} times the calibration's own (above {GENERALISATION_RATIO}): "
                   "the calibration does not generalise; too many free parameters for these poses, or "
                   "errors the model does not have (joint play, a tracker bias that varies over the workspace)")
    return {"ratio": ratio, "threshold": GENERALISATION_RATIO, "generalises": warning is None, "warning": warning}


def verdict_lines(comparison: str, verdict: dict, scope: str = "") -> list[str]:
    """The verdict in words: ``comparison`` with the ratio, then the warning or that it generalises (to ``scope``)."""
    return [f"{comparison} (ratio {verdict['ratio']:.3g})",
            "warning: " + verdict["warning"] if verdict["warning"] else
            f"the calibration generalises{scope} (ratio below {verdict['threshold']})"]


@dataclass(frozen=True, eq=False)
class CrossValidation:
    """What K-fold cross-validation over poses found.

    Attributes
    ----------
    folds : int
    units : str
        Length unit of every rms.
    fold : numpy.ndarray of int, shape (n,)
        Fold of every row (sessions stacked).
    held_out_rms, in_sample_rms : numpy.ndarray, shape (folds,)
        Per fold: the rms of the readings predicted for its own poses, and for the poses it was fitted
        to (:func:`prediction_rms`), length units.
    held_out_count, in_sample_count : numpy.ndarray of int, shape (folds,)
        Readings in each.
    converged : numpy.ndarray of bool, shape (folds,)
    residual_rms : float
        The full calibration's residual rms (the summary's ``rms_residual``), for reference.
    """

    folds: int
    units: str
    fold: np.ndarray
    held_out_rms: np.ndarray
    in_sample_rms: np.ndarray
    held_out_count: np.ndarray
    in_sample_count: np.ndarray
    converged: np.ndarray
    residual_rms: float

    @property
    def overall_held_out_rms(self) -> float:
        """The rms over every held-out prediction."""
        return _pooled(self.held_out_rms, self.held_out_count)

    @property
    def overall_in_sample_rms(self) -> float:
        """The rms over every in-sample prediction of the fold fits."""
        return _pooled(self.in_sample_rms, self.in_sample_count)

    @property
    def verdict(self) -> dict:
        """:func:`generalisation_verdict` of the overall held-out and in-sample rms."""
        return generalisation_verdict(self.overall_held_out_rms, self.overall_in_sample_rms)

    @property
    def ratio(self) -> float:
        return self.verdict["ratio"]

    @property
    def warning(self) -> str | None:
        """Why the calibration does not generalise, or None."""
        return self.verdict["warning"]

    def summary(self) -> dict:
        """The summary's ``cross_validation`` object."""
        return {
            "folds": self.folds, "units": self.units,
            "assignment": "distinct poses dealt to the folds in turn; replicates of a pose in one fold",
            "held_out_rms": self.overall_held_out_rms, "in_sample_rms": self.overall_in_sample_rms,
            "residual_rms": self.residual_rms, **self.verdict,
            "per_fold": [{"fold": k + 1, "poses": int(np.sum(self.fold == k)),
                          "held_out_rms": float(self.held_out_rms[k]), "in_sample_rms": float(self.in_sample_rms[k]),
                          "converged": bool(self.converged[k])} for k in range(self.folds)],
        }


def _session_subsets(sessions: list[Measurements], session: np.ndarray, rows: np.ndarray) -> list[Measurements]:
    """The stacked ``rows`` as one Measurements per session (sessions without such rows left out)."""
    offsets = np.concatenate([[0], np.cumsum([s.count for s in sessions])])
    parts = []
    for k, data in enumerate(sessions):
        mine = rows[session[rows] == k] - offsets[k]
        if mine.size:
            parts.append(data.subset(mine))
    return parts


def _nearest(points: np.ndarray, candidates: np.ndarray, block: int = 512) -> np.ndarray:
    """For each of ``points`` (n, d) the index of the nearest of ``candidates`` (m, d), in blocks."""
    nearest = np.empty(len(points), dtype=int)
    for first in range(0, len(points), block):
        distances = np.linalg.norm(points[first:first + block, None, :] - candidates[None, :, :], axis=-1)
        nearest[first:first + block] = np.argmin(distances, axis=1)
    return nearest


def cross_validate(geometry: Geometry, data: Measurements | Sequence[Measurements], folds: int, *,
                   result: CalibrationResult | None = None,
                   progress: Callable[[int, int], None] | None = None, **options) -> CrossValidation:
    """K-fold cross-validation over poses of :func:`hexcal.calibrate` (see the module).

    Parameters
    ----------
    geometry : Geometry
        The start estimate, as for :func:`hexcal.calibrate`.
    data : Measurements or sequence of Measurements
        One data set, or several sessions (folds are dealt over all rows; a session keeps its own
        calibrated tracker frames when they are per session).
    folds : int
        ``K`` >= 2.
    result : CalibrationResult, optional
        The calibration on all the data, for the summary's ``residual_rms`` (NaN without it).
    progress : callable, optional
        ``progress(fold, folds)`` before each fold's calibration (1-based).
    **options
        Passed to :func:`hexcal.calibrate` (``free``, ``method``, ``fix``, ``prior``, sigmas ...).

    Returns
    -------
    CrossValidation

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> truth = example_geometry()
    >>> data = simulate(truth, paper_sequence(truth, steps=4), noise_encoder=1e-3, noise_sensor=1e-3, rng=1)
    >>> check = cross_validate(truth, data, 4, free="base")
    >>> check.folds, check.warning is None
    (4, True)
    """
    if not isinstance(geometry, Geometry):
        raise UsageError("cross-validation takes one start geometry (one layout); several layouts are not "
                         "cross-validated")
    if isinstance(folds, bool) or not isinstance(folds, int | np.integer) or folds < 2:
        raise UsageError(f"cross-validation: expected at least 2 folds, got {folds!r}")
    sessions = as_sessions(data)
    stacked, session = stack_sessions(sessions)
    fold = fold_of_rows(geometry, stacked, int(folds))
    outcomes = []
    held_back = _HeldBackWarnings()
    logger.addFilter(held_back)
    try:
        with Progress("cross-validation", int(folds), "folds") as shown:
            for k in range(int(folds)):
                if progress is not None:
                    progress(k + 1, int(folds))
                held_back.fold = k
                logger.info("cross-validation: fold %d of %d (%d poses held out)", k + 1, folds,
                            int(np.sum(fold == k)))
                outcomes.append(_fold(geometry, sessions, stacked, session, fold == k, options))
                shown.update()
    finally:
        logger.removeFilter(held_back)
    for message, in_folds in held_back.kinds.values():
        logger.warning("cross-validation, %d of %d fold fits: %s", len(in_folds), folds, message)
    held, held_count, fitted, fitted_count, converged = (np.array(column) for column in zip(*outcomes, strict=True))
    return CrossValidation(folds=int(folds), units=geometry.units, fold=fold, held_out_rms=held,
                           in_sample_rms=fitted, held_out_count=held_count,
                           in_sample_count=fitted_count, converged=converged,
                           residual_rms=float(result.summary()["rms_residual"]) if result is not None
                           else float("nan"))


def _fold(geometry: Geometry, sessions: list[Measurements], stacked: Measurements, session: np.ndarray,
          testing_mask: np.ndarray, options: dict) -> tuple[float, int, float, int, bool]:
    """One fold: calibrated without the rows of ``testing_mask`` (n,), its predictions of them and of its own.

    Returns ``(held-out rms, readings, in-sample rms, readings, converged)``.
    """
    training, testing = np.flatnonzero(~testing_mask), np.flatnonzero(testing_mask)
    parts = _session_subsets(sessions, session, training)
    fit = calibrate(geometry, parts if len(parts) > 1 else parts[0], **options)
    # the fit's sessions are those with training rows, in order; each keeps its own tracker frames
    fitted_sessions = np.unique(session[training])
    by_session = dict(zip(fitted_sessions.tolist(), getattr(fit, "session_geometries", ()), strict=False))
    # forward kinematics starts from the fit's pose of the nearest fitted pose (the result's frames
    # may put the zero pose far from the workspace)
    starts = np.empty((stacked.count, 6))
    starts[training] = fit.poses
    starts[testing] = fit.poses[_nearest(stacked.encoders[testing], stacked.encoders[training])]
    outcome = []
    for rows in (testing, training):
        parts = _session_subsets(sessions, session, rows)
        values = np.concatenate([
            _length_errors(by_session.get(int(index), fit.geometry), part, starts[rows[session[rows] == index]])
            for index, part in zip(np.unique(session[rows]), parts, strict=True)])
        outcome += [_rms(values), int(values.size)]
    return (*outcome, fit.converged)


#: A number in a message (left out when telling the kinds of warnings apart).
_NUMBER = re.compile(r"\d+(\.\d*)?(e[-+]?\d+)?")


class _HeldBackWarnings(logging.Filter):
    """Holds back the fold fits' warnings, to be said once each after the folds.

    Warnings of one kind (the same text but for its numbers) count once per fold; ``kinds`` maps the
    kind to its first text and the folds that gave it.
    """

    def __init__(self):
        super().__init__()
        self.fold = 0
        self.kinds: dict[str, tuple[str, set[int]]] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        text = record.getMessage()
        self.kinds.setdefault(_NUMBER.sub("#", text), (text, set()))[1].add(self.fold)
        return False
