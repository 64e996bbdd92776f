"""The maximum-likelihood (errors-in-variables, implicit-loop) calibration method.

Unknowns: the free geometry parameters ``p`` and one pose ``q_k`` per data row. Residuals: every
limb equation weighted by the encoder sigma and every sensor or tracker equation weighted by its
sigma (:mod:`hexcal.model.evaluation`). With Gaussian noise on encoders and sensors, minimising the
sum of squares is maximum likelihood: the estimate is efficient, unlike fitting the sensors alone at
poses computed by forward kinematics (the paper's method), which treats the encoders as exact.

There is no forward kinematics inside the loop: the poses are unknowns like the parameters, so a
poor start estimate (joints hundreds of millimetres off, two joints at one point) does not make a
pose "unsolvable"; its residuals are merely large.

Each iteration is a Levenberg-Marquardt step on ``p`` with the poses eliminated exactly
(:mod:`hexcal.model.schur`): ``(H + lambda D) dp = -b`` solved in the eigenbasis of the scaled
``H`` (so a rejected step is retried at a new ``lambda`` without rebuilding anything), then
``dq_k = -V_k^{-1}(g_k + W_k^T dp)``. Steps are minimum-norm: directions of ``p`` that the data
cannot see (eigenvalue below the rank tolerance, e.g. the base frame when base joints and targets are
both free) are never moved along. When even a tiny parameter step fails, the poses alone are
re-estimated (a damped per-pose Gauss-Newton) before the next attempt.

A fit that ends statistically inconsistent (chi2/dof above :data:`RESTART_CHI2`) is taken for a wrong
local minimum and restarted, from a bounded list of other starts (:func:`_starts`): first the start
geometry moved to explain the readings to first order (:mod:`hexcal.calibration.first_order`), then
other starts for the poses. The lowest cost wins; the message says which start it came from.

Robust losses (``huber``, ``soft_l1``, ``cauchy``) are applied by iteratively reweighted least squares
on the residuals normalised by their sigma, with the loss scale ``f_scale`` in sigma units (the poses
are re-estimated with the same robust weights). ``huber`` and ``soft_l1`` start from the start
estimate; ``cauchy`` (redescending, not convex) from the ``huber`` solution. A linear-loss fit is not
used as the start: gross errors drag it far away. A robust stage has converged when its parameter
step is below a thousandth of a standard deviation.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..geometry import Geometry, pack, unpack
from ..kinematics import FKResult, fitted_start, forward_kinematics
from ..measurements import Measurements
from ..model.evaluation import Evaluation, chi2_per_dof, column_map, evaluate, length_equivalents
from ..model.priors import Prior, add_prior
from ..model.schur import block_normals, reduce_poses
from ..model.trackers import tracked_poses
from ..model.uncertainty import Spectrum, spectrum
from .first_order import first_order_start, response_mismatch

__all__ = ["LOSSES", "SolverState", "initial_poses", "loss_weights", "refine_poses", "resume_ml", "solve_ml"]

logger = logging.getLogger("hexcal")

LOSSES = ("linear", "huber", "soft_l1", "cauchy")


def loss_weights(normalized: np.ndarray, loss: str, f_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS row weights ``sqrt(rho'(z))`` and the loss value per residual, scipy's conventions.

    With ``z = (r / f_scale)^2``. Formed from ``|r|`` and ``t = |r| / f_scale`` in ways that neither
    overflow nor cancel for any positive ``f_scale`` (``f_scale^2`` and ``z`` overflow beyond 1e154;
    a scale of 1e300 sigmas is then the linear loss, as it should be, and a scale of 1e-300 gives
    finite costs).

    Parameters
    ----------
    normalized : numpy.ndarray
        Residuals divided by their sigma.
    loss : {"linear", "huber", "soft_l1", "cauchy"}
    f_scale : float
        Soft threshold between inliers and outliers, in sigma units.

    Returns
    -------
    weights : numpy.ndarray
        Same shape as ``normalized``.
    cost : numpy.ndarray
        ``f_scale^2 rho(z)``, which equals ``r^2`` for small ``r``.
    """
    if loss not in LOSSES:
        raise UsageError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    size = np.abs(normalized)
    if loss == "linear":
        return np.ones_like(size), size**2
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        t = size / f_scale  # inf: a residual beyond the float range in scales, weight 0
        if loss == "huber":  # rho = z inside, 2 sqrt(z) - 1 outside
            clipped = np.minimum(size, f_scale)
            return 1.0 / np.sqrt(np.maximum(t, 1.0)), clipped * (2.0 * size - clipped)
        root = np.hypot(1.0, t)  # sqrt(1 + z)
        if loss == "soft_l1":  # rho = 2 (sqrt(1 + z) - 1) = 2 z / (sqrt(1 + z) + 1)
            inverse = 1.0 / np.maximum(t, 1.0)
            cost = np.where(t <= 1.0, 2.0 * size**2 / (root + 1.0),
                            2.0 * f_scale * size / (np.hypot(1.0, inverse) + inverse))
            return 1.0 / np.sqrt(root), cost
        # cauchy: rho = log(1 + z); beyond the scale f^2 (2 log t + log(1 + 1 / z)), f below |r|
        z = np.minimum(t, 1.0) ** 2
        inside = size**2 * np.where(z > 0, np.log1p(z) / np.where(z > 0, z, 1.0), 1.0)  # log(1 + z) / z -> 1
        outside = np.float64(f_scale) ** 2 * (2.0 * (np.log(size) - np.log(f_scale))
                                              + np.log1p(1.0 / np.maximum(t, 1.0) ** 2))
        return 1.0 / root, np.where(t <= 1.0, inside, outside)


