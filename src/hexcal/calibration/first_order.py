"""A start estimate that explains the readings to first order: the ml method's fallback for far starts.

For small motions about a reference pose ``q0`` the leg lengths and the sensor readings change
linearly with the pose: ``dL = S dq`` (leg Jacobian, Eq. 2.4) and ``dd = B dq`` (sensor Jacobian,
Eq. 3.4). Eliminating ``dq`` gives ``dd = B S^{-1} dL``: how each sensor reading responds to each leg
length. That ``n_r x 6`` influence matrix is a property of the geometry at ``q0``, and the data measure
it without knowing any pose: it is the least-squares fit of the sensor changes on the leg-length
changes between the rows (quadratic terms of ``dL`` included so that the curvature of larger motions
does not bias it). With the leg lengths and sensor readings at the reference row, this gives
``6 n_r + 6 + n_r`` equations in the free parameters and ``q0``.

These are the best-determined combinations of the parameters: the data fix them to first order in
the motion, while everything else (where each joint sits along its limb, the second-order effects)
only shows through the curvature. A start that is wrong in them is what makes the ml fit end in a
wrong local minimum: on the Free-Hex paper sequence, starts with every joint up to 200 mm off reach
the truth 1 time in 5; the same starts with only their error in the 18 best-determined directions of
the information matrix removed (an experiment that knows the truth) reach it 11 times in 12. The
start returned here is the start estimate moved the least (a weak pull towards it, relative weight
:data:`PULL`) so that it meets the first-order equations, with ``q0`` started at the zero pose.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ..geometry import Geometry, pack, unpack
from ..kinematics import leg_jacobian, leg_lengths, sensor_distances, sensor_jacobian
from ..measurements import Measurements
from .model import length_equivalents

__all__ = ["PULL", "first_order_start"]

#: Default weight of the pull towards the start estimate (per unit of length moved), relative to the
#: first-order equations (length units): it only picks one solution among the many that meet them.
PULL = 1e-3
#: Function evaluations of the least-squares fit (each a handful of 6 x 6 products).
_EVALUATIONS = 300


def _leg_lengths_from_readings(geometry: Geometry, encoders: np.ndarray) -> np.ndarray:
    return geometry.offsets + geometry.encoder_scale * encoders


def _reference_row(data: Measurements) -> int | None:
    """The complete row whose encoders are nearest the median reading of every limb, or None."""
    complete = np.flatnonzero(np.all(np.isfinite(data.sensors), axis=1) & np.all(np.isfinite(data.encoders), axis=1))
    if complete.size == 0:
        return None
    spread = np.abs(data.encoders[complete] - np.median(data.encoders[complete], axis=0))
    return int(complete[np.argmin(np.sum(spread**2, axis=1))])


def measured_influence(geometry: Geometry, data: Measurements, reference: int) -> tuple[np.ndarray, float] | None:
    """The sensors' response to the leg lengths, fitted on the data about ``reference``.

    Parameters
    ----------
    geometry : Geometry
        Supplies the offsets and encoder scales that turn readings into leg lengths.
    data : Measurements
    reference : int
        Row the changes are taken from.

    Returns
    -------
    influence : numpy.ndarray, shape (6, n_r)
        ``d reading_j / d length_i``.
    amplitude : float
        RMS leg-length change over the rows (length units): the size of the motions the fit saw.
    None
        When some sensor has too few readings for the fit (6 linear and 21 quadratic terms).
    """
    changes = _leg_lengths_from_readings(geometry, data.encoders)
    changes = changes - changes[reference]
    upper = np.triu_indices(6)
    design = np.concatenate([changes, (changes[:, :, None] * changes[:, None, :])[:, upper[0], upper[1]]], axis=1)
    influence = np.empty((6, data.sensors.shape[1]))
    for sensor, readings in enumerate(data.sensors.T):
        rows = np.isfinite(readings) & np.all(np.isfinite(design), axis=1)
        if np.sum(rows) <= design.shape[1]:
            return None
        coefficients, *_ = np.linalg.lstsq(design[rows], readings[rows] - readings[reference], rcond=None)
        influence[:, sensor] = coefficients[:6]
    valid = np.all(np.isfinite(changes), axis=1)
    return influence, float(np.sqrt(np.mean(changes[valid] ** 2)))


def model_influence(geometry: Geometry, pose: np.ndarray) -> np.ndarray:
    """``d reading_j / d length_i = (B S^{-1})^T`` at ``pose``, shape (6, n_r) (least squares when S is singular)."""
    legs = leg_jacobian(geometry, pose)
    sensors = sensor_jacobian(geometry, pose)
    return np.linalg.lstsq(legs.T, sensors.T, rcond=None)[0]


def first_order_start(start: Geometry, data: Measurements, free_indices: np.ndarray,
                      pull: float = PULL) -> Geometry | None:
    """The start estimate moved the least so that it explains the readings to first order.

    Parameters
    ----------
    start : Geometry
        The start estimate; its parameters outside ``free_indices`` are kept.
    data : Measurements
    free_indices : numpy.ndarray of int
        Full-layout indices of the free parameters.
    pull : float
        Weight of the pull towards ``start`` (see :data:`PULL`); a weaker pull lets the result move
        further from ``start`` towards a closer fit of the equations.

    Returns
    -------
    Geometry or None
        None when the first-order equations do not apply: no distance sensors, trackers (their
        readings are not distances), or too few complete rows for the influence fit.

    Examples
    --------
    >>> from hexcal.simulation import example_geometry, paper_sequence, perturb, simulate
    >>> truth = example_geometry("reference")
    >>> data = simulate(truth, paper_sequence(truth))
    >>> free = truth.layout.indices(["base", "platform"])
    >>> start = perturb(truth, "base,platform", 200.0, rng=1)
    >>> moved = first_order_start(start, data, free)
    >>> bool(np.sqrt(np.mean((pack(moved) - pack(truth)) ** 2)) < np.sqrt(np.mean((pack(start) - pack(truth)) ** 2)))
    True
    """
    if not start.sensor_count or start.trackers:
        return None
    reference = _reference_row(data)
    if reference is None:
        return None
    measured = measured_influence(start, data, reference)
    if measured is None:
        return None
    influence, amplitude = measured
    lengths_at_reference = _leg_lengths_from_readings(start, data.encoders[reference])
    readings_at_reference = data.sensors[reference]
    # every unknown as a length: parameters by their length equivalents, angles of q0 as arc length
    units = np.concatenate([length_equivalents(start, free_indices, data), np.ones(3), np.full(3, start.size)])
    values = pack(start)
    initial = np.concatenate([values[free_indices], np.zeros(6)])

    def geometry_at(unknowns: np.ndarray) -> Geometry:
        moved = values.copy()
        moved[free_indices] = unknowns[:-6]
        return unpack(start, moved, checked=False)

    def equations(unknowns: np.ndarray) -> np.ndarray:
        geometry, pose = geometry_at(unknowns), unknowns[-6:]
        return np.concatenate([
            amplitude * (model_influence(geometry, pose) - influence).ravel(),
            leg_lengths(geometry, pose) - lengths_at_reference,
            sensor_distances(geometry, pose) - readings_at_reference,
            pull * units * (unknowns - initial)])

    with np.errstate(all="ignore"):
        if not np.all(np.isfinite(equations(initial))):
            return None
        fit = least_squares(equations, initial, method="trf", x_scale=1.0 / units, max_nfev=_EVALUATIONS)
    return geometry_at(fit.x) if np.all(np.isfinite(fit.x)) else None
