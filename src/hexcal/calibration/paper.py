"""The paper's calibration method (Russo & Dong, Section 3, Fig. 3): FK poses, then least squares.

Each iteration of Fig. 3:

1. forward kinematics (Fig. 2) of every pose from its encoder readings with the current parameters
   ``p``, warm-started from the previous iteration's poses (moved by the step to first order,
   ``dq = -S^{-1} dg/dp dp``, see below);
2. the predicted readings ``rho_jk`` (Eq. 3.1) and the errors ``e_jk = r_jk - rho_jk`` (Eq. 3.2);
3. the calibration matrix ``C = d rho / d p`` (Eqs. 3.3-3.16);
4. the correction ``dp = C^+ e`` (least squares, pseudo-inverse), ``p <- p + dp``;

until the largest ``|dp|`` is below the tolerance (1e-6 mm in the paper). The encoders are treated as
exact: only the sensor (and tracker) rows are fitted, at the poses that FK gives.

The calibration matrix by implicit differentiation
--------------------------------------------------
At pose ``k`` the limb equations ``g(q, p) = |h + R m_i - f_i| - o_i - scale_i l_i = 0`` define the
FK pose ``q(p)`` and the sensor rows are ``h(q, p) = rho - r``. Differentiating ``g(q(p), p) = 0``
gives ``dq/dp = -S^{-1} dg/dp`` with ``S = dg/dq`` the leg Jacobian (Eq. 2.4), hence

    C_k = dh/dp = dh/dp|_q - B_k S_k^{-1} dg/dp|_q                      (true Eqs. 3.11, 3.15)

with ``B_k = dh/dq`` the sensor Jacobian (Eq. 3.4). Every term is a row block of
:func:`hexcal.model.evaluation.evaluate` (limb rows 0..5, then sensor and tracker rows), so C is
exact for every parameter group (offsets, encoder scales, trackers too) and batched over poses.

The paper's printed C (:func:`published_calibration_matrix`) has the same structure,
``C_jk = [B_jk S_jk^{-1} M_k, N_jk]``, with ``M_k = -dg/dp`` (Eq. 3.10: right) but ``S_jk`` of
Eq. 3.8 taking the rotational columns about the sensor point (``m_i - s_j``) while ``B_jk`` (Eq. 3.4)
takes them about ``H``, and ``N_jk`` (Eq. 3.6) with the sign of ``-d rho / d(t_j, s_j)``. Both
differ from the derivative; the solver uses the true one (see the tests, which show the difference
against finite differences through FK).

The one deviation from the paper: step-length control
-----------------------------------------------------
The paper takes the full Gauss-Newton step every time. From the paper's own start (Table 2) and
noise-free data that diverges for 36 parameters and more: the first steps move joints by hundreds of
millimetres along directions the 241-pose sequence barely sees. Halving alone brings the 36 back (in
46 iterations) but lands the 54 in a wrong local minimum (joints 500 mm off, 20 um rms) and stalls the
60. With a cap on the step as well, all four sets converge to the truth. So the direction stays
the paper's, only its length is controlled: the correction is scaled so that no parameter moves by
more than ``_LONGEST_STEP`` times the robot's size in one iteration, and then halved (up to
``_HALVINGS`` times, a simple backtracking line search) while the cost grows, becomes non-finite, or
FK fails for many more poses (a tenth of them); a trial is judged on FK and its cost alone, and C is
formed only for the step taken. A pose whose FK fails (singular, unreachable,
iteration limit) is left out of that iteration. Steps are minimum-norm (the pseudo-inverse, taken in
the eigenbasis of the scaled ``C^T C``), so directions the data cannot see are never moved.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from ..errors import UsageError
from ..geometry import LIMBS, Geometry, ParameterLayout, degeneracy_warnings, pack, unpack
from ..kinematics import FKResult, forward_kinematics, point_distances
from ..measurements import Measurements
from ..model.evaluation import Evaluation, column_map, evaluate
from ..model.uncertainty import Spectrum, covariance, spectrum
from ..rotation import rotation_derivatives
from .problem import CalibrationProblem, Fit, Status

__all__ = ["JACOBIANS", "calibration_matrix", "published_calibration_matrix", "solve_paper"]

logger = logging.getLogger("hexcal")

#: ``"implicit"``: the true derivative through FK; ``"published"``: Eqs. 3.4-3.11 as printed.
JACOBIANS = ("implicit", "published")

#: Groups that the published calibration matrix (Eqs. 3.11-3.16) has columns for.
PUBLISHED_GROUPS = ("base", "platform", "sensors", "targets")

#: No parameter moves by more than this fraction of the robot's size in one iteration.
_LONGEST_STEP = 0.1
#: At most this many halvings of one Gauss-Newton step.
_HALVINGS = 10
#: Cost growth per reading (in sigma^2) that counts as rounding, not as an increase.
_ROUNDING_COST = 1e-6


def _pose_sensitivity(evaluation: Evaluation) -> np.ndarray:
    """``S^{-1} dg/dp = -dq/dp`` (n, 6, c) of an evaluation at FK poses: how the poses follow the parameters."""
    leg = evaluation.pose_jacobian[:, :LIMBS]                      # S, Eq. 2.4
    limb_parameters = evaluation.parameter_jacobian[:, :LIMBS]     # dg/dp = -M (Eq. 3.10)
    try:
        return np.linalg.solve(leg, limb_parameters)
    except np.linalg.LinAlgError:  # an S exactly singular at a pose FK accepted: least squares there
        return np.linalg.pinv(leg) @ limb_parameters


def _implicit_matrix(evaluation: Evaluation, pose_sensitivity: np.ndarray | None = None) -> np.ndarray:
    """``dh/dp - B S^{-1} dg/dp`` on the non-limb rows of an evaluation at FK poses, (n, r, c)."""
    if pose_sensitivity is None:
        pose_sensitivity = _pose_sensitivity(evaluation)
    # Eq. 3.11 as the true derivative, C = dh/dp|_q + B dq/dp = N + B S^-1 M, which differs from the
    # printed one in two places: S here is Eq. 2.4's (rotational columns about H, like B of Eq. 3.4),
    # not Eq. 3.8's with (m_i - s_j); and N = +d rho / d(t_j, s_j) = [-v^T, v^T R], the opposite sign
    # of Eq. 3.6 (which would contradict M of Eq. 3.10, whose sign is right).
    return evaluation.parameter_jacobian[:, LIMBS:] - evaluation.pose_jacobian[:, LIMBS:] @ pose_sensitivity


def calibration_matrix(geometry: Geometry, poses: np.ndarray, data: Measurements, free_indices: np.ndarray,
                       session: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reading errors and the true calibration matrix at forward-kinematics poses.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
        The FK poses of the data rows for ``geometry`` (limb equations satisfied), length units and
        radians.
    data : Measurements
        n rows.
    free_indices : numpy.ndarray of int, shape (c,)
        Full-layout indices of the parameters to differentiate by.
    session : numpy.ndarray of int, shape (n,), optional

    Returns
    -------
    residuals : numpy.ndarray, shape (n, r)
        Predicted minus measured reading ``rho - r = -e`` (Eq. 3.2) of every non-limb row (sensors,
        then tracker components), 0 where missing.
    matrix : numpy.ndarray, shape (n, r, c)
        ``d rho / d p`` through forward kinematics (the poses follow the parameters at fixed encoder
        readings); zero rows where missing.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> data = simulate(g, paper_sequence(g)[:5])
    >>> residuals, matrix = calibration_matrix(g, data.true_poses, data, g.layout.indices(["base"]))
    >>> matrix.shape, bool(np.abs(residuals).max() < 1e-9)
    ((5, 3, 18), True)
    """
    evaluation = evaluate(geometry, poses, data, column_map(geometry, free_indices), session=session)
    return evaluation.residuals[:, LIMBS:], _implicit_matrix(evaluation)


