"""The mirror twin: a second geometry that explains distance readings exactly.

Distances are unchanged by reflections. Reflect every base-frame point through a plane (``x -> M x +
c``) and every platform point through a plane of the platform frame (``p -> N p + d``), and move each
pose to ``R' = M R N``, ``h' = M h + M R d + c`` (``R'`` is a proper rotation: two reflections). Then
``h' + R' p' = M (h + R p) + c`` for every platform point, so every limb length and every sensor
distance is the same as before. A parameter that is not free must not move, so the twin exists when
the fixed base-frame points lie in one plane and the fixed platform points lie in one plane — always
so with three distance sensors whose targets and points are fixed (three points span a plane), and
always when both frames are free (then the twin is the mirror image of the whole set-up).

The data cannot tell the twins apart; the start estimate can. :func:`nearer_twin` keeps whichever of
the solution and its twin lies clearly nearer the start (by :data:`CLEARLY_NEARER`), and the solution
when neither does. A start on the wrong side leads to the wrong twin;
what tells them apart physically is where the platform is: :func:`describe_images` gives the height
of the platform joints over the plane of the base joints in each (on the +z side of the base frame,
where a platform normally is) and that of the sensor targets.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Geometry, pack, parse_groups, unpack
from ..model.frames import align_free_frames
from ..model.sessions import SessionGeometry
from ..rotation import angles_from_matrix, split_pose

__all__ = ["CLEARLY_NEARER", "describe_images", "mirror_twin", "nearer_twin"]

#: The twin replaces the solution only when its distance to the start is below this share of the
#: solution's. A start far off can be as near one as the other: of the 200 of 202 starts 200 mm off
#: (reproduce's multistart, seeds 0 and 1) that reach the truth, the truth is 33-88 mm (rms) from its
#: start and its twin 76-130 mm; in one the twin is 76.4 mm off and the truth, where the solver had
#: ended, 78.0 mm, and the twin (the platform below the base) was reported before this margin.
CLEARLY_NEARER = 0.8


def _best_fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Unit normal and centroid of the least-squares plane of ``points`` (k, 3), and how far they leave it.

    The last is the smallest singular value of the centred points (0 for fewer than three points).
    """
    centre = points.mean(axis=0)
    _, singular, vectors = np.linalg.svd(points - centre)
    return vectors[-1], centre, float(singular[2]) if singular.size == 3 else 0.0


