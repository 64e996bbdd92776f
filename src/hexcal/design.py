"""Optimal calibration poses: which poses to command so that the calibration is as precise as possible.

Information of one pose
-----------------------
With the poses as nuisance parameters, pose ``k`` (weighted pose Jacobian ``A_k``, m x 6, weighted
parameter Jacobian ``P_k``, m x c) contributes

    H_k = P_k^T P_k - P_k^T A_k (A_k^T A_k)^{-1} A_k^T P_k = P_k^T Q_k Q_k^T P_k = G_k^T G_k

to the reduced information ``H = sum_k H_k`` (:mod:`hexcal.model.schur`), where the columns of
``Q_k`` (m x (m - 6)) are an orthonormal basis of the complement of the range of ``A_k``: what the
readings say beyond locating the platform. So each pose adds a rank ``m - 6 = n_r`` term with the
factor ``G_k = Q_k^T P_k``, and the information of any set of poses is a sum: the factors of all
candidates are computed once (batched), and adding one candidate to a design is a rank-``n_r``
update of the covariance ``C = H^{-1}`` (Woodbury):

    C' = C - C G^T S^{-1} G C,     S = I + G C G^T,     det H' = det H det S.

For every candidate at once this gives the diagonal of ``C'`` (for the A-optimal and the worst-joint
criteria) and ``log det S`` (D-optimal) in ``O(n_r c^2)`` each.

Selection
---------
Greedy forward selection by D-optimality (with a weak prior, ``1e-6`` of an average pose's
information, so that the first poses can be compared), then Fedorov exchange passes on the chosen
criterion: each chosen pose in turn is removed and the candidate that best completes the others
takes its place, until a pass changes nothing. Criteria (all to be minimised; the covariance is taken
in the frame convention of :func:`hexcal.calibrate`, as :func:`hexcal.analysis.analyze` reports it):

* ``"worst-joint"``: the largest ``sqrt(trace)`` of a free joint's 3 x 3 position covariance;
* ``"A"``: the trace of the covariance (parameter units);
* ``"D"``: ``-log det H``.

Candidates
----------
When every stroke is known, candidate encoder readings are drawn uniformly inside the strokes, and
their poses found by forward kinematics along the straight line in encoder space from the zero
pose's readings (so each is the assembly the robot reaches from home). Otherwise poses are drawn in
:func:`hexcal.simulation.random_poses`' default box. Feasible candidates are inside the strokes, away
from singularities (condition number of the leg Jacobian, its angular columns scaled by the robot's
size, below a bound), inside a joint-angle limit (the angle between a limb and the base normal, and
between the limb and the platform normal) and, where the geometry states a leg diameter, with no two
leg axes closer than it: the limits of :func:`pose_limits`, which :func:`check_poses` applies.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from .analysis import Analysis, analyze, joint_columns, joint_std
from .errors import UsageError
from .geometry import LIMBS, Geometry, strokes_known
from .kinematics import encoder_readings, forward_kinematics, point_distances
from .model.evaluation import row_sigmas
from .model.information import convention_information
from .model.setup import ProblemSetup
from .simulation import random_poses, simulate

__all__ = [
    "CRITERIA",
    "JOINT_ANGLE_MARGIN",
    "Design",
    "InformationFactors",
    "PoseCheck",
    "PoseLimits",
    "candidate_poses",
    "check_poses",
    "design_for_target",
    "design_poses",
    "information_factors",
    "leg_condition",
    "pose_limits",
    "segment_distances",
    "select_poses",
]

logger = logging.getLogger(__name__)

CRITERIA = ("worst-joint", "D", "A")
#: Default bound on the scaled leg Jacobian's condition number for a feasible pose.
MAX_CONDITION = 100.0
_PRIOR = 1e-6
_CONTINUATION_STEPS = 4


def leg_condition(geometry: Geometry, poses) -> np.ndarray:
    """Condition number of the leg Jacobian at each pose (n,), angular columns times 1 / size.

    Scaling the angular columns (length per radian) by the robot's characteristic length
    (:attr:`Geometry.size`) makes them comparable with the translational ones, so the number does
    not depend on the length unit. Near 10 for a well-conditioned hexapod; infinite when singular.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> bool(leg_condition(example_geometry(), np.zeros((1, 6)))[0] < 20)
    True
    """
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    _, _, jacobian, _ = point_distances(geometry.platform_joints, geometry.base_joints, poses, jacobian=True)
    jacobian = jacobian.copy()
    jacobian[..., 3:] /= geometry.size
    condition = np.full(len(poses), np.inf)
    finite = np.all(np.isfinite(jacobian), axis=(1, 2))
    if np.any(finite):
        condition[finite] = np.linalg.cond(jacobian[finite])
    return condition


#: The default joint-angle limit lies this much (degrees) above the zero pose's largest joint angle.
JOINT_ANGLE_MARGIN = 15.0
_LIMB_PAIRS = np.array([(a, b) for a in range(LIMBS) for b in range(a + 1, LIMBS)])
_SIDES = ("base", "platform")


def _leg_geometry(geometry: Geometry, poses: np.ndarray):
    """Per pose and limb: the joint angles (n, 6, 2) in degrees and the leg axes' ends (n, 6, 3) twice."""
    lengths, directions, _, rotation = point_distances(geometry.platform_joints, geometry.base_joints, poses,
                                                       jacobian=True)
    base_cosine = directions[..., 2]
    platform_cosine = np.einsum("nka,na->nk", directions, rotation[:, :, 2])
    angles = np.degrees(np.arccos(np.clip(np.stack([base_cosine, platform_cosine], axis=-1), -1.0, 1.0)))
    starts = np.broadcast_to(geometry.base_joints, directions.shape)
    return angles, starts, starts + lengths[..., None] * directions


