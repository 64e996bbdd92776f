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
:data:`PULL`) so that it meets the first-order equations, with ``q0`` started at the zero pose (it
moves as the equations need: tens of millimetres and a few tenths of a radian on the Free-Hex). Used
as the ml method's restart (:func:`hexcal.calibration.ml.solve_ml`), it takes those starts to the
truth 78 times in 80.
"""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from ..geometry import LIMBS, Geometry, pack, unpack
from ..kinematics import paired_distances
from ..measurements import Measurements
from ..medians import median
from ..model.evaluation import length_equivalents
from ..model.sessions import SessionGeometry

__all__ = ["PLANAR", "PULL", "first_order_start", "measured_influence", "response_mismatch"]

#: Default weight of the pull towards the start estimate (per unit of length moved), relative to the
#: first-order equations (length units): it only picks one solution among the many that meet them.
PULL = 1e-3
#: Weight of the pull of each body's joints towards a plane in the flattened first-order start
#: (``planar`` of :func:`first_order_start`): 10 mm off the plane weighs as 1 mm of leg length. On
#: the Free-Hex, of three starts 200 mm off whose first-order starts all lead to wrong minima, 0.1 and
#: 1 led two to the truth (0.01: two, in 71 and 14 iterations instead of 21 and 13; 1e-3: none).
PLANAR = 0.1
#: Joints of the start that coincide (the paper's failure case) are first moved apart by this share of
#: the robot's size, towards the centroid of their set: at coincident joints the first-order equations
#: are symmetric in the two limbs, and whether the fit separates them was left to rounding (on the
#: Free-Hex with limbs 1 and 2 on one line it did or not as the data's last digits went).
SEPARATION = 1e-2
#: Function evaluations of the least-squares fit (each Jacobian is one more, batched, evaluation).
_EVALUATIONS = 300


def _reference_row(data: Measurements) -> int | None:
    """The complete row whose encoders are nearest the median reading of every limb, or None.

    Sequences that move one leg at a time from a home pose (the paper's: 240 of its 241 rows differ
    from the home row in one leg, by 1 to 10 mm) measure the influence about the home row only: about
    any other row the changes mix two legs, whose cross terms no row determines. About other rows even
    the truth's :func:`response_mismatch` is 0.4 to 1.0 (instead of 0.007), so first-order starts from
    other reference rows, or from several at once, do not help there.
    """
    complete = np.flatnonzero(np.all(np.isfinite(data.sensors), axis=1) & np.all(np.isfinite(data.encoders), axis=1))
    if complete.size == 0:
        return None
    spread = np.abs(data.encoders[complete] - median(data.encoders[complete], axis=0))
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
        ``d reading_j / d length_i``, the transpose of ``B S^{-1}``.
    amplitude : float
        RMS leg-length change over the rows (length units): the size of the motions the fit saw.
    None
        When some sensor has too few readings for the fit (6 linear and 21 quadratic terms).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> truth = example_geometry("reference")
    >>> influence, amplitude = measured_influence(truth, simulate(truth, paper_sequence(truth)), reference=0)
    >>> influence.shape, round(amplitude, 1)
    ((6, 3), 2.5)
    """
    return _influence_fit(geometry, data, reference, jointly=False)


def _influence_fit(geometry: Geometry, data: Measurements, reference: int,
                   jointly: bool) -> tuple[np.ndarray, float] | None:
    """:func:`measured_influence`; ``jointly``: one least-squares solve for all the sensors when no usable row
    misses a reading (else one per sensor, as without).

    The joint solve (one SVD of the design instead of one per sensor: 24,100 rows, 3 sensors, 35 -> 13 ms)
    gives the coefficients to a few units of rounding of the per-sensor solves, not to the bit: it serves
    the far-start check (:func:`response_mismatch`), whose threshold no such difference crosses, and not
    the first-order starts, whose fits it would move by rounding.
    """
    changes = geometry.offsets + geometry.encoder_scale * data.encoders
    changes = changes - changes[reference]
    upper = np.triu_indices(6)
    design = np.concatenate([changes, (changes[:, :, None] * changes[:, None, :])[:, upper[0], upper[1]]], axis=1)
    usable = np.all(np.isfinite(design), axis=1)
    influence = np.empty((6, data.sensors.shape[1]))
    if jointly and np.all(np.isfinite(data.sensors[usable])):
        if np.sum(usable) <= design.shape[1]:
            return None
        coefficients, *_ = np.linalg.lstsq(design[usable], data.sensors[usable] - data.sensors[reference],
                                           rcond=None)
        influence[:] = coefficients[:6]
    else:
        for sensor, readings in enumerate(data.sensors.T):
            rows = np.isfinite(readings) & usable
            if np.sum(rows) <= design.shape[1]:
                return None
            coefficients, *_ = np.linalg.lstsq(design[rows], readings[rows] - readings[reference], rcond=None)
            influence[:, sensor] = coefficients[:6]
    valid = np.all(np.isfinite(changes), axis=1)
    return influence, float(np.sqrt(np.mean(changes[valid] ** 2)))


