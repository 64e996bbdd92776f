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
geometry moved to explain the readings to first order (:mod:`hexcal.calibration.first_order`; twice
more with each body's joints pulled towards a plane), then other starts for the poses. The lowest
cost wins; the message says which start it came from.

Robust losses (``huber``, ``soft_l1``, ``cauchy``) are applied by iteratively reweighted least squares
on the residuals normalised by their sigma, with the loss scale ``f_scale`` in sigma units (the poses
are re-estimated with the same robust weights). ``huber`` and ``soft_l1`` start from the start
estimate; ``cauchy`` (redescending, not convex) from the ``huber`` solution. A linear-loss fit is not
used as the start: gross errors drag it far away. A robust stage has converged when its parameter
step is below a thousandth of a standard deviation.
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..geometry import Geometry, pack
from ..kinematics import FKResult, fitted_start, forward_kinematics
from ..measurements import Measurements
from ..model.evaluation import Evaluation, chi2_per_dof, evaluate
from ..model.priors import add_prior
from ..model.schur import block_normals, reduce_poses
from ..model.trackers import tracked_poses
from ..model.uncertainty import spectrum
from .first_order import PLANAR, first_order_start, response_mismatch
from .problem import CalibrationProblem, Fit, Status

__all__ = ["LOSSES", "Termination", "check_termination", "initial_poses", "loss_weights", "refine_poses", "resume_ml",
           "solve_ml"]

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
    pose by pose, the last evaluation at an accepted pose: nothing is evaluated twice. The parameter
    entries are formed only by the last iteration's trial (every pose's step is accepted there as a rule),
    and again at the end for the poses of earlier evaluations when one is not.
    """
    poses = poses.copy()
    evaluation = evaluate(geometry, poses, data, session=session)
    cost = np.sum((evaluation.residuals * weights) ** 2, axis=1)
    damping = np.full(len(poses), 1e-3)
    for iteration in range(iterations):
        residuals = evaluation.residuals * weights
        jacobian = evaluation.pose_jacobian * weights[..., None]
        damped = block_normals(jacobian)
        diagonal = damped.reshape(len(damped), 36)[:, ::7]  # a view of the six diagonals
        floor = 1e-12 * diagonal.max(axis=1, keepdims=True) + np.finfo(float).tiny
        diagonal += damping[:, None] * np.maximum(diagonal, floor) + floor
        gradient = np.einsum("nmi,nm->ni", jacobian, residuals)
        step = -np.linalg.solve(damped, gradient[..., None])[..., 0]
        trial = poses + step
        trial_evaluation = evaluate(geometry, trial, data, columns if iteration == iterations - 1 else None,
                                    session=session)
        trial_cost = np.sum((trial_evaluation.residuals * weights) ** 2, axis=1)
        better = np.isfinite(trial_cost) & (trial_cost < cost)
        poses[better] = trial[better]
        evaluation = evaluation.with_poses_from(trial_evaluation, better)
        gain = np.where(better, (cost - trial_cost) / np.maximum(cost, np.finfo(float).tiny), 0.0)
        cost = np.where(better, trial_cost, cost)
        damping = np.where(better, np.maximum(damping / 5.0, 1e-9), damping * 10.0)
        if np.all(~better | (gain < 1e-12)):
            break
    if columns is not None and evaluation.parameters is None:
        evaluation = evaluate(geometry, poses, data, columns, session=session)
    return poses, evaluation


def solve_ml(problem: CalibrationProblem, initial: Geometry, initial_poses: np.ndarray,
             start_fk: FKResult | None = None) -> Fit:
    """Run the maximum-likelihood calibration of ``problem`` from ``initial``.

    Parameters
    ----------
    problem : CalibrationProblem
        Its ``max_iterations`` is the budget of the whole calibration, shared by all its starts: each
        start may take :data:`START_SHARE` of what the starts before it left; one that runs out of
        it on its way to a fit consistent with the noise (:func:`_converging`) goes on at once, and
        the best other fit that ran out of its share resumes with the rest once the first-order
        starts are spent. Its prior
        stays centred on ``problem.start`` whichever start the fit runs from; the prior's cost is
        part of ``history``.
    initial : Geometry
        Start estimate (the user's, or with the sensor zeros moved to the readings); its fixed
        parameters are ``problem.start``'s.
    initial_poses : numpy.ndarray, shape (n, 6)
    start_fk : FKResult, optional
        The forward kinematics behind ``initial_poses``. When it failed on most poses, the start is
        far off: the first-order starts are tried before it (see :func:`_starts`).

    Returns
    -------
    Fit
        Its ``weights`` are the final row weights (1 / sigma times the robust-loss weight, 0 for
        missing readings); ``iterations`` and ``history`` cover every start in the order they ran.
    """
    if problem.loss not in LOSSES:
        raise UsageError(f"loss: expected one of {', '.join(LOSSES)}, got {problem.loss!r}")
    if not (np.isfinite(problem.f_scale) and problem.f_scale > 0):
        raise UsageError(f"f_scale: expected a positive number, got {problem.f_scale}")
    budget = problem.max_iterations
    costs: list[float] = []  # every start's iterations in the order they ran, after the first start's cost

    def run(fit: Fit, first_stage: int, limit: int, abandon: bool = True, accelerate: str = "always") -> int:
        """The loss stages from ``first_stage`` on, up to ``limit`` iterations of ``fit``: the stage reached."""
        known = len(fit.history)
        fit.earlier_iterations = spent - fit.iterations  # the other starts' (spent counts this fit's so far)
        stage = _fit_stages(problem, fit, limit, first_stage, abandon, accelerate)
        costs.extend(fit.history[known or (1 if costs else 0):])
        return stage

    best, unfinished, attempts, first, spent = None, None, 0, None, 0
    far = _far_start(initial, problem.data, initial_poses, start_fk)
    for label, geometry, poses in _starts(problem, initial, initial_poses, far):
        if unfinished is not None and not label.startswith(_MATCHED_START):
            # the first-order starts are spent: the best fit that ran out of its share goes on first
            break
        attempts += 1
        fit = Fit(parameters=pack(geometry), poses=poses)
        # a start near the solution converges as fast without the acceleration's extra evaluations,
        # unless its steps are mispredicted (a curved valley: one blank cell sent the Table 2 fit into one)
        stage = run(fit, 0, max(1, int(START_SHARE * (budget - spent))),
                    accelerate="always" if far or attempts > 1 else "on-demand")
        spent += fit.iterations
        chi2 = chi2_per_dof(fit.evaluation, problem.sigmas, problem.free_indices.size)
        if fit.status == Status.ITERATION_LIMIT and spent < budget and _converging(fit.history, chi2):
            logger.info("ml from %s: out of its share but converging (chi2/dof %.3g); goes on with the %d "
                        "iterations left", label, chi2, budget - spent)
            before = fit.iterations
            stage = run(fit, stage, before + budget - spent,
                        accelerate="always" if far or attempts > 1 else "on-demand")
            spent += fit.iterations - before
            chi2 = chi2_per_dof(fit.evaluation, problem.sigmas, problem.free_indices.size)
        if best is None or fit.history[-1] < best[0].history[-1]:
            best = (fit, label, attempts, stage)
        if fit.status == Status.ITERATION_LIMIT and (unfinished is None
                                                     or fit.history[-1] < unfinished[0].history[-1]):
            unfinished = (fit, label, attempts, stage)
        if fit.converged and not chi2 > RESTART_CHI2:
            unfinished = None
            break
        if spent >= budget:
            break
        if first is None:
            first = fit
        elif _same_minimum(problem, first, fit):
            # a far-moved start converging where the first did says the misfit is in the data or the
            # stated sigmas, not in the start: more starts would only find it again
            logger.info("ml from %s: the minimum of the first start again (chi2/dof %.3g); no more starts",
                        label, chi2)
            first.confirmed = fit.confirmed = True
            for ended in (first, fit):
                if ended.status == Status.STALLED:  # where the cost stagnates: a minimum, reached twice
                    ended.status = Status.CONVERGED
                    ended.message = (f"converged in {ended.iterations} iterations: the cost stagnates "
                                     f"({_STAGNATION_GAIN:.0%} lower or less over the last {_STAGNATION_STEPS}) "
                                     f"at the minimum another start reached too (cost {ended.history[-1]:.6g})")
            break
        logger.info("ml from %s: %s, chi2/dof %.3g; trying another start", label, fit.status, chi2)
    if unfinished is not None and spent < budget:
        # the best fit that ran out of its share goes on with what the other starts left
        fit, label, number, stage = unfinished
        logger.info("ml from %s: resumed with the %d iterations left", label, budget - spent)
        before = fit.iterations
        stage = run(fit, stage, before + budget - spent, abandon=False,
                    accelerate="always" if far or number > 1 else "on-demand")
        spent += fit.iterations - before
        if fit.history[-1] < best[0].history[-1]:
            best = (fit, label, number, stage)
    fit, label, number, stage = best
    if fit.status == Status.ITERATION_LIMIT:
        fit.message = (f"iteration limit {budget} reached before convergence, counted over all starts "
                       f"(cost {fit.history[-1]:.6g})")
    fit.iterations, fit.history, fit.earlier_iterations = spent, costs, 0
    if not fit.converged:
        fit.message += f" (best of {attempts} starts: {label})"
    elif label != _FIRST_START:
        why = "the first start ended in a worse fit" if number > 1 else "the start estimate is far off"
        fit.message += (f" (started from {label}, start {number} of {attempts} tried: {why}; {spent} iterations "
                        "over all starts)")
    fit.extra["minimum_confirmed"] = fit.confirmed
    fit.extra["far_start"] = far  # a misfit is judged more strictly from such a start (variance.misfit)
    return fit


def _fit_stages(problem: CalibrationProblem, fit: Fit, limit: int, first_stage: int = 0, abandon: bool = False,
                accelerate: str = "always") -> int:
    """The loss stages of one fit (updated in place) from ``first_stage`` on, up to ``limit`` iterations.

    Returns the stage reached (its index).
    """
    # a linear-loss fit with gross errors is dragged far off (hundreds of sigma, mm on the Free-Hex),
    # and a robust stage started there crawls or stays in a wrong minimum; the convex losses start
    # from the start estimate, the redescending cauchy from the huber solution
    stages = ["huber", "cauchy"] if problem.loss == "cauchy" else [problem.loss]
    for stage in range(first_stage, len(stages)):
        _iterate(problem, fit, stages[stage], limit, abandon, accelerate)
        if not fit.converged:
            break
    return stage


def resume_ml(problem: CalibrationProblem, fit: Fit) -> Fit:
    """The fit continued from a solution ``fit`` for ``problem`` (other sigmas), without restarts.

    It runs up to ``problem.max_iterations`` iterations in all, ``fit``'s included (the calibration's
    budget, counted over its starts and re-fits); the returned fit continues ``fit``'s count and cost
    history (the cost jumps where the weights change).
    """
    resumed = Fit(parameters=fit.parameters.copy(), poses=fit.poses.copy(), history=list(fit.history),
                  iterations=fit.iterations, evaluation=fit.evaluation, confirmed=fit.confirmed,
                  extra=dict(fit.extra))
    _fit_stages(problem, resumed, problem.max_iterations, accelerate="refit")
    if fit.message and resumed.status == fit.status:
        resumed.message = fit.message
    return resumed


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


def _converging(history: list[float], chi2: float) -> bool:
    """Whether a fit that ran out of its share is on its way to a minimum consistent with the noise.

    So when its chi2/dof is at most :data:`RESTART_CHI2` already, or at most :data:`_CONVERGING_CHI2`
    and falling by a factor :data:`_CONVERGING_FALL` or more over the last :data:`_STAGNATION_STEPS`
    steps. Such a fit goes on at once instead of after the other starts: of 22 far starts (reproduce's
    multistart and bench_far_starts, 8 seeds) whose first first-order fit ran out of its share, 10 were
    within the noise or falling like this (then 35 to 46 iterations in all instead of 73 to 83); the
    wrong minima crawl at chi2/dof 1e3-1e4, a few per cent a step.

    Parameters
    ----------
    history : list of float
        The fit's cost after each iteration.
    chi2 : float
        Its chi2/dof now.
    """
    if not chi2 > RESTART_CHI2:
        return True
    window = history[-_STAGNATION_STEPS - 1:]
    return (chi2 <= _CONVERGING_CHI2 and len(window) > _STAGNATION_STEPS
            and window[0] >= _CONVERGING_FALL * window[-1])


def _same_minimum(problem: CalibrationProblem, first: Fit, other: Fit) -> bool:
    """Both fits converged or stalled, to costs equal to a millionth, at parameters that agree.

    Two starts that stall at one cost have found one minimum, not a floor they creep along: with the
    sigmas still to be estimated (the start's 1 µm) every real fit stagnates "far above the noise"
    (issue 11's real-like rig with a 0.5 mm tracker: three starts stalled at the same cost to 1e-9).
    A cost alone does not name a minimum, though: the parameters must agree too, to
    :data:`_SAME_PARAMETERS` standard deviations (:func:`_parameter_distance`), since a confirmed
    minimum is spared the misfit check.
    """
    ended = (Status.CONVERGED, Status.STALLED)
    return (first.status in ended and other.status in ended
            and abs(first.history[-1] - other.history[-1]) <= _SAME_COST * first.history[-1]
            and _parameter_distance(problem, first, other) <= _SAME_PARAMETERS)


def _parameter_distance(problem: CalibrationProblem, first: Fit, other: Fit) -> float:
    """How far ``other``'s free parameters are from ``first``'s, in standard deviations (Mahalanobis).

    The information is ``first``'s (its weighted rows, the poses eliminated), its standard deviations
    scaled by the square root of ``first``'s chi2/dof when that is above 1 (the sigmas its residuals
    give): a stalled real fit with its sigmas still to be estimated is judged by its own scatter.
    Directions the data do not see (a free frame) do not count. ``first`` must hold its evaluation
    and weights (as every fit that ran does).
    """
    residuals, pose_jacobian, parameter_jacobian = _weighted(first.evaluation, first.weights)
    information = reduce_poses(pose_jacobian, parameter_jacobian, residuals).information
    change = (other.parameters - first.parameters)[problem.free_indices]
    chi2 = chi2_per_dof(first.evaluation, problem.sigmas, problem.free_indices.size)
    return float(np.sqrt(max(float(change @ information @ change), 0.0) / max(chi2, 1.0)))


#: Leg-length error, relative to the robot's size, to which the initial poses are solved (23 µm on the
#: Free-Hex, far below what a start estimate is off by; the fit moves every pose anyway).
INITIAL_POSE_TOLERANCE = 1e-4
#: Above this chi2/dof the fit from one start of the poses is taken for a wrong minimum and the next
#: start is tried (the residuals are then 10 times the stated noise or more).
RESTART_CHI2 = 100.0
#: The share of the iterations left that one start may take: a fit that crawls (a start in another
#: basin) leaves the rest to the next starts; the best unfinished fit resumes with what they leave.
#: At 0.5 the first first-order start of a far start could crawl through 50 of the paper's 100 iterations
#: and the one that converges (in 34) ran out: the reproduction's multistart 97 of 101 at 0.5, 98 at
#: 0.35 (start 51; CPU 49 -> 45 s); 162 other far starts (bench_far_starts, 8 seeds, 1 um) 161 either way.
#: A fit that runs out of it while converging goes on (:func:`_converging`).
START_SHARE = 0.35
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
#: The successive first-order starts (see :func:`_starts`), each ``(pull, planar, chained)``: the pull
#: towards the geometry it is moved from and the pull of each body's joints towards a plane
#: (:func:`~hexcal.calibration.first_order.first_order_start`), and whether it is moved from the
#: previous pass's result (True) or from the start estimate.
FIRST_ORDER_PASSES = ((1e-3, 0.0, True), (1e-3, 0.0, True), (1e-3, PLANAR, False), (1e-4, PLANAR, True))
#: A fit out of its share with chi2/dof up to this whose cost fell by :data:`_CONVERGING_FALL` over the
#: last :data:`_STAGNATION_STEPS` steps goes on (see :func:`_converging`).
_CONVERGING_CHI2 = 10.0 * RESTART_CHI2
_CONVERGING_FALL = 4.0
#: Relative difference of two fits' costs below which they ended in the same minimum.
_SAME_COST = 1e-6
#: Mahalanobis distance (standard deviations) of two fits' parameters up to which they ended in the same
#: minimum, given the same cost (see :func:`_same_minimum`). Two fits at one minimum differ by what their
#: stopping rules leave, about 1e-3 std; the wrong minima of far starts are hundreds of mm apart.
_SAME_PARAMETERS = 1.0
#: A predicted decrease of the cost below this (half a squared Mahalanobis step of 1.4e-3) is nothing.
_STATISTICAL_FLOOR = 1e-6
#: Damping divisor after a step whose gain the linearisation predicted well (ratio > 0.75); the noisy
#: 60-parameter Free-Hex case takes 37 iterations with 10 and 10 with 100.
_SHRINK_GOOD = 100.0
_FIRST_START = "forward kinematics of the start geometry"
_MATCHED_START = "the start geometry matched to the readings to first order"


def _starts(problem: CalibrationProblem, start: Geometry, given_poses: np.ndarray, far: bool = False):
    """Start estimates and poses to try, in order, each as ``(label, geometry, poses (n, 6))``.

    First the given ones: the start geometry, with its forward kinematics. When the start geometry
    is far off, the fit can end in a wrong minimum; then the start geometry is moved the least so that
    it explains the readings to first order (:mod:`hexcal.calibration.first_order`) and started with
    its own forward kinematics; if that fit fails too, the moved geometry is moved again (the
    first-order equations are not linear: one pass does not meet them), then the start estimate is
    moved with each body's joints pulled towards a plane, and that once more
    (:data:`FIRST_ORDER_PASSES`). Measured on the Free-Hex
    paper sequence from 80 starts with every joint up to 200 mm off (three seeds), 16 reached the
    truth without these starts and 78 with them (on 50 of them: 46 with the first pass alone); from
    30 starts up to 100 mm off, 25 without and 30 with. The wrong minima the unflattened passes lead
    to meet the first-order equations as well as the truth does, with joints hundreds of mm out of
    their body's plane; the flattened passes took 3 of the 4 of 269 far starts (reproduce's 101 and
    bench_far_starts' 8 seeds) that ended there to the truth. After that the start geometry is tried with
    the poses started from what the distance sensors say alone: the poses nearest the zero pose that
    fit the sensor readings (the encoders, which depend on the wrong geometry, weigh 100 times less;
    this start comes before the first-order ones when six sensors or more fix the poses), and finally
    the zero pose itself (from starts up to 100 mm off, these two raised the share from 5 to 8 in 10
    before the first-order start existed). At most ``3 + len(FIRST_ORDER_PASSES)`` starts in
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
        yield _sensor_pose_start(problem, start)
    matched = start
    for number, (pull, planar, chained) in enumerate(FIRST_ORDER_PASSES, start=1):
        matched = first_order_start(matched if chained else start, problem.data, problem.free_indices, pull,
                                    planar)
        if matched is None:
            break
        yield (f"{_MATCHED_START} (pass {number}), with its forward kinematics"), matched, \
            initial_poses(matched, problem.data)[0]
    if far:
        yield given
    if not sensors_fix_poses:
        yield _sensor_pose_start(problem, start)
    yield "the zero pose", start, np.zeros_like(given_poses, dtype=float)


def _sensor_pose_start(problem: CalibrationProblem, start: Geometry):
    """``(label, start, poses)``: the poses nearest the zero pose that fit the sensor (and tracker) readings."""
    weights = problem.base_weights.copy()
    weights[:, :6] *= 1e-2
    poses = refine_poses(start, np.zeros((problem.data.count, 6)), problem.data, weights, iterations=30,
                         session=problem.session)
    # named by the instruments there are (a motion-capture rig has no distance sensor)
    instruments = " and ".join(name for name, count in (("sensor", start.sensor_count),
                                                        ("tracker", len(start.trackers))) if count)
    return f"the poses nearest the zero pose that fit the {instruments} readings", start, poses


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


class _Step(enum.Enum):
    """What the attempts at one Levenberg-Marquardt step came to."""

    ACCEPTED = enum.auto()
    """A trial lowered the cost."""
    FLOOR = enum.auto()
    """Nothing is left to gain beyond rounding: converged where the fit stands."""
    STALLED = enum.auto()
    """No trial lowers the cost, even with the poses re-estimated."""


class Termination(enum.Enum):
    """Why a loss stage converged (:func:`check_termination`)."""

    FLOOR = "no step can lower the cost beyond rounding"
    SETTLED = "the next step would move the fit by less than 1.4e-3 standard deviations"
    STEP = "the largest parameter step is below the tolerance"
    COST = "the cost no longer falls (by 1e-14 of itself or less)"
    ROBUST = "the robust stage's step is below a thousandth of a standard deviation"


#: A step whose cost fall is at most this share of the cost has converged (the rounding of the cost).
_COST_FALL = 1e-14
#: The damping a refit from a solution starts with (relative to the scaled information's unit diagonal).
_REFIT_DAMPING = 1e-9
#: A robust stage has converged when its step's squared Mahalanobis length ``dp^T H dp`` is below this.
_ROBUST_STEP = 1e-6


def check_termination(cost: float, previous_cost: float, largest_step: float, tolerance: float,
                      information_step: float | None = None) -> Termination | None:
    """Whether an accepted step ends its loss stage, and why; None to go on.

    Parameters
    ----------
    cost, previous_cost : float
        The cost after and before the step.
    largest_step : float
        The step's largest parameter change as a length (length units; angles as arc length at the
        robot's size, scales times the largest encoder reading).
    tolerance : float
        Step tolerance, the same units.
    information_step : float, optional
        ``dp^T H dp`` of the step (the squared step in standard deviations), for a robust stage:
        IRLS converges linearly, so it stops once the step is a thousandth of a standard deviation
        (the length tolerance could take hundreds of iterations). None for a least-squares stage.

    Returns
    -------
    Termination or None

    Examples
    --------
    >>> check_termination(10.0, 12.0, 5e-7, 1e-6)
    <Termination.STEP: 'the largest parameter step is below the tolerance'>
    >>> check_termination(10.0, 12.0, 5e-3, 1e-6) is None
    True
    """
    if information_step is not None and information_step < _ROBUST_STEP:
        return Termination.ROBUST
    if largest_step < tolerance:
        return Termination.STEP
    if previous_cost - cost <= _COST_FALL * previous_cost:
        return Termination.COST
    return None


@dataclass
class _Damping:
    """The Levenberg-Marquardt state of one loss stage besides the fit: damping and acceleration switches.

    ``accelerate``: ``"always"``, steps carry their geodesic acceleration while the linearisation is
    poor (:func:`_accelerated`); ``"on-demand"``, from the first step whose gain the linearisation
    mispredicts; ``"refit"``, never: a refit from a solution with other weights (:func:`resume_ml`)
    starts as Gauss-Newton, damping :data:`_REFIT_DAMPING` and the linearised pose steps, since the
    linearisation at a solution is good (the noise refit of the Table 2 case: 2 iterations instead of
    4, which the damping 1e-3 of a fresh start took to shrink below the weak directions' eigenvalues).
    """

    accelerate: str
    value: float = 1e-3
    growth: float = 2.0
    linear_regime: bool = False  # the linearisation predicted the last step's gain well
    accelerating: bool = False

    def __post_init__(self):
        self.accelerating = self.accelerate == "always"
        if self.accelerate == "refit":
            self.value, self.linear_regime = _REFIT_DAMPING, True

    def accepted(self, ratio: float) -> None:
        """After a step that gained ``ratio`` times the predicted decrease."""
        self.linear_regime = ratio > 0.99
        self.accelerating = self.accelerating or (self.accelerate == "on-demand" and ratio < 0.75)
        # shrink the damping fast: the weakly determined directions have scaled eigenvalues
        # far below 1 and only move once the damping is below them
        if ratio > 0.25:
            self.value /= _SHRINK_GOOD if ratio > 0.75 else 10.0
        elif ratio < 0.1:
            self.value *= 2.0
        self.growth = 2.0

    def rejected(self) -> None:
        """After a trial that did not lower the cost."""
        self.value *= self.growth
        self.growth *= 2.0
        self.linear_regime = False
        self.accelerating = self.accelerating or self.accelerate == "on-demand"

    def restart(self) -> None:
        """After the poses were re-estimated."""
        self.value, self.growth = 1e-3, 2.0


def _iterate(problem: CalibrationProblem, fit: Fit, loss: str, limit: int, abandon: bool = False,
             accelerate: str = "always") -> None:
    """Levenberg-Marquardt iterations of one loss stage (``loss``) up to ``limit`` iterations of ``fit``.

    ``fit`` is updated in place (its ``weights`` are the stage's final row weights).

    ``accelerate`` (see :class:`_Damping`): ``"on-demand"`` switches the geodesic acceleration on at the
    first rejected step or one gaining less than 3/4 of the prediction (a curved valley; on the
    Free-Hex from the Table 2 start one blank sensor cell of 723 took 65 iterations without, against
    13 for the complete data); ``"refit"`` for a refit from a solution (:func:`resume_ml`).

    With ``abandon`` (another start may follow), a linear-loss fit whose cost stagnates far above the
    noise (chi2/dof above :data:`RESTART_CHI2`, yet less than :data:`_STAGNATION_GAIN` lower over the
    last :data:`_STAGNATION_STEPS` steps) stops as stalled: it creeps along the floor of a wrong
    minimum (on the Free-Hex from some first-order starts 200 mm off: 40 steps and more at one cost).
    """
    began = time.perf_counter()
    fit.analysis = fit.reduction = None
    data, free_indices, prior = problem.data, problem.free_indices, problem.prior

    def score(evaluation, parameters):
        """The evaluation, its row weights (robust loss included) and its cost (priors included)."""
        prior_cost = 0.0 if prior is None else prior.cost(parameters[free_indices])
        if loss == "linear":  # no reweighting: the same numbers in fewer passes over the rows
            weights = problem.base_weights * evaluation.valid
            return evaluation, weights, 0.5 * float(np.sum((evaluation.residuals * weights) ** 2)) + prior_cost
        normalized = evaluation.residuals * problem.base_weights * evaluation.valid
        robust, costs = loss_weights(normalized, loss, problem.f_scale)
        weights = problem.base_weights * evaluation.valid * robust
        return evaluation, weights, 0.5 * float(np.sum(costs)) + prior_cost

    def assess(parameters, poses):
        return score(problem.evaluate(parameters, poses), parameters)

    def reduce(evaluation, weights):
        """Weighted residuals and Jacobians, the reduced system and its spectrum at the fit's parameters."""
        residuals, pose_jacobian, parameter_jacobian = _weighted(evaluation, weights)
        reduced = add_prior(reduce_poses(pose_jacobian, parameter_jacobian, residuals), prior,
                            fit.parameters[free_indices])
        return residuals, pose_jacobian, parameter_jacobian, reduced, spectrum(reduced.information)

    def predict(value, residuals, pose_jacobian, parameter_jacobian, reduced, eigen):
        """The step at damping ``value``, its pose steps, its linearised residual change (n, m) and the decrease
        of the linearised cost it predicts, ``-(g.d) - |J d|^2 / 2`` (the prior's included)."""
        step = eigen.solve(reduced.gradient, value)
        parameter_change = parameter_jacobian.apply(step)
        pose_steps = reduced.pose_steps(step, parameter_change)
        linear = np.einsum("nmi,ni->nm", pose_jacobian, pose_steps) + parameter_change
        predicted = -(float(residuals.ravel() @ linear.ravel()) + 0.5 * float(np.sum(linear**2)))
        if prior is not None:
            predicted += prior.predicted_decrease(fit.parameters[free_indices], step)
        return step, pose_steps, linear, predicted

    def probe(step, pose_steps, fraction, weights):
        """Weighted residuals (n, m) a ``fraction`` of the way along the step."""
        parameters = fit.parameters.copy()
        parameters[free_indices] += fraction * step
        return problem.evaluate(parameters, fit.poses + fraction * pose_steps, jacobians=False).residuals * weights

    evaluation, weights, cost = (assess(fit.parameters, fit.poses) if fit.evaluation is None
                                 else score(fit.evaluation, fit.parameters))
    fit.evaluation = None  # set again where the stage stops
    if not fit.history:
        fit.history.append(cost)
    freedom = int(np.sum(evaluation.valid)) - 6 * data.count - free_indices.size
    abandon_above = 0.5 * RESTART_CHI2 * freedom if abandon and loss == "linear" and freedom > 0 else np.inf
    # a least-squares stage has settled when its next step is below 1.4e-3 std at the sigmas its residuals
    # give (chi2/dof times the stated ones): a predicted decrease below _STATISTICAL_FLOOR * chi2 / dof
    settled_scale = 2.0 / freedom if loss == "linear" and freedom > 0 else 0.0
    damping = _Damping(accelerate)
    for _ in range(limit - fit.iterations):
        residuals, pose_jacobian, parameter_jacobian, reduced, eigen = reduce(evaluation, weights)
        outcome, refined, first_predicted, floor = None, False, None, Termination.FLOOR
        while outcome is None:
            step, pose_steps, linear, predicted = predict(damping.value, residuals, pose_jacobian, parameter_jacobian,
                                                          reduced, eigen)
            first_predicted = predicted if first_predicted is None else first_predicted
            if predicted <= 1e-12 * cost:
                outcome = _Step.FLOOR  # nothing left to gain beyond rounding: converged where we stand
                break
            if (predicted <= _STATISTICAL_FLOOR * settled_scale * cost
                    and predict(0.0, residuals, pose_jacobian, parameter_jacobian, reduced, eigen)[3]
                    <= _STATISTICAL_FLOOR * settled_scale * cost):
                # even the undamped step (which the damped one's predicted decrease is below) would move the
                # parameters by less than 1.4e-3 of their std at the sigmas the residuals give: settled
                outcome, floor = _Step.FLOOR, Termination.SETTLED
                break
            if damping.accelerating and not damping.linear_regime:
                step, pose_steps = _accelerated(step, pose_steps, linear, residuals, reduced, eigen, damping.value,
                                                lambda h, s=step, p=pose_steps, w=weights: probe(s, p, h, w))
            parameters = fit.parameters.copy()
            parameters[free_indices] += step
            poses = fit.poses + pose_steps
            if damping.linear_regime:
                trial = assess(parameters, poses)
            else:
                # one damped Gauss-Newton pass on the poses alone at the new parameters: the
                # linearised pose steps are poor while the start is far off (two evaluations)
                poses, refined_evaluation = _refined_poses(problem.geometry(parameters), poses, data, weights, 1,
                                                           problem.session, problem.columns)
                trial = score(refined_evaluation, parameters)
            if np.isfinite(trial[2]) and trial[2] < cost:
                damping.accepted((cost - trial[2]) / predicted)
                outcome = _Step.ACCEPTED
                break
            damping.rejected()
            if damping.value > 1e8:
                if refined:
                    outcome = _Step.STALLED
                    break
                # even a tiny parameter step fails: the poses are far from their best; re-estimate them
                fit.poses = refine_poses(problem.geometry(fit.parameters), fit.poses, data, weights,
                                         session=problem.session)
                evaluation, weights, cost = assess(fit.parameters, fit.poses)
                residuals, pose_jacobian, parameter_jacobian, reduced, eigen = reduce(evaluation, weights)
                damping.restart()
                refined = True
        if outcome is _Step.STALLED and first_predicted <= _STATISTICAL_FLOOR:
            # no step lowers the cost, and the best one would have moved the parameters by less than
            # 1e-3 of their standard deviation: the rounding of the cost is in the way, not a wrong start
            outcome = _Step.FLOOR
        if outcome is _Step.STALLED:
            fit.iterations += 1
            fit.history.append(cost)
            fit.status = Status.STALLED
            fit.message = (f"no step reduces the cost any more after {fit.iterations} iterations "
                           f"(cost {cost:.6g}); the start may be too far off or the data inconsistent")
            break
        termination = floor
        if outcome is _Step.ACCEPTED:
            fit.iterations += 1
            previous_cost = cost
            fit.parameters, fit.poses = parameters, poses
            evaluation, weights, cost = trial
            fit.history.append(cost)
            if problem.progress is not None:
                problem.progress(fit.earlier_iterations + fit.iterations, cost)
            if cost > abandon_above and _stagnant(fit.history):
                fit.status = Status.STALLED
                fit.message = (f"the cost stagnates far above the noise after {fit.iterations} iterations "
                               f"(cost {cost:.6g}, {_STAGNATION_GAIN:.0%} lower or less over the last "
                               f"{_STAGNATION_STEPS}): a wrong minimum, or the start too far off")
                break
            largest_step = float(np.max(np.abs(step) * problem.lengths, initial=0.0))
            termination = check_termination(
                cost, previous_cost, largest_step, problem.tolerance,
                None if loss == "linear" else float(step @ reduced.information @ step))
        if termination is not None:
            fit.status = Status.CONVERGED
            why = (f"largest parameter step {largest_step:.3g} {problem.start.units}"
                   if termination is Termination.STEP else termination.value)
            fit.message = (f"converged in {fit.iterations} iterations ({loss} loss): {why}, cost {cost:.6g}, "
                           f"{time.perf_counter() - began:.3g} s")
            if outcome is _Step.FLOOR:  # the evaluation and its reduction are those of the final state
                fit.analysis, fit.reduction = (evaluation, eigen), reduced
            fit.weights, fit.evaluation = weights, evaluation
            return
    else:
        fit.status = Status.ITERATION_LIMIT
        fit.message = f"iteration limit {limit} reached before convergence (cost {cost:.6g})"
    logger.debug(fit.message)
    fit.weights, fit.evaluation = weights, evaluation


def _stagnant(history: list[float]) -> bool:
    """Whether the cost fell by less than :data:`_STAGNATION_GAIN` of itself over the last :data:`_STAGNATION_STEPS`."""
    window = history[-_STAGNATION_STEPS - 1:]
    return len(window) > _STAGNATION_STEPS and window[0] - window[-1] < _STAGNATION_GAIN * window[0]
