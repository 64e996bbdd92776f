"""Medians as numpy gives them, to the bit, at a fraction of ``numpy.median``'s cost per call.

The checks around a calibration (units, gross readings, drift, replicates, outliers) take some 25
medians of a few hundred values each; ``numpy.median`` spends 20-40 µs a call on its generality, and
``numpy.nanmedian`` takes a masked-array path below 600 rows (0.18 ms for 241 rows of 3 columns).
:func:`median` partitions once for the one or two middle order statistics and averages them as
``numpy.median`` does (their sum from 0.0, halved when there are two); :func:`column_medians` leaves out
the NaN of each column as ``numpy.nanmedian`` does.
"""

from __future__ import annotations

import numpy as np

__all__ = ["column_medians", "median"]


def median(values, axis: int | None = None):
    """``numpy.median(values, axis)``, the same numbers to the bit (NaN where a NaN is among the values).

    Parameters
    ----------
    values : array_like
        Floats.
    axis : int, optional
        The axis to take the median along; None: of all the values.

    Returns
    -------
    numpy.float64 or numpy.ndarray
        A scalar with ``axis`` None, else ``values``' shape without ``axis``.

    Examples
    --------
    >>> median([3.0, 1.0, 2.0, 10.0])
    np.float64(2.5)
    >>> median(np.array([[1.0, np.nan], [3.0, 4.0], [2.0, 5.0]]), axis=0)
    array([ 2., nan])
    """
    values = np.asarray(values, dtype=float)
    # a contiguous copy with the axis last: partitioning along a strided axis costs several times more
    ordered = (values.reshape(-1) if axis is None else np.moveaxis(values, axis, -1)).copy(order="C")
    count = ordered.shape[-1]
    if count == 0:
        return np.median(values, axis=axis)  # numpy's NaN and its warning
    middle, even = count // 2, count % 2 == 0
    # the last place too, as numpy does: a NaN (sorted last) is there when there is one
    ordered.partition([middle - 1, middle, count - 1] if even else [middle, count - 1])
    # numpy's mean of the middle ones: a sum from 0.0 (which turns a -0.0 to 0.0), halved when there are two
    result = ordered[..., middle] + 0.0
    if even:
        result = (ordered[..., middle - 1] + result) / 2.0
    return np.where(np.isnan(ordered[..., -1]), np.nan, result)[()]


def column_medians(values: np.ndarray) -> np.ndarray:
    """The median of each column over its entries that are not NaN (NaN for a column of NaN only).

    What ``numpy.nanmedian(values, axis=0)`` gives, to the bit, without its warning for a column of
    NaN only: every column in one :func:`median`, those with a NaN (few) again one at a time.

    Parameters
    ----------
    values : numpy.ndarray, shape (n, k)

    Returns
    -------
    numpy.ndarray, shape (k,)

    Examples
    --------
    >>> column_medians(np.array([[1.0, np.nan, np.nan], [2.0, 5.0, np.nan], [4.0, 7.0, np.nan]]))
    array([ 2.,  6., nan])
    """
    if not len(values):
        return np.full(values.shape[1], np.nan)
    medians = median(values, axis=0)  # NaN where a column holds a NaN: those again without theirs
    for column in np.flatnonzero(np.isnan(medians)):
        readings = values[:, column]
        readings = readings[~np.isnan(readings)]
        if readings.size:
            medians[column] = median(readings)
    return medians
