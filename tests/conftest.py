"""Shared fixtures: the paper's Free-Hex (reference and start estimate), a 1 m-class hexapod, a seeded rng."""

import numpy as np
import pytest

from hexcal.simulation import example_geometry, symmetric_hexapod


@pytest.fixture(scope="session")
def freehex():
    """The Free-Hex as built (paper Table 1), mm."""
    return example_geometry("reference")


@pytest.fixture(scope="session")
def freehex_start():
    """The Free-Hex initial estimate (paper Table 2), mm."""
    return example_geometry("start")


@pytest.fixture(scope="session")
def large_hexapod():
    """A 1 m-class hexapod (base radius 600 mm, height 800 mm), 6 sensors, 300 mm strokes, asymmetric."""
    return symmetric_hexapod(600.0, 350.0, 800.0, sensors=6, stroke=300.0, rng=7)


@pytest.fixture
def rng():
    return np.random.default_rng(20240601)