def _plane(points: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Unit normal and a point of the plane through ``points`` (best fit), or None if they span 3-D."""
    normal, centre, spread = _best_fit_plane(points)
    if len(points) >= 3 and spread > 1e-9 * scale * np.sqrt(len(points)):
        return None
    return normal, centre


def _reflection(normal: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x -> M x + c``: reflection through the plane with ``normal`` through ``point``."""
    matrix = np.eye(3) - 2.0 * np.outer(normal, normal)
    return matrix, 2.0 * normal * (normal @ point)


def _side_plane(fixed: list[np.ndarray], every: list[np.ndarray], scale: float):
    """The mirror plane of one side: through the fixed points, or the best fit of all when none is fixed.

    None when the fixed points do not determine a single plane (they span 3-D, or there are one or
    two of them, which leaves a family of planes).
    """
    fixed_points = np.concatenate(fixed) if fixed else np.zeros((0, 3))
    if len(fixed_points) == 0:
        return _plane(np.concatenate(every), scale) or (np.array([0.0, 0.0, 1.0]), np.zeros(3))
    if len(fixed_points) < 3:
        return None
    return _plane(fixed_points, scale)


def mirror_twin(geometry: Geometry, poses: np.ndarray, free) -> tuple[Geometry, np.ndarray] | None:
    """The mirror twin of a distance-sensor set-up, or None when the fixed parameters rule it out.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
    free : str or sequence of str
        Free parameter groups: the others must not move.

    Returns
    -------
    (Geometry, numpy.ndarray (n, 6)) or None
        None also for set-ups with trackers (they measure orientation or 3-D position in a frame,
        which a reflection changes).
    """
    reflected = _reflected(geometry, free)
    if reflected is None:
        return None
    twin, base_reflection, platform_reflection = reflected
    return twin, _pose_vectors(*_twin_frames(split_pose(poses), base_reflection, platform_reflection))


def _reflected(geometry: Geometry, free):
    """``(twin geometry, base reflection, platform reflection)`` or None; see :func:`mirror_twin`.

    Each reflection is ``(matrix, shift)``: ``x -> matrix x + shift`` in its own frame. None too for a
    geometry of several layouts (:mod:`~hexcal.model.sessions`): the start tells the twins apart
    there only layout by layout, which is not done.
    """
    if geometry.trackers or isinstance(geometry, SessionGeometry):
        return None
    groups = set(parse_groups(free, allow_empty=True))
    scale = geometry.size
    base_fixed = ([] if "base" in groups else [geometry.base_joints]) + (
        [] if "targets" in groups or not geometry.sensor_count else [geometry.sensor_base_points])
    platform_fixed = ([] if "platform" in groups else [geometry.platform_joints]) + (
        [] if "sensors" in groups or not geometry.sensor_count else [geometry.sensor_platform_points])
    base_plane = _side_plane(base_fixed, [geometry.base_joints, geometry.sensor_base_points], scale)
    platform_plane = _side_plane(platform_fixed, [geometry.platform_joints, geometry.sensor_platform_points],
                                 scale)
    if base_plane is None or platform_plane is None:
        return None
    base_matrix, base_shift = _reflection(*base_plane)
    platform_matrix, platform_shift = _reflection(*platform_plane)
    # the reflection of a valid geometry's points: built without validating them again (a third of the check)
    full, layout = pack(geometry), geometry.layout
    for group, points, (matrix, shift) in (
            ("base", geometry.base_joints, (base_matrix, base_shift)),
            ("targets", geometry.sensor_base_points, (base_matrix, base_shift)),
            ("platform", geometry.platform_joints, (platform_matrix, platform_shift)),
            ("sensors", geometry.sensor_platform_points, (platform_matrix, platform_shift))):
        full[layout.indices([group])] = (points @ matrix.T + shift).ravel()
    return unpack(geometry, full, checked=False), (base_matrix, base_shift), (platform_matrix, platform_shift)


def _twin_frames(frames, base_reflection, platform_reflection) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and rotations (n, 3, 3) of the mirror twin's poses: the platform frame reflected, seen
    from the reflected base; ``frames`` are the solution's (:func:`~hexcal.rotation.split_pose` of its poses,
    formed once for both images)."""
    (base_matrix, base_shift), (platform_matrix, platform_shift) = base_reflection, platform_reflection
    position, rotation = frames
    twin_rotation = base_matrix @ rotation @ platform_matrix
    twin_position = (position @ base_matrix.T + (rotation @ platform_shift) @ base_matrix.T + base_shift)
    return twin_position, twin_rotation


def _pose_vectors(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Poses (n, 6) from positions (n, 3) and rotation matrices (n, 3, 3)."""
    return np.concatenate([position, angles_from_matrix(rotation)], axis=1)


def _distance_to(geometry: Geometry, start: Geometry, free) -> float:
    """RMS distance of the free points to the start, after fitting the frames the data leave free."""
    aligned, _ = align_free_frames(geometry, start, free)
    groups = set(parse_groups(free, allow_empty=True))
    pairs = [("base", "base_joints"), ("platform", "platform_joints"), ("sensors", "sensor_platform_points"),
             ("targets", "sensor_base_points")]
    differences = [getattr(aligned, attribute) - getattr(start, attribute)
                   for group, attribute in pairs if group in groups]
    if not differences:
        return 0.0
    return float(np.sqrt(np.mean(np.concatenate(differences) ** 2)))


