"""Calibration: identify a hexapod's geometry from encoder, sensor and tracker readings.

:func:`calibrate` is the entry point: it checks its arguments and builds one frozen
:class:`~hexcal.calibration.problem.CalibrationProblem` (start, readings, free set, sigmas, frame fix,
prior, loss, budget), which both methods solve, each returning a :class:`~hexcal.calibration.problem.Fit`.
They share the measurement model (:mod:`~hexcal.model.evaluation`), the frame conventions
(:mod:`~hexcal.model.frames`) and the result (:mod:`~hexcal.calibration.result`):

* ``"ml"`` (default): maximum likelihood with the poses as unknowns (:mod:`~hexcal.calibration.ml`);
* ``"paper"``: the paper's algorithm, forward kinematics then a least-squares correction of the
  parameters from the sensor errors (:mod:`~hexcal.calibration.paper`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import logging
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from threadpoolctl import ThreadpoolController

from ..diagnostics import diagnose, where
from ..errors import DataError, UsageError
from ..geometry import Geometry, unpack
from ..kinematics import sensor_distances
from ..measurements import Measurements, as_sessions, require_readings
from ..medians import column_medians
from ..model.evaluation import evaluate, stack_sessions
from ..model.rows import RowLayout
from ..model.sessions import LIMB_GROUPS, as_starts, session_starts
from ..model.setup import ProblemSetup
from ..units import check_units
from .drift import drift_notes
from .gross import fitted_gross, gross_note, gross_readings, leave_out, merge_outliers, reading_place
from .mirror import nearer_twin
from .ml import LOSSES, initial_poses, refine_poses, resume_ml, solve_ml
from .problem import CalibrationProblem, Status
from .result import CalibrationResult, finish
from .sessions import merge, registered_session_starts, session_initial_poses
from .variance import (
    above_replicates,
    instrument_values,
    misfit,
    missing_zeros,
    noise_model,
    settle,
    stated_below_replicates,
    unconverged_note,
    zero_notes,
)

__all__ = ["LOSSES", "METHODS", "CalibrationProblem", "CalibrationResult", "Status", "calibrate", "initial_poses"]

logger = logging.getLogger("hexcal")

METHODS = ("ml", "paper")
#: Gross readings found after a fit (:func:`~hexcal.calibration.gross.fitted_gross`) are left out one at a
#: time, the fit done again, at most this many times.
FITTED_ROUNDS = 3


def _check_counts(data: Measurements, free_count: int, method: str) -> None:
    """Refuse a problem with fewer equations than unknowns, giving the counts."""
    sensor_equations = require_readings(data)
    poses = data.count
    if method == "paper":
        needed, have = free_count, sensor_equations
        what = "sensor and tracker readings"
    else:
        needed, have = free_count + 6 * poses, sensor_equations + 6 * poses
        what = f"equations ({6 * poses} encoder + {sensor_equations} sensor/tracker)"
    if have < needed:
        unknowns = f"{free_count} parameters" + ("" if method == "paper" else f" + {6 * poses} pose coordinates")
        raise DataError(f"too few readings: {have} {what} for {needed} unknowns ({unknowns}, {poses} poses); "
                        "take more poses or free fewer parameters")


@functools.cache
def _huge_page_advice() -> Callable[[bool], bool] | None:
    """numpy's switch of its huge-page advice (``_set_madvise_hugepage``: sets it, returns the previous), if any."""
    for name in ("numpy._core.multiarray", "numpy.core.multiarray"):  # numpy 2, numpy 1
        with contextlib.suppress(ImportError):
            switch = getattr(importlib.import_module(name), "_set_madvise_hugepage", None)
            if switch is not None:
                return switch
    return None


@contextlib.contextmanager
def _without_huge_page_advice():
    """numpy's huge-page advice off for the calibration, as it was again after.

    numpy advises the kernel to back every array of 4 MB or more with 2 MB pages (``madvise``); with
    the kernel's common ``defrag = madvise``, the first touch of such memory then compacts memory to
    find free 2 MB pages. The calibration's arrays are short-lived (a few dozen of 10-60 MB at 24,100
    poses), so that paid for nothing: a fresh process spent 0.5-0.9 s of system time of a 1.2-2.2 s
    24,100-pose calibration on it, and 0.07 s with the advice off (1.2-1.5 s in all); warm calls are as
    fast either way (0.97 off/on). The switch is process-wide, as the BLAS thread limit is: a thread
    running other numpy code meanwhile gets no advice either, and calibrations overlapping in threads
    may leave it off after them (a matter of speed only: numpy's results do not depend on it).
    """
    switch = _huge_page_advice()
    if switch is None:
        yield
        return
    before = switch(False)
    try:
        yield
    finally:
        switch(before)