@dataclass
class SolverState:
    """Where an iterative calibration stands: parameters, poses and the record so far."""

    parameters: np.ndarray          # full layout vector
    poses: np.ndarray               # (n, 6)
    history: list[float] = field(default_factory=list)
    iterations: int = 0
    status: str = "iteration-limit"
    message: str = ""
    #: ``(evaluation, spectrum)`` at the final parameters and poses when the solver stopped where it
    #: stood (the result reuses them instead of evaluating and reducing again); None otherwise.
    analysis: tuple[Evaluation, Spectrum] | None = None
    #: Another start converged to the same minimum (the misfit, if any, is not the start's).
    confirmed: bool = False


def _weighted(evaluation: Evaluation, weights: np.ndarray):
    residuals = evaluation.residuals * weights
    pose = None if evaluation.pose_jacobian is None else evaluation.pose_jacobian * weights[..., None]
    parameter = None if evaluation.parameters is None else evaluation.parameters.scaled(weights)
    return residuals, pose, parameter


def initial_poses(geometry: Geometry, data: Measurements) -> tuple[np.ndarray, FKResult]:
    """Start poses by forward kinematics with the start geometry, along the data's sequence.

    FK starts where a pose tracker read the platform (:func:`~hexcal.model.trackers.tracked_poses`),
    unless another start fits the leg lengths better (:func:`~hexcal.kinematics.fitted_start`: the
    tracker frames of a start geometry may be rough), and otherwise from a start that fits the legs.
    Poses that FK cannot solve (singular start geometry) start at the zero pose; unreachable ones at
    their least-squares pose. They are solved to :data:`INITIAL_POSE_TOLERANCE` times the robot's
    size, not to rounding: the fit moves every pose anyway, and the last Newton step of each is saved.

    Returns
    -------
    poses : numpy.ndarray, shape (n, 6)
    fk : FKResult
        The forward kinematics behind them (its status says which poses failed and how).
    """
    start = None
    if any(tracker.kind == "pose" for tracker in geometry.trackers):
        tracked = tracked_poses(geometry, data)
        if np.any(np.isfinite(tracked[:, 0])):
            start = fitted_start(geometry, data.encoders, tracked)
    result = forward_kinematics(geometry, data.encoders, start, sequence=True,
                                tolerance=INITIAL_POSE_TOLERANCE * geometry.size)
    poses = np.where(np.isnan(result.poses), 0.0, result.poses)
    return poses, result


def refine_poses(geometry: Geometry, poses: np.ndarray, data: Measurements, weights: np.ndarray,
                 iterations: int = 30, session: np.ndarray | None = None) -> np.ndarray:
    """Best poses for a fixed geometry: damped Gauss-Newton on each pose's weighted rows, all at once.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
        Starting poses.
    data : Measurements
    weights : numpy.ndarray, shape (n, m)
        Row weights (1 / sigma, 0 for missing readings).
    iterations : int

    Returns
    -------
    numpy.ndarray, shape (n, 6)
    """
    return _refined_poses(geometry, poses, data, weights, iterations, session)[0]