#: The parameter group of each point array of a geometry.
_POINT_GROUPS = {"base_joints": "base", "platform_joints": "platform", "sensor_platform_points": "sensors",
                 "sensor_base_points": "targets"}


def _packed_positions(geometry: Geometry) -> dict[str, np.ndarray]:
    """Where each point array (k, 3), the offsets, encoder scales and sensor zeros sit in the packed vector."""
    layout = geometry.layout
    positions = {name: layout.indices([group]).reshape(-1, 3) for name, group in _POINT_GROUPS.items()}
    positions.update(offsets=layout.indices(["offsets"]), encoder_scale=layout.indices(["scale"]),
                     sensor_zeros=layout.indices(["sensor-zeros"]))
    return positions


def _paired(platform_points: np.ndarray, base_points: np.ndarray, poses: np.ndarray):
    """Distances and their pose Jacobians of point set ``k`` at pose ``k``, for a batch of ``k``.

    Parameters
    ----------
    platform_points, base_points : numpy.ndarray, shape (k, p, 3)
    poses : numpy.ndarray, shape (k, 6)

    Returns
    -------
    distances : numpy.ndarray, shape (k, p)
    pose_jacobian : numpy.ndarray, shape (k, p, 6)
    """
    distances, _, jacobian, _ = paired_distances(platform_points, base_points, poses, jacobian=True)
    return distances, jacobian


def _modelled_influence(legs: np.ndarray, sensors: np.ndarray) -> np.ndarray:
    """``d reading_j / d length_i = (B S^{-1})^T`` from the leg and sensor Jacobians (k, 6, 6), (k, n_r, 6).

    The pseudo-inverse keeps a singular S finite. Shape (k, 6, n_r).
    """
    return np.linalg.pinv(np.swapaxes(legs, 1, 2)) @ np.swapaxes(sensors, 1, 2)


def response_mismatch(start: Geometry, data: Measurements, poses: np.ndarray) -> float | None:
    """How far the start estimate is from explaining the readings to first order, relative (unit-free).

    The rms difference between the sensors' response to the leg lengths that the start geometry
    predicts at the reference row's pose (from ``poses``) and the response the data measure
    (:func:`measured_influence`), over the rms of the measured response. About 0.01 at the truth
    (the curvature the influence fit leaves) on the Free-Hex paper sequence with 1 µm noise, 0.67 for
    the paper's Table 2 start (a few mm off), 1.3 to 2e8 for 60 starts with every joint moved by up to
    200 mm, 0.2 to 1.7 for 20 starts 20 mm off. None when the first-order equations do not apply (see
    :func:`first_order_start`).

    Parameters
    ----------
    start : Geometry
    data : Measurements
    poses : numpy.ndarray, shape (n, 6)
        A pose per row (e.g. forward kinematics with ``start``).
    """
    if not start.sensor_count or start.trackers:
        return None
    reference = _reference_row(data)
    measured = None if reference is None else _influence_fit(start, data, reference, jointly=True)
    if measured is None or not np.all(np.isfinite(poses[reference])):
        return None
    # the limbs' and the sensors' pose Jacobians in one batch (the same numbers as one call each)
    _, jacobian = _paired(np.concatenate([start.platform_joints, start.sensor_platform_points])[None],
                          np.concatenate([start.base_joints, start.sensor_base_points])[None], poses[reference][None])
    with np.errstate(all="ignore"):
        modelled = _modelled_influence(jacobian[:, :LIMBS], jacobian[:, LIMBS:])[0]
    mismatch = float(np.sqrt(np.mean((modelled - measured[0]) ** 2) / np.mean(measured[0] ** 2)))
    return mismatch if np.isfinite(mismatch) else None


def _separated(start: Geometry, free_indices: np.ndarray) -> Geometry:
    """``start`` with each free joint that coincides with an earlier one moved by :data:`SEPARATION`."""
    free = set(free_indices.tolist())
    positions = _packed_positions(start)
    changes = {}
    for name in ("base_joints", "platform_joints"):
        points = getattr(start, name).copy()
        for later in range(1, len(points)):
            coincident = np.linalg.norm(points[:later] - points[later], axis=1) <= 1e-9 * start.size
            if coincident.any() and set(positions[name][later].tolist()) <= free:
                towards = points.mean(axis=0) - points[later]
                points[later] += SEPARATION * start.size * towards / max(np.linalg.norm(towards), 1e-300)
        changes[name] = points
    return start.replace(**changes)


def _plane_offsets(points: np.ndarray) -> np.ndarray:
    """Signed distances of each point set's points (k, p, 3) from its best-fit plane, shape (k, p).

    The plane's normal is turned to +z, so that the sign does not flip between the nearby trial
    geometries of a finite difference (an SVD leaves it to rounding).
    """
    centred = points - points.mean(axis=1, keepdims=True)
    normal = np.linalg.svd(centred)[2][:, -1]
    normal *= np.where(normal[:, 2:3] < 0, -1.0, 1.0)
    return np.einsum("kpi,ki->kp", centred, normal)