@functools.cache
def _threadpools() -> ThreadpoolController:
    """The process's thread pools, inspected once (a fresh inspection costs a quarter millisecond)."""
    return ThreadpoolController()


def calibrate(geometry: Geometry | Sequence[Geometry], data: Measurements | Sequence[Measurements],
              free=("base", "platform"), method: str = "ml", *, fix=(),
              sigma_encoder: float | str | None = None, sigma_sensor: float | str | None = None,
              sigma_tracker: tuple[float, float] | str | None = None,
              loss: str = "linear", f_scale: float = 2.0,
              frame: str = "paper", frame_joints: tuple[int, int, int] = (1, 2, 3),
              tolerance: float | None = None, max_iterations: int | None = None,
              progress: Callable[[int, float], None] | None = None,
              per_session: Sequence[str] = (), prior: Mapping | None = None,
              keep_gross: bool = False) -> CalibrationResult:
    """Calibrate a hexapod: the geometry that best explains the readings.

    Parameters
    ----------
    geometry : Geometry or sequence of Geometry
        The start estimate. Parameters outside ``free`` keep its values. Several sessions may each
        have their own (one per data set, e.g. each layout of a reconfigurable hexapod with its feet
        where they were put down): the groups that are not per session take the first one's values
        (a warning says where another disagrees).
    data : Measurements or sequence of Measurements
        One data set, or several sessions sharing the robot's geometry.
    free : str or sequence of str
        Parameter groups to calibrate (``"base"``, ``"platform"``, ``"offsets"``, ``"scale"``,
        ``"sensors"``, ``"targets"``, ``"sensor-zeros"``, ``"tracker-frames"``, ``"tracker-tools"``). The
        paper's runs are ``base``; ``base,platform``; ``base,platform,sensors,targets``. Single
        parameters may be named beside the groups: ``("base", "limb3.platform.z")``.
    method : {"ml", "paper"}
    fix : str or sequence of str
        Groups or single parameters among ``free`` to hold at the start estimate's value
        (``("limb1.base.z",)``). A frame convention applies only to a frame whose quantities are all
        free; with one of them fixed, the frame is fixed by it (what it leaves undetermined, if
        anything, is reported as ``undetermined``).
    sigma_encoder, sigma_sensor : float or "auto", optional
        Reading noise in length units; default: the geometry's stated sigma, else estimated from the
        data (``"auto"``: estimated even where the geometry states one), see
        :mod:`hexcal.calibration.variance`. The summary's ``estimated_sigmas`` (with
        ``estimated_sigmas_std``) gives what the data say for every instrument, ``replicate_sigmas``
        the scatter of poses read twice with the same encoder readings.
    sigma_tracker : (float or "auto", float or "auto") or "auto", optional
        Tracker noise: position (length units), orientation (radians); default as above.
    loss : {"linear", "huber", "soft_l1", "cauchy"}
        Robust loss (``ml`` only; see :mod:`hexcal.calibration.ml`). With ``linear``, readings
        flagged as outliers are named in the message (they bias the estimate).
    f_scale : float
        Robust loss scale in sigma units.
    frame : {"paper", "start"}
        How to fix frames the data cannot see (see :mod:`hexcal.model.frames`).
    frame_joints : (int, int, int)
        The joints ``a, b, c`` (1-based) of the paper convention.
    tolerance : float, optional
        Stop when the largest parameter correction is below this (length units); default 1e-6 mm.
    max_iterations : int, optional
        Default 200 (``ml``) or 500 (``paper``): the budget of the whole calibration, counted over all
        its restarts (``ml``) and the re-fits with estimated sigmas (``result.iterations`` is that total).
        A re-fit that runs out of it leaves the fit before it, with a warning that the sigmas had not settled.
    progress : callable, optional
        ``progress(iteration, cost)`` after each iteration, ``iteration`` counted (with ``ml``) over
        all the calibration's restarts, as its budget is.
    per_session : sequence of str
        Groups that get one value per session (data set), each also free: ``("tracker-frames",)``
        when an instrument was set up again, ``("base",)`` (and ``"targets"``) for the layouts of a
        reconfigurable hexapod, any group that changed. The result is then a
        :class:`~hexcal.calibration.sessions.SessionCalibrationResult`: ``geometry`` is the first
        session's, ``session_geometries`` every session's; a per-session parameter of a later session
        is named with its session (``limb1.base.x~2``, ``mocap.frame.gamma~2``) in
        ``parameter_names`` and ``std``; the summary's ``layouts`` lists each session's residuals and
        parameters (and ``session_frames`` the tracker frames). A side (base or platform) whose free
        quantities are all per session has one invisible frame per session, each fixed by its own
        joints (see :mod:`~hexcal.model.sessions`). Default: every group shared.

    keep_gross : bool
        Fit the gross readings too. By default a reading far off what its pose's other readings give
        (:func:`~hexcal.calibration.gross.gross_readings`, at the start), or far off while the fit explains
        every other reading (:func:`~hexcal.calibration.gross.fitted_gross`: the fit was pulled to it), is left
        out as a missing reading (an encoder's whole pose, as encoders are always read), said in the log
        and the message, and listed first in ``outliers`` with ``left_out`` True, the value ``read`` and
        the ``residual`` the calibrated model gives there. Kept, a gross reading the fit ends far off,
        or gross readings that move a parameter more than :data:`GROSS_SHIFT` std from the fit without
        them (fitted too, to tell), make the fit a misfit.

    Returns
    -------
    CalibrationResult
        Not converging is a status (``result.converged`` False, ``result.message`` says why).

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> truth, start = example_geometry("reference"), example_geometry("start")
    >>> data = simulate(truth, paper_sequence(truth))
    >>> result = calibrate(start, data, free="base")
    >>> result.converged, bool(np.abs(result.geometry.base_joints - truth.base_joints).max() < 1e-6)
    (True, True)
    """
    began = time.perf_counter()
    if method not in METHODS:
        raise UsageError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if method == "paper" and loss != "linear":
        raise UsageError("the paper method has no robust loss; use --method ml for --loss " + loss)
    if max_iterations is not None and max_iterations < 1:
        raise UsageError(f"max_iterations: expected >= 1, got {max_iterations}")
    if tolerance is not None and not (np.isfinite(tolerance) and tolerance > 0):
        raise UsageError(f"tolerance: expected a positive length, got {tolerance}")
    sessions = as_sessions(data)
    starts = as_starts(geometry)
    starts_by_session = session_starts(starts, len(sessions))
    if "tracker-frames" in per_session:
        starts = starts_by_session = registered_session_starts(starts_by_session, sessions)
    setup = ProblemSetup.of(starts, len(sessions), free, fix, per_session=per_session, frame=frame,
                            frame_joints=frame_joints)
    work, free_indices, several_layouts = setup.work, setup.free_indices, setup.several_layouts
    limb_groups = sorted(set(setup.per_session) & set(LIMB_GROUPS))
    if method == "paper" and limb_groups:
        raise UsageError(f"per-session {', '.join(limb_groups)}: the paper method's forward kinematics takes one "
                         "geometry; use --method ml for several layouts")
    for session_data, session_start in zip(sessions, starts_by_session, strict=True):
        session_data.check_matches(session_start)
        check_units(session_start, session_data)
    stacked, session = stack_sessions(sessions)
    noise = noise_model(work, stacked, sigma_encoder, sigma_sensor, sigma_tracker)
    equations = _prior_equations(setup, prior, method)
    _check_counts(stacked, free_indices.size, method)
    for session_data, session_start in zip(sessions, starts_by_session, strict=True):
        findings = diagnose(session_start, session_data)
        errors = [f.message for f in findings if f.level == "error"]
        if errors:
            raise DataError("; ".join(errors))
        for finding in findings:
            logger.log(logging.INFO if finding.level == "info" else logging.WARNING, finding.message)
    drifts = [f"{session_data.source}: {note}" if session_data.source else note
              for number, (session_data, session_start) in enumerate(zip(sessions, starts_by_session, strict=True))
              for note in drift_notes(session_start, session_data, noise.sets[session == number])]
    def start_poses(stacked, session):
        return session_initial_poses(work, stacked, session) if several_layouts else initial_poses(work, stacked)

    def solve(stacked, session, noise, poses, fk, gross):
        """One calibration of ``stacked`` from the start poses ``poses`` (``fk`` their forward kinematics)."""
        problem = CalibrationProblem(
            start=work, data=stacked, free_indices=free_indices, sigmas=noise.sigmas, session=session, method=method,
            free=setup.free, fixed=setup.fixed, fix=setup.fix, prior=equations, loss=loss, f_scale=f_scale,
            tolerance=tolerance, max_iterations=max_iterations or (200 if method == "ml" else 500), progress=progress)
        # several layouts: their zeros start as given
        initial = work if several_layouts else _zeros_from_readings(work, stacked, poses, free_indices)
        if method == "ml":
            fit = solve_ml(problem, initial, poses, start_fk=fk)

            def refit(sigmas, fitted):
                refitted = resume_ml(problem.with_sigmas(sigmas), fitted)
                return refitted, refitted.weights

            def assess(fitted, weights):
                # the solver's evaluation at its fit is unweighted: it stands for any sigmas
                return fitted.evaluation, weights
        else:
            from .paper import solve_paper

            fit = solve_paper(problem, initial, poses)

            def refit(sigmas, fitted):
                # what is left of the calibration's budget (settle re-fits only while some is)
                again = dataclasses.replace(problem.with_sigmas(sigmas),
                                            max_iterations=problem.max_iterations - fitted.iterations)
                if progress is not None:  # counted on from the fits before, as the ml method's re-fits are
                    again = dataclasses.replace(again, progress=lambda iteration, cost: progress(
                        fitted.iterations + iteration, cost))
                refitted = solve_paper(again, unpack(work, fitted.parameters), fitted.poses)
                refitted.iterations += fitted.iterations
                refitted.history = fitted.history + refitted.history[1:]
                refitted.extra = {**fitted.extra, **refitted.extra}
                return refitted, refitted.weights

            def assess(fitted, weights):
                # the paper's fit leaves the encoders exact; the noise is judged in the errors-in-variables
                # model at its geometry, every pose moved to its best for the current sigmas
                refined = refine_poses(problem.geometry(fitted.parameters), fitted.poses, stacked, weights,
                                       session=session)
                return problem.evaluate(fitted.parameters, refined), weights

        # a prior's equations do not scale with the sigmas: then a common factor moves the solution too
        fit, weights, settled = settle(noise, fit, fit.weights, refit, assess, work.units,
                                       scale_invariant=loss == "linear" and equations is None,
                                       precision=None if equations is None else equations.precision,
                                       budget=problem.max_iterations)
        fit.weights = weights  # rescaled when every sigma moved by one common factor
        problem = problem.with_sigmas(settled.sigmas)
        fit.extra.update(_noise_summary(noise, settled))
        final_evaluation = settled.evaluation if settled.evaluation is not None else assess(fit, fit.weights)[0]
        if (fit.analysis is None and equations is None and settled.pieces is not None
                and final_evaluation is fit.evaluation):
            # the noise estimate's information spectrum is the final fit's: finish and the zero test reuse it
            fit.analysis = (fit.evaluation, settled.pieces.information)
        zeros = zero_notes(missing_zeros(final_evaluation, fit.weights, work, free_indices,
                                         None if equations is None else equations.precision,
                                         None if fit.analysis is None else fit.analysis[1], settled.pieces), work)
        verdict = misfit(noise, settled.estimate, final_evaluation, work,
                         fit.confirmed if method == "ml" else None, far=bool(fit.extra.get("far_start", False)),
                         hints=[*zeros, *drifts, *([gross_note(stacked, gross, work.units)] if gross else [])]
                         ) if fit.converged else None
        if verdict is not None:
            logger.warning(verdict)
            fit.status, fit.message = Status.MISFIT, f"{verdict} ({fit.message})"
        else:
            # a fit that stopped short: first what to try, then what its residuals would say of a converged one
            notes = [*settled.notes, *stated_below_replicates(noise, work.units),
                     *([] if fit.converged else [unconverged_note(noise, settled.estimate)]),
                     *above_replicates(noise, settled.estimate, final_evaluation, work), *zeros, *drifts]
            for note in notes:
                logger.warning(note)
            if notes:
                fit.message += "; warning: " + "; ".join(notes)
        solved, solved_poses, images = nearer_twin(work, unpack(work, fit.parameters), fit.poses, setup.groups)
        if images is not None:
            fit.extra["mirror"] = images
            if images["flipped"]:  # the solver's evaluation and information are those of the other image
                fit.analysis = fit.evaluation = None
        return finish(problem, fit, solved, solved_poses, seconds=time.perf_counter() - began, gross=gross)

    # The products here are thin (one block of 6 + n_r rows per pose, a few dozen columns): multi-threaded
    # BLAS gains little on them and loses badly when the cores are busy (measured 25x slower for
    # J^T J at 24,100 poses with the other core loaded), e.g. when studies run calibrations in parallel.
    with _threadpools().limit(limits=1, user_api="blas"), _without_huge_page_advice():
        poses, fk = start_poses(stacked, session)
        if not fk.all_converged:
            failed = np.flatnonzero(~fk.converged)
            logger.warning("forward kinematics with the start geometry: %s (%s); the %s method starts them at %s",
                           fk.describe(), where(stacked, failed), method,
                           "their least-squares pose" if method == "ml" else "the nearest solved pose")
        gross = gross_readings(work, stacked, poses, noise.sigmas, session if several_layouts else None)
        if gross:
            logger.warning(gross_note(stacked, gross, work.units, left_out=not keep_gross))
        original, original_session = stacked, session

        def fit_without(left):
            """Calibrate again with the readings ``left`` left out: the result, its data and their rows."""
            remaining, rows = leave_out(work, original, left)
            part = original_session[rows]
            return (solve(remaining, part, noise_model(work, remaining, sigma_encoder, sigma_sensor, sigma_tracker),
                          *start_poses(remaining, part), []), remaining, rows)

        left = [] if keep_gross else gross
        if left:
            # a gross reading is left out: the fit treats it as missing (an encoder's whole pose), so one
            # wild cell cannot pull the joints along a direction the data see weakly
            result, stacked, kept = fit_without(left)
        else:
            result, kept = solve(stacked, session, noise, poses, fk, gross), np.arange(stacked.count)
        if gross and keep_gross and result.converged:
            # kept: the fit without them says whether they moved the geometry beyond its uncertainty
            result = _kept_gross_shift(result, fit_without(gross)[0], gross)
        for round_number in range(FITTED_ROUNDS + 1):
            # one the fit took up: its residual alone is far off while the fit converged and is otherwise
            # clean; left out and fitted again up to FITTED_ROUNDS times, then (or when kept) a misfit
            found = fitted_gross(result.residuals, result.sigmas, result.row_kinds, result.row_names,
                                 stacked) if result.converged else None
            if found is None:
                break
            found["row"] = int(kept[found["row"]])
            if keep_gross or round_number == FITTED_ROUNDS:
                result = _gross_misfit(result, found)
                break
            logger.warning(gross_note(original, [found], work.units, left_out=True)
                           + " (found after the fit, which it had pulled off)")
            left = [*left, found]
            result, stacked, kept = fit_without(left)
        if left:
            result = _note_left_out(result, original, original_session if several_layouts else None, kept, left)
    result = _note_mirror(_note_outliers(result, loss))
    return merge(result, work, original_session, [s.source or None for s in sessions]) if several_layouts else result