def segment_distances(start_a, end_a, start_b, end_b) -> np.ndarray:
    """Least distance between the segments ``start_a``-``end_a`` and ``start_b``-``end_b``, shape (...).

    Arrays of shape (..., 3), segments of nonzero length. The closest points are found on the
    infinite lines, then clamped to the segments (Ericson, *Real-Time Collision Detection*, 5.1.9).

    Examples
    --------
    >>> float(segment_distances(np.zeros(3), [1.0, 0, 0], [0.5, 1.0, 2.0], [0.5, -1.0, 2.0]))
    2.0
    """
    start_a, end_a, start_b, end_b = (np.asarray(v, dtype=float) for v in (start_a, end_a, start_b, end_b))
    along_a, along_b, between = end_a - start_a, end_b - start_b, start_a - start_b
    aa, bb = np.sum(along_a**2, axis=-1), np.sum(along_b**2, axis=-1)
    ab, a_between, b_between = (np.sum(along_a * along_b, axis=-1), np.sum(along_a * between, axis=-1),
                                np.sum(along_b * between, axis=-1))
    denominator = aa * bb - ab**2
    parallel = denominator <= 1e-12 * aa * bb
    s = np.where(parallel, 0.0, np.clip((ab * b_between - a_between * bb) / np.where(parallel, 1.0, denominator),
                                        0.0, 1.0))
    t = np.clip((ab * s + b_between) / bb, 0.0, 1.0)
    s = np.clip((ab * t - a_between) / aa, 0.0, 1.0)
    gap = start_a + along_a * s[..., None] - start_b - along_b * t[..., None]
    return np.linalg.norm(gap, axis=-1)


