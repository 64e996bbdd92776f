"""Readings that drift with time: a pose read again later in the session reads consistently more (or less).

A machine warming up, a ball-bar or draw-wire sensor creeping, a tracker settling: the readings change
with time at a fixed pose. The model has no term for that, so a calibration absorbs part of it into the
geometry and reports the rest as noise. Replicates (a pose commanded again later, as the paper's sequence
runs twice) measure it without any model: within each replicate set the readings of one instrument
should scatter by their noise whatever the time between them, and a drift makes them grow with it.

The test, per sensor and per tracker position axis: the pooled within-set regression of the reading on
the pose's place in its session (the row order of the data file, a proxy for time),

    b = sum_s sum_k (r_sk - mean_s r) (t_sk - mean_s t) / sum_s sum_k (t_sk - mean_s t)^2,

its standard error from the within-set residuals about the fitted slope, ``e_sk = (r_sk - mean_s r) -
b (t_sk - mean_s t)``, with ``sum_s (c_s - 1) - 1`` degrees of freedom (``c_s`` rows in set ``s``). Joint
play, backlash and workspace-dependent biases make a replicate's readings differ by where it is, not by
when, so they do not show here; only a reading's dependence on time does (or on the order the poses
were commanded in).
"""

from __future__ import annotations

import numpy as np

from ..geometry import Geometry
from ..measurements import Measurements
from ..medians import median
from .variance import replicate_sets

#: A drift is named when its slope is this many standard errors from zero: pure noise gives |t| below
#: 5 in all but one of ~3 million tests, a margin for the dozen columns of one calibration.
SIGNIFICANCE = 8.0
#: ... and when, over the session, it moves a reading by more than this many times the pure error:
#: a drift well inside the noise changes no calibration worth a warning.
NOISE_MULTIPLE = 3.0
#: A set with a reading this many robust sigmas off its mean is left out (a wild reading).
GROSS = 10.0
#: Fewer within-set degrees of freedom than this give no test.
MINIMUM_FREEDOM = 10


def drift_notes(geometry: Geometry, data: Measurements, sets: np.ndarray | None = None) -> list[str]:
    """Notes on the sensors and tracker axes whose replicated readings drift with the pose order.

    Parameters
    ----------
    geometry : Geometry
        Sensor names and units.
    data : Measurements
        One session's readings, in the order they were taken.
    sets : numpy.ndarray of int, shape (n,), optional
        The replicate set of each pose, -1 for none (default :func:`hexcal.calibration.variance.replicate_sets`
        of the encoder readings; a set may have rows in other sessions too).

    Returns
    -------
    list of str
        One note per drifting reading, with how much a pose read again later reads more, its
        significance and what to try; empty when nothing drifts or nothing repeats.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> data = simulate(g, paper_sequence(g), noise_encoder=1e-3, noise_sensor=1e-3, rng=1)
    >>> drift_notes(g, data)
    []
    """
    sets = replicate_sets(data.encoders) if sets is None else sets
    if not np.any(sets >= 0):
        return []
    columns = {name: data.sensors[:, j] for j, name in enumerate(geometry.sensor_names)}
    for tracker in geometry.trackers:
        for axis, letter in enumerate("xyz"):
            columns[f"{tracker.name}.{letter}"] = data.trackers[tracker.name][:, axis]
    order = np.arange(data.count, dtype=float)
    span = data.count - 1.0
    replicated = np.flatnonzero(sets >= 0)
    numbering = replicated, np.unique(sets[replicated], return_inverse=True)[1]  # of a column read everywhere
    notes = []
    for name, readings in columns.items():
        found = _drift(readings, order, sets, numbering)
        if found is None:
            continue
        slope, error, scatter = found
        if abs(slope) < SIGNIFICANCE * error or abs(slope) * span < NOISE_MULTIPLE * scatter:
            continue
        gap = _typical_gap(order, sets)
        more = "more" if slope > 0 else "less"
        notes.append(f"{name} readings drift with the order of the poses: a pose read again {gap:.0f} poses later "
                     f"reads {abs(slope) * gap:.3g} {geometry.units} {more} ({abs(slope) / error:.3g} standard errors; "
                     f"{abs(slope) * span:.3g} {geometry.units} over the session, {abs(slope) * span / scatter:.3g} "
                     f"times the scatter of repeated poses): thermal drift, a creeping instrument or one set up "
                     "again partway, which the model has no term for and the geometry absorbs in part; let the "
                     "machine warm up first, or measure in shorter sessions (one data file each)")
    return notes


def _drift(readings: np.ndarray, order: np.ndarray, sets: np.ndarray,
           numbering: tuple[np.ndarray, np.ndarray]) -> tuple[float, float, float] | None:
    """``(slope, its standard error, the within-set scatter)`` of ``readings`` on ``order``, or None.

    The pooled within-set regression of the module docstring over the rows of ``sets`` >= 0 with a
    finite reading, leaving out the sets with a reading more than :data:`GROSS` robust sigmas off its
    set's mean (a wild reading, which the calibration leaves out too); None with fewer than
    :data:`MINIMUM_FREEDOM` degrees of freedom or no spread in time. ``numbering``: the rows of
    ``sets`` >= 0 and their sets numbered 0, 1, ..., which a column with every reading finite takes as
    they are (the numbering is one sort of the rows: 24,100 poses, 1 ms a column).
    """
    rows, members = numbering
    finite = np.isfinite(readings[rows])
    if not finite.all():
        rows = rows[finite]
        members = np.unique(sets[rows], return_inverse=True)[1]
    deviations = _within(members, readings[rows])
    robust = 1.4826 * float(median(np.abs(deviations))) if rows.size else 0.0
    wild = np.unique(members[np.abs(deviations) > GROSS * robust]) if robust > 0 else np.zeros(0, int)
    if wild.size:  # numbered again without them (else the numbering stands: 24,100 poses, a sort saved)
        rows = rows[~np.isin(members, wild)]
        members = np.unique(sets[rows], return_inverse=True)[1]
    counts = np.bincount(members)
    freedom = int(np.sum(counts - 1)) - 1
    if freedom < MINIMUM_FREEDOM:
        return None
    value, time = _within(members, readings[rows]), _within(members, order[rows])
    spread = float(np.sum(time**2))
    if spread == 0:
        return None
    slope = float(np.sum(value * time)) / spread
    # at least the rounding of the readings: noise-free replicates read alike to the bit
    rounding = 16 * np.finfo(float).eps * float(np.max(np.abs(readings[rows])))
    scatter = max(float(np.sqrt(np.sum((value - slope * time) ** 2) / freedom)), rounding)
    return slope, scatter / np.sqrt(spread), scatter


def _within(members: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` less the mean of their set (``members`` numbers the sets 0, 1, ...)."""
    counts = np.bincount(members)
    return values - (np.bincount(members, weights=values) / np.maximum(counts, 1))[members]


def _typical_gap(order: np.ndarray, sets: np.ndarray) -> float:
    """The median time between a replicate set's first and last rows (poses)."""
    rows = np.flatnonzero(sets >= 0)
    first = np.full(int(sets.max()) + 1, np.inf)
    last = np.full(int(sets.max()) + 1, -np.inf)
    np.minimum.at(first, sets[rows], order[rows])
    np.maximum.at(last, sets[rows], order[rows])
    gaps = (last - first)[np.isfinite(first) & (last > first)]
    return float(np.median(gaps)) if gaps.size else 0.0
