"""A calibrated geometry in the form a controller reads: LinuxCNC's ``genhexkins``, or a flat parameter set.

The geometry file (TOML) stays the master; these are views of it for the machine, written by
``hexcal export``.

LinuxCNC ``genhexkins``
-----------------------
LinuxCNC's generalised hexapod kinematics module (``src/emc/kinematics/genhexkins.c``, the
``genhexkins`` section of the ``kins(9)`` manual page) reads the joint coordinates from HAL: for strut
``N`` = 0..5, ``genhexkins.base.N.x|y|z``, the base end "in base (world) coordinates", and
``genhexkins.platform.N.x|y|z``, the platform end "in platform coordinates". Its inverse kinematics
gives each joint (the strut length) as ``|X + R a_N - b_N|``, the same model as hexcal's
``|h + R m_i - F_i|``, so hexcal's limb ``i`` is strut ``N = i - 1`` with ``b_N = F_i`` and
``a_N = m_i``, unchanged: LinuxCNC's world frame is then hexcal's base frame, its platform
frame hexcal's platform frame (coinciding with the base frame at the zero pose, so the home pose is
X Y Z A B C = 0). Only the angles differ: genhexkins turns A, B, C (roll, pitch, yaw, degrees)
into ``R = Rz(C) Ry(B) Rx(A)`` (posemath's ``pmRpyMatConvert``), hexcal uses
``R = Ry(beta) Rx(alpha) Rz(gamma)``; a pose's orientation has to be converted, the joint
coordinates do not.

genhexkins knows no offsets or encoder scales: a joint's position *is* the strut length. hexcal's
``length = offset + scale * reading`` maps onto a joint's homing and scale: with the encoder reading
0 at the home switch, ``[JOINT_N] HOME_OFFSET = offset`` (the strut length there), ``HOME`` = the
strut length at the zero pose, the joint's position scale divided by ``scale``, and the strokes
become the joint limits ``MIN_LIMIT``/``MAX_LIMIT`` (strut lengths). The export writes these as
comments beside the ``setp`` lines.

Flat parameters
---------------
:func:`flat_parameters` gives one ``name: value`` per parameter (``limb1.base.x`` ...; the names of
:func:`hexcal.geometry.parameter_layout`, lengths in the geometry's units, angles in degrees) plus
``units``, ``name`` and each limb's length at the zero pose: a file a ROS-style parameter server
(``rosparam load``, ``ros2 param load`` after nesting) or a PLC program can take as it is.
"""

from __future__ import annotations

import re

import numpy as np

from .errors import GeometryError
from .geometry import LIMBS, Geometry, pack, unpack
from .kinematics import leg_lengths

__all__ = ["FORMATS", "flat_parameters", "genhexkins_hal", "geometry_from_flat", "read_genhexkins_joints"]

#: Export formats and their usual file suffix.
FORMATS = {"linuxcnc": ".hal", "json": ".json"}

_SETP = re.compile(r"^\s*setp\s+genhexkins\.(base|platform)\.([0-5])\.([xyz])\s+(\S+)\s*$")


def _zero_pose_lengths(geometry: Geometry) -> np.ndarray:
    """Strut lengths at the zero pose, shape (6,), length units."""
    return leg_lengths(geometry, np.zeros(6))