def _refined_poses(geometry: Geometry, poses: np.ndarray, data: Measurements, weights: np.ndarray,
                   iterations: int, session: np.ndarray | None, columns: np.ndarray | None = None
                   ) -> tuple[np.ndarray, Evaluation]:
    """:func:`refine_poses`, and the evaluation at the refined poses (parameter entries of ``columns``).

    Each pose keeps its step only when its own weighted cost falls, so the returned evaluation is,
    pose by pose, the last evaluation at an accepted pose: nothing is evaluated twice.
    """
    poses = poses.copy()
    evaluation = evaluate(geometry, poses, data, columns, session=session)
    cost = np.sum((evaluation.residuals * weights) ** 2, axis=1)
    damping = np.full(len(poses), 1e-3)
    for _ in range(iterations):
        residuals = evaluation.residuals * weights
        jacobian = evaluation.pose_jacobian * weights[..., None]
        damped = block_normals(jacobian)
        diagonal = damped.reshape(len(damped), 36)[:, ::7]  # a view of the six diagonals
        floor = 1e-12 * diagonal.max(axis=1, keepdims=True) + np.finfo(float).tiny
        diagonal += damping[:, None] * np.maximum(diagonal, floor) + floor
        gradient = np.einsum("nmi,nm->ni", jacobian, residuals)
        step = -np.linalg.solve(damped, gradient[..., None])[..., 0]
        trial = poses + step
        trial_evaluation = evaluate(geometry, trial, data, columns, session=session)
        trial_cost = np.sum((trial_evaluation.residuals * weights) ** 2, axis=1)
        better = np.isfinite(trial_cost) & (trial_cost < cost)
        poses[better] = trial[better]
        evaluation = evaluation.with_poses_from(trial_evaluation, better)
        gain = np.where(better, (cost - trial_cost) / np.maximum(cost, np.finfo(float).tiny), 0.0)
        cost = np.where(better, trial_cost, cost)
        damping = np.where(better, np.maximum(damping / 5.0, 1e-9), damping * 10.0)
        if np.all(~better | (gain < 1e-12)):
            break
    return poses, evaluation


def solve_ml(start: Geometry, data: Measurements, free_indices: np.ndarray, sigmas: np.ndarray,
             initial_poses: np.ndarray, *, loss: str = "linear", f_scale: float = 2.0,
             tolerance: float | None = None, max_iterations: int = 200,
             session: np.ndarray | None = None, start_fk: FKResult | None = None,
             progress: Callable[[int, float], None] | None = None,
             prior: Prior | None = None) -> tuple[SolverState, np.ndarray]:
    """Run the maximum-likelihood calibration from ``start``.

    Parameters
    ----------
    start : Geometry
        Start estimate (its fixed parameters stay as they are).
    data : Measurements
        All rows (sessions stacked).
    free_indices : numpy.ndarray of int
        Full-layout indices of the free parameters.
    sigmas : numpy.ndarray, shape (m,)
        Standard deviation of each residual row.
    initial_poses : numpy.ndarray, shape (n, 6)
    loss, f_scale : see :func:`loss_weights`.
    tolerance : float, optional
        Convergence when the largest parameter step is below this (length units; angles count as
        arc length at the robot's size). Default 1e-6 mm, as in the paper.
    max_iterations : int
        The iteration budget of the whole calibration, shared by all its starts: each start may take
        :data:`START_SHARE` of what the starts before it left, and the best fit that ran out of its
        share resumes with the rest once the first-order starts are spent.
    start_fk : FKResult, optional
        The forward kinematics behind ``initial_poses``. When it failed on most poses, the start is
        far off: the first-order starts are tried before it (see :func:`_starts`).
    progress : callable, optional
        Called as ``progress(iteration, cost)`` after each iteration.
    prior : Prior, optional
        Prior equations of the free parameters (:mod:`hexcal.model.priors`), centred on the
        user's start whichever start the fit runs from; their cost is part of ``history``.

    Returns
    -------
    state : SolverState
    weights : numpy.ndarray, shape (n, m)
        The final row weights (1 / sigma times the robust-loss weight, 0 for missing readings).
    """
    if loss not in LOSSES:
        raise UsageError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    if not (np.isfinite(f_scale) and f_scale > 0):
        raise UsageError(f"f_scale: expected a positive number, got {f_scale}")
    tolerance = 1e-6 / start.millimetres_per_unit if tolerance is None else tolerance
    columns = column_map(start, free_indices)
    base_weights = np.ones((data.count, len(sigmas))) / sigmas
    lengths = length_equivalents(start, free_indices, data)
    costs: list[float] = []  # every start's iterations in the order they ran, after the first start's cost

    def fit(state: SolverState, first_stage: int, limit: int, abandon: bool = True, accelerate: str = "always"):
        """The loss stages from ``first_stage`` on, up to ``limit`` iterations of ``state``: (weights, stage)."""
        known = len(state.history)
        weights, stage = _fit_stages(start, data, free_indices, columns, base_weights, loss, f_scale, tolerance,
                                     limit, state, lengths, session, progress, prior, first_stage, abandon,
                                     accelerate)
        costs.extend(state.history[known or (1 if costs else 0):])
        return weights, stage

    best, unfinished, attempts, first, spent = None, None, 0, None, 0
    far = _far_start(start, data, initial_poses, start_fk)
    for label, geometry, poses in _starts(start, data, free_indices, base_weights, initial_poses, session, far):
        if unfinished is not None and not label.startswith(_MATCHED_START):
            # the first-order starts are spent: the best fit that ran out of its share goes on first
            break
        attempts += 1
        state = SolverState(parameters=pack(geometry), poses=poses)
        # a start near the solution converges as fast without the acceleration's extra evaluations,
        # unless its steps are mispredicted (a curved valley: one blank cell sent the Table 2 fit into one)
        weights, stage = fit(state, 0, max(1, int(START_SHARE * (max_iterations - spent))),
                             accelerate="always" if far or attempts > 1 else "on-demand")
        spent += state.iterations
        final = state.analysis[0] if state.analysis is not None else evaluate(
            unpack(start, state.parameters, checked=False), state.poses, data, jacobians=False, session=session)
        chi2 = chi2_per_dof(final, sigmas, free_indices.size)
        if best is None or state.history[-1] < best[0].history[-1]:
            best = (state, weights, label, attempts, stage)
        if state.status == "iteration-limit" and (unfinished is None or state.history[-1] < unfinished[0].history[-1]):
            unfinished = (state, weights, label, attempts, stage)
        if state.status == "converged" and not chi2 > RESTART_CHI2:
            unfinished = None
            break
        if spent >= max_iterations:
            break
        if first is None:
            first = state
        elif _same_minimum(first, state):
            # a far-moved start converging where the first did says the misfit is in the data or the
            # stated sigmas, not in the start: more starts would only find it again
            logger.info("ml from %s: the minimum of the first start again (chi2/dof %.3g); no more starts",
                        label, chi2)
            first.confirmed = state.confirmed = True
            break
        logger.info("ml from %s: %s, chi2/dof %.3g; trying another start", label, state.status, chi2)
    if unfinished is not None and spent < max_iterations:
        # the best fit that ran out of its share goes on with what the other starts left
        state, weights, label, number, stage = unfinished
        logger.info("ml from %s: resumed with the %d iterations left", label, max_iterations - spent)
        before = state.iterations
        weights, stage = fit(state, stage, before + max_iterations - spent, abandon=False,
                             accelerate="always" if far or number > 1 else "on-demand")
        spent += state.iterations - before
        if state.history[-1] < best[0].history[-1]:
            best = (state, weights, label, number, stage)
    state, weights, label, number, stage = best
    if state.status == "iteration-limit":
        state.message = (f"iteration limit {max_iterations} reached before convergence, counted over all starts "
                         f"(cost {state.history[-1]:.6g})")
    state.iterations, state.history = spent, costs
    if state.status != "converged":
        state.message += f" (best of {attempts} starts: {label})"
    elif label != _FIRST_START:
        why = "the first start ended in a worse fit" if number > 1 else "the start estimate is far off"
        state.message += (f" (started from {label}, start {number} of {attempts} tried: {why}; {spent} iterations "
                          "over all starts)")
    return state, weights