def _leg_distances(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Least distance between the axes of every pair of legs (:data:`_LIMB_PAIRS`), shape (n, 15)."""
    first, second = _LIMB_PAIRS[:, 0], _LIMB_PAIRS[:, 1]
    return segment_distances(starts[:, first], ends[:, first], starts[:, second], ends[:, second])


@dataclass(frozen=True, eq=False)
class PoseLimits:
    """The limits a pose must keep to be commanded.

    Attributes
    ----------
    max_condition : float
        Bound on :func:`leg_condition`.
    max_joint_angle : float
        Largest angle (degrees) between a limb and the base or the platform normal.
    joint_angle_source : str
        Where that limit comes from: ``"given"``, ``"geometry"`` (its ``max_joint_angle``) or
        ``"zero pose"`` (its largest joint angle plus :data:`JOINT_ANGLE_MARGIN`).
    home_joint_angle : float
        The zero pose's largest joint angle, degrees.
    home_joint : tuple of (int, str)
        Its limb (1-based) and side (``"base"`` or ``"platform"``).
    clearance : numpy.ndarray, shape (15,), or None
        Least distance allowed between the axes of each pair of legs (:data:`_LIMB_PAIRS`), length
        units: the geometry's leg diameter, or the pair's distance at the zero pose where that is
        smaller (legs built closer, e.g. sharing a joint). None when the geometry states no diameter.
    leg_diameter : float or None
    """

    max_condition: float
    max_joint_angle: float
    joint_angle_source: str
    home_joint_angle: float
    home_joint: tuple[int, str]
    clearance: np.ndarray | None
    leg_diameter: float | None

    def describe_joint_angle(self) -> str:
        """``"47.5 deg: the zero pose's largest joint angle (32.5 deg) + 15 deg"`` and the like."""
        where = {"given": "given",
                 "geometry": "the geometry's max_joint_angle",
                 "zero pose": f"the zero pose's largest joint angle ({self.home_joint_angle:.1f} deg) "
                              f"+ {JOINT_ANGLE_MARGIN:g} deg"}[self.joint_angle_source]
        return f"{self.max_joint_angle:.3g} deg: {where}"

    def describe(self, units: str) -> str:
        """All the limits in one line, for the command line."""
        legs = ("no leg diameter stated, legs not checked for clearance" if self.leg_diameter is None
                else f"leg axes at least {self.leg_diameter:g} {units} apart (the leg diameter)")
        return (f"strokes, leg Jacobian condition <= {self.max_condition:g}, joint angles <= "
                f"{self.describe_joint_angle()}; {legs}")

    def home_conflict(self) -> str | None:
        """Why the zero pose itself breaks the joint-angle limit (None when it keeps it)."""
        if self.home_joint_angle <= self.max_joint_angle:
            return None
        limb, side = self.home_joint
        what = {"given": "the joint-angle limit", "geometry": "the geometry's max_joint_angle",
                "zero pose": "the joint-angle limit"}[self.joint_angle_source]
        return (f"{what} {self.max_joint_angle:g} deg is below the zero pose's own largest joint angle "
                f"({self.home_joint_angle:.1f} deg, limb {limb} at the {side}): the robot breaks it at "
                f"home already; raise it (the default where the geometry states none: "
                f"{self.home_joint_angle + JOINT_ANGLE_MARGIN:.1f} deg, the zero pose's + {JOINT_ANGLE_MARGIN:g})")


def pose_limits(geometry: Geometry, max_condition: float = MAX_CONDITION,
                max_joint_angle: float | None = None) -> PoseLimits:
    """The limits of a commanded pose: given ones, else what the geometry states, else defaults.

    Parameters
    ----------
    geometry : Geometry
    max_condition : float
        Bound on :func:`leg_condition`.
    max_joint_angle : float, optional
        Degrees. Default: the geometry's ``max_joint_angle``, else the zero pose's largest joint
        angle plus :data:`JOINT_ANGLE_MARGIN` (a joint built for that pose moves about as far again).

    Returns
    -------
    PoseLimits

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> pose_limits(example_geometry()).describe_joint_angle()
    "47.5 deg: the zero pose's largest joint angle (32.5 deg) + 15 deg"
    """
    if max_joint_angle is not None and not (np.isfinite(max_joint_angle) and 0 < max_joint_angle < 180):
        raise UsageError(f"max joint angle: expected degrees between 0 and 180, got {max_joint_angle}")
    if not (np.isfinite(max_condition) and max_condition >= 1):
        raise UsageError(f"max condition: expected a number >= 1, got {max_condition}")
    angles, starts, ends = _leg_geometry(geometry, np.zeros((1, 6)))
    limb, side = np.unravel_index(int(np.argmax(angles[0])), angles[0].shape)
    home = float(angles[0, limb, side])
    if max_joint_angle is not None:
        limit, source = float(max_joint_angle), "given"
    elif geometry.max_joint_angle is not None:
        limit, source = float(np.degrees(geometry.max_joint_angle)), "geometry"
    else:
        limit, source = home + JOINT_ANGLE_MARGIN, "zero pose"
    clearance = None
    if geometry.leg_diameter is not None:
        clearance = np.minimum(geometry.leg_diameter, _leg_distances(starts, ends)[0])
    return PoseLimits(max_condition=float(max_condition), max_joint_angle=limit, joint_angle_source=source,
                      home_joint_angle=home, home_joint=(int(limb) + 1, _SIDES[side]), clearance=clearance,
                      leg_diameter=geometry.leg_diameter)


@dataclass(frozen=True, eq=False)
class PoseCheck:
    """Which poses a robot can be commanded to.

    Attributes
    ----------
    readings : numpy.ndarray, shape (n, 6)
        Encoder readings (encoder units) at each pose.
    outside : numpy.ndarray of bool, shape (n, 6)
        Where a limb's reading leaves its (known) stroke.
    condition : numpy.ndarray, shape (n,)
        :func:`leg_condition`.
    joint_angles : numpy.ndarray, shape (n, 6, 2)
        Per limb, its angle to the base normal and to the platform normal, degrees.
    leg_distances : numpy.ndarray, shape (n, 15)
        Least distance between the axes of each pair of legs (``limits.clearance`` order), length units.
    limits : PoseLimits
    """

    readings: np.ndarray
    outside: np.ndarray
    condition: np.ndarray
    joint_angles: np.ndarray
    leg_distances: np.ndarray
    limits: PoseLimits

    @property
    def singular(self) -> np.ndarray:
        """Poses (n,) at or near a singularity (condition above the bound)."""
        return ~(self.condition <= self.limits.max_condition)

    @property
    def beyond_angle(self) -> np.ndarray:
        """(n, 6, 2) joint angles beyond the limit."""
        return self.joint_angles > self.limits.max_joint_angle

    @property
    def colliding(self) -> np.ndarray:
        """(n, 15) pairs of legs closer than their clearance (all False without a leg diameter)."""
        if self.limits.clearance is None:
            return np.zeros(self.leg_distances.shape, dtype=bool)
        # a pair built closer than the diameter may come back to its zero-pose distance (rounding)
        return self.leg_distances < self.limits.clearance * (1 - 1e-9)

    @property
    def ok(self) -> np.ndarray:
        """Feasible poses (n,)."""
        return ~(self.outside.any(axis=1) | self.singular | self.beyond_angle.any(axis=(1, 2))
                 | self.colliding.any(axis=1))

    def problems(self, geometry: Geometry, labels) -> list[str]:
        """One message per infeasible pose, naming the pose, the limb and the limit it breaks."""
        limits = self.limits
        messages = []
        for row in np.flatnonzero(~self.ok):
            parts = [f"limb {limb + 1} reads {self.readings[row, limb]:.6g}, outside its stroke "
                     f"[{geometry.strokes[limb, 0]:g}, {geometry.strokes[limb, 1]:g}]"
                     for limb in np.flatnonzero(self.outside[row])]
            if self.singular[row]:
                parts.append(f"near a singularity (leg Jacobian condition {self.condition[row]:.3g} > "
                             f"{limits.max_condition:g})")
            for limb, side in zip(*np.nonzero(self.beyond_angle[row]), strict=True):
                parts.append(f"limb {limb + 1} at {self.joint_angles[row, limb, side]:.1f} deg to the "
                             f"{_SIDES[side]} normal (limit {limits.describe_joint_angle()})")
            for pair in np.flatnonzero(self.colliding[row]):
                first, second = _LIMB_PAIRS[pair] + 1
                parts.append(f"legs {first} and {second} {self.leg_distances[row, pair]:.3g} {geometry.units} "
                             f"apart (axis to axis; leg diameter {limits.leg_diameter:g})")
            messages.append(f"pose {labels[row]}: " + ", ".join(parts))
        return messages


def check_poses(geometry: Geometry, poses, max_condition: float = MAX_CONDITION,
                max_joint_angle: float | None = None) -> PoseCheck:
    """Strokes, singularities, joint angles and leg clearance at each pose.

    Parameters
    ----------
    geometry : Geometry
    poses : array_like, shape (n, 6)
        Length units and radians.
    max_condition, max_joint_angle
        As for :func:`pose_limits` (default joint-angle limit: the geometry's, else the zero pose's
        largest joint angle + 15 degrees).

    Returns
    -------
    PoseCheck

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> check = check_poses(g, [[0, 0, 0, 0, 0, 0], [0, 0, 40.0, 0, 0, 0]])
    >>> check.ok.tolist(), check.problems(g, ["home", "up"])[0][:57]
    ([True, False], 'pose up: limb 1 reads 65.7478, outside its stroke [0, 60]')
    """
    return _check_poses(geometry, poses, pose_limits(geometry, max_condition, max_joint_angle))


def _check_poses(geometry: Geometry, poses, limits: PoseLimits) -> PoseCheck:
    """:func:`check_poses` against ``limits`` already found."""
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    readings = encoder_readings(geometry, poses)
    known = strokes_known(geometry)
    outside = np.zeros(readings.shape, dtype=bool)
    outside[:, known] = ((readings[:, known] < geometry.strokes[known, 0])
                         | (readings[:, known] > geometry.strokes[known, 1]))
    angles, starts, ends = _leg_geometry(geometry, poses)
    return PoseCheck(readings=readings, outside=outside, condition=leg_condition(geometry, poses),
                     joint_angles=angles, leg_distances=_leg_distances(starts, ends), limits=limits)


def _poses_from_home(geometry: Geometry, readings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics along straight encoder paths from the zero pose; poses and success mask."""
    home = encoder_readings(geometry, np.zeros(6))
    poses = np.zeros((len(readings), 6))
    solved = np.ones(len(readings), dtype=bool)
    for fraction in np.linspace(0.0, 1.0, _CONTINUATION_STEPS + 1)[1:]:
        result = forward_kinematics(geometry, home + fraction * (readings - home), initial=poses)
        solved &= result.converged
        poses = np.where(solved[:, None], result.poses, 0.0)
    return poses, solved


def candidate_poses(geometry: Geometry, count: int, rng=None, max_condition: float = MAX_CONDITION,
                    max_joint_angle: float | None = None) -> np.ndarray:
    """Feasible candidate poses spread over the workspace (see the module docstring).

    Parameters
    ----------
    geometry : Geometry
    count : int
        Candidates drawn (fewer are returned: the infeasible ones are dropped).
    rng : int or numpy.random.Generator, optional
    max_condition, max_joint_angle
        As for :func:`check_poses`.

    Returns
    -------
    numpy.ndarray, shape (k, 6), k <= count
        Length units and radians; the zero pose first.
    """
    return _candidate_poses(geometry, count, rng, pose_limits(geometry, max_condition, max_joint_angle))


def _candidate_poses(geometry: Geometry, count: int, rng, limits: PoseLimits) -> np.ndarray:
    """:func:`candidate_poses` within ``limits`` already found."""
    generator = np.random.default_rng(rng)
    if np.all(strokes_known(geometry)):
        readings = generator.uniform(geometry.strokes[:, 0], geometry.strokes[:, 1], size=(count, LIMBS))
        poses, solved = _poses_from_home(geometry, readings)
        poses = poses[solved]
    else:
        unknown = ", ".join(str(k + 1) for k in np.flatnonzero(~strokes_known(geometry)))
        logger.warning("stroke of limb(s) %s unknown: candidate poses drawn in the default box "
                       "(5%% of the limb length, 5 degrees)", unknown)
        poses = random_poses(geometry, count, generator)
    poses = np.vstack([np.zeros(6), poses])
    return poses[_check_poses(geometry, poses, limits).ok]


@dataclass(frozen=True, eq=False)
class InformationFactors:
    """Per-pose factors of the reduced information, ``H_k = G_k^T G_k``.

    Attributes
    ----------
    factors : numpy.ndarray, shape (n, m - 6, c)
        ``G_k`` (unit-free: rows weighted by 1 / sigma), columns ``parameters``.
    parameters : tuple of str
        The free parameters less those the frame convention holds.
    groups : tuple of str
        The free groups.
    """

    factors: np.ndarray
    parameters: tuple[str, ...]
    groups: tuple[str, ...]

    @property
    def joints(self) -> dict[str, np.ndarray]:
        """Per free joint (``limb3.base``), its columns among ``parameters``."""
        return joint_columns(self.parameters, self.groups)

    @property
    def information(self) -> np.ndarray:
        """``H = sum_k G_k^T G_k`` (c, c)."""
        flat = self.factors.reshape(-1, self.factors.shape[2])
        return flat.T @ flat


def information_factors(geometry: Geometry, poses, free, sigma_encoder: float | None = None,
                        sigma_sensor: float | None = None, *, fix=(), frame: str = "paper",
                        frame_joints: tuple[int, int, int] = (1, 2, 3)) -> InformationFactors:
    """The factors ``G_k`` of every pose's reduced information, all readings present.

    Parameters as for :func:`hexcal.analysis.analyze`. The parameters held by the frame convention are
    left out and the Jacobians are taken in the convention's frames, so
    ``inv(information)`` is the covariance that :func:`~hexcal.analysis.analyze` reports.

    Returns
    -------
    InformationFactors
    """
    setup = ProblemSetup.of([geometry], 1, free, fix, frame=frame, frame_joints=frame_joints)
    free_indices, frames = setup.free_indices, setup.fix
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    data = simulate(geometry, poses)
    row_weights = 1.0 / row_sigmas(geometry, sigma_encoder, sigma_sensor)
    weights = np.broadcast_to(row_weights, (len(poses), len(row_weights)))
    # the same convention, held parameters and frames as the covariance analyze reports
    fixed = convention_information(geometry, geometry, poses, data, free_indices, weights, frames)
    pose_jacobian = fixed.evaluation.pose_jacobian * weights[..., None]
    parameter_jacobian = fixed.evaluation.parameter_jacobian * weights[..., None]
    left, _, _ = np.linalg.svd(pose_jacobian, full_matrices=True)
    complement = left[:, :, 6:]  # Q_k: orthogonal to the pose directions
    factors = np.swapaxes(complement, 1, 2) @ parameter_jacobian
    names = tuple(name for name in setup.names if name not in fixed.held)
    return InformationFactors(factors=factors, parameters=names, groups=geometry.layout.groups_of(free_indices))


def _with_each(covariance: np.ndarray, factors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each candidate: the covariance diagonal once it is added, and ``log det S`` (see above)."""
    product = factors @ covariance  # G C, (k, r, c)
    gain = product @ np.swapaxes(factors, 1, 2) + np.eye(factors.shape[1])  # S
    solved = np.linalg.inv(gain) @ product  # for many small blocks, inv + matmul beats solve
    diagonal = np.diag(covariance) - np.einsum("krc,krc->kc", product, solved)
    return diagonal, np.linalg.slogdet(gain)[1]


def _scores(criterion: str, covariance: np.ndarray, factors: np.ndarray, joints: list) -> np.ndarray:
    """The criterion (lower is better) of the design with each candidate added, (k,)."""
    diagonal, log_gain = _with_each(covariance, factors)
    if criterion == "D":
        return -log_gain
    if criterion == "A":
        return diagonal.sum(axis=1)
    return np.sqrt(np.clip(np.stack([diagonal[:, j].sum(axis=1) for j in joints], axis=1), 0, None)).max(axis=1)


def select_poses(information: InformationFactors, count: int, criterion: str = "worst-joint",
                 passes: int = 5) -> np.ndarray:
    """Indices of ``count`` distinct candidates chosen by greedy D-optimal selection then exchange.

    Parameters
    ----------
    information : InformationFactors
        Of the candidates.
    count : int
    criterion : {"worst-joint", "D", "A"}
    passes : int
        Largest number of exchange passes.

    Returns
    -------
    numpy.ndarray of int, shape (count,)
    """
    if criterion not in CRITERIA:
        raise UsageError(f"criterion: expected one of {', '.join(CRITERIA)}, got {criterion!r}")
    joints = [c for c in information.joints.values() if c.size]
    if criterion == "worst-joint" and not joints:
        raise UsageError("the worst-joint criterion needs base or platform joints free; use D or A")
    factors = information.factors
    candidates, rank, width = factors.shape
    if count > candidates:
        raise UsageError(f"{count} poses asked for, but only {candidates} feasible candidates; "
                         "draw more candidates")
    needed = -(-width // rank)
    if count < needed:
        raise UsageError(f"{width} parameters need at least {needed} poses ({rank} readings each)")
    # many small products: one BLAS thread is several times faster than contended threads
    with threadpool_limits(limits=1, user_api="blas"):
        return _exchange(factors, joints, count, criterion, passes)


def _exchange(factors: np.ndarray, joints: list, count: int, criterion: str, passes: int) -> np.ndarray:
    """Greedy D-optimal selection, then exchange passes on ``criterion`` (see :func:`select_poses`)."""
    candidates = len(factors)
    per_pose = np.einsum("krc,krd->kcd", factors, factors)
    prior = _PRIOR * np.diag(np.diag(per_pose.mean(axis=0)) + np.finfo(float).tiny)
    chosen: list[int] = []
    total = prior.copy()
    available = np.ones(candidates, dtype=bool)
    for _ in range(count):
        scores = _scores("D", np.linalg.inv(total), factors, joints)
        best = int(np.argmin(np.where(available, scores, np.inf)))
        chosen.append(best)
        available[best] = False
        total += per_pose[best]
    for _ in range(passes):
        changed = False
        for position, current in enumerate(chosen):
            without = total - per_pose[current]
            open_ = available.copy()
            open_[current] = True
            scores = np.where(open_, _scores(criterion, np.linalg.inv(without), factors, joints), np.inf)
            best = int(np.argmin(scores))
            if best != current and scores[best] < scores[current] - 1e-9 * abs(scores[current]):
                chosen[position] = best
                available[current], available[best] = True, False
                total = without + per_pose[best]
                changed = True
        if not changed:
            break
    return np.array(chosen, dtype=int)


def _travel_order(readings: np.ndarray, start: np.ndarray) -> np.ndarray:
    """A short motion through all rows: nearest neighbour in encoder space from ``start``."""
    remaining = list(range(len(readings)))
    order, here = [], start
    while remaining:
        distances = np.linalg.norm(readings[remaining] - here, axis=1)
        order.append(remaining.pop(int(np.argmin(distances))))
        here = readings[order[-1]]
    return np.array(order, dtype=int)


@dataclass(frozen=True, eq=False)
class Design:
    """Poses chosen for a calibration.

    Attributes
    ----------
    poses : numpy.ndarray, shape (N, 6)
        In a short travel order from the zero pose; length units and radians.
    readings : numpy.ndarray, shape (N, 6)
        The encoder targets, encoder units.
    analysis : Analysis
        Predicted identifiability and uncertainty with these poses.
    criterion : str
    candidates : int
        Feasible candidates the poses were chosen from.
    limits : PoseLimits
        What the poses keep to.
    """

    poses: np.ndarray
    readings: np.ndarray
    analysis: Analysis
    criterion: str
    candidates: int
    limits: PoseLimits


def design_poses(geometry: Geometry, count: int, free, sigma_encoder: float | None = None,
                 sigma_sensor: float | None = None, rng=None, *, fix=(), criterion: str = "worst-joint",
                 candidates: int = 3000, max_condition: float = MAX_CONDITION,
                 max_joint_angle: float | None = None) -> Design:
    """Choose ``count`` feasible poses that make the calibration of ``free`` most precise.

    Parameters
    ----------
    geometry : Geometry
        The robot (nominal geometry), with its strokes.
    count : int
        Poses to choose.
    free : str or sequence of str
        Parameter groups (and single parameters) to calibrate.
    sigma_encoder, sigma_sensor : float, optional
        Reading noise, length units (default: the geometry's, else 1 µm).
    rng : int or numpy.random.Generator, optional
        For the candidates.
    criterion : {"worst-joint", "D", "A"}
    fix : str or sequence of str
        Groups or single parameters of ``free`` held fixed, as for :func:`hexcal.calibrate`.
    candidates : int
        Candidate poses drawn.
    max_condition, max_joint_angle
        Feasibility, as for :func:`pose_limits` (default joint-angle limit: the geometry's, else the
        zero pose's largest joint angle + 15 degrees; leg clearance where the geometry states a leg
        diameter).

    Returns
    -------
    Design

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> design = design_poses(example_geometry(), 20, "base", rng=1, candidates=300)
    >>> design.poses.shape, design.analysis.identifiable
    ((20, 6), 18)
    """
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
        raise UsageError(f"count: expected a positive integer, got {count!r}")
    pool, limits = _feasible_pool(geometry, candidates, int(count), rng, max_condition, max_joint_angle)
    information = information_factors(geometry, pool, free, sigma_encoder, sigma_sensor, fix=fix)
    return _design(geometry, pool, select_poses(information, int(count), criterion), free, fix, sigma_encoder,
                   sigma_sensor, criterion, limits)


def _feasible_pool(geometry: Geometry, candidates, count: int, rng, max_condition, max_joint_angle):
    """``(candidate poses that keep the limits, the limits)``, at least ``count`` of them."""
    if isinstance(candidates, bool) or not isinstance(candidates, int | np.integer) or candidates < count:
        raise UsageError(f"candidates: expected an integer >= count ({count}), got {candidates!r}")
    limits = pose_limits(geometry, max_condition, max_joint_angle)
    conflict = limits.home_conflict()
    if conflict is not None:  # every candidate is reached from the zero pose
        raise UsageError(conflict)
    pool = _candidate_poses(geometry, int(candidates), rng, limits)
    if len(pool) < count:
        raise UsageError(f"only {len(pool)} of {candidates} candidate poses keep the limits "
                         f"({limits.describe(geometry.units)}) for {count} poses: draw more candidates or relax "
                         "the limits")
    return pool, limits


def _design(geometry: Geometry, pool: np.ndarray, chosen: np.ndarray, free, fix, sigma_encoder, sigma_sensor,
            criterion: str, limits) -> Design:
    """The chosen candidates in travel order, with their encoder targets and analysis."""
    readings = encoder_readings(geometry, pool[chosen])
    order = _travel_order(readings, encoder_readings(geometry, np.zeros(6)))
    poses = pool[chosen][order]
    return Design(poses=poses, readings=readings[order],
                  analysis=analyze(geometry, poses, free, sigma_encoder, sigma_sensor, fix=fix),
                  criterion=criterion, candidates=len(pool), limits=limits)


def _worst_joint_std(information: InformationFactors, chosen: np.ndarray) -> float:
    """The largest free joint position std (``sqrt(trace)``) predicted for the ``chosen`` candidates."""
    factors = information.factors[chosen].reshape(-1, information.factors.shape[2])
    return max(joint_std(information.parameters, np.linalg.pinv(factors.T @ factors), information.groups).values())


def design_for_target(geometry: Geometry, target_std: float, free, sigma_encoder: float | None = None,
                      sigma_sensor: float | None = None, rng=None, *, fix=(), candidates: int = 3000,
                      max_condition: float = MAX_CONDITION, max_joint_angle: float | None = None) -> Design:
    """The smallest designed set of poses whose predicted worst joint std reaches ``target_std``.

    The re-calibration after a move: with the platform known (from earlier layouts), how many poses,
    and which, to know the new feet (``free="base"``) to ``target_std``. Each count is designed as by
    :func:`design_poses` (criterion ``"worst-joint"``); the count is doubled from the fewest poses
    with more readings than parameters (so that the fit has residuals to check itself by) until the
    target is reached, then bisected to the smallest that reaches it.

    Parameters
    ----------
    target_std : float
        Length units: the largest acceptable ``sqrt(trace)`` of a free joint's position covariance.
    Others
        As for :func:`design_poses`.

    Returns
    -------
    Design
        ``analysis.worst_joint`` is the predicted std reached.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> design = design_for_target(example_geometry(), 0.05, "base", 0.001, 0.001, rng=1, candidates=300)
    >>> bool(design.analysis.worst_joint[1] <= 0.05), len(design.poses) < 30
    (True, True)
    """
    if not (np.isfinite(target_std) and target_std > 0):
        raise UsageError(f"target std: expected a positive length, got {target_std}")
    pool, limits = _feasible_pool(geometry, candidates, 1, rng, max_condition, max_joint_angle)
    information = information_factors(geometry, pool, free, sigma_encoder, sigma_sensor, fix=fix)
    if not any(c.size for c in information.joints.values()):
        raise UsageError("a target std needs base or platform joints free")
    rank, width = information.factors.shape[1:]
    designs = {}

    def reaches(count: int) -> bool:
        designs[count] = select_poses(information, count, "worst-joint")
        return _worst_joint_std(information, designs[count]) <= target_std

    low = width // rank + 1  # the fewest poses with more readings than parameters: a fit that can check itself
    high = low
    while not reaches(high):
        if high == len(pool):
            best = _worst_joint_std(information, designs[high])
            raise UsageError(f"target std {target_std:g} {geometry.units} not reached: all {len(pool)} feasible "
                             f"candidates predict {best:.3g} {geometry.units}; draw more candidates or lower the noise")
        low, high = high + 1, min(2 * high, len(pool))
    while low < high:  # the smallest count that reaches it, between the last miss and the first hit
        middle = (low + high) // 2
        if reaches(middle):
            high = middle
        else:
            low = middle + 1
    return _design(geometry, pool, designs[high], free, fix, sigma_encoder, sigma_sensor, "worst-joint", limits)

