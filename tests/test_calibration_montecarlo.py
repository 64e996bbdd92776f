"""Noisy Monte-Carlo: the ml estimate's errors agree with the covariance it reports.

Free-Hex, paper sequence, 36 parameters (base, platform), 1 µm Gaussian noise on every encoder and
sensor, 60 independent noise draws. If the estimator is efficient and its covariance honest, the
normalized errors ``z = (estimate - truth) / reported sigma`` are standard normal and the Mahalanobis
distance ``e^T C^-1 e`` of each run is chi-square with 36 degrees of freedom.

The reported covariance is the linearised one (the Cramér-Rao bound). On this problem the weakest
directions have sigmas of ~0.3 mm at 1 µm noise, and errors of that size bend the few best-determined
combinations (sigma ~70 nm) by a second-order amount of the order of a micrometre: at 1 µm the
per-parameter z are standard normal but the Mahalanobis distance is not (mean ~110 instead of 36). At
0.1 µm the linearisation holds in every direction, so the chi-square check is made there.
"""

import functools
import logging

import numpy as np
import pytest

from hexcal.calibration import calibrate
from hexcal.examples import example_geometry
from hexcal.geometry import pack
from hexcal.simulation import paper_sequence, simulate

RUNS = 60
SIGMA = 0.001  # mm
FREE = "base,platform"


@functools.cache
def run_monte_carlo(sigma: float):
    """Errors (RUNS, 36), reported sigmas (RUNS, 36) and Mahalanobis distances (RUNS,) at noise ``sigma``."""
    logger = logging.getLogger("hexcal")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the paper sequence repeats its poses (a warning)
    try:
        return _monte_carlo(sigma)
    finally:
        logger.setLevel(level)


def _monte_carlo(sigma: float):
    truth = example_geometry("reference")
    poses = paper_sequence(truth)
    rng = np.random.default_rng(77)
    errors, sigmas, mahalanobis = [], [], []
    for _ in range(RUNS):
        data = simulate(truth, poses, noise_encoder=sigma, noise_sensor=sigma, rng=rng)
        result = calibrate(truth, data, free=FREE, sigma_encoder=sigma, sigma_sensor=sigma)
        assert result.converged, result.message
        true_values = pack(truth)[[truth.layout.index(n) for n in result.parameter_names]]
        error = result.parameters - true_values
        errors.append(error)
        sigmas.append(result.std)
        mahalanobis.append(float(error @ np.linalg.solve(result.covariance, error)))
    return np.array(errors), np.array(sigmas), np.array(mahalanobis)


@pytest.fixture
def monte_carlo():
    return run_monte_carlo(SIGMA)


def test_normalized_errors_are_standard_normal(monte_carlo):
    errors, sigmas, _ = monte_carlo
    z = errors / sigmas
    assert z.shape == (RUNS, 36)
    # the parameters of one run are correlated, so these tolerances are wider than for 2160 draws
    assert abs(float(np.mean(z))) < 0.15
    assert 0.85 < float(np.std(z)) < 1.15
    assert abs(float(np.mean(np.abs(z))) - np.sqrt(2 / np.pi)) < 0.1
    # no parameter is badly off on its own: its spread over the runs matches its reported sigma
    per_parameter = np.std(z, axis=0)
    assert np.all((per_parameter > 0.6) & (per_parameter < 1.45)), per_parameter


def test_mahalanobis_distances_are_chi_square():
    _, _, mahalanobis = run_monte_carlo(SIGMA / 10)
    # mean of RUNS chi-square(36) draws: 36 +- sqrt(2 * 36 / RUNS) ~ 1.1 (four sigma band)
    assert abs(float(np.mean(mahalanobis)) - 36.0) < 4 * np.sqrt(72 / RUNS)
    assert float(np.max(mahalanobis)) < 80.0  # chi-square(36) exceeds 80 with probability ~3e-5


def test_reported_sigma_is_the_same_every_run(monte_carlo):
    _, sigmas, _ = monte_carlo
    # the covariance depends on the geometry and poses, hardly on the noise draw (evaluated at the estimate)
    assert np.max(np.std(sigmas, axis=0) / np.mean(sigmas, axis=0)) < 0.05
    assert np.all(sigmas > 0)