def _fit_stages(start, data, free_indices, columns, base_weights, loss, f_scale, tolerance, max_iterations,
                state: SolverState, lengths, session, progress, prior=None, first_stage: int = 0,
                abandon: bool = False, accelerate: str = "always") -> tuple[np.ndarray, int]:
    """The loss stages of one fit from ``state`` (updated in place), from ``first_stage`` on.

    Returns the final row weights and the stage reached (its index).
    """
    # a linear-loss fit with gross errors is dragged far off (hundreds of sigma, mm on the Free-Hex),
    # and a robust stage started there crawls or stays in a wrong minimum; the convex losses start
    # from the start estimate, the redescending cauchy from the huber solution
    stages = ["huber", "cauchy"] if loss == "cauchy" else [loss]
    for stage in range(first_stage, len(stages)):
        weights = _iterate(start, data, free_indices, columns, base_weights, stages[stage], f_scale, tolerance,
                           max_iterations, state, lengths, session, progress, prior, abandon, accelerate)
        if state.status != "converged":
            break
    return weights, stage


def resume_ml(start: Geometry, data: Measurements, free_indices: np.ndarray, sigmas: np.ndarray,
              state: SolverState, *, loss: str = "linear", f_scale: float = 2.0, tolerance: float | None = None,
              max_iterations: int = 200, session: np.ndarray | None = None,
              progress: Callable[[int, float], None] | None = None,
              prior: Prior | None = None) -> tuple[SolverState, np.ndarray]:
    """The fit continued from a solution ``state`` with other ``sigmas`` (no restarts), as :func:`solve_ml`.

    ``max_iterations`` more iterations are allowed; the returned state continues ``state``'s count and
    cost history (the cost jumps where the weights change).
    """
    tolerance = 1e-6 / start.millimetres_per_unit if tolerance is None else tolerance
    resumed = SolverState(parameters=state.parameters.copy(), poses=state.poses.copy(), history=list(state.history),
                          iterations=state.iterations, confirmed=state.confirmed)
    weights, _ = _fit_stages(start, data, free_indices, column_map(start, free_indices),
                             np.ones((data.count, len(sigmas))) / sigmas, loss, f_scale, tolerance,
                             state.iterations + max_iterations, resumed, length_equivalents(start, free_indices, data),
                             session, progress, prior, accelerate="never")
    if state.message and resumed.status == state.status:
        resumed.message = state.message
    return resumed, weights


