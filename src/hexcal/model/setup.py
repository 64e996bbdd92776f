"""What a calibration and an identifiability analysis both work out first: the free set, its layout, the frame fix.

:func:`hexcal.calibrate` and :func:`hexcal.analysis.analyze` take the same ``free``, ``fix``,
``per_session`` and frame-convention arguments. :meth:`ProblemSetup.of` turns them, with the start
geometries of the sessions, into what both need, in one place so that the two cannot drift:

1. the free and fixed items and the free parameters' indices (:func:`~hexcal.geometry.check_free`);
2. the groups that are free as a whole (:meth:`~hexcal.geometry.ParameterLayout.complete_groups`):
   the frame conventions, the mirror image and the per-session copies concern whole groups;
3. the per-session groups (:func:`~hexcal.model.sessions.check_per_session`; with one session nothing
   differs, so none) and the working geometry of the sessions
   (:func:`~hexcal.model.sessions.layout_geometry`), the free indices expanded into its layout;
4. how the frames the readings cannot see are fixed (:meth:`~hexcal.model.frames.FrameFix.of`), and
   the prior equations of the free parameters (:meth:`ProblemSetup.prior`).

The noise model is not part of it: a calibration estimates its sigmas from the readings, an analysis
assumes them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..geometry import Geometry, check_free
from .frames import FrameFix, check_convention
from .priors import Prior, prior_for
from .sessions import SessionGeometry, check_per_session, layout_geometry

__all__ = ["ProblemSetup"]


@dataclass(frozen=True, eq=False)
class ProblemSetup:
    """The free set of a calibration (or its analysis) over one or several sessions, and its frame fix.

    Attributes
    ----------
    start : Geometry
        The first session's start geometry: the layout ``free`` and ``fix`` name parameters of, the
        geometry the frame convention and the tolerances refer to.
    work : Geometry
        The working geometry: a :class:`~hexcal.model.sessions.SessionGeometry` with every later
        session's copies when there are several sessions and per-session groups, else ``start``.
    free, fixed : tuple of str
        The free and the fixed groups and single parameters as asked for (canonical order).
    groups : tuple of str
        The groups free as a whole (no parameter of theirs fixed).
    per_session : tuple of str
        The groups with one value per session (empty with one session).
    free_indices : numpy.ndarray of int, shape (c,)
        Positions in ``work``'s layout of the free parameters (every session's copies included).
    fix : FrameFix
        How the frames the readings cannot see are fixed.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> setup = ProblemSetup.of([example_geometry()], 1, "base,platform", fix="limb1.base.z")
    >>> setup.groups, setup.free_indices.size, setup.fix.base_free
    (('platform',), 35, False)
    """

    start: Geometry
    work: Geometry
    free: tuple[str, ...]
    fixed: tuple[str, ...]
    groups: tuple[str, ...]
    per_session: tuple[str, ...]
    free_indices: np.ndarray
    fix: FrameFix

    @classmethod
    def of(cls, starts: Sequence[Geometry], sessions: int, free, fix=(), *, per_session=(), frame: str = "paper",
           frame_joints=(1, 2, 3)) -> ProblemSetup:
        """Check the arguments shared by :func:`hexcal.calibrate` and :func:`~hexcal.analysis.analyze` and set up.

        Parameters
        ----------
        starts : sequence of Geometry
            One start geometry for every session, or one per session.
        sessions : int
            Number of sessions (data sets).
        free, fix, per_session, frame, frame_joints
            As for :func:`hexcal.calibrate` (UsageError naming the argument when one is bad).
        """
        joints = check_convention(frame, frame_joints)
        starts = list(starts)
        first = starts[0]
        items, fixed, original_indices = check_free(first, free, fix)
        groups = first.layout.complete_groups(original_indices)
        per = check_per_session(per_session, first, groups)
        per = per if sessions > 1 else ()  # one session: nothing differs
        work = layout_geometry(starts, sessions, per)
        free_indices = (work.expanded_indices(original_indices) if isinstance(work, SessionGeometry)
                        else original_indices)
        return cls(start=first, work=work, free=items, fixed=fixed, groups=groups, per_session=per,
                   free_indices=free_indices, fix=FrameFix.of(first, groups, frame, joints, sessions, per))

    @property
    def several_layouts(self) -> bool:
        """Whether ``work`` holds several sessions' copies (a :class:`~hexcal.model.sessions.SessionGeometry`)."""
        return isinstance(self.work, SessionGeometry)

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Names of the free parameters in ``work``'s layout, shape (c,)."""
        return self.work.layout.names_of(self.free_indices)

    def prior(self, prior: Mapping | None = None) -> Prior | None:
        """The prior equations of the free parameters: the start's tolerances, with ``prior``'s beside or over them.

        None when no free parameter has a tolerance (:func:`~hexcal.model.priors.prior_for`).
        """
        return prior_for(self.start, self.free_indices, prior, work=self.work)
