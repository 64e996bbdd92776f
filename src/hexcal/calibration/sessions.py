"""Results of several sessions: the solvers' working result expressed per session.

The measurement model runs a calibration of several sessions as an ordinary one over a
:class:`~hexcal.model.sessions.SessionGeometry` (see :mod:`hexcal.model.sessions`). Here are what the
solvers add: each session's first pose estimates (:func:`session_initial_poses`) and :func:`merge`, which
folds the working result back: ``geometry`` is the first session's, ``session_geometries`` every
session's, the parameter names and covariance those of the expanded layout, and the summary lists every
layout's residuals and per-session parameters.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from ..geometry import SESSION_SEPARATOR, Geometry, file_pose, pack
from ..kinematics import FKResult, fitted_start, forward_kinematics
from ..measurements import Measurements
from ..model.sessions import SessionGeometry, session_rows, session_slices
from ..model.trackers import frame_move, moved_frame
from .ml import INITIAL_POSE_TOLERANCE, initial_poses
from .result import CalibrationResult, residual_statistics

__all__ = ["SessionCalibrationResult", "merge", "registered_session_starts", "session_initial_poses"]

logger = logging.getLogger("hexcal")


def registered_session_starts(starts: list[Geometry], sessions: list[Measurements]) -> list[Geometry]:
    """Each session's start with its tracker frames fitted to its readings where they are clearly elsewhere.

    With a frame per session (``per_session=("tracker-frames",)``: the tracker set up again between
    sessions), every session starts from the one start frame, which can be hundreds of mm and tens of
    degrees from where the tracker stood; the fit then ends in a wrong minimum or runs out of
    iterations. So each tracker's frame is fitted (Kabsch) to map its readings onto the points forward
    kinematics of the encoders at the start geometry puts them at (started from the legs alone, on the
    physical side: :func:`~hexcal.kinematics.fitted_start`), and taken when it fits the positions far
    better (:func:`~hexcal.model.trackers.moved_frame`); a frame about right is kept as given.

    Parameters
    ----------
    starts : list of Geometry
        One start per session.
    sessions : list of Measurements

    Returns
    -------
    list of Geometry
    """
    registered = []
    for number, (start, data) in enumerate(zip(starts, sessions, strict=True), start=1):
        trackers = [t for t in start.trackers if t.name in data.trackers]
        if not trackers:
            registered.append(start)
            continue
        # from the legs alone: FK started from the tracker's readings would take the frame it registers
        fk = forward_kinematics(start, data.encoders, fitted_start(start, data.encoders), sequence=True,
                                tolerance=INITIAL_POSE_TOLERANCE * start.size)
        poses = np.where(fk.converged[:, None], fk.poses, np.nan)
        moved = {}
        for tracker in trackers:
            found = moved_frame(tracker, poses, data.trackers[tracker.name])
            if found is not None:
                frame, before, after = found
                moved[tracker.name] = frame
                shift, turn = frame_move(tracker.frame, frame)
                logger.info(f"session {number}: the {tracker.name} frame starts where its readings put it, "
                            f"{shift:.4g} {start.units} and {turn:.3g} degrees from the start geometry's "
                            f"(position rms {before:.4g} -> {after:.4g} {start.units})")
        registered.append(start.replace(trackers=tuple(
            dataclasses.replace(t, frame=moved[t.name]) if t.name in moved else t for t in start.trackers)))
    return registered


def session_initial_poses(geometry: SessionGeometry, data: Measurements, session: np.ndarray
                          ) -> tuple[np.ndarray, FKResult]:
    """:func:`~hexcal.calibration.ml.initial_poses` with every session's own geometry."""
    rows = session_slices(session, geometry.count)
    parts = [initial_poses(geometry.session_geometry(k), session_rows(data, r)) for k, r in enumerate(rows)]
    poses = np.zeros((data.count, 6))
    fields = {name: np.zeros(data.count, dtype=getattr(parts[0][1], name).dtype)
              for name in ("status", "residuals", "iterations")}
    fk_poses = np.zeros((data.count, 6))
    for r, (part_poses, fk) in zip(rows, parts, strict=True):
        poses[r], fk_poses[r] = part_poses, fk.poses
        for name, values in fields.items():
            values[r] = getattr(fk, name)
    return poses, FKResult(poses=fk_poses, **fields)


@dataclass(frozen=True, eq=False)
class SessionCalibrationResult(CalibrationResult):
    """A :class:`CalibrationResult` of several sessions with per-session groups.

    Attributes
    ----------
    session_geometries : tuple of Geometry
        The calibrated geometry of each session, in order (``geometry`` is the first of them).
    expanded : SessionGeometry
        The working geometry, in which ``parameter_names`` and ``covariance`` are expressed.
    session : numpy.ndarray of int, shape (n,)
        0-based session of each row of ``poses`` and ``residuals``.
    """

    session_geometries: tuple[Geometry, ...] = ()
    expanded: SessionGeometry | None = None
    session: np.ndarray | None = None

    @property
    def parameters(self) -> np.ndarray:
        """The calibrated values of the free parameters (``parameter_names`` order)."""
        layout = self.expanded.layout
        return pack(self.expanded)[[layout.index(n) for n in self.parameter_names]]

    def layout_summaries(self, sources=None) -> list[dict]:
        """Per session: its poses, residual statistics and per-session parameters with their std."""
        std = self.std_by_name()
        values = dict(zip(self.parameter_names, self.parameters, strict=True))
        per_session = self.expanded.per_session
        first = self.expanded.one_session_layout
        names = first.names_of(first.indices(per_session))
        layouts = []
        for k, rows in enumerate(session_slices(self.session, len(self.session_geometries))):
            suffix = "" if k == 0 else f"{SESSION_SEPARATOR}{k + 1}"
            own = [n + suffix for n in names if n + suffix in values]
            layouts.append({
                "session": k + 1,
                "source": None if sources is None else sources[k],
                "poses": len(self.residuals[rows]),
                **residual_statistics(self.residuals[rows], self.row_names, self.row_kinds),
                "parameters": self.expanded.layout.file_values(own, [values[n] for n in own]),
                "std": {n: std[n] for n in own},
            })
        return layouts


def merge(result: CalibrationResult, expanded_start: SessionGeometry, session: np.ndarray,
          sources=None) -> SessionCalibrationResult:
    """``result`` of the working problem expressed per session (see the module docstring).

    ``start`` stays the working start (its layout names every session's parameters); ``sources``
    names each session's data in the summary's ``layouts``.
    """
    geometries = result.geometry.split()
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(CalibrationResult)}
    fields.update(geometry=geometries[0], start=expanded_start)
    merged = SessionCalibrationResult(**fields, session_geometries=geometries, expanded=result.geometry,
                                      session=np.asarray(session, dtype=int))
    extra = dict(result.extra, per_session=list(expanded_start.per_session), sessions=len(geometries),
                 layouts=merged.layout_summaries(sources))
    if expanded_start.trackers:
        extra["session_frames"] = {t.name: [file_pose(g.trackers[i].frame) for g in geometries]
                                   for i, t in enumerate(expanded_start.trackers)}
    return dataclasses.replace(merged, extra=extra)