def _prior_equations(setup: ProblemSetup, prior, method: str):
    """The :class:`~hexcal.model.priors.Prior` of the free parameters (None without tolerances).

    A later session's copy of a parameter takes its original's tolerance (:meth:`ProblemSetup.prior`).
    """
    if method == "paper":
        if prior:
            raise UsageError("the paper method has no prior equations; use --method ml with --prior")
        if setup.prior() is not None:
            logger.warning("the paper method ignores the geometry's [tolerance] table (use --method ml)")
        return None
    return setup.prior(prior)


def _noise_summary(noise, settled) -> dict:
    """The summary keys of the noise model: estimated and replicate sigmas, per instrument and group."""
    estimate = settled.estimate
    # an estimated group reports the sigma the final fit used (floored at rounding for noise-free data)
    values = {g.name: float(settled.sigmas[g.rows[0]]) if g.estimated else estimate.sigmas[g.name]
              for g in noise.groups}
    summary = {"estimated_sigmas": instrument_values(noise, values),
               "estimated_sigmas_std": instrument_values(noise, estimate.std),
               "sigma_sources": {group.name: group.source for group in noise.groups},
               "noise_rounds": settled.rounds}
    if noise.replicates:
        summary["replicate_sigmas"] = instrument_values(noise, noise.replicates)

    def degrees(group, value):
        return None if value is None or not np.isfinite(value) else float(
            np.degrees(value) if group.angular else value)

    summary["noise_groups"] = [
        {"group": g.name, "unit": "degrees" if g.angular else "length", "source": g.source,
         "sigma": degrees(g, noise.group_sigma(g, settled.sigmas)),
         "estimate": degrees(g, values[g.name]), "std": degrees(g, estimate.std[g.name]),
         "replicate": degrees(g, noise.replicates.get(g.name)), "redundancy": estimate.redundancy[g.name],
         "readings": estimate.readings[g.name]} for g in noise.groups]
    return summary


