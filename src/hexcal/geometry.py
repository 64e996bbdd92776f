"""The hexapod model: a frozen :class:`Geometry`, its parameter names and groups, pack and unpack.

Frames and units
----------------
* Base joints ``F_i`` (``base_joints``) and sensor targets ``T_j`` (``sensor_base_points``) are in the
  base frame; platform joints ``m_i`` (``platform_joints``) and sensor points ``s_j``
  (``sensor_platform_points``) are in the platform frame, which coincides with the base frame at the
  zero pose.
* Limb ``i`` has length ``o_i + scale_i * l_i`` (offset, encoder scale, encoder reading).
* Sensor ``j`` reads ``|h + R s_j - t_j| - zero_j``: ``zero_j`` is 0 for a ``"distance"`` sensor (an
  absolute length, a ball-bar) and a calibratable unknown for a ``"displacement"`` sensor (a draw-wire
  sensor, an LVDT, a dial gauge: the same length less a zero the instrument does not know).
* All lengths are in ``units`` (``"mm"``, ``"m"`` or ``"um"``); angles are radians in memory.

Parameters
----------
Every calibratable quantity has a name (``limb3.base.x``, ``limb3.platform.z``, ``limb3.offset``,
``limb2.scale``, ``bb1.platform.y``, ``bb1.base.x``, ``d1.zero``, ``mocap.frame.gamma``,
``mocap.tool.z``, ``lt.point.y``) and belongs to a group (``base``, ``platform``, ``offsets``, ``scale``,
``sensors``, ``targets``, ``sensor-zeros``, ``tracker-frames``, ``tracker-tools``).
:func:`parameter_layout` lists them in one fixed order; :func:`pack` and :func:`unpack` move between a
geometry and a flat vector of any subset of groups.

What is calibrated may also be named parameter by parameter: :meth:`ParameterLayout.select` takes
groups and single names (``"base,limb3.platform.z"``) to free, and groups or names to hold fixed
(``"limb1.base.z"``); an unknown name is refused with the closest known one.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import GeometryError, GeometryPlace, UsageError

__all__ = [
    "GROUPS",
    "KINDS",
    "LENGTH_UNITS",
    "SENSOR_KINDS",
    "SESSION_SEPARATOR",
    "Geometry",
    "ParameterLayout",
    "Tracker",
    "check_free",
    "degeneracy_warnings",
    "file_degrees",
    "file_pose",
    "pack",
    "parameter_layout",
    "parse_groups",
    "split_items",
    "tolerance_values",
    "unpack",
]

#: Millimetres per unit of each accepted length unit.
LENGTH_UNITS = {"mm": 1.0, "m": 1000.0, "um": 0.001}

#: Parameter groups, in the order they appear in a parameter vector.
GROUPS = ("base", "platform", "offsets", "scale", "sensors", "targets", "sensor-zeros", "tracker-frames",
          "tracker-tools")

#: Kinds of ``[[sensor]]``: an absolute length, or a length less an unknown zero.
SENSOR_KINDS = ("distance", "displacement")

#: What a parameter is: a length (length units), an angle (radians; degrees in files) or an encoder
#: scale (dimensionless).
KINDS = ("length", "angle", "scale")

#: Joins a parameter's name and a session number in the name of its per-session copy (``limb1.base.x~2``).
SESSION_SEPARATOR = "~"

_AXES = ("x", "y", "z")
_POSE_AXES = ("x", "y", "z", "alpha", "beta", "gamma")
LIMBS = 6


def file_degrees(radians) -> np.ndarray:
    """Degrees, as written in files, that ``np.radians`` maps back to exactly ``radians`` where such a float exists.

    ``np.degrees`` then ``np.radians`` can be an ulp off: of the naive value and its two nearest
    neighbours on each side, the exact one with the shortest decimal form is taken (so an angle read
    as ``12.345`` is written back as ``12.345``). Where none is exact, the naive value is kept.

    Parameters
    ----------
    radians : array_like
        Angles, radians.

    Returns
    -------
    numpy.ndarray
        The same shape, degrees.
    """
    radians = np.asarray(radians, dtype=float)
    naive = np.degrees(radians)
    up, down = np.nextafter(naive, np.inf), np.nextafter(naive, -np.inf)
    candidates = np.stack([naive, up, down, np.nextafter(up, np.inf), np.nextafter(down, -np.inf)])
    lengths = np.vectorize(lambda value: len(repr(float(value))), otypes=[int])(candidates)
    cost = np.where(np.radians(candidates) == radians, lengths, np.iinfo(int).max)
    return np.take_along_axis(candidates, np.argmin(cost, axis=0)[None], axis=0)[0]


def file_pose(pose) -> list[float]:
    """A pose (6,) as written in files and summaries: ``x, y, z`` (length units), then the angles in degrees.

    The angles by :func:`file_degrees`, so that reading the file back gives ``pose`` exactly.

    Examples
    --------
    >>> file_pose([1.0, 2.0, 3.0, np.radians(12.345), 0.0, np.pi])
    [1.0, 2.0, 3.0, 12.345, 0.0, 180.0]
    """
    pose = np.asarray(pose, dtype=float)
    return [*pose[:3].tolist(), *file_degrees(pose[3:]).tolist()]


def _array(value, shape: tuple[int, ...], what: str, place: GeometryPlace | None = None) -> np.ndarray:
    """A read-only float copy of ``value`` with the given shape, or a GeometryError naming ``what``."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise GeometryError(f"{what}: expected numbers, got {value!r}", place) from error
    if array.shape != shape:
        raise GeometryError(f"{what}: expected shape {shape}, got {array.shape}", place)
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        raise GeometryError(f"{what}: non-finite value at index {tuple(int(i) for i in bad[0])}", place)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class Tracker:
    """An instrument that measures the platform's pose (``kind="pose"``) or one platform point.

    Attributes
    ----------
    name : str
        Unique among sensors and trackers; data columns are ``name.x`` etc.
    kind : {"pose", "point"}
    frame : numpy.ndarray, shape (6,)
        The tracker's frame in the base frame, ``(x, y, z, alpha, beta, gamma)``, lengths in the
        geometry's units, angles in radians.
    tool : numpy.ndarray, shape (6,) or (3,)
        For a pose tracker the measured body frame in the platform frame (a pose, as ``frame``);
        for a point tracker the measured point in the platform frame.
    sigma : tuple of float, optional
        Reading noise: ``(position,)`` for a point tracker, ``(position, orientation_rad)`` for a pose
        tracker. ``None`` when the geometry file states none.
    """

    name: str
    kind: str
    frame: np.ndarray
    tool: np.ndarray
    sigma: tuple[float, ...] | None = None

    def __post_init__(self):
        where = f"tracker {self.name!r}"

        def place(key: str) -> GeometryPlace:
            return GeometryPlace("tracker", name=self.name, key=key)

        if not isinstance(self.name, str) or not self.name:
            raise GeometryError(f"{where}: name must be a non-empty string")
        if self.kind not in ("pose", "point"):
            raise GeometryError(f"{where}: kind must be 'pose' or 'point', got {self.kind!r}", place("kind"))
        object.__setattr__(self, "frame", _array(self.frame, (6,), f"{where} frame", place("frame")))
        tool_shape = (6,) if self.kind == "pose" else (3,)
        tool_name = "tool" if self.kind == "pose" else "point"
        object.__setattr__(self, "tool", _array(self.tool, tool_shape, f"{where} {tool_name}", place(tool_name)))
        if self.sigma is not None:
            sigma = tuple(float(s) for s in np.atleast_1d(self.sigma))
            expected = 2 if self.kind == "pose" else 1
            if len(sigma) != expected or not all(np.isfinite(s) and s > 0 for s in sigma):
                raise GeometryError(f"{where} sigma: expected {expected} positive number(s), got {sigma}",
                                    place("sigma"))
            object.__setattr__(self, "sigma", sigma)

    @property
    def readings_per_pose(self) -> int:
        """Number of scalar residuals per pose: 6 for a pose tracker, 3 for a point tracker."""
        return 6 if self.kind == "pose" else 3