def nearer_twin(start: Geometry, geometry: Geometry, poses: np.ndarray, free):
    """``(geometry, poses, images)``: the solution, or its mirror twin when that is clearly nearer the start.

    Clearly: its distance to the start (rms over the free points, after fitting the frames the data
    leave free) below :data:`CLEARLY_NEARER` times the solution's; a start about as far from both does
    not tell them apart, and the image the solver reached from it is kept.

    ``images`` is :func:`describe_images`' account of the one returned and the other (its
    ``flipped``: the twin is returned), or None when there is no twin.
    """
    reflected = _reflected(geometry, free)
    if reflected is None:
        return geometry, poses, None
    frames = split_pose(poses)
    twin, twin_frames = reflected[0], _twin_frames(frames, *reflected[1:])
    if not _distance_to(twin, start, free) < CLEARLY_NEARER * _distance_to(geometry, start, free):
        return geometry, poses, _images(geometry, frames, twin, twin_frames, flipped=False)
    return twin, _pose_vectors(*twin_frames), _images(twin, twin_frames, geometry, frames, flipped=True)


def _heights(geometry: Geometry, position: np.ndarray, rotation: np.ndarray) -> tuple[float, float]:
    """Mean height of the platform joints' centroid, and height of the targets' centroid, over the base plane.

    The base plane is the best fit of the base joints, its normal turned to the +z side of the base
    frame; heights are in length units, the platform's averaged over the poses given by their
    positions (n, 3) and rotations (n, 3, 3).
    """
    normal, centre, _ = _best_fit_plane(geometry.base_joints)
    normal = -normal if normal[2] < 0 else normal
    platform = position + rotation @ geometry.platform_joints.mean(axis=0)
    targets = (geometry.sensor_base_points.mean(axis=0) - centre) @ normal if geometry.sensor_count else np.nan
    return float(np.mean((platform - centre) @ normal)), float(targets)


def describe_images(geometry: Geometry, poses: np.ndarray, free, flipped: bool = False) -> dict | None:
    """What tells a result from its mirror twin, for the summary and the user; None when there is no twin.

    Parameters
    ----------
    geometry : Geometry
        The result, in the frame the solver worked in (near the start's: "up" is its +z).
    poses : numpy.ndarray, shape (n, 6)
    free : str or sequence of str
    flipped : bool
        Whether the solver had ended at the twin and the result is the image nearer the start.

    Returns
    -------
    dict or None
        ``platform_height`` and ``mirror_platform_height`` (the platform joints' centroid over the
        base joints' plane at the mean pose, length units, + on the base frame's +z side),
        ``targets_height`` and ``mirror_targets_height`` (the sensor targets' centroid likewise),
        ``flipped``, ``note`` (one sentence saying all that) and ``warning`` (True when the result has
        the platform below the base and its twin above: the start was probably on the wrong side).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence
    >>> g = example_geometry()
    >>> images = describe_images(g, paper_sequence(g), "base,platform")
    >>> round(images["platform_height"]), round(images["mirror_platform_height"]), images["warning"]
    (184, -184, False)
    """
    reflected = _reflected(geometry, free)
    if reflected is None:
        return None
    frames = split_pose(poses)
    return _images(geometry, frames, reflected[0], _twin_frames(frames, *reflected[1:]), flipped)


def _images(geometry: Geometry, frames, twin: Geometry, twin_frames, flipped: bool) -> dict:
    """:func:`describe_images` of ``geometry`` and its ``twin`` at their poses' ``(positions, rotations)``.

    The twin's heights come from its rotation matrices: no Euler angles (nor scipy, which a
    calibration needs nowhere else) to go through.
    """
    platform, targets = _heights(geometry, *frames)
    mirror_platform, mirror_targets = _heights(twin, *twin_frames)
    units = geometry.units

    def where(height: float) -> str:
        return f"{abs(height):.4g} {units} {'above' if height >= 0 else 'below'}"

    warning = platform < 0 < mirror_platform
    note = (f"mirror image: the readings have a second, mirrored solution; this result has the platform "
            f"{where(platform)} the base joints' plane at the mean pose, its mirror image {where(mirror_platform)}")
    if geometry.sensor_count:
        note += f" (sensor targets {where(targets)} that plane here, {where(mirror_targets)} in the image)"
    if flipped:
        note += "; the solver had ended at the image, the one nearer the start estimate is reported"
    if warning:
        note += ("; if the platform is above the base, this is the wrong image: start from a geometry with the "
                 "platform above the base")
    return {"flipped": flipped, "warning": warning, "platform_height": platform,
            "mirror_platform_height": mirror_platform, "targets_height": targets,
            "mirror_targets_height": mirror_targets, "note": note}