def published_calibration_matrix(geometry: Geometry, poses: np.ndarray, data: Measurements,
                                 free_indices: np.ndarray) -> np.ndarray:
    """The calibration matrix C exactly as the paper prints it (Eqs. 3.4, 3.6, 3.8, 3.10, 3.11, 3.15).

    ``C_jk = [B_jk S_jk^{-1} M_k, N_jk]`` with

    * ``B_jk = [v^T, v^T dR/dalpha s_j, v^T dR/dbeta s_j, v^T dR/dgamma s_j]`` (Eq. 3.4; the paper
      writes ``m_j`` for the sensor point, which in context is ``s_j``);
    * ``S_jk``: rows ``[u_i^T, u_i^T dR/d angle (m_i - s_j)]`` (Eq. 3.8; the paper writes
      ``m_i - m_j``, where ``m_j`` is again the sensor point ``s_j``);
    * ``M_k``: ``[u_i^T, -u_i^T R]`` for ``(f_i, m_i)`` (Eq. 3.10);
    * ``N_jk = [v^T, -v^T R]`` for ``(t_j, s_j)`` (Eq. 3.6).

    It is not the derivative of the readings (see the module notes); it is kept to show that.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
        FK poses, length units and radians.
    data : Measurements
        n rows (only the missing sensor readings are used: their rows are zero).
    free_indices : numpy.ndarray of int, shape (c,)
        Full-layout indices, all in the groups ``base``, ``platform``, ``sensors``, ``targets``.

    Returns
    -------
    numpy.ndarray, shape (n, n_r, c)
        ``d r / d p`` as published (Eq. 3.12: ``dr_jk = C_jk dp``).

    Raises
    ------
    UsageError
        For a parameter outside those groups (the paper gives no columns for it).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> data = simulate(g, paper_sequence(g)[:5])
    >>> published_calibration_matrix(g, data.true_poses, data, g.layout.indices(["base"])).shape
    (5, 3, 18)
    """
    layout = geometry.layout
    outside = sorted({layout.groups[k] for k in free_indices} - set(PUBLISHED_GROUPS))
    if outside:
        raise UsageError(f"the published calibration matrix (Eqs. 3.11-3.16) has no columns for the "
                         f"group{'s' if len(outside) > 1 else ''} {', '.join(outside)}; "
                         f"use the implicit one or free only {', '.join(PUBLISHED_GROUPS)}")
    poses = np.asarray(poses, dtype=float)
    count, n_r = len(poses), geometry.sensor_count
    rotation, derivatives = rotation_derivatives(poses[:, 3:])           # (n,3,3), (n,3 angles,3,3)
    _, limb_directions, _, _ = point_distances(geometry.platform_joints, geometry.base_joints, poses,
                                               jacobian=True)             # u_i, (n, 6, 3)
    _, sensor_directions, _, _ = point_distances(geometry.sensor_platform_points,
                                                 geometry.sensor_base_points, poses, jacobian=True)  # v_j
    points = geometry.sensor_platform_points
    # Eq. 3.4: B_jk (n, r, 6)
    sensor_angular = np.einsum("nrx,naxy,ry->nra", sensor_directions, derivatives, points)
    sensor_pose = np.concatenate([sensor_directions, sensor_angular], axis=-1)
    # Eq. 3.8: S_jk (n, r, 6, 6), rotational columns about the sensor point
    arms = geometry.platform_joints[None, :, :] - points[:, None, :]     # m_i - s_j, (r, 6, 3)
    leg_angular = np.einsum("nix,naxy,riy->nria", limb_directions, derivatives, arms)
    leg_pose = np.concatenate([np.broadcast_to(limb_directions[:, None], (count, n_r, LIMBS, 3)),
                               leg_angular], axis=-1)
    # Eq. 3.10: M_k (n, 6, P) and Eq. 3.6: N_jk (n, r, P) over the full layout
    full = len(layout)
    limb_matrix = np.zeros((count, LIMBS, full))
    base, platform = layout.index("limb1.base.x"), layout.index("limb1.platform.x")
    for i in range(LIMBS):
        limb_matrix[:, i, base + 3 * i:base + 3 * i + 3] = limb_directions[:, i]
        limb_matrix[:, i, platform + 3 * i:platform + 3 * i + 3] = -np.einsum(
            "nx,nxy->ny", limb_directions[:, i], rotation)
    sensor_matrix = np.zeros((count, n_r, full))
    first = geometry.sensor_names[0]
    sensors, targets = layout.index(f"{first}.platform.x"), layout.index(f"{first}.base.x")
    for j in range(n_r):
        sensor_matrix[:, j, targets + 3 * j:targets + 3 * j + 3] = sensor_directions[:, j]
        sensor_matrix[:, j, sensors + 3 * j:sensors + 3 * j + 3] = -np.einsum(
            "nx,nxy->ny", sensor_directions[:, j], rotation)
    # Eq. 3.11: B_jk S_jk^{-1} M_k + N_jk, the row vector B S^{-1} as S^{-T} B^T
    chain = np.linalg.solve(np.swapaxes(leg_pose, -1, -2), sensor_pose[..., None])[..., 0]
    matrix = np.einsum("nra,nap->nrp", chain, limb_matrix) + sensor_matrix
    matrix[np.isnan(data.sensors)] = 0.0
    return matrix[..., free_indices]