@dataclass(frozen=True, eq=False)
class Geometry:
    """A Gough-Stewart hexapod with its distance sensors and trackers.

    Attributes
    ----------
    base_joints : numpy.ndarray, shape (6, 3)
        ``F_i``, base frame.
    platform_joints : numpy.ndarray, shape (6, 3)
        ``m_i``, platform frame.
    offsets : numpy.ndarray, shape (6,)
        ``o_i``: the limb length when the encoder reads 0.
    sensor_names : tuple of str, length n_r
    sensor_platform_points : numpy.ndarray, shape (n_r, 3)
        ``s_j``, platform frame.
    sensor_base_points : numpy.ndarray, shape (n_r, 3)
        ``t_j`` (targets), base frame.
    encoder_scale : numpy.ndarray, shape (6,)
        Length units per encoder unit (1 when encoders read lengths).
    strokes : numpy.ndarray, shape (6, 2)
        Encoder range ``[min, max]`` per limb, NaN where unknown.
    trackers : tuple of Tracker
    units : {"mm", "m", "um"}
    name : str
    encoder_sigma : float or None
        Encoder noise in length units, if stated.
    sensor_sigmas : numpy.ndarray, shape (n_r,)
        Distance-sensor noise in length units, NaN where not stated.
    tolerances : tuple of (str, (float, float))
        The drawing's tolerances (the geometry file's ``[tolerance]`` table): per group or parameter
        name, ``(length, angle)``: the tolerance of its lengths (length units; encoder scales
        unitless) and of its angles (radians). Given as a mapping ``{key: number or (length,
        angle)}``; empty when the file has none. See :mod:`hexcal.model.priors`.
    sensor_kinds : tuple of str, length n_r
        ``"distance"`` (default) or ``"displacement"`` per sensor.
    sensor_zeros : numpy.ndarray, shape (n_r,)
        ``zero_j`` in length units: what a sensor reads less than the distance; 0 for distance sensors.
    max_joint_angle : float or None
        Largest angle (radians) the joints allow between a limb and the base normal (base Z) or the
        platform normal (platform Z), if stated; pose design and planning keep within it.
    leg_diameter : float or None
        Diameter of the legs (length units), if stated: no two leg axes may pass closer.

    Examples
    --------
    >>> import numpy as np
    >>> angles = np.radians(np.arange(6) * 60.0)
    >>> ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(6)], axis=1)
    >>> geometry = Geometry(base_joints=200 * ring, platform_joints=100 * ring + [0, 0, 150],
    ...                     offsets=np.full(6, 150.0), sensor_names=("bb1",),
    ...                     sensor_platform_points=[[0, 0, 150]], sensor_base_points=[[0, 0, 0]])
    >>> geometry.sensor_count
    1
    """

    base_joints: np.ndarray
    platform_joints: np.ndarray
    offsets: np.ndarray
    sensor_names: tuple[str, ...] = ()
    sensor_platform_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sensor_base_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    encoder_scale: np.ndarray | None = None
    strokes: np.ndarray | None = None
    trackers: tuple[Tracker, ...] = ()
    units: str = "mm"
    name: str = ""
    encoder_sigma: float | None = None
    sensor_sigmas: np.ndarray | None = None
    tolerances: tuple = ()
    sensor_kinds: tuple[str, ...] | None = None
    sensor_zeros: np.ndarray | None = None
    max_joint_angle: float | None = None
    leg_diameter: float | None = None

    def __post_init__(self):
        setter = object.__setattr__
        setter(self, "base_joints", _array(self.base_joints, (LIMBS, 3), "base joints"))
        setter(self, "platform_joints", _array(self.platform_joints, (LIMBS, 3), "platform joints"))
        setter(self, "offsets", _array(self.offsets, (LIMBS,), "offsets"))
        names = tuple(self.sensor_names)
        if not all(isinstance(n, str) and n for n in names):
            raise GeometryError(f"sensor names must be non-empty strings, got {names}")
        setter(self, "sensor_names", names)
        count = len(names)
        setter(self, "sensor_platform_points",
               _array(self.sensor_platform_points, (count, 3), "sensor platform points"))
        setter(self, "sensor_base_points", _array(self.sensor_base_points, (count, 3), "sensor base points"))
        scale = np.ones(LIMBS) if self.encoder_scale is None else self.encoder_scale
        scale_place = GeometryPlace("encoder", key="scale")
        setter(self, "encoder_scale", _array(scale, (LIMBS,), "encoder scale", scale_place))
        if np.any(self.encoder_scale == 0):
            limb = int(np.argmin(np.abs(self.encoder_scale))) + 1
            raise GeometryError(f"encoder scale: limb {limb} has scale 0", scale_place)
        strokes = np.full((LIMBS, 2), np.nan) if self.strokes is None else np.array(self.strokes, dtype=float)
        if strokes.shape != (LIMBS, 2):
            raise GeometryError(f"strokes: expected shape (6, 2), got {strokes.shape}")
        for limb, (low, high) in enumerate(strokes, start=1):
            if np.isnan(low) != np.isnan(high) or np.isinf(low) or np.isinf(high) or low >= high:
                raise GeometryError(f"limb {limb} stroke: expected [min, max] with min < max, "
                                    f"got {[float(low), float(high)]}", GeometryPlace("limb", limb, key="stroke"))
        strokes.flags.writeable = False
        setter(self, "strokes", strokes)
        trackers = tuple(self.trackers)
        if not all(isinstance(t, Tracker) for t in trackers):
            raise GeometryError("trackers must be Tracker objects")
        setter(self, "trackers", trackers)
        instrument_names = names + tuple(t.name for t in trackers)
        duplicates = sorted({n for n in instrument_names if instrument_names.count(n) > 1})
        if duplicates:
            raise GeometryError(f"sensor and tracker names must be unique; repeated: {', '.join(duplicates)}",
                                GeometryPlace(name=duplicates[0], key="name", occurrence=2))
        if not instrument_names:
            raise GeometryError("a geometry needs at least one distance sensor or tracker")
        if self.units not in LENGTH_UNITS:
            raise GeometryError(f"units: expected one of {', '.join(LENGTH_UNITS)}, got {self.units!r}",
                                GeometryPlace(key="units"))
        if self.encoder_sigma is not None:
            sigma = float(self.encoder_sigma)
            if not (np.isfinite(sigma) and sigma > 0):
                raise GeometryError(f"encoder sigma: expected a positive number, got {self.encoder_sigma!r}",
                                    GeometryPlace("encoder", key="sigma"))
            setter(self, "encoder_sigma", sigma)
        sigmas = np.full(count, np.nan) if self.sensor_sigmas is None else np.array(self.sensor_sigmas, float)
        if sigmas.shape != (count,):
            raise GeometryError(f"sensor sigmas: expected {count} positive numbers or NaN, got {sigmas}")
        if np.any(sigmas <= 0):
            bad = names[int(np.argmax(sigmas <= 0))]
            raise GeometryError(f"sensor sigmas: expected {count} positive numbers or NaN, got {sigmas}",
                                GeometryPlace("sensor", name=bad, key="sigma"))
        sigmas.flags.writeable = False
        setter(self, "sensor_sigmas", sigmas)
        self._set_sensor_kinds(count)
        try:
            tolerances = tolerance_values(self, dict(self.tolerances), "tolerance")
        except UsageError as error:
            raise GeometryError(str(error), GeometryPlace("tolerance")) from None
        setter(self, "tolerances", tuple(tolerances.items()))
        for key, upper in (("max_joint_angle", np.pi), ("leg_diameter", np.inf)):
            value = getattr(self, key)
            if value is not None:
                if isinstance(value, bool) or not (np.isfinite(float(value)) and 0 < float(value) < upper):
                    unit = "radians, below pi" if key == "max_joint_angle" else "length units"
                    raise GeometryError(f"{key}: expected a positive number ({unit}), got {value!r}",
                                        GeometryPlace(key=key))
                setter(self, key, float(value))

    def _set_sensor_kinds(self, count: int) -> None:
        kinds = ("distance",) * count if self.sensor_kinds is None else tuple(self.sensor_kinds)
        if len(kinds) != count:
            raise GeometryError(f"sensor kinds: expected {count} (one per sensor), got {len(kinds)}")
        for name, kind in zip(self.sensor_names, kinds, strict=True):
            if kind not in SENSOR_KINDS:
                raise GeometryError(f"sensor {name!r} kind: expected one of {', '.join(SENSOR_KINDS)}, got {kind!r}",
                                    GeometryPlace("sensor", name=name, key="kind"))
        object.__setattr__(self, "sensor_kinds", kinds)
        zeros = np.zeros(count) if self.sensor_zeros is None else self.sensor_zeros
        zeros = _array(zeros, (count,), "sensor zeros")
        for name, kind, zero in zip(self.sensor_names, kinds, zeros, strict=True):
            if kind == "distance" and zero != 0:
                raise GeometryError(f"sensor {name!r} zero: only a displacement sensor has a zero "
                                    f"(kind = \"displacement\"), got {zero!r} for a distance sensor",
                                    GeometryPlace("sensor", name=name, key="zero"))
        object.__setattr__(self, "sensor_zeros", zeros)

    @cached_property
    def displacement_sensors(self) -> np.ndarray:
        """Indices (among the sensors) of the displacement sensors, whose zero is a parameter."""
        return np.array([j for j, kind in enumerate(self.sensor_kinds) if kind == "displacement"], dtype=int)

    @property
    def sensor_count(self) -> int:
        """Number of distance sensors ``n_r``."""
        return len(self.sensor_names)

    @property
    def millimetres_per_unit(self) -> float:
        """How many millimetres one length unit of this geometry is."""
        return LENGTH_UNITS[self.units]

    @property
    def size(self) -> float:
        """A characteristic length of the robot (largest joint distance from the origin), in its units."""
        points = np.concatenate([self.base_joints, self.platform_joints])
        return float(np.max(np.linalg.norm(points, axis=1)))

    def replace(self, **changes) -> Geometry:
        """A copy with some attributes replaced (validated like a new geometry)."""
        return dataclasses.replace(self, **changes)

    def without_sensors(self, **changes) -> Geometry:
        """A copy without sensors (a tracker-only set-up), with other attributes replaced as in :meth:`replace`."""
        empty = np.zeros((0, 3))
        return self.replace(sensor_names=(), sensor_platform_points=empty, sensor_base_points=empty,
                            sensor_sigmas=None, sensor_kinds=None, sensor_zeros=None, **changes)

    @cached_property
    def layout(self) -> ParameterLayout:
        """The names and groups of every calibratable parameter of this geometry."""
        return parameter_layout(self)

    def _parameter_vector(self) -> np.ndarray:
        """Every parameter in :attr:`layout` order (what :func:`pack` cuts from)."""
        return _full_vector(self)

    def _with_parameter_vector(self, full: np.ndarray, checked: bool) -> Geometry:
        """A copy holding the parameters ``full`` (:attr:`layout` order; what :func:`unpack` builds)."""
        return _from_full_vector(self, full, checked)


