"""The calibration problem, the fit both solvers return, the status enum and the ml termination test."""

import dataclasses
import json
import re

import numpy as np
import pytest

from hexcal.calibration import calibrate
from hexcal.calibration.ml import Termination, _same_minimum, check_termination, initial_poses, resume_ml, solve_ml
from hexcal.calibration.paper import solve_paper
from hexcal.calibration.problem import CalibrationProblem, Fit, Status
from hexcal.kinematics import forward_kinematics
from hexcal.model.evaluation import row_sigmas
from hexcal.model.uncertainty import covariance
from hexcal.simulation import paper_sequence, perturb, simulate


@pytest.mark.parametrize(("arguments", "expected"), [
    ((10.0, 12.0, 5e-7, 1e-6), Termination.STEP),
    ((10.0, 12.0, 1e-6, 1e-6), None),                       # the tolerance itself is not below it
    ((10.0, 12.0, 5e-3, 1e-6), None),
    ((10.0, 10.0 + 1e-14, 5e-3, 1e-6), Termination.COST),    # a fall of 1e-15 of the cost: rounding
    ((10.0, 10.0 + 1e-12, 5e-3, 1e-6), None),
    ((10.0, 12.0, 5e-3, 1e-6, 1e-7), Termination.ROBUST),    # a robust step of 3e-4 standard deviations
    ((10.0, 12.0, 5e-7, 1e-6, 1e-7), Termination.ROBUST),    # the robust test comes first
    ((10.0, 12.0, 5e-7, 1e-6, 1.0), Termination.STEP),       # a robust step of 1 std still meets the tolerance
    ((10.0, 12.0, 5e-3, 1e-6, 1.0), None),
])
def test_check_termination(arguments, expected):
    assert check_termination(*arguments) is expected


def test_a_loose_tolerance_stops_at_the_first_step_below_it(freehex, freehex_start, rng):
    """The step tolerance ends the fit as soon as a step's largest change is below it, not later."""
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3, rng=rng)
    tight = calibrate(freehex_start, data, free="base", sigma_encoder=1e-3, sigma_sensor=1e-3)
    loose = calibrate(freehex_start, data, free="base", sigma_encoder=1e-3, sigma_sensor=1e-3, tolerance=0.5)
    step = float(re.search(r"largest parameter step (\S+) mm", loose.message).group(1))
    assert step < 0.5
    assert loose.iterations < tight.iterations


def test_a_robust_fit_ends_by_the_robust_test(freehex, freehex_start, rng):
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3, rng=rng)
    result = calibrate(freehex_start, data, free="base", loss="huber", sigma_encoder=1e-3, sigma_sensor=1e-3)
    assert result.converged and Termination.ROBUST.value in result.message


def test_status_values_are_the_summary_strings(freehex, freehex_start, freehex_paper_data):
    assert {s.value for s in Status} == {"converged", "iteration-limit", "stalled", "fk-failed", "diverged",
                                         "misfit"}
    result = calibrate(freehex_start, freehex_paper_data, free="base", max_iterations=2)
    assert result.status == Status.ITERATION_LIMIT == "iteration-limit"
    summary = json.loads(json.dumps(result.summary()))
    assert summary["status"] == "iteration-limit" and type(result.summary()["status"]) is str


def test_the_problem_is_frozen_and_other_sigmas_make_a_new_one(freehex, freehex_paper_data):
    sigmas = row_sigmas(freehex)
    problem = CalibrationProblem(freehex, freehex_paper_data, freehex.layout.indices(["base"]), sigmas)
    with pytest.raises(dataclasses.FrozenInstanceError):
        problem.sigmas = 2 * sigmas
    other = problem.with_sigmas(2 * sigmas)
    assert problem.sigmas is sigmas and np.all(other.sigmas == 2 * sigmas)
    assert np.allclose(other.base_weights, 0.5 * problem.base_weights)
    assert problem.tolerance == 1e-6 and np.array_equal(problem.session, np.zeros(freehex_paper_data.count))


@pytest.mark.parametrize("method", ["ml", "paper"])
def test_both_solvers_return_one_shape(freehex, freehex_start, rng, method):
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3, rng=rng)
    sensors = data.sensors.copy()
    sensors[3, 1] = np.nan
    data = dataclasses.replace(data, sensors=sensors)
    problem = CalibrationProblem(freehex_start, data, freehex_start.layout.indices(["base"]),
                                 row_sigmas(freehex_start, 1e-3, 1e-3), method=method)
    poses, fk = initial_poses(freehex_start, data)
    fit = solve_ml(problem, freehex_start, poses, start_fk=fk) if method == "ml" else solve_paper(
        problem, freehex_start, poses)
    assert isinstance(fit, Fit) and fit.status is Status.CONVERGED and fit.converged
    assert len(fit.history) == fit.iterations + 1 and fit.poses.shape == (data.count, 6)
    assert fit.weights.shape == (data.count, 9)
    assert fit.weights[3, 7] == 0 and np.all(fit.weights[np.arange(data.count) != 3, 7] == 1e3)
    assert np.abs(fit.parameters[problem.free_indices] - freehex.base_joints.ravel()).max() < 0.05