@dataclass(frozen=True)
class _Point:
    """FK and the weighted sensor errors at one parameter vector; the calibration matrix once it is accepted."""

    parameters: np.ndarray     # full layout
    poses: np.ndarray          # (n, 6), finite: the previous pose where FK failed
    fk: FKResult | None        # None for a trial given up while FK ran (cost above the bound)
    solved: np.ndarray         # (n,) bool, FK converged
    row_weights: np.ndarray    # (n_ok, r) 1 / sigma, 0 for missing readings
    residuals: np.ndarray      # (n_ok, r) weighted rho - r
    cost: float
    matrix: np.ndarray | None = None         # (n_ok, r, c) weighted C (:func:`_linearized`)
    pose_jacobian: np.ndarray | None = None  # (n_ok, m, 6) unweighted: S and B
    pose_sensitivity: np.ndarray | None = None  # (n_ok, 6, c) -dq/dp (:func:`_pose_sensitivity`)

    @property
    def failures(self) -> int:
        return int(np.sum(~self.solved))

    def predicted_poses(self, change: np.ndarray) -> np.ndarray:
        """The poses (n, 6) to first order at the free parameters moved by ``change`` (c,), the start of a trial's FK.

        ``q + dq/dp change`` at the solved poses (the others as they are): FK from there lands where it
        would from ``q`` (the same solution), in fewer Newton iterations (from a far start's steps: 26%
        fewer pose iterations on the reproduction's paper multistart).
        """
        poses = self.poses.copy()
        poses[self.solved] -= self.pose_sensitivity @ change
        return poses

    @cached_property
    def correction(self) -> tuple[np.ndarray, Spectrum]:
        """The minimum-norm least-squares correction ``C^+ e`` (Fig. 3) and the spectrum of ``C^T C``."""
        width = self.matrix.shape[-1]
        flat = self.matrix.reshape(-1, width)
        eigen = spectrum(flat.T @ flat)
        return eigen.solve(flat.T @ self.residuals.ravel()), eigen