def _far_start(start: Geometry, data: Measurements, poses: np.ndarray, start_fk: FKResult | None) -> bool:
    """Whether the start estimate is far off, by what needs no noise model (the first-order starts then go first).

    Far when forward kinematics with it fails on most poses (:data:`FAR_START_FK`), or when the
    sensors' response to the leg lengths it predicts differs from the measured one by more than
    :data:`FAR_START_MISMATCH` (:func:`~hexcal.calibration.first_order.response_mismatch`).
    """
    if start_fk is not None and np.mean(start_fk.converged) < FAR_START_FK:
        logger.info("forward kinematics with the start geometry fails on %d of %d poses: the start is far off, "
                    "the first-order start goes first", int(np.sum(~start_fk.converged)), data.count)
        return True
    mismatch = response_mismatch(start, data, poses)
    if mismatch is not None and mismatch > FAR_START_MISMATCH:
        logger.info("the start geometry's first-order response to the legs is off by %.3g of the measured one: "
                    "the start is far off, the first-order start goes first", mismatch)
        return True
    return False


def _same_minimum(first: SolverState, other: SolverState) -> bool:
    """Both fits converged, to costs equal to a millionth (a different minimum differs far more)."""
    return (first.status == other.status == "converged"
            and abs(first.history[-1] - other.history[-1]) <= _SAME_COST * first.history[-1])


#: Leg-length error, relative to the robot's size, to which the initial poses are solved (23 µm on the
#: Free-Hex, far below what a start estimate is off by; the fit moves every pose anyway).
INITIAL_POSE_TOLERANCE = 1e-4
#: Above this chi2/dof the fit from one start of the poses is taken for a wrong minimum and the next
#: start is tried (the residuals are then 10 times the stated noise or more).
RESTART_CHI2 = 100.0
#: The share of the iterations left that one start may take: a fit that crawls (a start in another
#: basin) leaves the rest to the next starts; the best unfinished fit resumes with what they leave.
START_SHARE = 0.5
#: A fit far above the noise whose cost fell by less than this share over the last :data:`_STAGNATION_STEPS`
#: steps is in a wrong minimum (see :func:`_iterate`).
_STAGNATION_GAIN = 0.01
_STAGNATION_STEPS = 6
#: When forward kinematics with the start geometry solves fewer than this share of the poses, the start
#: is far off (on the Free-Hex: 0 to 2 of 241 from starts 200 mm off, all 241 from the paper's Table 2).
FAR_START_FK = 0.5
#: Above this relative mismatch of the first-order response the start is far off (see :func:`_far_start`;
#: the values measured on the Free-Hex are in :func:`~hexcal.calibration.first_order.response_mismatch`).
#: The paper's Table 2 start gives 0.67 on its 241 poses but up to 1.11 on random subsets of 30-210 of
#: them (1 µm noise); at 1.0, 3 of 90 such subsets went to the first-order start first and ended stalled
#: 200-390 mm off. Starts 200 mm off whose forward kinematics solves (58 of 100) give 0.82 to 250.
FAR_START_MISMATCH = 1.2
#: The pulls towards the previous start of the successive first-order starts (see :func:`_starts`).
FIRST_ORDER_PULLS = (1e-3, 1e-3, 1e-4)
#: Relative difference of two fits' costs below which they ended in the same minimum.
_SAME_COST = 1e-6
#: A predicted decrease of the cost below this (half a squared Mahalanobis step of 1.4e-3) is nothing.
_STATISTICAL_FLOOR = 1e-6
#: Damping divisor after a step whose gain the linearisation predicted well (ratio > 0.75); the noisy
#: 60-parameter Free-Hex case takes 37 iterations with 10 and 10 with 100.
_SHRINK_GOOD = 100.0
_FIRST_START = "forward kinematics of the start geometry"
_MATCHED_START = "the start geometry matched to the readings to first order"