def _zeros_from_readings(start: Geometry, data: Measurements, poses: np.ndarray, free_indices: np.ndarray) -> Geometry:
    """``start`` with each free displacement sensor's zero where its readings put it at the start poses.

    A gauge's zero is what the user does not know (0 by default, a length off): the median over the
    poses (n, 6) of the start's distance less the reading is a start within the start geometry's error.
    """
    free = np.isin(start.layout.indices(["sensor-zeros"]), free_indices)
    if not free.any():
        return start
    sensors = start.displacement_sensors[free]
    with np.errstate(all="ignore"):
        differences = sensor_distances(start, poses)[:, sensors] - data.sensors[:, sensors]
        found = column_medians(differences)
    zeros = start.sensor_zeros.copy()
    zeros[sensors] = np.where(np.isfinite(found), found, zeros[sensors])
    return start.replace(sensor_zeros=zeros)


#: Gross readings kept (``keep_gross``) that move a free parameter more than this many of its std (of
#: the fit without them) make the fit a misfit.
GROSS_SHIFT = 10.0


def _kept_gross_shift(result: CalibrationResult, reference: CalibrationResult, gross: list[dict]) -> CalibrationResult:
    """``result`` (gross readings kept) a misfit when it lies far from ``reference`` (the fit without them)."""
    if not reference.converged:
        return result
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.abs(result.parameters - reference.parameters) / reference.std
    shift = np.where(reference.std > 0, shift, 0.0)
    if not shift.max(initial=0.0) > GROSS_SHIFT:
        return result
    worst = int(np.argmax(shift))
    note = (f"misfit: the {len(gross)} gross reading(s) kept (--keep-gross) move {result.parameter_names[worst]} "
            f"{abs(result.parameters[worst] - reference.parameters[worst]):.4g} {result.geometry.units} "
            f"({shift[worst]:.3g} std) from the fit without them: leave them out or correct them")
    logger.warning(note)
    return dataclasses.replace(result, converged=False, status=Status.MISFIT, message=f"{note} ({result.message})")


