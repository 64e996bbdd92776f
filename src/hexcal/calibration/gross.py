"""Gross readings: a mistyped cell or a wild instrument, found before and after a fit and left out.

One wild reading among a thousand can pull a linear fit hundreds of millimetres along a direction the
data barely see (the joints' z on the paper's sequence), with every residual of the wrong fit within a
few sigma. So :func:`gross_readings` checks each pose's readings against each other before the fit
(refitting the pose without each in turn), :func:`fitted_gross` looks once more after a converged fit,
:func:`leave_out` treats what they find as missing readings, and :func:`gross_note` says which pose
(file line), column and value, and what the model predicts there.
"""

from __future__ import annotations

import numpy as np

from ..diagnostics import ENCODER_NAMES, SHOWN
from ..geometry import Geometry
from ..measurements import Measurements
from ..medians import column_medians, median
from ..model.evaluation import evaluate
from ..model.rows import RowLayout
from .ml import refine_poses

__all__ = ["FITTED_FEW", "FITTED_GROSS", "GROSS", "STANDS_OUT", "fitted_gross", "gross_note", "gross_readings",
           "kind_spreads", "leave_out", "merge_outliers", "reading_place"]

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
            middle[read] = column_medians(block[:, read])
            spread = np.ones(kinds.size)
            for kind in set(kinds):
                values = np.abs(block[:, kinds == kind] - middle[kinds == kind])
                values = values[np.isfinite(values)]
                spread[kinds == kind] = 1.4826 * median(values) if values.size else np.inf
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


def kind_spreads(normalized: np.ndarray, kinds) -> np.ndarray:
    """Robust standard deviation of normalized residuals per kind of reading, given per column.

    Parameters
    ----------
    normalized : numpy.ndarray, shape (n, m)
        Residuals over their sigmas (NaN where missing).
    kinds : sequence of str, length m
        Each column's kind (:class:`~hexcal.model.rows.RowLayout`).

    Returns
    -------
    numpy.ndarray, shape (m,)
        1.4826 times the median absolute value over the kind's finite entries, at least 1 (a sigma stated
        too small then does not flag every reading); NaN for a kind without any.
    """
    kinds = np.asarray(kinds)
    spreads = np.full(kinds.size, np.nan)
    for kind in set(kinds.tolist()):
        block = normalized[:, kinds == kind]
        finite = block[np.isfinite(block)]
        if finite.size:
            spreads[kinds == kind] = max(1.0, 1.4826 * float(median(np.abs(finite))))
    return spreads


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
    scaled = np.abs(np.nan_to_num(normalized / kind_spreads(normalized, kinds)))
    if not (scaled.max(initial=0.0) > FITTED_GROSS
            and np.sum(scaled > 5.0) <= FITTED_FEW * np.isfinite(normalized).sum()):
        return None
    row, column = np.unravel_index(np.argmax(scaled), scaled.shape)
    return {"row": int(row), "pose": data.labels[row], "line": None if data.lines is None else data.lines[row],
            "sensor": names[column], "residual": float(residuals[row, column]),
            "normalized": float(normalized[row, column])}


def reading_place(entry: dict) -> str:
    """``'pose 5 (line 6) l1'``: the pose, file line (where known) and column of an outlier or gross reading."""
    line = f" (line {entry['line']})" if entry.get("line") is not None else ""
    return f"pose {entry['pose']}{line} {entry['sensor']}"


def gross_note(data: Measurements, found: list[dict], units: str, left_out: bool = False) -> str:
    """The gross readings of :func:`gross_readings` in words: which pose (file line) and which column."""
    shown = []
    for entry in found[:SHOWN]:
        size = (f"{np.degrees(abs(entry['residual'])):.3g} degrees" if entry["sensor"].endswith((".rx", ".ry", ".rz"))
                else f"{abs(entry['residual']):.4g} {units}")
        shown.append(f"{reading_place(entry)} ({size} off what the pose's other readings give)")
    more = f" and {len(found) - SHOWN} more" if len(found) > SHOWN else ""
    prefix = f"{data.source}: " if data.source else ""
    plural = len(found) > 1
    if left_out:
        encoder = any(entry["sensor"] in ENCODER_NAMES for entry in found)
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