#: Newton iterations per forward-kinematics attempt in the loop. Warm-started from the poses of the last
#: accepted step, a pose FK can solve converges in a few; the default 50 went to poses that failed anyway
#: (from starts 200 mm off: 26 of the reproduction's multistart starts 2.2x faster, statuses unchanged on
#: 24, the paper-method tests unchanged).
_FK_ITERATIONS = 20
#: FK of a trial step with a cost bound gives up a pose whose leg error is not halved over this many
#: iterations, or whose Newton step fails to lower its cost, far from the lengths
#: (:func:`~hexcal.kinematics.forward_kinematics`' ``give_up``; None: never), see :func:`_point`.
#: On 51 of the reproduction's paper-method far starts (the coincident one among them), alternated in one
#: process: 0.76 of the CPU with 3 (0.91 with 5); the same one converged, bit for bit, the others fail
#: still, 5 of them by the iteration limit instead of stalling (their paths differ: some poses given up
#: would have converged late). Fits from the Table 2 start or 1 mm off give no pose up. Giving up at a failed
#: step too, with the predicted trial starts (:meth:`_Point.predicted_poses`): 0.81 of the CPU on all 101 paper
#: far starts (alternated in one process, load 5; FK loop iterations -22%, pose iterations -26%), the same
#: one (the coincident start) converged, within 3e-12 mm; the others fail still, by other paths.
_FK_GIVE_UP: int | None = 3


