"""Exceptions raised by hexcal.

Every error the library raises on purpose derives from :class:`HexcalError`; the command line turns
each into one line on stderr and exit status 2.
"""


class HexcalError(Exception):
    """Base class of every error hexcal raises on purpose."""


class GeometryError(HexcalError, ValueError):
    """A geometry (in memory or in a file) is malformed: wrong shape, non-finite value, bad key."""


class DataError(HexcalError, ValueError):
    """A measurement set (in memory or in a file) is malformed or does not match its geometry."""


class UsageError(HexcalError, ValueError):
    """An argument of a library call or of the command line is invalid."""
