"""The example geometries packaged with hexcal: the Free-Hex of the paper, as built and as first estimated.

The files are ``hexcal/data/freehex_reference.toml`` (Table 1) and ``freehex_start.toml`` (Table 2);
copies sit in the repository's ``examples/`` folder beside data simulated with them.
"""

from __future__ import annotations

from importlib import resources

from .errors import UsageError
from .geometry import Geometry
from .io import load_geometry

__all__ = ["EXAMPLES", "example_geometry"]

#: The packaged example geometries: name -> file in ``hexcal/data``.
EXAMPLES = {"reference": "freehex_reference.toml", "start": "freehex_start.toml"}


def example_geometry(which: str = "reference") -> Geometry:
    """The Free-Hex hexapod of the paper, as packaged with hexcal.

    Parameters
    ----------
    which : {"reference", "start"}
        ``"reference"``: the paper's Table 1 (the robot as built); ``"start"``: its Table 2 (the
        rough initial estimate that calibration starts from). Lengths in mm.

    Returns
    -------
    Geometry

    Examples
    --------
    >>> example_geometry().sensor_names
    ('bb1', 'bb2', 'bb3')
    >>> example_geometry("start").units
    'mm'
    """
    try:
        filename = EXAMPLES[which]
    except KeyError:
        raise UsageError(f"example geometry: expected one of {', '.join(EXAMPLES)}, got {which!r}") from None
    with resources.as_file(resources.files("hexcal") / "data" / filename) as path:
        return load_geometry(path)