def _starts(start: Geometry, data: Measurements, free_indices: np.ndarray, base_weights: np.ndarray,
            given_poses: np.ndarray, session, far: bool = False):
    """Start estimates and poses to try, in order, each as ``(label, geometry, poses (n, 6))``.

    First the given ones: the start geometry, with its forward kinematics. When the start geometry
    is far off, the fit can end in a wrong minimum; then the start geometry is moved the least so that
    it explains the readings to first order (:mod:`hexcal.calibration.first_order`) and started with
    its own forward kinematics; if that fit fails too, the moved geometry is moved again (the
    first-order equations are not linear: one pass does not meet them), with the pulls of
    :data:`FIRST_ORDER_PULLS`. Measured on the Free-Hex
    paper sequence from 80 starts with every joint up to 200 mm off (three seeds), 16 reached the
    truth without these starts and 78 with them (on 50 of them: 46 with the first pass alone); from
    30 starts up to 100 mm off, 25 without and 30 with. After that the start geometry is tried with
    the poses started from what the distance sensors say alone: the poses nearest the zero pose that
    fit the sensor readings (the encoders, which depend on the wrong geometry, weigh 100 times less;
    this start comes before the first-order ones when six sensors or more fix the poses), and finally
    the zero pose itself (from starts up to 100 mm off, these two raised the share from 5 to 8 in 10
    before the first-order start existed). At most ``3 + len(FIRST_ORDER_PULLS)`` starts in
    all, sharing one iteration budget; everything is deterministic.

    A ``far`` start (:func:`_far_start`) comes after the first-order starts instead of first: from it
    the first fit crawls through its whole budget (on the Free-Hex 200 mm off, 100 iterations and
    more, its cost falling by a few per cent an iteration, in the basin of a wrong minimum) before
    the first-order start, from which the fit then converges in 11 to 35 (with the geodesic
    acceleration of :func:`_accelerated`; 40 to 90 without).
    """
    given = _FIRST_START, start, np.array(given_poses, dtype=float)
    if not far:
        yield given
    # six distance sensors or more fix every pose by themselves: then the sensors' poses are the
    # cheaper and surer restart (on a 1 m hexapod with 6 sensors, 10 of 10 starts 400 mm off)
    sensors_fix_poses = start.sensor_count >= 6
    if sensors_fix_poses:
        yield _sensor_pose_start(start, data, base_weights, session)
    matched = start
    for number, pull in enumerate(FIRST_ORDER_PULLS, start=1):
        matched = first_order_start(matched, data, free_indices, pull)
        if matched is None:
            break
        yield (f"{_MATCHED_START} (pass {number}), with its forward kinematics"), matched, \
            initial_poses(matched, data)[0]
    if far:
        yield given
    if not sensors_fix_poses:
        yield _sensor_pose_start(start, data, base_weights, session)
    yield "the zero pose", start, np.zeros_like(given_poses, dtype=float)


def _sensor_pose_start(start: Geometry, data: Measurements, base_weights: np.ndarray, session):
    """``(label, start, poses)``: the poses nearest the zero pose that fit the sensor readings."""
    weights = base_weights.copy()
    weights[:, :6] *= 1e-2
    poses = refine_poses(start, np.zeros((data.count, 6)), data, weights, iterations=30, session=session)
    return "the poses nearest the zero pose that fit the sensor readings", start, poses


#: Where along a step the residuals are probed for its geodesic acceleration (fraction of the step).
_ACCELERATION_PROBE = 0.1
#: Largest ratio ``2 |a| / |v|`` (scaled parameter norms) at which the acceleration ``a`` of a step ``v``
#: is used. Transtrum & Sethna's bound, 0.75, left out the acceleration where it was needed: one
#: blank sensor cell among 723 (bb2 at the end of motor 6's travel) sent the Table 2 start's fit along
#: a curved valley in 20 iterations instead of 13 at 0.75, 11 instead of 11 at 2.
_ACCELERATION_RATIO = 2.0


