"""Simulated robots and readings: generic hexapods, pose sequences, noise, perturbed estimates.

The packaged example robot (the paper's Free-Hex) is :func:`hexcal.examples.example_geometry`.

Everything random takes an ``rng`` argument: a seed (int), a :class:`numpy.random.Generator`, or
None for fresh entropy. The same seed always gives the same poses, noise and perturbations.

Poses are ``(x, y, z, alpha, beta, gamma)`` in the geometry's length units and radians (see
:mod:`hexcal.rotation`); readings are in encoder units (encoders) and length units (sensors).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from .errors import UsageError
from .geometry import LENGTH_UNITS, LIMBS, Geometry, pack, parse_groups, strokes_known, unpack
from .kinematics import FKStatus, encoder_readings, forward_kinematics, leg_lengths, point_distances, sensor_readings
from .measurements import Measurements
from .model.trackers import tracker_readings

__all__ = [
    "leg_forces",
    "move_feet",
    "outside_strokes",
    "paper_sequence",
    "paper_sequence_readings",
    "perturb",
    "random_poses",
    "simulate",
    "symmetric_hexapod",
    "with_joint_play",
    "with_tracker_bias",
]

logger = logging.getLogger(__name__)

_DEFAULT_ANGLE_RANGE = float(np.radians(5.0))


def _generator(rng) -> np.random.Generator:
    """A Generator from a seed, a Generator (returned as is) or None."""
    try:
        return np.random.default_rng(rng)
    except (TypeError, ValueError) as error:
        raise UsageError(f"rng: expected a seed (int), a numpy Generator or None, got {rng!r}") from error


def _positive(value, what: str, allow_zero: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what}: expected a number, got {value!r}") from None
    if not np.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        expected = "a non-negative" if allow_zero else "a positive"
        raise UsageError(f"{what}: expected {expected} finite number, got {value!r}")
    return number


def _count(value, what: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise UsageError(f"{what}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _ring(radius: float, angles: np.ndarray, z: float) -> np.ndarray:
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(len(angles), z)], axis=1)


def _jitter(rng: np.random.Generator, shape: tuple[int, ...], size: float) -> np.ndarray:
    """Random displacements of uniform direction and length uniform in [0, size], shape (..., 3)."""
    directions = rng.normal(size=shape)
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return directions * rng.uniform(0.0, size, size=(*shape[:-1], 1))


def symmetric_hexapod(base_radius: float, platform_radius: float, height: float, sensors: int = 6,
                      units: str = "mm", stroke: float | None = None, rng=None) -> Geometry:
    """A generic Gough-Stewart hexapod with joints in pairs on two circles, and distance sensors.

    Base joints sit in three pairs at ``120 k +- 15`` degrees on a circle of ``base_radius`` in the
    plane z = 0; platform joints in three pairs at ``60 + 120 k +- 15`` degrees on a circle of
    ``platform_radius`` at z = ``height`` (platform frame; at the zero pose it coincides with the
    base frame). Each limb joins a base joint to the nearest platform joint of the neighbouring pair.

    Sensor ``j`` (named ``s1``, ``s2``, ...) has its target on the base on a circle of half the base
    radius at z = 0 and its point on the platform on a circle of half the platform radius at
    z = ``height / 2``, turned by +-20 degrees (alternating), so the sensors look in well-spread
    directions and neither the targets nor the points are collinear (for three sensors or more).

    Parameters
    ----------
    base_radius, platform_radius, height : float
        Positive lengths, in ``units``.
    sensors : int
        Number of distance sensors (at least 1).
    units : {"mm", "m", "um"}
    stroke : float, optional
        Encoder travel. When given, each limb's stroke is ``[0, stroke]`` and its offset makes the
        encoder read ``stroke / 2`` at the zero pose; otherwise the strokes are unknown and the
        encoders read 0 at the zero pose.
    rng : int or numpy.random.Generator, optional
        When given, every joint, sensor point and target is moved by a random vector of length up to
        2 % of ``platform_radius`` (breaking the symmetry, as a real robot would); offsets are then
        recomputed for the same zero-pose readings.

    Returns
    -------
    Geometry

    Examples
    --------
    >>> g = symmetric_hexapod(600.0, 350.0, 800.0, stroke=200.0)
    >>> np.round(encoder_readings(g, np.zeros(6)), 9)
    array([100., 100., 100., 100., 100., 100.])
    >>> g.sensor_names[:2]
    ('s1', 's2')
    """
    base_radius = _positive(base_radius, "base_radius")
    platform_radius = _positive(platform_radius, "platform_radius")
    height = _positive(height, "height")
    sensors = _count(sensors, "sensors")
    if units not in LENGTH_UNITS:
        raise UsageError(f"units: expected one of {', '.join(LENGTH_UNITS)}, got {units!r}")
    pairs = np.radians(120.0 * (np.arange(LIMBS) // 2))
    side = np.where(np.arange(LIMBS) % 2 == 0, -1.0, 1.0)
    base = _ring(base_radius, pairs + side * np.radians(15.0), 0.0)
    platform = _ring(platform_radius, pairs + side * np.radians(45.0), height)
    sensor_angles = 2.0 * np.pi * np.arange(sensors) / sensors + np.radians(20.0)
    twist = np.where(np.arange(sensors) % 2 == 0, 1.0, -1.0) * np.radians(20.0)
    targets = _ring(0.5 * base_radius, sensor_angles, 0.0)
    points = _ring(0.5 * platform_radius, sensor_angles + twist, 0.5 * height)
    if rng is not None:
        generator = _generator(rng)
        size = 0.02 * platform_radius
        base, platform, targets, points = (p + _jitter(generator, p.shape, size)
                                           for p in (base, platform, targets, points))
    zero_reading = 0.0 if stroke is None else 0.5 * _positive(stroke, "stroke")
    strokes = None if stroke is None else np.tile([0.0, float(stroke)], (LIMBS, 1))
    lengths = np.linalg.norm(platform - base, axis=1)
    name = f"symmetric hexapod {base_radius:g}/{platform_radius:g}/{height:g} {units}"
    return Geometry(base_joints=base, platform_joints=platform, offsets=lengths - zero_reading,
                    sensor_names=tuple(f"s{j + 1}" for j in range(sensors)),
                    sensor_platform_points=points, sensor_base_points=targets,
                    strokes=strokes, units=units, name=name)


def outside_strokes(geometry: Geometry, readings) -> np.ndarray:
    """Which rows of encoder readings leave a known stroke.

    Parameters
    ----------
    geometry : Geometry
    readings : array_like, shape (n, 6)
        Encoder readings, encoder units.

    Returns
    -------
    numpy.ndarray of bool, shape (n,)
        True where some limb's reading is outside its stroke (limbs of unknown stroke never are).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> outside_strokes(example_geometry(), [[30.0] * 6, [61.0] + [30.0] * 5])
    array([False,  True])
    """
    readings = np.atleast_2d(np.asarray(readings, dtype=float))
    known = strokes_known(geometry)
    low, high = geometry.strokes[known, 0], geometry.strokes[known, 1]
    values = readings[:, known]
    return np.any((values < low) | (values > high), axis=1)


def paper_sequence_readings(geometry: Geometry, step: float = 1.0, steps: int = 10,
                            repeats: int = 2) -> np.ndarray:
    """Encoder readings of the paper's pose sequence (Section 5), as ``hexcal simulate --poses paper``.

    The zero pose; then for each motor 1..6 in order, with the others at their zero-pose readings,
    that motor alone at ``+1, +2, ... +steps`` and then ``-1, ... -steps`` times ``step`` from its
    zero-pose reading; that block of ``12 * steps`` rows repeated ``repeats`` times.

    Parameters
    ----------
    geometry : Geometry
    step : float
        Motor increment in length units (divided by each limb's encoder scale).
    steps : int
        Increments each way per motor.
    repeats : int
        Times the block of ``12 * steps`` rows is repeated.

    Returns
    -------
    numpy.ndarray, shape (1 + 12 * steps * repeats, 6)
        Encoder readings, encoder units. A warning is logged when some leave a known stroke.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> readings = paper_sequence_readings(example_geometry())
    >>> readings.shape
    (241, 6)
    >>> np.round(readings[[0, 1, 11, 21]], 6)
    array([[30., 30., 30., 30., 30., 30.],
           [31., 30., 30., 30., 30., 30.],
           [29., 30., 30., 30., 30., 30.],
           [30., 31., 30., 30., 30., 30.]])
    """
    step = _positive(step, "step")
    steps = _count(steps, "steps")
    repeats = _count(repeats, "repeats")
    zero = encoder_readings(geometry, np.zeros(6))
    increments = step * np.concatenate([np.arange(1, steps + 1), -np.arange(1, steps + 1)])
    block = np.tile(zero, (LIMBS * increments.size, 1))
    for limb in range(LIMBS):
        rows = slice(limb * increments.size, (limb + 1) * increments.size)
        block[rows, limb] += increments / geometry.encoder_scale[limb]
    readings = np.vstack([zero, np.tile(block, (repeats, 1))])
    outside = outside_strokes(geometry, readings)
    if np.any(outside):
        logger.warning("paper sequence: %d of %d poses have readings outside the strokes (first: row %d)",
                       int(outside.sum()), len(readings), int(np.argmax(outside)) + 1)
    return readings


def paper_sequence(geometry: Geometry, step: float = 1.0, steps: int = 10, repeats: int = 2) -> np.ndarray:
    """The true poses of the paper's sequence: forward kinematics of :func:`paper_sequence_readings`.

    Parameters are those of :func:`paper_sequence_readings`.

    Returns
    -------
    numpy.ndarray, shape (1 + 12 * steps * repeats, 6)
        Poses, length units and radians.

    Raises
    ------
    UsageError
        When forward kinematics fails for some pose (the increments are too large for this robot).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> poses = paper_sequence(g, steps=2, repeats=1)
    >>> poses.shape, bool(np.allclose(encoder_readings(g, poses), paper_sequence_readings(g, 1.0, 2, 1)))
    ((25, 6), True)
    """
    readings = paper_sequence_readings(geometry, step, steps, repeats)
    result = forward_kinematics(geometry, readings, sequence=True)
    if not result.all_converged:
        row = int(np.flatnonzero(~result.converged)[0])
        failed = int(np.sum(~result.converged))
        status = FKStatus(result.status[row]).name.lower().replace("_", " ")
        raise UsageError(f"paper sequence: forward kinematics failed for {failed} of {len(readings)} poses "
                         f"({result.describe()}; first: row {row + 1}, {status}); "
                         "use a smaller step or fewer steps")
    return result.poses


def random_poses(geometry: Geometry, count: int, rng=None, position_range=None,
                 angle_range=_DEFAULT_ANGLE_RANGE, max_draws: int = 100) -> np.ndarray:
    """Poses drawn uniformly in a box around the zero pose, inside the known strokes.

    Parameters
    ----------
    geometry : Geometry
    count : int
        Number of poses.
    rng : int or numpy.random.Generator, optional
    position_range : float or array_like, shape (3,), optional
        Half-widths of the box in x, y, z (length units). Default: 5 % of the mean zero-pose limb
        length.
    angle_range : float or array_like, shape (3,)
        Half-widths in alpha, beta, gamma (radians). Default 5 degrees.
    max_draws : int
        Rounds of drawing (each of ``2 * missing`` candidates) before giving up.

    Returns
    -------
    numpy.ndarray, shape (count, 6)
        Length units and radians. Poses whose encoder readings leave a known stroke are redrawn.

    Raises
    ------
    UsageError
        When ``max_draws`` rounds give too few poses inside the strokes.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> poses = random_poses(example_geometry(), 5, rng=1)
    >>> poses.shape
    (5, 6)
    """
    count = _count(count, "count")
    generator = _generator(rng)
    if position_range is None:
        position_range = 0.05 * float(np.mean(leg_lengths(geometry, np.zeros(6))))
    half_widths = np.concatenate([np.broadcast_to(np.asarray(position_range, dtype=float), (3,)),
                                  np.broadcast_to(np.asarray(angle_range, dtype=float), (3,))])
    if not np.all(np.isfinite(half_widths) & (half_widths >= 0)):
        raise UsageError("position_range, angle_range: expected non-negative finite numbers, "
                         f"got {half_widths}")
    accepted: list[np.ndarray] = []
    found = 0
    for _ in range(_count(max_draws, "max_draws")):
        candidates = generator.uniform(-half_widths, half_widths, size=(2 * (count - found), 6))
        inside = candidates[~outside_strokes(geometry, encoder_readings(geometry, candidates))]
        accepted.append(inside[:count - found])
        found += len(accepted[-1])
        if found == count:
            return np.concatenate(accepted)
    raise UsageError(f"random poses: only {found} of {count} poses drawn inside the strokes after "
                     f"{max_draws} rounds; use a smaller position or angle range")


def simulate(geometry: Geometry, poses, noise_encoder: float = 0.0, noise_sensor: float = 0.0,
             rng=None, labels=None, noise_tracker: tuple[float, float] = (0.0, 0.0)) -> Measurements:
    """The readings a robot of ``geometry`` would give at ``poses``, with Gaussian noise.

    Parameters
    ----------
    geometry : Geometry
        The true robot.
    poses : array_like, shape (n, 6)
        True poses, length units and radians.
    noise_encoder : float
        Standard deviation of the encoder noise in length units (divided by each encoder scale).
    noise_sensor : float
        Standard deviation of the distance-sensor noise, length units.
    rng : int or numpy.random.Generator, optional
    labels : sequence of str, optional
        Pose labels (default: 1-based row numbers).
    noise_tracker : (float, float)
        Standard deviations of the tracker noise: position (length units, per axis) and orientation
        (radians, per axis of a body-frame rotation vector applied to the true orientation).

    Returns
    -------
    Measurements
        Encoder, sensor and tracker readings (see :attr:`Measurements.trackers`), with ``true_poses``
        set to ``poses``.

    Raises
    ------
    UsageError
        For a bad noise level.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> data = simulate(g, np.zeros((2, 6)), noise_sensor=0.001, rng=1)
    >>> data.count, data.sensors.shape
    (2, (2, 3))
    """
    from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

    noise_encoder = _positive(noise_encoder, "noise_encoder", allow_zero=True)
    noise_sensor = _positive(noise_sensor, "noise_sensor", allow_zero=True)
    noise_position, noise_orientation = (_positive(value, f"noise_tracker[{k}]", allow_zero=True)
                                         for k, value in enumerate(noise_tracker))
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 6 or not np.all(np.isfinite(poses)):
        raise UsageError(f"poses: expected finite values of shape (n, 6), got shape {poses.shape}")
    generator = _generator(rng)
    encoders = encoder_readings(geometry, poses)
    sensors = sensor_readings(geometry, poses)
    if noise_encoder > 0:
        encoders = encoders + generator.normal(0.0, noise_encoder, encoders.shape) / geometry.encoder_scale
    if noise_sensor > 0:
        sensors = sensors + generator.normal(0.0, noise_sensor, sensors.shape)
    trackers = tracker_readings(geometry, poses)
    for name, readings in trackers.items():
        if noise_position > 0:
            readings[:, :3] += generator.normal(0.0, noise_position, (len(poses), 3))
        if noise_orientation > 0 and readings.shape[1] == 7:
            turn = Rotation.from_rotvec(generator.normal(0.0, noise_orientation, (len(poses), 3)))
            quaternion = (Rotation.from_quat(readings[:, 3:]) * turn).as_quat()
            readings[:, 3:] = quaternion * np.where(quaternion[:, 3:] < 0, -1.0, 1.0)
        trackers[name] = readings
    return Measurements(encoders=encoders, sensors=sensors, trackers=trackers, labels=labels, true_poses=poses)


def move_feet(geometry: Geometry, distance: float, rng=None) -> Geometry:
    """A new layout of a reconfigurable hexapod: every base joint put down ``distance`` away.

    Each foot moves by ``distance`` (length units) in a random direction of the base frame's XY
    plane; the platform, the legs and the sensors stay.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> moved = move_feet(g, 30.0, rng=1)
    >>> np.round(np.linalg.norm(moved.base_joints - g.base_joints, axis=1), 9).tolist()
    [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]
    """
    distance = _positive(distance, "distance", allow_zero=True)
    angles = _generator(rng).uniform(0.0, 2.0 * np.pi, len(geometry.base_joints))
    shift = distance * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    return geometry.replace(base_joints=geometry.base_joints + shift)


def perturb(geometry: Geometry, groups, magnitude: float, rng=None, angle_magnitude: float = 0.0) -> Geometry:
    """A copy of ``geometry`` with the parameters of ``groups`` moved at random (a rough estimate).

    Every point (joints, sensor points, targets, tracker frame and tool positions) moves by a random
    vector of uniform direction and length uniform in ``[0, magnitude]``; every scalar (offsets,
    encoder scales) by a uniform amount in ``[-magnitude, magnitude]``; tracker angles by a uniform
    amount in ``[-angle_magnitude, angle_magnitude]``.

    Parameters
    ----------
    geometry : Geometry
    groups : str or sequence of str
        Parameter groups, e.g. ``"base,platform"`` (see :data:`hexcal.geometry.GROUPS`).
    magnitude : float
        Largest displacement, length units (for ``scale``: encoder-scale units).
    rng : int or numpy.random.Generator, optional
    angle_magnitude : float
        Largest change of a tracker angle, radians.

    Returns
    -------
    Geometry

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> moved = perturb(g, "base", 200.0, rng=1)
    >>> distances = np.linalg.norm(moved.base_joints - g.base_joints, axis=1)
    >>> bool(np.all(distances <= 200.0)), bool(np.all(moved.platform_joints == g.platform_joints))
    (True, True)
    """
    magnitude = _positive(magnitude, "magnitude", allow_zero=True)
    angle_magnitude = _positive(angle_magnitude, "angle_magnitude", allow_zero=True)
    generator = _generator(rng)
    layout = geometry.layout
    index = layout.indices(parse_groups(groups))
    values = pack(geometry).copy()
    axes = [name.rsplit(".", 1)[1] for name in layout.names]
    # points are stored x, y, z consecutively: each selected "x" starts one
    starts = np.array([k for k in index if axes[k] == "x"], dtype=int)
    points = starts[:, None] + np.arange(3)
    values[points] += _jitter(generator, points.shape, magnitude)
    angles = index[layout.angular[index]]
    values[angles] += generator.uniform(-angle_magnitude, angle_magnitude, angles.size)
    scalars = np.setdiff1d(index, np.concatenate([points.ravel(), angles]))
    values[scalars] += generator.uniform(-magnitude, magnitude, scalars.size)
    return unpack(geometry, values)


def leg_forces(geometry: Geometry, poses, centre=(0.0, 0.0, 0.0), force=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Each leg's axial force holding a load: ``force`` applied at ``centre`` (platform frame).

    Statics of the six two-force legs: ``sum_i f_i u_i = F`` and ``sum_i f_i (p_i x u_i) = c x F``,
    with ``u_i`` the leg's unit vector and ``p_i`` its platform joint (base frame).

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
    centre : array_like, shape (3,)
        Where the load acts, platform frame, length units.
    force : array_like, shape (3,)
        The load, base frame (any force unit).

    Returns
    -------
    numpy.ndarray, shape (n, 6)
        Tension positive, in the unit of ``force``.

    Examples
    --------
    >>> g = symmetric_hexapod(600.0, 350.0, 800.0)
    >>> forces = leg_forces(g, np.zeros((1, 6)), force=(0.0, 0.0, -6.0))
    >>> bool(np.all(forces < 0))  # a weight on the platform's axis compresses every leg
    True
    """
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    _, directions, _, rotation = point_distances(geometry.platform_joints, geometry.base_joints, poses, jacobian=True)
    joints = poses[:, None, :3] + geometry.platform_joints @ np.swapaxes(rotation, 1, 2)
    where = poses[:, :3] + np.asarray(centre, dtype=float) @ np.swapaxes(rotation, 1, 2)
    load = np.broadcast_to(np.asarray(force, dtype=float), where.shape)
    wrench = np.concatenate([load, np.cross(where, load)], axis=1)
    statics = np.concatenate([directions, np.cross(joints, directions)], axis=2)  # one row per leg
    # a tension t_i pulls the platform along -u_i (u_i points from the base joint to the platform
    # joint): balance with the load is sum t_i u_i = F, and the same for the moments
    return np.linalg.solve(np.swapaxes(statics, 1, 2), wrench[..., None])[..., 0]


def with_joint_play(geometry: Geometry, data: Measurements, play: float, centre=(0.0, 0.0, 0.0),
                    force=(0.0, 0.0, -1.0)) -> Measurements:
    """The readings of a robot whose joints have play: not white noise, a function of the load.

    Each leg's joint-to-joint length exceeds what its encoder says by ``play tanh(f_i / f_0)``
    (``f_i`` its force under the load, :func:`leg_forces`, at the data's true poses; ``f_0`` the std
    of all the forces): the sign follows the force direction, so it changes over the workspace, and
    the same pose always plays the same way (replicates do not see it).

    Parameters
    ----------
    geometry : Geometry
        The robot the data were simulated with (its encoder scales).
    data : Measurements
        Simulated readings with ``true_poses``.
    play : float
        Length units.
    centre, force : see :func:`leg_forces`.

    Returns
    -------
    Measurements
    """
    if data.true_poses is None:
        raise UsageError("joint play: the readings need their true poses (simulated data)")
    forces = leg_forces(geometry, data.true_poses, centre, force)
    lengths = _positive(play, "play", allow_zero=True) * np.tanh(forces / max(float(np.std(forces)), 1e-300))
    return dataclasses.replace(data, encoders=data.encoders - lengths / geometry.encoder_scale)


def with_tracker_bias(data: Measurements, name: str, amplitude: float, wavelength: float,
                      angle: float = 0.0, phases=(0.3, 1.9, 4.1)) -> Measurements:
    """The readings of a tracker whose error varies smoothly over its volume (a calibration error).

    Position ``y`` read as ``y + amplitude sin(2 pi y / wavelength + phases)`` per axis (tracker
    coordinates: the bias moves with the tracker when it is set up again); a pose tracker's orientation
    turned by the rotation vector ``angle`` times the same waves, axes rolled by one.

    Parameters
    ----------
    data : Measurements
    name : str
        The tracker.
    amplitude, wavelength : float
        Length units.
    angle : float
        Radians.
    phases : array_like, shape (3,)

    Returns
    -------
    Measurements
    """
    from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

    if name not in data.trackers:
        raise UsageError(f"tracker bias: no tracker {name!r} in the readings")
    readings = data.trackers[name].copy()
    wave = np.sin(2 * np.pi * readings[:, :3] / _positive(wavelength, "wavelength") + np.asarray(phases))
    readings[:, :3] += _positive(amplitude, "amplitude", allow_zero=True) * wave
    if readings.shape[1] == 7:
        quaternions = (Rotation.from_quat(readings[:, 3:]) * Rotation.from_rotvec(angle * np.roll(wave, 1, axis=1))
                       ).as_quat()
        readings[:, 3:] = quaternions * np.where(quaternions[:, 3:] < 0, -1.0, 1.0)
    return dataclasses.replace(data, trackers={**data.trackers, name: readings})