@dataclass(frozen=True)
class ParameterLayout:
    """Names, groups and kinds of the parameters of one geometry, in vector order.

    Attributes
    ----------
    names : tuple of str
    groups : tuple of str
        The group of each parameter.
    kinds : tuple of str
        The kind of each parameter (:data:`KINDS`): ``"length"`` (in ``length_unit``), ``"angle"``
        (radians; degrees in files and summaries) or ``"scale"`` (dimensionless).
    length_unit : str
        The geometry's length unit (:data:`LENGTH_UNITS`).

    Examples
    --------
    >>> from hexcal.geometry import Tracker
    >>> from hexcal.examples import example_geometry
    >>> layout = example_geometry().replace(trackers=(Tracker("mocap", "pose", [0.0] * 6, [0.0] * 6),)).layout
    >>> [layout.kind(n) for n in ("limb1.base.x", "limb1.scale", "mocap.frame.gamma")]
    ['length', 'scale', 'angle']
    >>> layout.unit("limb1.base.x"), layout.unit("mocap.frame.gamma", angles="deg"), layout.unit("limb1.scale")
    ('mm', 'deg', '')
    """

    names: tuple[str, ...]
    groups: tuple[str, ...]
    kinds: tuple[str, ...]
    length_unit: str

    def kind(self, name: str) -> str:
        """The kind of parameter ``name`` (:data:`KINDS`)."""
        return self.kinds[self.index(name)]

    @cached_property
    def angular(self) -> np.ndarray:
        """Whether each parameter is an angle, shape (len(self),) of bool."""
        return np.array(self.kinds) == "angle"

    def unit(self, name: str, angles: str = "rad") -> str:
        """The unit of parameter ``name``: the length unit, ``angles`` for an angle, ``""`` for a scale."""
        return {"length": self.length_unit, "angle": angles, "scale": ""}[self.kind(name)]

    def file_value(self, name: str, value: float) -> float:
        """A value of parameter ``name`` in file units: degrees for an angle (given in radians), else as is."""
        return float(np.degrees(value)) if self.kind(name) == "angle" else float(value)

    def file_values(self, names, values) -> dict[str, float]:
        """``{name: value}`` in file units (:meth:`file_value`) of the parameters ``names``, e.g. their std."""
        return {name: self.file_value(name, value) for name, value in zip(names, values, strict=True)}

    def from_file_value(self, name: str, value: float) -> float:
        """The inverse of :meth:`file_value`: radians for an angle given in degrees, else as is."""
        return float(np.radians(value)) if self.kind(name) == "angle" else float(value)

    def indices(self, groups: str | Iterable[str]) -> np.ndarray:
        """Positions (in the full vector) of the parameters of ``groups``, in vector order.

        ``groups`` may also hold single parameter names (``["base", "limb3.platform.z"]``).
        """
        if isinstance(groups, (list, tuple)) and len(groups) == 1 and groups[0] in GROUPS:
            return self._group_indices[groups[0]]  # the solvers' frequent case
        items = self.parse(groups)
        wanted = np.isin(np.array(self.groups), items) | np.isin(np.array(self.names), items)
        return np.flatnonzero(wanted)

    def parse(self, items: str | Iterable[str], what: str = "free") -> tuple[str, ...]:
        """Validate groups and parameter names (``"base, limb3.platform.z"`` or a sequence).

        ``what`` names the option in error messages (``"fix"``, ``"prior"``; none for ``"free"``).

        Returns them in canonical order: the groups in :data:`GROUPS` order, then the names not in
        one of those groups, in vector order. An unknown item is a UsageError naming the closest
        known group or parameter.

        Examples
        --------
        >>> from hexcal.examples import example_geometry
        >>> example_geometry().layout.parse("limb3.platform.z, base, limb1.base.x")
        ('base', 'limb3.platform.z')
        """
        items = split_items(items)
        prefix = "" if what == "free" else f"{what}: "
        known = set(GROUPS) | set(self.names)
        unknown = [item for item in items if item not in known]
        if unknown:
            close = difflib.get_close_matches(unknown[0], [*GROUPS, *self.names], n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise UsageError(f"{prefix}unknown parameter group {unknown[0]!r} (nor a parameter of this geometry); "
                             f"{hint}groups: {', '.join(GROUPS)}; parameters are named like {self.names[0]}")
        if not items:
            raise UsageError(f"{prefix}no parameter group given; expected some of {', '.join(GROUPS)}")
        groups = tuple(g for g in GROUPS if g in items)
        names = tuple(n for n, g in zip(self.names, self.groups, strict=True) if n in items and g not in groups)
        return groups + names

    def select(self, free: str | Iterable[str], fix: str | Iterable[str] = ()) -> np.ndarray:
        """Positions of the parameters to calibrate: those of ``free`` less those of ``fix``.

        Both take groups and parameter names. Fixing a name (or a group) none of which is free, or
        fixing everything, is a UsageError.

        Examples
        --------
        >>> from hexcal.examples import example_geometry
        >>> layout = example_geometry().layout
        >>> layout.select("base,limb3.platform.z", fix="limb1.base.z").size
        18
        """
        chosen = self.indices(self.parse(free))
        if not split_items(fix):
            return chosen
        fixed_items = self.parse(fix, "fix")
        stray = [item for item in fixed_items if not np.isin(self.indices([item]), chosen).any()]
        if stray:
            raise UsageError(f"fix: {stray[0]!r} is not free (free it with --free, or leave it out)")
        fixed = self.indices(fixed_items)
        kept = np.setdiff1d(chosen, fixed)
        if not kept.size:
            raise UsageError("fix: every free parameter is fixed; nothing is left to calibrate")
        return kept

    def complete_groups(self, indices: Iterable[int]) -> tuple[str, ...]:
        """The groups all of whose parameters are among ``indices`` (full-vector positions).

        Examples
        --------
        >>> from hexcal.examples import example_geometry
        >>> layout = example_geometry().layout
        >>> layout.complete_groups(layout.select("base,platform", fix="limb1.platform.x"))
        ('base',)
        """
        chosen = np.zeros(len(self.names), dtype=bool)
        chosen[np.asarray(list(indices), dtype=int)] = True
        return tuple(g for g in GROUPS
                     if self._group_indices[g].size and chosen[self._group_indices[g]].all())

    def names_of(self, indices: Iterable[int]) -> tuple[str, ...]:
        """The names of the parameters at ``indices``, in that order.

        Examples
        --------
        >>> from hexcal.examples import example_geometry
        >>> layout = example_geometry().layout
        >>> layout.names_of(layout.select("limb1.base.z,limb2.platform.x"))
        ('limb1.base.z', 'limb2.platform.x')
        """
        return tuple(self.names[k] for k in indices)

    def groups_of(self, indices: Iterable[int]) -> tuple[str, ...]:
        """The groups with at least one parameter among ``indices``, in :data:`GROUPS` order."""
        present = {self.groups[k] for k in indices}
        return tuple(g for g in GROUPS if g in present)

    @cached_property
    def _group_indices(self) -> dict[str, np.ndarray]:
        groups = np.array(self.groups)
        return {group: np.flatnonzero(groups == group) for group in GROUPS}

    def index(self, name: str) -> int:
        """Position of one parameter in the full vector."""
        try:
            return self.names.index(name)
        except ValueError:
            raise UsageError(f"unknown parameter {name!r}") from None

    def __len__(self) -> int:
        return len(self.names)


def tolerance_values(geometry: Geometry, entries: dict, what: str) -> dict[str, tuple[float, float]]:
    """Validated tolerances ``{group or parameter name: (length, angle)}`` of ``geometry``'s parameters.

    Each value is a positive number, or ``(length, angle)`` for a key whose parameters are lengths
    and angles both (a tracker's frame); a single number for such a key is an error. Angles in
    radians. ``what`` names the source in messages (``"tolerance"``, ``"prior"``).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> tolerance_values(example_geometry(), {"base": 0.5, "limb1.base.z": 0.1}, "prior")
    {'base': (0.5, 0.5), 'limb1.base.z': (0.1, 0.1)}
    """
    layout = geometry.layout
    values = {}
    for key, value in entries.items():
        if not isinstance(key, str):
            raise UsageError(f"{what}: keys are groups or parameter names, got {key!r}")
        layout.parse([key], what)
        kinds = {layout.kinds[k] for k in layout.indices([key])}
        numbers = value if isinstance(value, tuple | list | np.ndarray) else (value,)
        try:
            numbers = tuple(float(v) for v in numbers)
        except (TypeError, ValueError):
            raise UsageError(f"{what}.{key}: expected a positive number, got {value!r}") from None
        if len(numbers) not in (1, 2) or not all(np.isfinite(v) and v > 0 for v in numbers):
            raise UsageError(f"{what}.{key}: expected a positive number or [length, angle], got {value!r}")
        if len(numbers) == 1 and "angle" in kinds and len(kinds) > 1:
            raise UsageError(f"{what}.{key}: the group has lengths and angles: give [length, degrees]")
        values[key] = numbers * 2 if len(numbers) == 1 else numbers
    return values


def split_items(items: str | Iterable[str] | None) -> list[str]:
    """A comma-separated string (or a sequence, or None) as a list of stripped, non-empty items.

    Examples
    --------
    >>> split_items(" base, limb3.platform.z,")
    ['base', 'limb3.platform.z']
    """
    if items is None:
        return []
    if isinstance(items, str):
        items = items.split(",")
    return [item.strip() for item in items if item.strip()]


def parse_groups(groups: str | Iterable[str], allow_empty: bool = False) -> tuple[str, ...]:
    """Validate parameter groups, given as ``"base,platform"`` or as a sequence; canonical order.

    ``allow_empty``: no group is then no error (what a set of single parameters leaves complete).

    Examples
    --------
    >>> parse_groups("platform, base")
    ('base', 'platform')
    """
    groups = split_items(groups)
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise UsageError(f"unknown parameter group {unknown[0]!r}; expected some of {', '.join(GROUPS)}")
    if not groups and not allow_empty:
        raise UsageError(f"no parameter group given; expected some of {', '.join(GROUPS)}")
    return tuple(g for g in GROUPS if g in groups)


def check_free(geometry: Geometry, free, fix=()) -> tuple[tuple[str, ...], tuple[str, ...], np.ndarray]:
    """Validate what to calibrate: ``(free items, fixed items, full-layout indices of the free parameters)``.

    ``free`` and ``fix`` hold groups and single parameter names (see :meth:`ParameterLayout.select`);
    the items come back in canonical order. A free group without parameters in ``geometry`` is a
    UsageError.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> items, fixed, indices = check_free(example_geometry(), "platform,base", fix="limb1.base.z")
    >>> items, fixed, indices.size
    (('base', 'platform'), ('limb1.base.z',), 35)
    """
    layout = geometry.layout
    items = layout.parse(free)
    empty = [g for g in items if g in GROUPS and layout.indices([g]).size == 0]
    if empty:
        raise UsageError(f"free group {empty[0]!r} has no parameters in this geometry "
                         f"({geometry.sensor_count} sensors, {len(geometry.trackers)} trackers)")
    fixed = layout.parse(fix, "fix") if split_items(fix) else ()
    return items, fixed, layout.select(items, fixed)


#: The kinds of a pose's six components: x, y, z, alpha, beta, gamma.
_POSE_KINDS = ("length",) * 3 + ("angle",) * 3


def _parameter_blocks(geometry: Geometry) -> list[tuple]:
    """The blocks of the parameter vector, in order: the one place that order is written.

    Each block is ``(group, field, values, names, kinds, where)``: the parameters of ``group`` held by
    the geometry's attribute ``field`` (``("frame", k)`` / ``("tool", k)``: tracker ``k``'s), whose
    current ``values`` (any shape) are flattened into the vector; ``names()`` gives their names;
    ``kinds`` is one kind for every value or one per value; ``where`` (or None) the positions in
    ``field`` that the values fill (the displacement sensors' zeros among all the sensors' zeros).
    :func:`parameter_layout` takes the names and kinds, :func:`_full_vector` the values and
    :func:`_from_full_vector` puts a vector back, so the three agree by construction.
    """
    limbs = range(1, LIMBS + 1)
    sensors, zeros = geometry.sensor_names, geometry.displacement_sensors
    blocks = [
        ("base", "base_joints", geometry.base_joints,
         lambda: [f"limb{i}.base.{a}" for i in limbs for a in _AXES], "length", None),
        ("platform", "platform_joints", geometry.platform_joints,
         lambda: [f"limb{i}.platform.{a}" for i in limbs for a in _AXES], "length", None),
        ("offsets", "offsets", geometry.offsets, lambda: [f"limb{i}.offset" for i in limbs], "length", None),
        ("scale", "encoder_scale", geometry.encoder_scale, lambda: [f"limb{i}.scale" for i in limbs], "scale", None),
        ("sensors", "sensor_platform_points", geometry.sensor_platform_points,
         lambda: [f"{n}.platform.{a}" for n in sensors for a in _AXES], "length", None),
        ("targets", "sensor_base_points", geometry.sensor_base_points,
         lambda: [f"{n}.base.{a}" for n in sensors for a in _AXES], "length", None),
        ("sensor-zeros", "sensor_zeros", geometry.sensor_zeros[zeros],
         lambda: [f"{sensors[j]}.zero" for j in zeros], "length", zeros),
    ]
    for k, tracker in enumerate(geometry.trackers):
        blocks.append(("tracker-frames", ("frame", k), tracker.frame,
                       lambda name=tracker.name: [f"{name}.frame.{a}" for a in _POSE_AXES], _POSE_KINDS, None))
    for k, tracker in enumerate(geometry.trackers):
        pose = tracker.kind == "pose"
        blocks.append(("tracker-tools", ("tool", k), tracker.tool,
                       lambda name=tracker.name, pose=pose: [f"{name}.{'tool' if pose else 'point'}.{a}"
                                                             for a in (_POSE_AXES if pose else _AXES)],
                       _POSE_KINDS if pose else "length", None))
    return blocks


def parameter_layout(geometry: Geometry) -> ParameterLayout:
    """Every parameter of ``geometry`` in vector order, with its group and kind.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> layout = parameter_layout(example_geometry())
    >>> layout.names[:4]
    ('limb1.base.x', 'limb1.base.y', 'limb1.base.z', 'limb2.base.x')
    """
    names: list[str] = []
    groups: list[str] = []
    kinds: list[str] = []
    for group, _, values, block_names, block_kinds, _ in _parameter_blocks(geometry):
        names += block_names()
        groups += [group] * values.size
        kinds += [block_kinds] * values.size if isinstance(block_kinds, str) else list(block_kinds)
    return ParameterLayout(names=tuple(names), groups=tuple(groups), kinds=tuple(kinds),
                           length_unit=geometry.units)


def _full_vector(geometry: Geometry) -> np.ndarray:
    return np.concatenate([values.ravel() for _, _, values, *_ in _parameter_blocks(geometry)])


def pack(geometry: Geometry, groups: str | Iterable[str] | None = None) -> np.ndarray:
    """The parameters of ``groups`` (all when None) as one flat vector, in layout order.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> pack(example_geometry(), "base,offsets").shape
    (24,)
    """
    full = geometry._parameter_vector()
    if groups is None:
        return full
    return full[geometry.layout.indices(groups)]


def unpack(geometry: Geometry, values, groups: str | Iterable[str] | None = None, *,
           checked: bool = True) -> Geometry:
    """A copy of ``geometry`` whose parameters of ``groups`` (all when None) are taken from ``values``.

    ``checked=False`` skips the validation of the new values (solvers use it for trial steps, whose
    values may be non-finite); the public default validates like any new geometry.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> bool(np.all(pack(unpack(g, pack(g, "base") + 1.0, "base"), "base") == pack(g, "base") + 1.0))
    True
    """
    full = geometry._parameter_vector().copy()
    index = np.arange(full.size) if groups is None else geometry.layout.indices(groups)
    values = np.asarray(values, dtype=float)
    if values.shape != index.shape:
        raise UsageError(f"parameter vector: expected {index.size} values, got shape {values.shape}")
    full[index] = values
    return geometry._with_parameter_vector(full, checked)


def _from_full_vector(geometry: Geometry, full: np.ndarray, checked: bool) -> Geometry:
    """A copy of ``geometry`` with every parameter taken from ``full`` (layout order)."""
    changes: dict = {}
    poses = {"frame": [t.frame for t in geometry.trackers], "tool": [t.tool for t in geometry.trackers]}
    cursor = 0
    for _, attribute, values, _, _, where in _parameter_blocks(geometry):
        part = full[cursor:cursor + values.size].reshape(values.shape)
        cursor += values.size
        if isinstance(attribute, tuple):
            poses[attribute[0]][attribute[1]] = part
        elif where is not None:
            changes[attribute] = getattr(geometry, attribute).copy()
            changes[attribute][where] = part
        else:
            changes[attribute] = part
    frames, tools = poses["frame"], poses["tool"]
    if not checked:
        trackers = tuple(_unchecked(t, frame=f, tool=u)
                         for t, f, u in zip(geometry.trackers, frames, tools, strict=True))
        return _unchecked(geometry, trackers=trackers, **changes)
    trackers = tuple(dataclasses.replace(t, frame=f, tool=u)
                     for t, f, u in zip(geometry.trackers, frames, tools, strict=True))
    return geometry.replace(trackers=trackers, **changes)


def _unchecked(instance, **changes):
    """A copy of a frozen geometry or tracker with some fields replaced, without validation.

    For solvers only: a trial step may hold non-finite values, which must give a non-finite cost
    (a rejected step), not an exception. The parameter layout (names only) is kept.
    """
    copy = object.__new__(type(instance))
    copy.__dict__.update(instance.__dict__)
    copy.__dict__.update(changes)
    return copy


def _coincident_pairs(points: np.ndarray, tolerance: float) -> list[tuple[int, int]]:
    distances = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    rows, cols = np.nonzero(np.triu(distances <= tolerance, k=1))
    return list(zip(rows.tolist(), cols.tolist(), strict=True))


def _is_collinear(points: np.ndarray, tolerance: float) -> bool:
    if len(points) < 3:  # also no mean of an empty set (a geometry with trackers only)
        return False
    centred = points - points.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return singular[1] <= tolerance


def degeneracy_warnings(geometry: Geometry, relative_tolerance: float = 1e-6) -> list[str]:
    """Layouts that make kinematics or calibration ill-posed, as human-readable warnings.

    A rough start estimate may have them (calibration by the ``ml`` method still works from it); a
    calibrated geometry should not.

    Parameters
    ----------
    geometry : Geometry
    relative_tolerance : float
        Two points closer than this times ``geometry.size`` count as coincident.

    Returns
    -------
    list of str
        Empty when nothing is degenerate.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> degeneracy_warnings(g)
    []
    >>> base = g.base_joints.copy(); base[1] = base[0]
    >>> degeneracy_warnings(g.replace(base_joints=base))
    ['base joints of limbs 1 and 2 coincide']
    """
    tolerance = relative_tolerance * geometry.size
    warnings = []
    for label, points, what in (("base joints", geometry.base_joints, "limbs"),
                                ("platform joints", geometry.platform_joints, "limbs")):
        pairs = _coincident_pairs(points, tolerance)
        warnings += [f"{label} of {what} {i + 1} and {j + 1} coincide" for i, j in pairs]
        if not pairs and _is_collinear(points, tolerance):
            warnings.append(f"all six {label} lie on one line")
    legs = np.linalg.norm(geometry.platform_joints - geometry.base_joints, axis=1)
    warnings += [f"limb {i + 1}: base and platform joints coincide at the zero pose"
                 for i in np.flatnonzero(legs <= tolerance)]
    names = geometry.sensor_names
    for label, points in (("targets", geometry.sensor_base_points),
                          ("sensor points", geometry.sensor_platform_points)):
        pairs = _coincident_pairs(points, tolerance)
        warnings += [f"{label} of sensors {names[i]} and {names[j]} coincide" for i, j in pairs]
        if not pairs and _is_collinear(points, tolerance):
            warnings.append(f"all {label} lie on one line")
    return warnings


def strokes_known(geometry: Geometry) -> np.ndarray:
    """Boolean mask (6,) of limbs whose stroke is known."""
    return ~np.isnan(geometry.strokes[:, 0])