def _gross_misfit(result: CalibrationResult, found: dict) -> CalibrationResult:
    """A fit ending far off one reading while it explains the others: a misfit (exit 1), whatever its status."""
    note = (f"misfit: {reading_place(found)} is {abs(found['normalized']):.3g} sigma off the "
            "fit while the other readings fit: a gross reading the fit was pulled to; correct it or leave it out "
            "(without --keep-gross it is left out)")
    logger.warning(note)
    if result.converged:
        return dataclasses.replace(result, converged=False, status=Status.MISFIT,
                                   message=f"{note} ({result.message})")
    return dataclasses.replace(result, message=f"{result.message}; {note}")


def _note_left_out(result: CalibrationResult, data: Measurements, session, kept: np.ndarray,
                   left: list[dict]) -> CalibrationResult:
    """``result`` with the readings left out of it first in ``outliers``, named in its message, and its
    rows those of ``data`` again.

    Each entry gets ``left_out`` True, ``read`` (the value in the file: encoder units for an encoder)
    and, at the calibrated geometry and the pose the pose's other readings give, ``residual`` (modelled
    minus read) and ``normalized`` (in the fit's sigmas). A pose left out for its encoder is back in
    ``poses`` (refined from its nearest kept neighbour's) and ``residuals``, its left-out reading NaN
    there as a missing one.
    """
    layout = RowLayout.of(result.start)

    def instrument(name):  # a tracker's reading is all its columns
        return name.partition(".")[0]

    poses = np.empty((data.count, 6))
    residuals = np.full((data.count, len(layout.names)), np.nan)
    poses[kept], residuals[kept] = result.poses, result.residuals
    at = {}
    for row in sorted({entry["row"] for entry in left}):
        one, part = data.subset([row]), None if session is None else session[[row]]
        gone = {instrument(entry["sensor"]) for entry in left if entry["row"] == row}
        columns = [k for k, name in enumerate(layout.names) if instrument(name) in gone]
        valid = evaluate(result.geometry, poses[kept[:1]], one, jacobians=False, session=part).valid
        weights = np.where(valid, 1.0 / result.sigmas, 0.0)
        weights[0, columns] = 0.0
        near = result.poses[[int(np.argmin(np.abs(kept - row)))]]  # its own pose where it was kept
        poses[row] = refine_poses(result.geometry, near, one, weights, session=part)[0]
        at[row] = evaluate(result.geometry, poses[[row]], one, jacobians=False, session=part).residuals[0]
        if row not in kept:
            residuals[row] = np.where(valid[0], at[row], np.nan)
            residuals[row, columns] = np.nan
    entries = []
    for entry in left:
        column = layout.names.index(entry["sensor"])
        residual = float(at[entry["row"]][column])
        entries.append({**entry, "residual": residual, "normalized": residual / float(result.sigmas[column]),
                        "left_out": True, "read": _read(data.subset([entry["row"]]), result.start, entry["sensor"])})
    shown = ", ".join(reading_place(entry) for entry in entries)
    return dataclasses.replace(result, outliers=merge_outliers(entries, result.outliers), poses=poses,
                               residuals=residuals, labels=data.labels,
                               message=f"{result.message}; {len(entries)} gross reading(s) left out of the fit: "
                                       f"{shown} (--keep-gross keeps them)")