def _accelerated(step, pose_steps, linear, residuals, reduced, eigen, damping, probe):
    """The step with its geodesic acceleration (Transtrum & Sethna, 2012), ``(parameter step, pose steps)``.

    Along a curved valley of the cost the Levenberg-Marquardt step ``v`` leaves the valley and is
    damped down to a crawl (from a far start on the Free-Hex: 50 to 100 steps, each gaining a tenth
    of the cost). The second directional derivative of the residuals along ``v``,
    ``r_vv = (2 / h) ((r(x + h v) - r(x)) / h - J v)`` (one evaluation without Jacobians), gives the
    acceleration ``a = -(J^T J + lambda D)^{-1} J^T r_vv`` through the same reduced system, and the
    step ``v + a / 2`` follows the valley. The acceleration is left out when it is not small beside
    the step (:data:`_ACCELERATION_RATIO`).
    """
    fraction = _ACCELERATION_PROBE
    with np.errstate(all="ignore"):
        curvature = (2.0 / fraction) * ((probe(fraction) - residuals) / fraction - linear)
    if not np.all(np.isfinite(curvature)):
        return step, pose_steps
    bent = reduced.with_residuals(curvature)
    acceleration = eigen.solve(bent.gradient, damping)
    if not 2.0 * np.linalg.norm(acceleration * eigen.scale) <= _ACCELERATION_RATIO * np.linalg.norm(step * eigen.scale):
        return step, pose_steps
    return step + 0.5 * acceleration, pose_steps + 0.5 * bent.pose_steps(acceleration)


