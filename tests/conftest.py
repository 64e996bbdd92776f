"""Shared fixtures and helpers.

Fixtures: the paper's Free-Hex (reference and start estimate) and its noise-free paper sequence, a
1 m-class hexapod, a seeded rng. Helpers (``from conftest import ...``): :func:`central_differences`,
the independent route every analytic Jacobian is checked against.
"""

import numpy as np
import pytest

from hexcal.examples import example_geometry
from hexcal.simulation import paper_sequence, simulate, symmetric_hexapod


def central_differences(function, point, steps, indices=None) -> np.ndarray:
    """Derivatives of ``function`` by central differences along the last axis of ``point``.

    Parameters
    ----------
    function : callable
        ``function(point) -> array``; ``point`` is moved along one coordinate at a time.
    point : array_like, shape (..., k)
        Where to differentiate: a pose batch ``(n, 6)`` (every pose moved at once) or a packed
        parameter vector ``(k,)``.
    steps : float or array_like, shape (k,)
        Step per coordinate (in that coordinate's unit).
    indices : sequence of int, optional
        The coordinates to differentiate by (default all ``k``).

    Returns
    -------
    numpy.ndarray, shape function(point).shape + (len(indices),)
    """
    point = np.asarray(point, dtype=float)
    steps = np.broadcast_to(np.asarray(steps, dtype=float), point.shape[-1:])
    columns = []
    for index in range(point.shape[-1]) if indices is None else indices:
        delta = np.zeros(point.shape[-1])
        delta[index] = steps[index]
        columns.append((np.asarray(function(point + delta)) - np.asarray(function(point - delta)))
                       / (2 * steps[index]))
    return np.stack(columns, axis=-1)


@pytest.fixture(scope="session")
def freehex():
    """The Free-Hex as built (paper Table 1), mm."""
    return example_geometry("reference")


@pytest.fixture(scope="session")
def freehex_start():
    """The Free-Hex initial estimate (paper Table 2), mm."""
    return example_geometry("start")


@pytest.fixture(scope="session")
def freehex_paper_data(freehex):
    """Noise-free readings of the Free-Hex along the paper's 241-pose sequence, with the true poses."""
    return simulate(freehex, paper_sequence(freehex))


@pytest.fixture(scope="session")
def large_hexapod():
    """A 1 m-class hexapod (base radius 600 mm, height 800 mm), 6 sensors, 300 mm strokes, asymmetric."""
    return symmetric_hexapod(600.0, 350.0, 800.0, sensors=6, stroke=300.0, rng=7)


@pytest.fixture
def rng():
    return np.random.default_rng(20240601)