def genhexkins_hal(geometry: Geometry, header: str = "") -> str:
    """HAL commands that set LinuxCNC genhexkins' joint coordinates to ``geometry``'s joints.

    Parameters
    ----------
    geometry : Geometry
        Base joints (base frame) and platform joints (platform frame), in its length units: they
        must be LinuxCNC's machine units.
    header : str
        Lines put first, as comments (what the file was made from).

    Returns
    -------
    str
        ``setp genhexkins.base.N.x VALUE`` ... for N = 0..5, full precision, and comments giving how
        each limb's offset, scale and stroke map onto the joint's homing and limits.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> text = genhexkins_hal(example_geometry())
    >>> [line for line in text.splitlines() if line.startswith("setp")][0]
    'setp genhexkins.base.0.x -120.47'
    """
    units = geometry.units
    lengths = _zero_pose_lengths(geometry)
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [
        f"# LinuxCNC genhexkins joint coordinates ({units}; [TRAJ] LINEAR_UNITS must be {units}).",
        "# Strut N is hexcal's limb N+1. Base ends in the world (hexcal base) frame, platform ends in the",
        "# platform frame, which is the world frame at the zero pose X Y Z A B C = 0. Orientation: genhexkins",
        "# R = Rz(C) Ry(B) Rx(A), hexcal R = Ry(beta) Rx(alpha) Rz(gamma); the coordinates below need no change.",
        "# A joint's position is the strut length = offset + scale * encoder reading: with the encoder at 0",
        "# on its home switch, HOME_OFFSET = offset; HOME = the strut length at the zero pose.",
        "",
    ]
    for limb in range(LIMBS):
        offset, scale = float(geometry.offsets[limb]), float(geometry.encoder_scale[limb])
        ends = sorted(float(offset + scale * reading) for reading in geometry.strokes[limb])
        limits = "" if np.isnan(ends).any() else f", MIN_LIMIT = {ends[0]!r}, MAX_LIMIT = {ends[1]!r}"
        lines.append(f"# strut {limb} (limb {limb + 1}): [JOINT_{limb}] HOME_OFFSET = {offset!r}, "
                     f"HOME = {float(lengths[limb])!r}{limits}"
                     + ("" if scale == 1 else f"; position scale divided by {scale!r} (length per encoder unit)"))
        for end, points in (("base", geometry.base_joints), ("platform", geometry.platform_joints)):
            for axis, value in zip("xyz", points[limb], strict=True):
                lines.append(f"setp genhexkins.{end}.{limb}.{axis} {float(value)!r}")
    return "\n".join(lines) + "\n"


def read_genhexkins_joints(text: str, source: str = "HAL file") -> tuple[np.ndarray, np.ndarray]:
    """The base and platform joint coordinates a genhexkins HAL file sets, each shape (6, 3).

    Every ``setp genhexkins.{base,platform}.N.{x,y,z}`` line is read; the 36 must all be there once.

    Raises
    ------
    GeometryError
        For a missing or repeated coordinate, naming it.
    """
    values: dict[tuple[str, int, str], float] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        match = _SETP.match(line)
        if match is None:
            continue
        key = (match[1], int(match[2]), match[3])
        if key in values:
            raise GeometryError(f"{source}, line {number}: genhexkins.{key[0]}.{key[1]}.{key[2]} set twice")
        values[key] = float(match[4])
    joints = {}
    for end in ("base", "platform"):
        missing = [f"genhexkins.{end}.{n}.{a}" for n in range(LIMBS) for a in "xyz" if (end, n, a) not in values]
        if missing:
            raise GeometryError(f"{source}: {missing[0]} is not set")
        joints[end] = np.array([[values[(end, n, a)] for a in "xyz"] for n in range(LIMBS)])
    return joints["base"], joints["platform"]


def flat_parameters(geometry: Geometry) -> dict:
    """Every parameter of ``geometry`` under its name, with the units and the zero-pose limb lengths.

    Returns
    -------
    dict
        ``units``, ``name``, ``angles: "degrees"``, every parameter (``limb1.base.x``, ...,
        ``bb1.platform.z``, ``mocap.frame.gamma``: lengths in ``units``, angles in degrees) and
        ``limbN.length_at_zero_pose``.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> flat_parameters(example_geometry())["limb1.base.x"]
    -120.47
    """
    values = pack(geometry)
    flat: dict = {"units": geometry.units, "name": geometry.name, "angles": "degrees"}
    for name, value in zip(geometry.layout.names, values.tolist(), strict=True):
        flat[name] = geometry.layout.file_value(name, value)
    for limb, length in enumerate(_zero_pose_lengths(geometry).tolist(), start=1):
        flat[f"limb{limb}.length_at_zero_pose"] = length
    return flat


def geometry_from_flat(flat: dict, like: Geometry) -> Geometry:
    """``like`` with every parameter taken from a :func:`flat_parameters` dict (the inverse, for checks).

    Raises
    ------
    GeometryError
        For a parameter missing from ``flat`` or a unit that differs from ``like``'s.
    """
    if flat.get("units") != like.units:
        raise GeometryError(f"flat parameters: units {flat.get('units')!r}, expected {like.units!r}")
    missing = [name for name in like.layout.names if name not in flat]
    if missing:
        raise GeometryError(f"flat parameters: {missing[0]} is missing")
    values = [like.layout.from_file_value(name, flat[name]) for name in like.layout.names]
    return unpack(like, np.array(values, dtype=float))