def _read(one: Measurements, geometry: Geometry, name: str) -> float | None:
    """The value read in column ``name`` of a one-row ``one`` (encoder units for an encoder; None for an
    orientation, which a quaternion gives)."""
    if name in geometry.sensor_names:
        return float(one.sensors[0, geometry.sensor_names.index(name)])
    tracker, _, axis = name.partition(".")
    if axis:
        return float(one.trackers[tracker][0, "xyz".index(axis)]) if axis in ("x", "y", "z") else None
    return float(one.encoders[0, int(name[1:]) - 1])


def _note_mirror(result: CalibrationResult) -> CalibrationResult:
    """When the reported image is in doubt (the solver ended at the other, or the platform is below the base
    in this one and above it in the other), say so in the message and the log with what tells them apart."""
    images = result.extra.get("mirror")
    if images is None or not (images["flipped"] or images["warning"]):
        return result
    logger.warning(images["note"])
    label = "warning" if images["warning"] else "note"
    return dataclasses.replace(result, message=f"{result.message}; {label}: {images['note']}")


def _note_outliers(result: CalibrationResult, loss: str) -> CalibrationResult:
    """With the linear loss, flagged outliers bias the estimate: say so in the message and the log."""
    fitted = [entry for entry in result.outliers if not entry.get("left_out")]  # the others are not in the fit
    if loss != "linear" or not fitted:
        return result
    first = fitted[0]
    gross = sum(bool(entry.get("gross")) for entry in fitted)
    note = (f"{len(fitted)} reading(s) flagged as outliers{f', {gross} gross' if gross else ''} (first: "
            f"{reading_place(first)}, {first['normalized']:.3g} sigma); with the linear loss "
            "they bias the estimate: use a robust loss (--loss huber, method ml)")
    logger.warning(note)
    return dataclasses.replace(result, message=f"{result.message}; warning: {note}")
