"""Checks of a calibration problem before solving: what is degenerate or suspicious, and where.

:func:`diagnose` never raises for a problem it finds; it returns :class:`Finding` objects, each with a
level (``"info"``, ``"warning"`` or ``"error"``) and a message naming the pose (label and file line)
and the reading. :func:`hexcal.calibrate` logs the information and warnings and raises on the errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Geometry, degeneracy_warnings
from .measurements import Measurements
from .units import displacement_hints

__all__ = ["Finding", "diagnose", "fitted_gross", "gross_note", "gross_readings", "leave_out", "merge_outliers",
           "where"]

#: The encoders' column names.
_ENCODERS = tuple(f"l{limb}" for limb in range(1, 7))
#: At most this many poses are named in one finding; the rest are counted.
_SHOWN = 5
#: A reading is gross when, at the start geometry, it is this many robust standard deviations (of its
#: kind's residuals over all poses) off what the other readings of its pose give ...
GROSS = 20.0
#: ... and leaving it out lowers the weighted rms of the pose's other readings this many times more
#: than leaving out a typical one (the median over its readings).
STANDS_OUT = 4.0
#: After a fit, a reading this many robust standard deviations (of its kind's normalized residuals)
#: off is gross (clean fits of every kind measured stay below 5; one 5 mm ball-bar error in the paper
#: sequence, which the linear fit takes up by moving the joints 70 mm, ends at 26) ...
FITTED_GROSS = 12.0
#: ... when at most this share of the readings is beyond 5 of them (a wrong minimum misfits many).
FITTED_FEW = 0.01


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
    for row in rows[:_SHOWN]:
        line = f" (line {data.lines[row]})" if data.lines is not None else ""
        shown.append(f"{data.labels[row]}{line}")
    more = f" and {len(rows) - _SHOWN} more" if len(rows) > _SHOWN else ""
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


def _repeated_rows(values: np.ndarray) -> tuple[np.ndarray, int]:
    """The first row of each group of equal rows of ``values`` (NaN equal to NaN), and the largest group."""
    _, first, counts = np.unique(np.where(np.isnan(values), np.inf, values), axis=0, return_index=True,
                                 return_counts=True)
    return np.sort(first[counts > 1]), int(counts.max(initial=0))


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
    findings = []
    for limb in range(6):
        low, high = geometry.strokes[limb]
        if np.isnan(low):
            continue
        readings = data.encoders[:, limb]
        rows = np.flatnonzero((readings < low) | (readings > high))
        if rows.size:
            findings.append(Finding("warning", f"{where(data, rows)}: encoder l{limb + 1} reads "
                                               f"{readings[rows[0]]:.6g}, outside its stroke [{low:g}, {high:g}]"))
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


def gross_readings(geometry: Geometry, data: Measurements, poses: np.ndarray, sigmas: np.ndarray,
                   session: np.ndarray | None = None) -> list[dict]:
    """Readings far off what the other readings of their pose give: a mistyped cell, a wild instrument.

    A least-squares fit moves a pose to take up one gross reading (the errors-in-variables model has
    six degrees of freedom per pose), so the fit's residuals need not show it; the readings of one pose
    against each other do. At the start geometry and poses, each residual less its column's median over
    the poses (the start's error, much the same at every pose) is judged in robust standard deviations
    of its kind (1.4826 times the median absolute such deviation, at least the row's sigma: the start's
    own error sets the scale). A pose with one beyond :data:`GROSS` is fitted (``refine_poses``)
    without each of its readings in turn (from its own start and from its neighbours' in the file); with
    ``session``, medians and spreads are each session's (an instrument set up again is off by its own
    move there). The reading whose leaving out fits the others best is gross when it is that far off the pose they give,
    and they fit :data:`STANDS_OUT` times better (weighted rms) than without a typical one of the pose's
    readings. A pose needs two readings more than its six unknowns to tell which one is wild.

    Parameters
    ----------
    geometry : Geometry
        The start estimate (or a :class:`~hexcal.model.sessions.SessionGeometry` with ``session``).
    data : Measurements
    poses : numpy.ndarray, shape (n, 6)
        Start poses (length units, radians), e.g. by forward kinematics.
    sigmas : numpy.ndarray, shape (m,)
        Row sigmas (only their ratios within a pose's rows weigh its fit).
    session : numpy.ndarray of int, shape (n,), optional

    Returns
    -------
    list of dict
        Per gross reading: ``row`` (0-based pose), ``pose`` (label), ``line`` (file line or None),
        ``sensor`` (the reading's column: ``l1``, ``bb2``, ``mocap.z``), ``residual`` (modelled minus
        read at the pose the other readings give, less its column's median; length units or radians) and
        ``normalized`` (the same in robust standard deviations of its kind; a calibration result gives
        it in the fit's sigmas, as its other outliers).
    """
    from .calibration.ml import refine_poses  # here: the calibration package imports this module
    from .model.evaluation import evaluate
    from .model.rows import RowLayout

    layout = RowLayout.of(geometry)
    kinds = np.array(layout.kinds)

    def residuals(rows, pose_rows, weight_rows):
        """Residuals (k, m) at ``pose_rows`` refitted to the readings of ``rows`` with ``weight_rows``."""
        subset = data.subset(rows)
        part = None if session is None else session[rows]
        fitted = refine_poses(geometry, pose_rows, subset, weight_rows, session=part)
        evaluation = evaluate(geometry, fitted, subset, jacobians=False, session=part)
        return np.where(evaluation.valid, evaluation.residuals, np.nan)

    evaluation = evaluate(geometry, poses, data, jacobians=False, session=session)
    weights = evaluation.valid / sigmas
    first = np.where(evaluation.valid, evaluation.residuals, np.nan)
    group = np.zeros(data.count, int) if session is None else np.asarray(session)
    centre, scale = np.zeros(first.shape), np.ones(first.shape)
    with np.errstate(all="ignore"):
        # each column less its median (a start geometry's error is much the same at every pose: a
        # sensor target 25 mm off reads 25 mm off everywhere), scaled by its kind's spread about it;
        # per session (an instrument set up again is off by its own move there)
        for part in np.unique(group):
            rows = group == part
            block = first[rows]
            read = np.isfinite(block).any(axis=0)  # columns with a reading
            middle = np.zeros(kinds.size)
            middle[read] = np.nanmedian(block[:, read], axis=0)
            spread = np.ones(kinds.size)
            for kind in set(kinds):
                values = np.abs(block[:, kinds == kind] - middle[kinds == kind])
                values = values[np.isfinite(values)]
                spread[kinds == kind] = 1.4826 * np.median(values) if values.size else np.inf
            centre[rows], scale[rows] = middle, np.maximum(spread, sigmas)  # at least the rows' noise
        normalized = np.abs(first - centre) / scale
    valid = np.isfinite(first)
    candidates = np.flatnonzero((np.nan_to_num(normalized) > GROSS).any(axis=1) & (valid.sum(axis=1) >= 8))
    if not candidates.size:
        return []
    # one trial per candidate pose, reading left out and start: the pose's own start (which the wild
    # reading may have pulled) and its neighbours' in the file (a sequence moves little from row to row)
    rows, columns, starts = [], [], []
    for row in candidates:
        for column in np.flatnonzero(valid[row]):
            for neighbour in (row, max(row - 1, 0), min(row + 1, data.count - 1)):
                rows.append(row)
                columns.append(column)
                starts.append(neighbour)
    rows, columns, starts = np.array(rows), np.array(columns), np.array(starts)
    trials = weights[rows]
    trials[np.arange(rows.size), columns] = 0.0
    with np.errstate(all="ignore"):
        left_out = (residuals(rows, poses[starts], trials) - centre[rows]) / scale[rows]
    cost = np.sum((np.nan_to_num(left_out * scale[rows]) * trials) ** 2, axis=1)  # of the readings kept
    signed = left_out[np.arange(rows.size), columns]
    found = []
    for row in candidates:
        trials_of = [np.flatnonzero((rows == row) & (columns == column)) for column in np.flatnonzero(valid[row])]
        chosen = np.array([trial[np.argmin(cost[trial])] for trial in trials_of])  # the start fitting best
        best = chosen[np.argmin(cost[chosen])]  # the reading whose leaving out fits the others best
        if not (abs(signed[best]) > GROSS and STANDS_OUT**2 * cost[best] < np.median(cost[chosen])):
            continue
        column = int(columns[best])
        found.append({"row": int(row), "pose": data.labels[row],
                      "line": None if data.lines is None else data.lines[row], "sensor": layout.names[column],
                      "residual": float(signed[best] * scale[row, column]), "normalized": float(signed[best])})
    return found



def leave_out(geometry: Geometry, data: Measurements, found: list[dict]) -> tuple[Measurements, np.ndarray]:
    """``data`` without the gross readings ``found``: each treated as a missing reading.

    A sensor's reading is blanked (NaN), a tracker's reading at that pose too (all its coordinates:
    one reading); an encoder is always read, so its pose (row) is left out.

    Parameters
    ----------
    geometry : Geometry
        For the columns' names (``l1``, ``bb2``, ``mocap.z``).
    data : Measurements
    found : list of dict
        Entries with ``row`` (0-based, of ``data``) and ``sensor`` (:func:`gross_readings`).

    Returns
    -------
    Measurements
        The readings kept.
    numpy.ndarray of int
        The rows of ``data`` kept, in order.
    """
    sensors = data.sensors.copy()
    trackers = {name: values.copy() for name, values in data.trackers.items()}
    dropped = set()
    for entry in found:
        row, name = entry["row"], entry["sensor"]
        if name in geometry.sensor_names:
            sensors[row, geometry.sensor_names.index(name)] = np.nan
        elif name.split(".")[0] in trackers:
            trackers[name.split(".")[0]][row] = np.nan
        else:  # an encoder
            dropped.add(row)
    kept = np.setdiff1d(np.arange(data.count), sorted(dropped))
    blanked = Measurements(encoders=data.encoders, sensors=sensors, trackers=trackers, labels=data.labels,
                           true_poses=data.true_poses, source=data.source, lines=data.lines)
    return (blanked.subset(kept) if dropped else blanked), kept


def fitted_gross(residuals: np.ndarray, sigmas: np.ndarray, kinds, names, data: Measurements) -> dict | None:
    """The one reading a fit left far off while it fits the others: gross, or None.

    A linear fit takes up a gross reading with its parameters wherever the data see a direction weakly
    (the joints' z on the paper's sequence), so the fit looks clean but for that one reading. Normalized
    residuals are judged in robust standard deviations of their kind (1.4826 times the median absolute
    value, at least 1): the largest is gross beyond :data:`FITTED_GROSS` when at most :data:`FITTED_FEW`
    of the readings are beyond 5.

    Parameters
    ----------
    residuals : numpy.ndarray, shape (n, m)
        Modelled minus read at the fit (NaN where missing); length units, radians.
    sigmas : numpy.ndarray, shape (m,)
    kinds, names : sequence of str, length m
        Each column's kind and name (:class:`~hexcal.model.rows.RowLayout`).
    data : Measurements
        The fitted readings (labels, lines).

    Returns
    -------
    dict or None
        As :func:`gross_readings`'s entries (``normalized`` in the fit's sigmas).
    """
    normalized = residuals / sigmas
    kinds = np.asarray(kinds)
    scaled = np.full(normalized.shape, np.nan)
    for kind in set(kinds.tolist()):
        block = normalized[:, kinds == kind]
        finite = block[np.isfinite(block)]
        if finite.size:
            scaled[:, kinds == kind] = block / max(1.0, 1.4826 * float(np.median(np.abs(finite))))
    scaled = np.abs(np.nan_to_num(scaled))
    if not (scaled.max(initial=0.0) > FITTED_GROSS
            and np.sum(scaled > 5.0) <= FITTED_FEW * np.isfinite(normalized).sum()):
        return None
    row, column = np.unravel_index(np.argmax(scaled), scaled.shape)
    return {"row": int(row), "pose": data.labels[row], "line": None if data.lines is None else data.lines[row],
            "sensor": names[column], "residual": float(residuals[row, column]),
            "normalized": float(normalized[row, column])}


def gross_note(data: Measurements, found: list[dict], units: str, left_out: bool = False) -> str:
    """The gross readings of :func:`gross_readings` in words: which pose (file line) and which column."""
    shown = []
    for entry in found[:_SHOWN]:
        line = f" (line {entry['line']})" if entry["line"] is not None else ""
        size = (f"{np.degrees(abs(entry['residual'])):.3g} degrees" if entry["sensor"].endswith((".rx", ".ry", ".rz"))
                else f"{abs(entry['residual']):.4g} {units}")
        shown.append(f"pose {entry['pose']}{line} {entry['sensor']} ({size} off what the pose's other readings give)")
    more = f" and {len(found) - _SHOWN} more" if len(found) > _SHOWN else ""
    prefix = f"{data.source}: " if data.source else ""
    plural = len(found) > 1
    if left_out:
        encoder = any(entry["sensor"] in _ENCODERS for entry in found)
        return (f"{prefix}gross reading{'s' if plural else ''} LEFT OUT of the fit: {', '.join(shown)}{more}: a "
                f"mistyped cell or a wild instrument? {'they are' if plural else 'it is'} treated as missing"
                f"{' (an encoder by its whole pose)' if encoder else ''}; correct the file, or --keep-gross to fit "
                f"{'them' if plural else 'it'} anyway")
    return (f"{prefix}gross reading{'s' if plural else ''}: {', '.join(shown)}{more}: a mistyped cell or a "
            "wild instrument? correct it, or leave it out (blank a sensor or tracker cell, remove the row of an "
            "encoder); a fit with it may end far off, robust loss or not")


def merge_outliers(gross: list[dict], flagged: list[dict]) -> list[dict]:
    """One outlier list: the gross readings first (each once, marked ``gross``), then the other flagged ones.

    A gross reading left out of the fit keeps its ``left_out`` and ``read`` keys.
    """
    merged, seen = [], set()
    for entry in gross:
        key = (entry["pose"], entry["sensor"])
        if key not in seen:
            seen.add(key)
            merged.append({"pose": entry["pose"], "sensor": entry["sensor"], "residual": entry["residual"],
                           "normalized": entry["normalized"], "line": entry["line"], "gross": True,
                           **{k: entry[k] for k in ("left_out", "read") if k in entry}})
    return merged + [entry for entry in flagged if (entry["pose"], entry["sensor"]) not in seen]