def first_order_start(start: Geometry, data: Measurements, free_indices: np.ndarray,
                      pull: float = PULL, planar: float = 0.0) -> Geometry | None:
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
    planar : float
        Weight of a pull of the base joints towards their best-fit plane, and of the platform joints
        towards theirs (per unit of length off the plane, relative to the equations), for each body
        whose joints are all free; 0 for none. Most hexapods have each body's joints nearly in a
        plane; the pull only picks, among the geometries that meet the equations, one with flatter
        bodies (:data:`PLANAR`), and nothing holds the fit that starts from it to a plane.

    Returns
    -------
    Geometry or None
        None when the first-order equations do not apply: no distance sensors, trackers (their
        readings are not distances), too few complete rows for the influence fit, or several layouts
        (:mod:`~hexcal.model.sessions`: the influence is one layout's, at one reference pose).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, perturb, simulate
    >>> truth = example_geometry("reference")
    >>> data = simulate(truth, paper_sequence(truth))
    >>> free = truth.layout.indices(["base", "platform"])
    >>> start = perturb(truth, "base,platform", 200.0, rng=1)
    >>> moved = first_order_start(start, data, free)
    >>> def rms(geometry):
    ...     return np.sqrt(np.mean((pack(geometry) - pack(truth)) ** 2))
    >>> bool(rms(moved) < rms(start))
    True
    """
    if not start.sensor_count or start.trackers or isinstance(start, SessionGeometry):
        return None
    reference = _reference_row(data)
    if reference is None:
        return None
    start = _separated(start, free_indices)
    measured = measured_influence(start, data, reference)
    if measured is None:
        return None
    influence, amplitude = measured
    readings_at_reference = data.sensors[reference]
    positions = _packed_positions(start)
    # every unknown as a length: parameters by their length equivalents, angles of q0 as arc length
    units = np.concatenate([length_equivalents(start, free_indices, data), np.ones(3), np.full(3, start.size)])
    values = pack(start)
    initial = np.concatenate([values[free_indices], np.zeros(6)])
    free = set(free_indices.tolist())
    flattened = [name for name in ("base_joints", "platform_joints")
                 if planar > 0 and set(positions[name].ravel().tolist()) <= free]

    def equations(unknowns: np.ndarray) -> np.ndarray:
        """The weighted equations for a batch of unknown vectors, shape (k, c + 6) -> (k, equations)."""
        full = np.tile(values, (len(unknowns), 1))
        full[:, free_indices] = unknowns[:, :-6]
        points = {name: full[:, positions[name]] for name in _POINT_GROUPS}
        poses = unknowns[:, -6:]
        lengths, legs = _paired(points["platform_joints"], points["base_joints"], poses)
        distances, sensors = _paired(points["sensor_platform_points"], points["sensor_base_points"], poses)
        distances[:, start.displacement_sensors] -= full[:, positions["sensor_zeros"]]  # readings, not lengths
        modelled = _modelled_influence(legs, sensors)
        lengths_at_reference = (full[:, positions["offsets"]]
                                + full[:, positions["encoder_scale"]] * data.encoders[reference])
        parts = [amplitude * (modelled - influence).reshape(len(unknowns), -1),
                 lengths - lengths_at_reference, distances - readings_at_reference,
                 pull * units * (unknowns - initial)]
        for name in flattened:
            parts.append(planar * _plane_offsets(points[name]))
        return np.concatenate(parts, axis=1)

    def jacobian(unknowns: np.ndarray) -> np.ndarray:
        """Forward differences, every column in one batch."""
        steps = np.sqrt(np.finfo(float).eps) * np.maximum(1.0, np.abs(unknowns))
        shifted = equations(unknowns + np.diag(steps))
        return ((shifted - equations(unknowns[None])) / steps[:, None]).T

    from scipy.optimize import least_squares  # here, not at the top: importing scipy takes half a second

    # scipy's own BLAS is loaded only now, after calibrate limited the loaded libraries to one thread:
    # its SVDs of this thin matrix (a few hundred rows) ran 5x slower on two threads with the cores busy
    with np.errstate(all="ignore"), threadpool_limits(limits=1, user_api="blas"):
        if not np.all(np.isfinite(equations(initial[None]))):
            return None
        try:
            fit = least_squares(lambda unknowns: equations(unknowns[None])[0], initial, jac=jacobian,
                                method="trf", x_scale=1.0 / units, max_nfev=_EVALUATIONS)
        except (ValueError, np.linalg.LinAlgError):  # a degenerate trial geometry: no start from here
            return None
    if not np.all(np.isfinite(fit.x)):
        return None
    moved = values.copy()
    moved[free_indices] = fit.x[:-6]
    return unpack(start, moved, checked=False)