def _iterate(start, data, free_indices, columns, base_weights, loss, f_scale, tolerance, max_iterations,
             state: SolverState, lengths, session, progress, prior=None, abandon: bool = False,
             accelerate: str = "always"):
    """Levenberg-Marquardt iterations of one loss stage; updates ``state`` in place.

    ``accelerate``: ``"always"``, steps carry their geodesic acceleration while the linearisation is
    poor (:func:`_accelerated`); ``"on-demand"``, from the first step whose gain the linearisation
    mispredicts (rejected, or gaining less than 3/4 of the prediction: a curved valley; on the
    Free-Hex from the Table 2 start one blank sensor cell of 723 took 65 iterations without, against
    13 for the complete data); ``"never"`` (a refit from a solution, :func:`resume_ml`).

    With ``abandon`` (another start may follow), a linear-loss fit whose cost stagnates far above the
    noise (chi2/dof above :data:`RESTART_CHI2`, yet less than :data:`_STAGNATION_GAIN` lower over the
    last :data:`_STAGNATION_STEPS` steps) stops as stalled: it creeps along the floor of a wrong
    minimum (on the Free-Hex from some first-order starts 200 mm off: 40 steps and more at one cost).
    """
    began = time.perf_counter()
    state.analysis = None

    def score(evaluation, parameters):
        """The evaluation, its row weights (robust loss included) and its cost (priors included)."""
        normalized = evaluation.residuals * base_weights * evaluation.valid
        robust, costs = loss_weights(normalized, loss, f_scale)
        weights = base_weights * evaluation.valid * robust
        prior_cost = 0.0 if prior is None else prior.cost(parameters[free_indices])
        return evaluation, weights, 0.5 * float(np.sum(costs)) + prior_cost

    def assess(parameters, poses):
        return score(evaluate(unpack(start, parameters, checked=False), poses, data, columns, session=session),
                     parameters)

    def probe(state, step, pose_steps, fraction, weights):
        """Weighted residuals (n, m) a ``fraction`` of the way along the step."""
        parameters = state.parameters.copy()
        parameters[free_indices] += fraction * step
        return evaluate(unpack(start, parameters, checked=False), state.poses + fraction * pose_steps, data,
                        jacobians=False, session=session).residuals * weights

    evaluation, weights, cost = assess(state.parameters, state.poses)
    if not state.history:
        state.history.append(cost)
    freedom = int(np.sum(evaluation.valid)) - 6 * data.count - free_indices.size
    abandon_above = 0.5 * RESTART_CHI2 * freedom if abandon and loss == "linear" and freedom > 0 else np.inf
    damping = 1e-3
    growth = 2.0
    linear_regime = False  # the linearisation predicted the last step's gain well
    accelerating = accelerate == "always"
    for _ in range(max_iterations - state.iterations):
        residuals, pose_jacobian, parameter_jacobian = _weighted(evaluation, weights)
        reduced = add_prior(reduce_poses(pose_jacobian, parameter_jacobian, residuals), prior,
                            state.parameters[free_indices])
        eigen = spectrum(reduced.information)
        outcome, refined, first_predicted = None, False, None
        while outcome is None:
            step = eigen.solve(reduced.gradient, damping)
            parameter_change = parameter_jacobian.apply(step)
            pose_steps = reduced.pose_steps(step, parameter_change)
            # predicted decrease of the linearised model: -(g.d) - |J d|^2 / 2
            linear = np.einsum("nmi,ni->nm", pose_jacobian, pose_steps) + parameter_change
            predicted = -(float(residuals.ravel() @ linear.ravel()) + 0.5 * float(np.sum(linear**2)))
            if prior is not None:
                predicted += prior.predicted_decrease(state.parameters[free_indices], step)
            first_predicted = predicted if first_predicted is None else first_predicted
            if predicted <= 1e-12 * cost:
                outcome = "floor"  # nothing left to gain beyond rounding: converged where we stand
                break
            if accelerating and not linear_regime:
                step, pose_steps = _accelerated(step, pose_steps, linear, residuals, reduced, eigen, damping,
                                                lambda h, s=step, p=pose_steps, w=weights: probe(state, s, p, h, w))
            parameters = state.parameters.copy()
            parameters[free_indices] += step
            poses = state.poses + pose_steps
            if linear_regime:
                trial = assess(parameters, poses)
            else:
                # one damped Gauss-Newton pass on the poses alone at the new parameters: the
                # linearised pose steps are poor while the start is far off (two evaluations)
                poses, refined_evaluation = _refined_poses(unpack(start, parameters, checked=False), poses, data,
                                                           weights, 1, session, columns)
                trial = score(refined_evaluation, parameters)
            if np.isfinite(trial[2]) and trial[2] < cost:
                ratio = (cost - trial[2]) / predicted
                linear_regime = ratio > 0.99
                accelerating = accelerating or (accelerate == "on-demand" and ratio < 0.75)
                # shrink the damping fast: the weakly determined directions have scaled eigenvalues
                # far below 1 and only move once the damping is below them
                if ratio > 0.25:
                    damping /= _SHRINK_GOOD if ratio > 0.75 else 10.0
                elif ratio < 0.1:
                    damping *= 2.0
                growth = 2.0
                outcome = "accepted"
                break
            damping *= growth
            growth *= 2.0
            linear_regime = False
            accelerating = accelerating or accelerate == "on-demand"
            if damping > 1e8:
                if refined:
                    outcome = "stalled"
                    break
                # even a tiny parameter step fails: the poses are far from their best; re-estimate them
                state.poses = refine_poses(unpack(start, state.parameters, checked=False), state.poses, data,
                                           weights, session=session)
                evaluation, weights, cost = assess(state.parameters, state.poses)
                residuals, pose_jacobian, parameter_jacobian = _weighted(evaluation, weights)
                reduced = add_prior(reduce_poses(pose_jacobian, parameter_jacobian, residuals), prior,
                                    state.parameters[free_indices])
                eigen = spectrum(reduced.information)
                damping, growth, refined = 1e-3, 2.0, True
        if outcome == "stalled" and first_predicted <= _STATISTICAL_FLOOR:
            # no step lowers the cost, and the best one would have moved the parameters by less than
            # 1e-3 of their standard deviation: the rounding of the cost is in the way, not a wrong start
            outcome = "floor"
        if outcome == "stalled":
            state.iterations += 1
            state.history.append(cost)
            state.status = "stalled"
            state.message = (f"no step reduces the cost any more after {state.iterations} iterations "
                             f"(cost {cost:.6g}); the start may be too far off or the data inconsistent")
            break
        largest_step = 0.0
        moved = outcome == "accepted"
        if moved:
            state.iterations += 1
            previous_cost = cost
            state.parameters, state.poses = parameters, poses
            evaluation, weights, cost = trial
            state.history.append(cost)
            if progress is not None:
                progress(state.iterations, cost)
            window = state.history[-_STAGNATION_STEPS - 1:]
            stagnant = len(window) > _STAGNATION_STEPS and window[0] - cost < _STAGNATION_GAIN * window[0]
            if stagnant and cost > abandon_above:
                state.status = "stalled"
                state.message = (f"the cost stagnates far above the noise after {state.iterations} iterations "
                                 f"(cost {cost:.6g}, {_STAGNATION_GAIN:.0%} lower or less over the last "
                                 f"{_STAGNATION_STEPS}): a wrong minimum, or the start too far off")
                break
            largest_step = float(np.max(np.abs(step) * lengths, initial=0.0))
            # IRLS converges linearly: a robust stage stops once its step is a thousandth of a
            # standard deviation (the length tolerance could take hundreds of iterations)
            if loss != "linear" and float(step @ reduced.information @ step) < 1e-6:
                outcome = "floor"
        if outcome == "floor" or largest_step < tolerance or previous_cost - cost <= 1e-14 * previous_cost:
            state.status = "converged"
            why = ("no step can lower the cost beyond rounding" if outcome == "floor"
                   else f"largest parameter step {largest_step:.3g} {start.units}")
            state.message = (f"converged in {state.iterations} iterations ({loss} loss): {why}, cost {cost:.6g}, "
                             f"{time.perf_counter() - began:.3g} s")
            if not moved:  # the evaluation and its reduction are those of the final state
                state.analysis = (evaluation, eigen)
            return weights
    else:
        state.status = "iteration-limit"
        state.message = f"iteration limit {max_iterations} reached before convergence (cost {cost:.6g})"
    logger.debug(state.message)
    return weights