def _point(problem: CalibrationProblem, parameters: np.ndarray, warm: np.ndarray, bound: float | None = None,
           watch: bool = False) -> _Point:
    """FK at ``parameters`` from ``warm`` poses, then the errors and cost on the poses that FK solved.

    A trial step needs no more to be judged (:func:`_acceptable`); most trials of a far start are
    rejected, so the calibration matrix waits for :func:`_linearized`. With a ``bound`` on the cost,
    FK's retries of failed poses from earlier ones are left out when the poses its first attempt
    solved already cost more (the retries only add poses, each adding to the cost): the point is then
    rejected as it would have been, for about half the FK (far starts: most rejected trials); and, with
    ``watch``, FK is given up as soon as the poses solved so far cost more (:class:`_CostTally`): the
    point then has ``fk`` None, infinite cost and the poses solved until then, and is rejected likewise.

    With a ``bound`` (every trial step but the last of a step's halvings), FK also gives up the poses
    whose leg error is not halved over :data:`_FK_GIVE_UP` iterations: a pose near the solution
    converges quadratically and is never given up (the Table 2 starts' fits are the same bit for bit),
    while in far starts such poses mostly end at the iteration limit anyway. Some of those would have
    converged late, so a far start's path changes (not its outcome, measured on the reproduction's
    multistart: see :data:`_FK_GIVE_UP`).
    """
    geometry = problem.geometry(parameters)

    def worth_retrying(first: FKResult) -> bool:
        return not _errors(problem, geometry, first.poses, first.converged)[2] * (1.0 - _BOUND_ROUNDING) > bound

    # only the converged poses count: an unreachable one stops where it is found so (not at its least-squares
    # pose), and one that needs more than _FK_ITERATIONS from its warm start counts as unsolved
    tally = _CostTally(problem, geometry, bound) if watch and bound is not None else None
    try:
        fk = forward_kinematics(geometry, problem.data.encoders, warm, sequence=True, least_squares=False,
                                max_iterations=_FK_ITERATIONS, retry_if=None if bound is None else worth_retrying,
                                on_solved=tally, give_up=None if bound is None else _FK_GIVE_UP)
    except _AboveBound:
        return _Point(parameters=parameters, poses=warm, fk=None, solved=tally.solved, row_weights=np.zeros((0, 0)),
                      residuals=np.zeros((0, 0)), cost=np.inf)
    solved = fk.converged
    poses = np.where(solved[:, None], fk.poses, warm)
    row_weights, residuals, cost = _errors(problem, geometry, poses, solved)
    return _Point(parameters=parameters, poses=poses, fk=fk, solved=solved, row_weights=row_weights,
                  residuals=residuals, cost=cost)


class _AboveBound(Exception):
    """The poses forward kinematics has solved so far already cost more than a trial may (:class:`_CostTally`)."""


class _CostTally:
    """Adds up the cost of the poses forward kinematics solves, while it runs (its ``on_solved``).

    The cost of a trial is a sum over its solved poses, and every pose FK's first attempt solves stays
    solved, so once the part summed exceeds the ``bound`` the trial will be rejected, whatever the
    poses still iterating do: :class:`_AboveBound` is raised then, which saves their iterations (far
    starts: many rejected trials have a few poses that iterate to FK's limit and fail). Measured on 40
    of the reproduction's far starts, watching every trial after a rejected one: 20% less CPU with this
    session's FK changes, the fits bit for bit the same; the poses study (Table 2 starts) unchanged.
    """

    def __init__(self, problem: CalibrationProblem, geometry: Geometry, bound: float):
        self.problem, self.geometry, self.bound = problem, geometry, bound
        self.solved = np.zeros(problem.data.count, dtype=bool)
        self.cost = 0.0

    def __call__(self, rows: np.ndarray, poses: np.ndarray) -> None:
        self.solved[rows] = True
        chosen = np.zeros(len(self.solved), dtype=bool)
        chosen[rows] = True
        full = np.zeros((len(self.solved), 6))
        full[rows] = poses
        self.cost += _errors(self.problem, self.geometry, full, chosen)[2]
        if self.cost * (1.0 - _BOUND_ROUNDING) > self.bound:
            raise _AboveBound


