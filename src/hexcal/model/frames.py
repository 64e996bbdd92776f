"""Reference frames the data cannot see, and the conventions that fix them (paper Section 4).

Distance readings, limb lengths and tracker readings are unchanged when every base-frame quantity
(base joints ``F_i``, targets ``T_j``, tracker frames) and every pose are moved by one rigid motion
``G``: ``|G h + G R m - G f| = |h + R m - f|``. So when all base-frame quantities are free, six
directions of the parameter space are invisible; likewise for the platform frame when the platform
joints ``m_i``, sensor points ``s_j`` and tracker tools are all free (``pose -> pose * G^{-1}``).

The solvers never step along such directions (their steps are minimum-norm, like the paper's
pseudo-inverse); once converged, the result is moved into the frame the convention asks for:

* ``"paper"`` (Section 4): the base frame has its origin at joint ``F_a``, its X axis through
  ``F_b`` and ``F_c`` in its XY plane (positive Y side). Equivalently the six coordinates
  ``F_a.x, F_a.y, F_a.z, F_b.y, F_b.z, F_c.z`` are zero. The platform frame, when free, is fixed
  the same way by the platform joints ``m_a, m_b, m_c``. ``(a, b, c)`` default to joints 1, 2, 3.
* ``"start"``: each free frame is placed where its points best fit (least squares, all free points
  of that frame) the start estimate: the result stays as close as possible to the user's frame.

With the paper's convention six coordinates per free frame carry no information (their variance is
zero by construction), and the covariance is computed with them held fixed. With ``"start"`` nothing
is held: the fit fixes the frame by six conditions on all its points together. To first order a
change ``dx_i`` of the points ``x_i`` leaves the fitted frame where it is when it has no net
translation and no net rotation, ``sum_i dx_i = 0`` and ``sum_i x_i x dx_i = 0``
(:func:`fit_conditions`), and the covariance is that of the parameters restricted to the changes
that meet them: ``C = S (S^T H S)^{-1} S^T``, the columns of ``S`` a basis of those changes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import UsageError
from ..geometry import GROUPS, SESSION_SEPARATOR, Geometry, pack, parse_groups, unpack
from ..rotation import angles_from_matrix, compose_poses, invert_poses, skew, split_pose
from .sessions import SessionGeometry, session_slices

__all__ = [
    "FrameFix",
    "align_free_frames",
    "align_rigid",
    "apply_base_transform",
    "apply_platform_transform",
    "check_convention",
    "convention_transform",
    "fit_conditions",
    "frames_per_session",
    "free_frames",
    "rigid_fit",
]

CONVENTIONS = ("paper", "start")

#: The base-frame and platform-frame groups (see :func:`free_frames`).
BASE_SIDE = ("base", "targets", "tracker-frames")
PLATFORM_SIDE = ("platform", "sensors", "tracker-tools")


@dataclass(frozen=True)
class FrameFix:
    """How the frames left free by a calibration were fixed.

    Attributes
    ----------
    base_free, platform_free : bool
        Whether the free set leaves that frame undetermined.
    convention : str
        ``"paper"`` or ``"start"``.
    joints : tuple of int
        The 1-based joints ``(a, b, c)`` of the paper convention.
    sessions : int
        Number of sessions (layouts) of the calibration.
    base_per_session, platform_per_session : bool
        Whether each session has that frame on its own (every free quantity of that side is per
        session, :mod:`hexcal.model.sessions`): then each session's frame is fixed by its own
        joints, else the first session's fix all.
    held : tuple of str
        Parameter names held at zero by the paper convention (``limb1.base.x~2`` for a later
        session's own frame).
    """

    base_free: bool
    platform_free: bool
    convention: str
    joints: tuple[int, int, int]
    sessions: int = 1
    base_per_session: bool = False
    platform_per_session: bool = False

    @classmethod
    def of(cls, geometry: Geometry, free, convention: str, joints, sessions: int = 1,
           per_session: tuple[str, ...] = ()) -> FrameFix:
        """The fix of the frames that the ``free`` groups leave undetermined (:func:`free_frames`).

        ``sessions`` sessions with ``per_session`` groups of their own: see :func:`frames_per_session`.

        Examples
        --------
        >>> from hexcal.examples import example_geometry
        >>> FrameFix.of(example_geometry(), ("base", "targets"), "paper", (1, 2, 3)).held[:3]
        ('limb1.base.x', 'limb1.base.y', 'limb1.base.z')
        """
        base_own, platform_own = frames_per_session(geometry, free, per_session)
        return cls(*free_frames(geometry, free), convention=convention, joints=tuple(joints), sessions=sessions,
                   base_per_session=base_own, platform_per_session=platform_own)

    @property
    def held(self) -> tuple[str, ...]:
        if self.convention != "paper":
            return ()
        a, b, c = self.joints
        names = []
        for side, free, own in (("base", self.base_free, self.base_per_session),
                                ("platform", self.platform_free, self.platform_per_session)):
            if free:
                side_names = [f"limb{a}.{side}.x", f"limb{a}.{side}.y", f"limb{a}.{side}.z",
                              f"limb{b}.{side}.y", f"limb{b}.{side}.z", f"limb{c}.{side}.z"]
                names += side_names
                if own:
                    names += [f"{n}{SESSION_SEPARATOR}{k}" for k in range(2, self.sessions + 1) for n in side_names]
        return tuple(names)

    def describe(self) -> str:
        """One line for the summary's ``frame`` field."""
        if not (self.base_free or self.platform_free):
            return "defined by the fixed parameters (no frame convention needed)"
        a, b, c = self.joints
        parts = []
        for side, letter, free, own in (("base", "F", self.base_free, self.base_per_session),
                                        ("platform", "M", self.platform_free, self.platform_per_session)):
            if not free:
                continue
            whose = f"each layout's {side} frame" if own and self.sessions > 1 else f"{side} frame"
            if self.convention == "paper":
                parts.append(f"{whose} by the paper's Section 4 convention: origin at {letter}{a}, "
                             f"X axis through {letter}{b}, {letter}{c} in the XY plane"
                             + ("" if own or self.sessions == 1 else " (of the first layout)"))
            else:
                parts.append(f"{whose} placed at the least-squares fit to the start estimate")
        return "; ".join(parts)


def check_convention(frame, frame_joints) -> tuple[int, int, int]:
    """Check a ``frame`` convention name and its ``frame_joints``; the joints as ints (UsageError if bad)."""
    if frame not in CONVENTIONS:
        raise UsageError(f"frame: expected one of {', '.join(CONVENTIONS)}, got {frame!r}")
    try:
        joints = tuple(int(j) for j in frame_joints)
    except (TypeError, ValueError):
        joints = ()
    if len(joints) != 3 or len(set(joints)) != 3 or not all(1 <= j <= 6 for j in joints):
        raise UsageError(f"frame joints: expected three different limbs in 1..6, got {frame_joints}")
    return joints


def free_frames(geometry: Geometry, free) -> tuple[bool, bool]:
    """Whether the free groups leave the base frame and the platform frame undetermined.

    The base frame is free when the base joints are free and so is every other base-frame quantity
    (targets if there are distance sensors, tracker frames if there are trackers); the platform frame
    likewise with platform joints, sensor points and tracker tools.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> free_frames(example_geometry(), "base,platform,sensors,targets")
    (True, True)
    >>> free_frames(example_geometry(), "base,platform")
    (False, False)
    """
    groups = set(parse_groups(free, allow_empty=True))
    sensors = geometry.sensor_count > 0
    trackers = bool(geometry.trackers)
    base = ("base" in groups and (not sensors or "targets" in groups)
            and (not trackers or "tracker-frames" in groups))
    platform = ("platform" in groups and (not sensors or "sensors" in groups)
                and (not trackers or "tracker-tools" in groups))
    return base, platform


def frames_per_session(geometry: Geometry, free: tuple[str, ...], per_session: tuple[str, ...]) -> tuple[bool, bool]:
    """Whether each session's base frame and platform frame are invisible on their own.

    True for a side when the free set leaves that side's frame undetermined and every free group of
    that side is per session (then nothing ties one session's frame to another's).
    """
    base_free, platform_free = free_frames(geometry, free)
    present = [g for g in GROUPS if geometry.layout.indices([g]).size]

    def own(side, side_free):
        return side_free and all(g in per_session for g in side if g in present and g in free)

    return own(BASE_SIDE, base_free), own(PLATFORM_SIDE, platform_free)


def _frame_from_points(origin, on_x, in_xy, what: str) -> np.ndarray:
    """Rotation (rows = new axes in old coordinates) of the frame at ``origin`` with X towards ``on_x``."""
    x_axis = on_x - origin
    if np.linalg.norm(x_axis) == 0:
        raise UsageError(f"frame convention: {what}: the first two joints coincide; choose other joints")
    x_axis = x_axis / np.linalg.norm(x_axis)
    normal = np.cross(x_axis, in_xy - origin)
    if np.linalg.norm(normal) <= 1e-9 * np.linalg.norm(in_xy - origin):
        raise UsageError(f"frame convention: {what}: the three joints are collinear; choose other joints")
    z_axis = normal / np.linalg.norm(normal)
    return np.stack([x_axis, np.cross(z_axis, x_axis), z_axis])


def rigid_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion ``x -> R x + p`` that best maps ``source`` points onto ``target`` (Kabsch).

    Parameters
    ----------
    source, target : numpy.ndarray, shape (k, 3)

    Returns
    -------
    rotation : numpy.ndarray, shape (3, 3)
    translation : numpy.ndarray, shape (3,)
    """
    from scipy.spatial.transform import Rotation

    source_centre, target_centre = source.mean(axis=0), target.mean(axis=0)
    rotation, _ = Rotation.align_vectors(target - target_centre, source - source_centre)
    matrix = rotation.as_matrix()
    return matrix, target_centre - matrix @ source_centre


def _as_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    return np.concatenate([translation, angles_from_matrix(rotation)])


def apply_base_transform(geometry: Geometry, poses, transform: np.ndarray):
    """Re-express base-frame quantities and poses in a new base frame.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6) or None
    transform : numpy.ndarray, shape (6,)
        The old base frame as a pose in the new one: ``x_new = R x_old + p``.

    Returns
    -------
    Geometry, numpy.ndarray (n, 6) or None
    """
    position, rotation = split_pose(transform)
    moved = geometry.replace(
        base_joints=geometry.base_joints @ rotation.T + position,
        sensor_base_points=geometry.sensor_base_points @ rotation.T + position,
        trackers=tuple(replace(t, frame=compose_poses(transform, t.frame)) for t in geometry.trackers))
    new_poses = None if poses is None else compose_poses(transform, poses)
    return moved, new_poses


def apply_platform_transform(geometry: Geometry, poses, transform: np.ndarray):
    """Re-express platform-frame quantities and poses in a new platform frame.

    Parameters
    ----------
    transform : numpy.ndarray, shape (6,)
        The old platform frame as a pose in the new one: ``x_new = R x_old + p``.
    """
    position, rotation = split_pose(transform)

    def tool(t):
        if t.kind == "pose":
            return compose_poses(transform, t.tool)
        return rotation @ t.tool + position

    moved = geometry.replace(
        platform_joints=geometry.platform_joints @ rotation.T + position,
        sensor_platform_points=geometry.sensor_platform_points @ rotation.T + position,
        trackers=tuple(replace(t, tool=tool(t)) for t in geometry.trackers))
    new_poses = None if poses is None else compose_poses(poses, invert_poses(transform))
    return moved, new_poses


def _base_points(geometry: Geometry) -> np.ndarray:
    return np.concatenate([geometry.base_joints, geometry.sensor_base_points,
                           np.array([t.frame[:3] for t in geometry.trackers]).reshape(-1, 3)])


def _platform_points(geometry: Geometry) -> np.ndarray:
    tools = [t.tool[:3] for t in geometry.trackers]
    return np.concatenate([geometry.platform_joints, geometry.sensor_platform_points,
                           np.array(tools).reshape(-1, 3)])


def _point_prefixes(geometry: Geometry, side: str) -> list[str]:
    """Parameter-name stems of :func:`_base_points` (``side="base"``) or :func:`_platform_points`, in order."""
    joints = [f"limb{i}.{side}" for i in range(1, len(geometry.base_joints) + 1)]
    sensors = [f"{name}.{side}" for name in geometry.sensor_names]
    if side == "base":
        trackers = [f"{t.name}.frame" for t in geometry.trackers]
    else:
        trackers = [f"{t.name}.{'tool' if t.kind == 'pose' else 'point'}" for t in geometry.trackers]
    return joints + sensors + trackers


def fit_conditions(geometry: Geometry, fix: FrameFix, names) -> np.ndarray:
    """The first-order conditions under which the ``"start"`` convention's rigid fit does not move.

    Parameters
    ----------
    geometry : Geometry
        Where the conditions are taken (the points ``x_i`` of each free frame).
    fix : FrameFix
        Which frames are free.
    names : sequence of str
        The parameters (columns of a covariance): every point coordinate of a free frame must be
        among them.

    Returns
    -------
    numpy.ndarray, shape (len(names), 6 k)
        For ``k`` free frames, six columns each: a change ``dp`` of the parameters leaves the fit in
        place when ``conditions.T @ dp = 0``, i.e. its points have no net translation
        (``sum_i dx_i = 0``, columns 1-3) and no net rotation (``sum_i x_i x dx_i = 0``, columns 4-6).
        The columns are the rigid motions of that frame's points, so they also span what the
        readings cannot see.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> fix = FrameFix(base_free=True, platform_free=False, convention="start", joints=(1, 2, 3))
    >>> fit_conditions(g, fix, g.layout.names).shape == (len(g.layout), 6)
    True
    """
    if isinstance(geometry, SessionGeometry):
        return _session_fit_conditions(geometry, fix, names)
    names = list(names)
    columns = []
    for side, free, points in (("base", fix.base_free, _base_points), ("platform", fix.platform_free,
                                                                       _platform_points)):
        if not free:
            continue
        block = np.zeros((len(names), 6))
        for stem, point in zip(_point_prefixes(geometry, side), points(geometry), strict=True):
            rows = [names.index(f"{stem}.{axis}") for axis in "xyz"]
            block[rows, :3] = np.eye(3)
            # rotation about axis a moves the point by e_a x x: column a of the cross-product matrix -[x]_x
            block[rows, 3:] = -skew(point)
        columns.append(block)
    return np.concatenate(columns, axis=1) if columns else np.zeros((len(names), 0))


def _session_fit_conditions(geometry, fix: FrameFix, names) -> np.ndarray:
    """:func:`fit_conditions` of several sessions: the first session's, then each later session's own frames.

    A frame shared by the sessions is fitted by the first session's points (as one session); a frame
    each session has on its own (``fix.base_per_session``...) by each session's own points, named
    ``limb1.base.x~2`` for the second.
    """
    blocks = []
    for k, part in enumerate(geometry.split()):
        suffix = f"{SESSION_SEPARATOR}{k + 1}"
        own = replace(fix, base_free=fix.base_free and (k == 0 or fix.base_per_session),
                      platform_free=fix.platform_free and (k == 0 or fix.platform_per_session))
        if own.base_free or own.platform_free:
            local = names if k == 0 else [n.removesuffix(suffix) if n.endswith(suffix) else "" for n in names]
            blocks.append(fit_conditions(part, own, local))
    return np.concatenate(blocks, axis=1) if blocks else np.zeros((len(names), 0))


def convention_transform(geometry: Geometry, fix: FrameFix, start: Geometry | None = None):
    """The frame changes that put ``geometry`` into the convention of ``fix``.

    Returns
    -------
    base, platform : numpy.ndarray, shape (6,), or None
        Transforms for :func:`apply_base_transform` / :func:`apply_platform_transform` (None when that
        frame is not free).
    """
    if fix.convention not in CONVENTIONS:
        raise UsageError(f"frame convention: expected one of {', '.join(CONVENTIONS)}, got {fix.convention!r}")
    a, b, c = (j - 1 for j in fix.joints)
    transforms = []
    for free, joints, points, reference, what in (
            (fix.base_free, geometry.base_joints, _base_points, start, "base joints"),
            (fix.platform_free, geometry.platform_joints, _platform_points, start, "platform joints")):
        if not free:
            transforms.append(None)
            continue
        if fix.convention == "paper":
            axes = _frame_from_points(joints[a], joints[b], joints[c], what)
            transforms.append(_as_pose(axes, -axes @ joints[a]))
        else:
            rotation, translation = rigid_fit(points(geometry), points(reference))
            transforms.append(_as_pose(rotation, translation))
    return transforms[0], transforms[1]


def move_sessions(geometry: SessionGeometry, poses: np.ndarray | None, fix, start: Geometry | None,
                  session: np.ndarray | None) -> tuple[SessionGeometry, np.ndarray | None]:
    """:func:`apply_convention`'s frame changes for several sessions.

    A side whose frame each session has on its own (``fix.base_per_session``...) is moved session by
    session by that session's convention; a shared side by the first session's, the same for all.
    """
    geometries = list(geometry.split())
    starts = list(start.split()) if isinstance(start, SessionGeometry) else [start] * geometry.count
    rows = session_slices(session, geometry.count) if poses is not None else [None] * geometry.count
    moved_poses = None if poses is None else np.array(poses, dtype=float)
    first = convention_transform(geometries[0], fix, starts[0])
    for k, (part, reference, r) in enumerate(zip(geometries, starts, rows, strict=True)):
        own = convention_transform(part, fix, reference) if k and (fix.base_per_session or
                                                                    fix.platform_per_session) else first
        transforms = (own[0] if fix.base_per_session else first[0], own[1] if fix.platform_per_session else first[1])
        geometries[k], part_poses = _transformed(part, None if poses is None else moved_poses[r], transforms)
        if poses is not None:
            moved_poses[r] = part_poses
    return SessionGeometry.from_sessions(geometries, geometry.per_session), moved_poses


def _transformed(geometry: Geometry, poses, transforms):
    """``geometry`` and ``poses`` (or None) in new frames.

    ``transforms``: the base's and the platform's, as :func:`convention_transform` gives them (None
    keeps that frame).
    """
    base, platform = transforms
    if base is not None:
        geometry, poses = apply_base_transform(geometry, poses, base)
    if platform is not None:
        geometry, poses = apply_platform_transform(geometry, poses, platform)
    return geometry, poses


def apply_convention(geometry: Geometry, poses, fix: FrameFix, start: Geometry | None = None,
                     session: np.ndarray | None = None):
    """``geometry`` and ``poses`` moved into the frames of the convention (unchanged if none is free).

    ``session``: the 0-based session of each pose, for a geometry of several sessions.
    """
    if isinstance(geometry, SessionGeometry):
        geometry, poses = move_sessions(geometry, poses, fix, start, session)
    else:
        geometry, poses = _transformed(geometry, poses, convention_transform(geometry, fix, start))
    if fix.held:
        # the transforms leave rounding errors (~1e-13) in the held coordinates; they are zero by definition
        values = pack(geometry)
        values[[geometry.layout.index(name) for name in fix.held]] = 0.0
        geometry = unpack(geometry, values)
    return geometry, poses


def align_rigid(geometry: Geometry, reference: Geometry, base: bool = True, platform: bool = True) -> Geometry:
    """``geometry`` with its base and/or platform frame moved to best fit ``reference`` (least squares).

    Used to compare a calibration whose frames were free with a known truth.
    """
    if base:
        rotation, translation = rigid_fit(_base_points(geometry), _base_points(reference))
        geometry, _ = apply_base_transform(geometry, None, _as_pose(rotation, translation))
    if platform:
        rotation, translation = rigid_fit(_platform_points(geometry), _platform_points(reference))
        geometry, _ = apply_platform_transform(geometry, None, _as_pose(rotation, translation))
    return geometry


def align_free_frames(geometry: Geometry, reference: Geometry, free) -> tuple[Geometry, bool]:
    """``geometry`` with the frames that ``free`` leaves undetermined fitted to ``reference``.

    Returns the geometry (unchanged when no frame is free) and whether any frame was moved.
    """
    base_free, platform_free = free_frames(geometry, free)
    if not (base_free or platform_free):
        return geometry, False
    return align_rigid(geometry, reference, base=base_free, platform=platform_free), True
