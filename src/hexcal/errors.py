"""Exceptions raised by hexcal.

Every error the library raises on purpose derives from :class:`HexcalError`; the command line turns
each into one line on stderr and exit status 2.
"""

from __future__ import annotations

from dataclasses import dataclass


class HexcalError(Exception):
    """Base class of every error hexcal raises on purpose."""


@dataclass(frozen=True)
class GeometryPlace:
    """Where in a geometry file's structure a :class:`GeometryError` lies, so a reader can find its line.

    Attributes
    ----------
    table : str or None
        ``"limb"``, ``"sensor"``, ``"encoder"``, ``"tracker"``, ``"tolerance"``; None for the top level.
    index : int or None
        The 1-based position in an array of tables (``[[limb]] 3``); None for a table (``[encoder]``)
        or where ``name`` says which.
    name : str or None
        The ``name`` of the sensor or tracker table at fault, where the position is not known (the
        Geometry and Tracker constructors know instruments by name).
    key : str or None
        The key at fault; None for the table as a whole.
    occurrence : int
        Which of the tables called ``name``: 2 for a name repeated, whose second table is at fault.
    """

    table: str | None = None
    index: int | None = None
    name: str | None = None
    key: str | None = None
    occurrence: int = 1


class GeometryError(HexcalError, ValueError):
    """A geometry (in memory or in a file) is malformed: wrong shape, non-finite value, bad key.

    Parameters
    ----------
    message : str
        What is wrong, naming the table and key.
    place : GeometryPlace, optional
        The table and key it is about, where there is one place (not for "six limbs expected").
    """

    def __init__(self, message: str, place: GeometryPlace | None = None):
        super().__init__(message)
        self.place = place

    def prefixed(self, prefix: str) -> GeometryError:
        """The same error with ``prefix: `` (a file name, a table) in front of its message."""
        return GeometryError(f"{prefix}: {self}", self.place)


class DataError(HexcalError, ValueError):
    """A measurement set (in memory or in a file) is malformed or does not match its geometry."""


class UsageError(HexcalError, ValueError):
    """An argument of a library call or of the command line is invalid."""