#: Relative rounding of a sum of squares of a few thousand terms, by far: a first attempt's cost counts as
#: above the bound only beyond it (the same terms summed in another order may differ by this much).
_BOUND_ROUNDING = 1e-9


def _errors(problem: CalibrationProblem, geometry: Geometry, poses: np.ndarray,
            solved: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Row weights (n_ok, r), weighted errors ``rho - r`` (n_ok, r) and their cost on the ``solved`` poses."""
    rows = np.flatnonzero(solved)
    evaluation = evaluate(geometry, poses[rows], problem.data.subset(rows), jacobians=False,
                          session=problem.session[rows])
    row_weights = evaluation.valid[:, LIMBS:] / problem.sigmas[LIMBS:]
    residuals = evaluation.residuals[:, LIMBS:] * row_weights
    with np.errstate(over="ignore", invalid="ignore"):
        cost = 0.5 * float(np.sum(residuals**2)) if rows.size else np.nan
    return row_weights, residuals, cost


def _linearized(problem: CalibrationProblem, point: _Point, jacobian: str) -> _Point:
    """``point`` with the weighted calibration matrix C and the pose Jacobians of its solved poses."""
    geometry = problem.geometry(point.parameters)
    rows = np.flatnonzero(point.solved)
    subset = problem.data.subset(rows)
    evaluation = evaluate(geometry, point.poses[rows], subset, problem.columns, session=problem.session[rows])
    sensitivity = _pose_sensitivity(evaluation)
    if jacobian == "implicit":
        matrix = _implicit_matrix(evaluation, sensitivity)
    else:
        matrix = published_calibration_matrix(geometry, point.poses[rows], subset, problem.free_indices)
    return replace(point, matrix=matrix * point.row_weights[..., None], pose_jacobian=evaluation.pose_jacobian,
                   pose_sensitivity=sensitivity)


def _breaks_fk(trial: _Point, current: _Point) -> bool:
    """Whether FK fails for many more poses (a tenth of them) at the trial than at the current point."""
    return trial.failures > current.failures + max(1, len(trial.solved) // 10)


def _acceptable(trial: _Point, current: _Point) -> bool:
    """Whether a trial step keeps FK working for most poses and does not increase the cost."""
    if not trial.solved.any() or not np.isfinite(trial.cost) or _breaks_fk(trial, current):
        return False
    # costs at rounding level (noise-free data near the solution) may grow a little
    return trial.cost <= current.cost + _ROUNDING_COST * trial.residuals.size


def _failed_step(trial: _Point, current: _Point, start: Geometry, iteration: int,
                 jacobian: str) -> tuple[Status, str]:
    """Status and message when no fraction of the correction is acceptable."""
    halved = f", even with the correction halved {_HALVINGS} times"
    if not trial.solved.any():
        return Status.FK_FAILED, _fk_failure_message(trial, start, iteration) + halved
    if not np.isfinite(trial.cost):
        return Status.DIVERGED, f"the cost becomes non-finite at iteration {iteration}{halved}"
    if _breaks_fk(trial, current):
        return Status.FK_FAILED, _fk_failure_message(trial, start, iteration) + halved
    why = ("the start may be too far off" if jacobian == "implicit"
           else "the published calibration matrix is not the derivative of the readings")
    return Status.STALLED, (f"no fraction of the correction down to 1/{2**_HALVINGS} reduces the cost at "
                       f"iteration {iteration} (cost {current.cost:.6g}); {why}")


def _fk_failure_message(point: _Point, start: Geometry, iteration: int) -> str:
    warnings = degeneracy_warnings(unpack(start, point.parameters))
    which = "start geometry" if iteration == 1 else "geometry"
    why = f"; {which}: {'; '.join(warnings)}" if warnings else ""
    return (f"forward kinematics failed for {point.failures} of {len(point.solved)} poses at iteration "
            f"{iteration} ({point.fk.describe()}){why}")


def _paper_std(point: _Point, sigmas: np.ndarray, layout: ParameterLayout, names) -> dict[str, float]:
    """Sandwich std of the paper's estimator with the encoder noise propagated through FK.

    The errors of pose k are ``e_k = eps_s - B S^{-1} eps_g`` (``eps_g``: limb-length noise from the
    encoders), so ``Var(w e_k) = I + G_k G_k^T`` with ``G_k = w B S^{-1} diag(sigma_encoder)``; with
    ``A = C^T C`` (weighted) the estimate's covariance is ``A^{-1} (A + sum K_k K_k^T) A^{-1}``,
    ``K_k = C_k^T G_k``. Angles in degrees, like the summary's ``std``.
    """
    inverse = covariance(point.correction[1])
    leg = point.pose_jacobian[:, :LIMBS]
    gain = point.row_weights[..., None] * (point.pose_jacobian[:, LIMBS:] @ np.linalg.pinv(leg)) * sigmas[:LIMBS]
    coupling = np.swapaxes(point.matrix, 1, 2) @ gain                   # K_k, (n, c, 6)
    propagated = np.einsum("nci,ndi->cd", coupling, coupling)
    std = np.sqrt(np.clip(np.diag(inverse + inverse @ propagated @ inverse), 0.0, None))
    return layout.file_values(names, std)


def solve_paper(problem: CalibrationProblem, initial: Geometry, initial_poses: np.ndarray,
                jacobian: str = "implicit") -> Fit:
    """Run the paper's calibration (Fig. 3) of ``problem`` from ``initial``.

    Plain Gauss-Newton on the sensor (and tracker) errors at FK poses, with the one deviation from
    the paper that the step length is controlled: capped, then halved while the cost grows or FK
    breaks (see the module notes). The sensor rows are weighted by ``1 / sigma`` (one sigma for all
    sensors, as in the paper, is its unweighted least squares); ``problem.max_iterations`` bounds the
    iterations, ``problem.tolerance`` the largest correction ``|dp|`` (length units; angles as arc
    length at the robot's size, scales times the largest encoder reading).

    Parameters
    ----------
    problem : CalibrationProblem
    initial : Geometry
        Start estimate (its fixed parameters are ``problem.start``'s).
    initial_poses : numpy.ndarray, shape (n, 6)
        Warm start of the first forward kinematics.
    jacobian : {"implicit", "published"}
        The calibration matrix: the true derivative through FK, or the paper's printed one
        (:func:`published_calibration_matrix`, groups base/platform/sensors/targets only), to study how
        that converges.

    Returns
    -------
    Fit
        Status ``"converged"``, ``"iteration-limit"``, ``"fk-failed"`` (FK fails for every pose, or
        for many more with every fraction of the correction), ``"diverged"`` (the cost becomes
        non-finite) or ``"stalled"`` (no fraction of the correction reduces the cost). Its ``weights``
        are ``1 / sigma`` where a reading exists, 0 otherwise (for the result's covariance and rank);
        its ``extra``, for the summary: ``jacobian``, ``fk_failures`` (per accepted iterate, the start
        first), ``step_halvings`` (total), ``paper_rank`` (rank of ``C``) and, when ``C`` has full
        rank, ``paper_std``: the std of this estimator per parameter with the encoder noise propagated
        (it is larger than the maximum-likelihood ``std``, which the result reports).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> from hexcal.model.evaluation import row_sigmas
    >>> from hexcal.calibration.problem import CalibrationProblem
    >>> truth, start = example_geometry("reference"), example_geometry("start")
    >>> data = simulate(truth, paper_sequence(truth))
    >>> problem = CalibrationProblem(start, data, start.layout.indices(["base"]), row_sigmas(start), method="paper")
    >>> fit = solve_paper(problem, start, np.zeros((data.count, 6)))
    >>> str(fit.status), bool(np.abs(unpack(start, fit.parameters).base_joints - truth.base_joints).max() < 1e-6)
    ('converged', True)
    """
    if jacobian not in JACOBIANS:
        raise UsageError(f"jacobian: expected one of {', '.join(JACOBIANS)}, got {jacobian!r}")
    if problem.max_iterations < 1:
        raise UsageError(f"max_iterations: expected >= 1, got {problem.max_iterations}")
    began = time.perf_counter()
    start, free_indices = problem.start, problem.free_indices
    fit = Fit(parameters=pack(initial), poses=np.array(initial_poses, dtype=float))
    fit.extra = {"jacobian": "implicit (true derivative through FK)" if jacobian == "implicit"
                 else "published (Eqs. 3.4-3.11 as printed)", "fk_failures": [], "step_halvings": 0}

    current = _point(problem, fit.parameters, fit.poses)
    fit.extra["fk_failures"].append(current.failures)
    if not current.solved.any():
        fit.status, fit.message = Status.FK_FAILED, _fk_failure_message(current, start, 1)
        return _finish(problem, fit, current)
    current = _linearized(problem, current, jacobian)
    fit.poses = current.poses
    fit.history.append(current.cost)
    while fit.iterations < problem.max_iterations:
        step, eigen = current.correction
        fit.extra["paper_rank"] = eigen.rank
        largest = float(np.max(np.abs(step) * problem.lengths, initial=0.0))
        factor = min(1.0, _LONGEST_STEP * start.size / largest) if largest > 0 else 1.0
        # what _acceptable allows a trial to cost at most; the last trial is evaluated in full, for its message
        bound = current.cost + _ROUNDING_COST * current.residuals.shape[1] * len(current.solved)
        for halving in range(_HALVINGS + 1):
            parameters = current.parameters.copy()
            parameters[free_indices] += factor * step
            # the cost is watched while FK runs once a trial of this step was rejected: a first trial is
            # accepted as a rule near the solution, where watching it would cost ~10% and save nothing
            trial = _point(problem, parameters, current.predicted_poses(factor * step),
                           bound if halving < _HALVINGS else None,
                           watch=halving > 0)
            if _acceptable(trial, current):
                break
            factor *= 0.5
            fit.extra["step_halvings"] += 1
        else:
            fit.status, fit.message = _failed_step(trial, current, start, fit.iterations + 1, jacobian)
            break
        fit.iterations += 1
        current = _linearized(problem, trial, jacobian)
        fit.parameters, fit.poses = current.parameters, current.poses
        fit.history.append(current.cost)
        fit.extra["fk_failures"].append(current.failures)
        if problem.progress is not None:
            problem.progress(fit.iterations, current.cost)
        if largest < problem.tolerance:
            fit.status = Status.CONVERGED
            left_out = f", FK failed for {current.failures} poses" if current.failures else ""
            fit.message = (f"converged in {fit.iterations} iterations: largest correction {largest:.3g} "
                           f"{start.units}, cost {current.cost:.6g}{left_out}, "
                           f"{time.perf_counter() - began:.3g} s")
            break
    else:
        fit.status = Status.ITERATION_LIMIT
        fit.message = (f"iteration limit {problem.max_iterations} reached before convergence "
                       f"(cost {current.cost:.6g})")
    logger.debug(fit.message)
    return _finish(problem, fit, current)


def _finish(problem: CalibrationProblem, fit: Fit, current: _Point) -> Fit:
    """The fit with the result weights (``1 / sigma`` on every existing reading) and the estimator's own std."""
    valid = evaluate(unpack(problem.start, fit.parameters), fit.poses, problem.data, jacobians=False,
                     session=problem.session).valid
    if current.solved.any():
        _, eigen = current.correction
        fit.extra["paper_rank"] = eigen.rank
        if eigen.rank == len(problem.free_indices):
            fit.extra["paper_std"] = _paper_std(current, problem.sigmas, problem.start.layout, problem.names)
    fit.weights = valid / problem.sigmas
    return fit
