"""The rows of a pose block: which residual row belongs to which reading.

Its own module so that the measurement model (:mod:`~hexcal.model.evaluation`) and the tracker rows
(:mod:`~hexcal.model.trackers`) both use it without importing each other in a circle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import LIMBS, Geometry

__all__ = ["RowLayout"]


@dataclass(frozen=True)
class RowLayout:
    """Which residual row of a pose block belongs to which reading.

    Attributes
    ----------
    names : tuple of str
        ``l1 .. l6``, then sensor names, then tracker components (``mocap.x`` ...).
    kinds : tuple of str
        ``"encoder"``, ``"sensor"``, ``"tracker-position"`` or ``"tracker-orientation"`` per row.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]

    @classmethod
    def of(cls, geometry: Geometry) -> RowLayout:
        names = [f"l{i}" for i in range(1, LIMBS + 1)] + list(geometry.sensor_names)
        kinds = ["encoder"] * LIMBS + ["sensor"] * geometry.sensor_count
        for tracker in geometry.trackers:
            names += [f"{tracker.name}.{a}" for a in "xyz"]
            kinds += ["tracker-position"] * 3
            if tracker.kind == "pose":
                names += [f"{tracker.name}.r{a}" for a in "xyz"]
                kinds += ["tracker-orientation"] * 3
        return cls(names=tuple(names), kinds=tuple(kinds))

    def __len__(self) -> int:
        return len(self.names)

    def rows(self, kind: str) -> np.ndarray:
        """Indices of the rows of one kind."""
        return np.array([k for k, value in enumerate(self.kinds) if value == kind], dtype=int)

    @property
    def length_rows(self) -> np.ndarray:
        """Rows measured in length units (everything but tracker orientations)."""
        return np.array([k for k, value in enumerate(self.kinds) if value != "tracker-orientation"], int)
