"""Checks of a calibration problem before solving: what is degenerate or suspicious, and where.

:func:`diagnose` never raises for a problem it finds; it returns :class:`Finding` objects, each with a
level (``"info"``, ``"warning"`` or ``"error"``) and a message naming the pose (label and file line)
and the reading. :func:`hexcal.calibrate` logs the information and warnings and raises on the errors.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .geometry import Geometry, degeneracy_warnings
from .measurements import Measurements
from .units import displacement_hints

__all__ = ["ENCODER_NAMES", "SHOWN", "Finding", "diagnose", "where"]

#: The encoders' column names.
ENCODER_NAMES = tuple(f"l{limb}" for limb in range(1, 7))
#: At most this many poses are named in one finding; the rest are counted.
SHOWN = 5


@dataclass(frozen=True)
class Finding:
    """One thing :func:`diagnose` found.

    Attributes
    ----------
    level : {"info", "warning", "error"}
    message : str
    """

    level: str
    message: str


def where(data: Measurements, rows) -> str:
    """``'poses 3 (line 5), 7 (line 9) and 4 more'`` for messages."""
    rows = list(rows)
    shown = []
    for row in rows[:SHOWN]:
        line = f" (line {data.lines[row]})" if data.lines is not None else ""
        shown.append(f"{data.labels[row]}{line}")
    more = f" and {len(rows) - SHOWN} more" if len(rows) > SHOWN else ""
    prefix = f"{data.source}: " if data.source else ""
    return f"{prefix}pose{'s' if len(rows) > 1 else ''} {', '.join(shown)}{more}"


def diagnose(geometry: Geometry, data: Measurements) -> list[Finding]:
    """Degenerate geometry, duplicate poses, readings outside the strokes, impossible or infinite readings.

    Parameters
    ----------
    geometry : Geometry
        The start estimate (its degeneracies are warnings: the ml method still works from them).
    data : Measurements

    Returns
    -------
    list of Finding

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import random_poses, simulate
    >>> g = example_geometry()
    >>> [f.message for f in diagnose(g, simulate(g, random_poses(g, 30, rng=1)))]
    []
    """
    findings = [Finding("warning", f"start geometry: {w}") for w in degeneracy_warnings(geometry)]
    findings += _duplicate_poses(data)
    findings += _outside_strokes(geometry, data)
    findings += _impossible_distances(geometry, data)
    findings += [Finding("warning", f"{data.source or 'data'}: {hint}") for hint in displacement_hints(geometry, data)]
    return findings


@functools.cache
def _mixing(columns: int) -> np.ndarray:
    """Odd 64-bit multipliers, one per column, that mix a row's bits into :func:`_repeated_rows`' key.

    The same for every call (a generator seeded 0), made once per column count: a fresh generator costs
    more than the key of the paper's 241 rows.
    """
    mixing = np.random.default_rng(0).integers(1, 2**63, size=columns, dtype=np.uint64) | np.uint64(1)
    mixing.flags.writeable = False
    return mixing


def _repeated_rows(values: np.ndarray) -> tuple[np.ndarray, int]:
    """The first row of each group of equal rows of ``values`` (NaN equal to NaN), and the largest group.

    Rows that can be equal are found by one sort of a 64-bit key mixing each row's bits (equal rows
    have equal keys); only the rows whose key another row shares are compared exactly. At 24,100 rows
    a tenth of the cost of ``numpy.unique(axis=0)`` on them all, which sorts the rows as records.
    """
    if not len(values):
        return np.zeros(0, dtype=int), 0
    # NaN as inf and -0 as +0: the rows compare equal exactly when their bits do
    filled = np.ascontiguousarray(np.where(np.isnan(values), np.inf, values) + 0.0)
    key = np.sum(filled.view(np.uint64) * _mixing(filled.shape[1]), axis=1, dtype=np.uint64)  # modulo 2^64
    ordered = np.sort(key)
    shared = ordered[np.flatnonzero(ordered[1:] == ordered[:-1])]
    candidates = np.flatnonzero(np.isin(key, shared))
    if not candidates.size:
        return candidates, 1
    _, first, counts = np.unique(filled[candidates], axis=0, return_index=True, return_counts=True)
    return np.sort(candidates[first[counts > 1]]), int(counts.max())


def _duplicate_poses(data: Measurements) -> list[Finding]:
    """Rows repeated in every reading (a line given twice: a warning), and replicates (information).

    A replicate is a pose commanded again, as the paper's sequence does (same encoder readings): its
    sensor readings differ by their noise, so it measures repeatability. A row whose every reading
    is the same as another's is not a second measurement: it most likely was copied, and counts
    twice in the fit.
    """
    readings = np.hstack([data.encoders, data.sensors, *data.trackers.values()])
    copied, copies = _repeated_rows(readings)
    replicated, replicates = _repeated_rows(data.encoders)
    findings = []
    if copied.size:
        findings.append(Finding("warning", f"{where(data, copied)}: every reading repeats exactly, {copies} times "
                                           "or more: a row given twice? (each copy counts in the fit; only noise-free "
                                           "simulated data repeat a pose exactly)"))
    replicated = np.setdiff1d(replicated, copied)
    if replicated.size:
        findings.append(Finding("info", f"{where(data, replicated)}: the same encoder readings appear "
                                        f"{replicates} times or more, with other readings: replicates, which "
                                        "measure repeatability (they add no new geometry)"))
    return findings


def _outside_strokes(geometry: Geometry, data: Measurements) -> list[Finding]:
    """A warning per encoder with readings outside its stroke (where the stroke is known)."""
    low, high = geometry.strokes.T
    known = np.flatnonzero(~np.isnan(low))
    readings = data.encoders[:, known]
    outside = (readings < low[known]) | (readings > high[known])
    findings = []
    for column in np.flatnonzero(outside.any(axis=0)):
        limb, rows = known[column], np.flatnonzero(outside[:, column])
        findings.append(Finding("warning", f"{where(data, rows)}: encoder l{limb + 1} reads "
                                           f"{data.encoders[rows[0], limb]:.6g}, outside its stroke "
                                           f"[{low[limb]:g}, {high[limb]:g}]"))
    return findings


def _impossible_distances(geometry: Geometry, data: Measurements) -> list[Finding]:
    findings = []
    for column, (name, kind) in enumerate(zip(geometry.sensor_names, geometry.sensor_kinds, strict=True)):
        readings = data.sensors[:, column]
        # a displacement sensor reads a length less its zero: zero or negative is fine
        rows = np.flatnonzero(readings <= 0) if kind == "distance" else np.zeros(0, int)
        if rows.size:
            findings.append(Finding("error", f"{where(data, rows)}: sensor {name} reads {readings[rows[0]]:.6g}; "
                                             "a distance must be positive (a displacement sensor, "
                                             "which reads a length less its zero? kind = \"displacement\")"))
        rows = np.flatnonzero(np.isinf(readings))
        if rows.size:
            findings.append(Finding("error", f"{where(data, rows)}: sensor {name} reads {readings[rows[0]]}; "
                                             "a reading must be finite (nan for a missing one)"))
        if np.all(np.isnan(readings)) and data.count:
            findings.append(Finding("warning", f"{data.source or 'data'}: sensor {name} has no readings"))
    for name, values in data.trackers.items():
        rows = np.flatnonzero(np.isinf(values).any(axis=1))
        if rows.size:
            findings.append(Finding("error", f"{where(data, rows)}: tracker {name} reading is not finite "
                                             "(nan for a missing one)"))
    return findings