def _table2_fit(truth, start, noise_sensor, seed):
    """The ml fit of 36 parameters from ``start`` to the paper sequence simulated on ``truth`` (1 µm encoder
    noise, ``noise_sensor`` on the ball-bars), at 1 µm sigmas: ``(problem, start poses, their FK, fit)``."""
    data = simulate(truth, paper_sequence(truth), noise_encoder=1e-3, noise_sensor=noise_sensor,
                    rng=np.random.default_rng(seed))
    problem = CalibrationProblem(start, data, start.layout.indices(["base", "platform"]), row_sigmas(start, 1e-3, 1e-3))
    poses, fk = initial_poses(start, data)
    return problem, poses, fk, solve_ml(problem, start, poses, start_fk=fk)


def test_a_refit_from_a_solution_takes_gauss_newton_steps_to_the_fresh_fit(freehex, freehex_start):
    """Other sigmas move the minimum a little: the refit from the old one reaches the new one in two steps
    (five with the damping of a fresh start, 1e-3, and its pose refinement passes)."""
    problem, poses, fk, fit = _table2_fit(freehex, freehex_start, noise_sensor=1.2e-3, seed=0)
    other = problem.with_sigmas(row_sigmas(freehex_start, 1e-3, 1.2e-3))
    refit = resume_ml(other, fit)
    fresh = solve_ml(other, freehex_start, poses, start_fk=fk)
    assert refit.converged and refit.iterations - fit.iterations <= 2
    assert refit.history[-1] == pytest.approx(fresh.history[-1], rel=1e-9)
    # each stops once its next step is below 1.4e-3 std (ml._STATISTICAL_FLOOR): they meet to a few of that
    std = np.sqrt(np.diag(covariance(fresh.analysis[1])))
    shift = np.abs(refit.parameters - fresh.parameters)[problem.free_indices] / std
    assert shift.max() < 3e-3
    assert np.abs(refit.parameters - fit.parameters).max() > 1e-3  # the minimum did move


def test_a_refit_runs_within_the_calibrations_budget(freehex, freehex_start):
    """``max_iterations`` is the whole calibration's budget: a refit continues the count and stops where it ends."""
    problem, _, _, fit = _table2_fit(freehex, freehex_start, noise_sensor=1.2e-3, seed=0)
    other = problem.with_sigmas(row_sigmas(freehex_start, 1e-3, 1.2e-3))
    spent = resume_ml(dataclasses.replace(other, max_iterations=fit.iterations), fit)
    assert spent.status == Status.ITERATION_LIMIT and spent.iterations == fit.iterations
    np.testing.assert_array_equal(spent.parameters, fit.parameters)
    one_more = resume_ml(dataclasses.replace(other, max_iterations=fit.iterations + 1), fit)
    assert one_more.iterations == fit.iterations + 1 and not one_more.converged
    assert resume_ml(other, fit).converged


def test_two_fits_at_one_cost_are_one_minimum_only_where_their_parameters_agree(freehex, freehex_start):
    """A confirmed minimum is spared the misfit check, so a cost alone must not name it: a second fit
    stalled at the same cost but 3 std away (one joint coordinate moved by 3 of its std) is another
    minimum; 0.3 std away along the covariance (the coordinate moved by 0.3 std, the others following
    it), the same one. The std come from the covariance of the converged fit, not from the check."""
    problem, _, _, fit = _table2_fit(freehex, freehex_start, noise_sensor=1e-3, seed=3)
    assert fit.status is Status.CONVERGED
    covariances = covariance(fit.analysis[1])
    weakest = int(np.argmax(np.diag(covariances)))
    std = np.sqrt(covariances[weakest, weakest])

    def stalled_at_the_same_cost(change):
        parameters = fit.parameters.copy()
        parameters[problem.free_indices] += change
        return Fit(parameters=parameters, poses=fit.poses, history=[fit.history[-1]], status=Status.STALLED)

    unit = np.zeros(problem.free_indices.size)
    unit[weakest] = 1.0
    assert not _same_minimum(problem, fit, stalled_at_the_same_cost(3.0 * std * unit))
    assert _same_minimum(problem, fit, stalled_at_the_same_cost(0.3 * covariances[:, weakest] / std))
    assert not _same_minimum(problem, fit, dataclasses.replace(fit, history=[fit.history[-1] * (1 + 1e-5)]))


def test_a_failed_paper_step_reports_a_status_member(freehex, freehex_paper_data):
    """The published C stalls next to the truth: the status is the enum's, not a bare string."""
    start = perturb(freehex, "base", 0.01, rng=1)
    problem = CalibrationProblem(start, freehex_paper_data, start.layout.indices(["base"]), row_sigmas(start),
                                 method="paper", max_iterations=50)
    poses = forward_kinematics(start, freehex_paper_data.encoders, sequence=True).poses
    fit = solve_paper(problem, start, poses, jacobian="published")
    assert fit.status is Status.STALLED and not fit.converged


def test_fits_from_two_starts_stop_within_a_small_fraction_of_a_std_of_each_other(freehex, freehex_start):
    """A least-squares stage stops once its next step is below 1.4e-3 std (Termination.SETTLED): fits of one
    data set from the Table 2 start and from 1 mm off the truth end at one minimum to a few of that."""
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=1e-3, noise_sensor=1e-3,
                    rng=np.random.default_rng(7))
    table2 = calibrate(freehex_start, data, free="base,platform")
    near = calibrate(perturb(freehex, "base,platform", 1.0, rng=3), data, free="base,platform")
    assert table2.converged and near.converged
    assert Termination.SETTLED.value in table2.message + near.message
    seen = table2.std > 0
    shift = np.abs(table2.parameters - near.parameters)[seen] / table2.std[seen]
    assert shift.max() < 3e-3
