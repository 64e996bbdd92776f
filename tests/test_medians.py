"""The medians of :mod:`hexcal.medians` are numpy's, to the bit, on data shaped as the checks see it."""

import warnings

import numpy as np
import pytest

from hexcal.medians import column_medians, median


def _values(rows: int, columns: int, seed: int) -> np.ndarray:
    """Readings of very different sizes, ties, signed zeros, infinities and NaN."""
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(rows, columns)) * 10.0 ** rng.integers(-3, 4, size=columns)
    values[rng.random(values.shape) < 0.1] = 0.0
    values[rng.random(values.shape) < 0.05] = -0.0
    values[rng.random(values.shape) < 0.03] = np.inf
    values[rng.random(values.shape) < 0.03] = -np.inf
    values[:, ::3] = np.round(values[:, ::3])  # ties
    return values


def _same(found, expected) -> None:
    assert np.shape(found) == np.shape(expected)
    found, expected = np.asarray(found), np.asarray(expected)
    assert np.array_equal(np.isnan(found), np.isnan(expected))
    known = ~np.isnan(expected)
    assert np.array_equal(found[known], expected[known])
    assert np.array_equal(np.signbit(found[known]), np.signbit(expected[known]))  # -0.0 where numpy has it


@pytest.mark.parametrize("rows", [1, 2, 3, 240, 241, 700])
@pytest.mark.parametrize("axis", [None, 0, 1])
def test_median_is_numpy_median_to_the_bit(rows, axis):
    values = _values(rows, 7, rows)
    values[rows // 2, 5] = np.nan  # NaN wherever numpy has it: in column 5 and in row rows // 2
    with np.errstate(invalid="ignore"):  # inf - inf in numpy's mean and ours
        expected, found = np.median(values, axis=axis), median(values, axis=axis)
        _same(found, expected)
        _same(median(values[:, :5], axis=axis), np.median(values[:, :5], axis=axis))  # without NaN
    if axis is None:
        assert isinstance(found, np.floating)


def test_median_of_nothing_is_numpy_nan():
    with pytest.warns(RuntimeWarning):
        assert np.isnan(median(np.zeros(0)))


@pytest.mark.parametrize("rows", [0, 1, 2, 241, 700])
def test_column_medians_are_numpy_nanmedian_to_the_bit(rows):
    values = _values(rows, 7, rows + 1)
    values[np.random.default_rng(rows).random(values.shape) < 0.2] = np.nan
    values[:, 1] = np.nan  # a column without a reading
    values[:, 2] = np.abs(np.nan_to_num(values[:, 2]))  # one without NaN
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmedian warns for the column of NaN only
        expected = np.nanmedian(values, axis=0) if rows else np.full(7, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning here
        found = column_medians(values)
    _same(found, expected)
