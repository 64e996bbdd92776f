"""How well a calibrated geometry predicts data it was not fitted to (``hexcal validate``).

Two routes, each compared with what was measured:

* **from the encoders**: the pose that forward kinematics gives from the encoder readings, then the
  distance-sensor and tracker readings predicted there (per sensor and tracker component);
* **from a pose tracker**: the platform pose the tracker measured, ``F * M * T^{-1}`` (tracker frame
  ``F`` in the base frame, measured tool pose ``M`` in the tracker frame, tool ``T`` in the platform
  frame), then the limb lengths predicted there, ``|h + R m_i - f_i|``, against the measured ones,
  ``o_i + scale_i l_i`` (per limb).

On a second day the instrument has usually been set up again while the robot did not change:
``register=True`` first fits only the tracker frames to the data (a rigid fit of the tracked points to
their FK positions, then a maximum-likelihood fit of the frames with the poses as unknowns), and the
zeros of the displacement sensors (a dial gauge or LVDT set up again reads from another zero), nothing
else.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from .calibration import CalibrationResult, calibrate
from .errors import UsageError
from .geometry import Geometry, Tracker, file_pose
from .kinematics import FKResult, forward_kinematics, leg_lengths
from .measurements import Measurements, require_readings
from .model.evaluation import RowLayout, evaluate
from .model.frames import rigid_fit
from .model.trackers import (
    frame_move,
    moved_frame,
    pose_tracker_readings,
    registered_frame,
    tracker_platform_poses,
)
from .rotation import angles_from_matrix, rotation_matrix
from .units import check_units

logger = logging.getLogger("hexcal")

__all__ = ["ValidationResult", "encoder_poses", "prediction_errors", "register_trackers", "validate"]


def _statistics(values: np.ndarray) -> dict[str, float | int]:
    """rms, largest absolute value and count of the finite ``values``."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"rms": float("nan"), "max": float("nan"), "count": 0}
    return {"rms": float(np.sqrt(np.mean(values**2))), "max": float(np.max(np.abs(values))),
            "count": int(values.size)}


@dataclass(frozen=True, eq=False)
class ValidationResult:
    """Prediction errors of a calibrated geometry on one data set.

    Attributes
    ----------
    geometry : Geometry
        The geometry validated (with the registered tracker frames when ``registration`` is set).
    poses : numpy.ndarray, shape (n, 6)
        Forward kinematics of the encoder readings (NaN where it failed).
    fk_converged : numpy.ndarray of bool, shape (n,)
    readings : dict
        Per distance sensor and tracker component (``bb1``, ``mocap.x`` ... ``mocap.rz``): statistics of
        predicted minus measured at the FK poses, length units (degrees for ``.rx/.ry/.rz``).
    trackers : dict
        Per tracker: ``position`` (distance between predicted and measured points, length units) and,
        for a pose tracker, ``angle_deg`` (angle of the rotation between predicted and measured).
    limbs : dict
        Per pose tracker, per limb ``l1`` .. ``l6`` and ``all``: statistics of the limb length predicted
        at the tracker's measured pose minus the measured limb length, length units.
    registration : CalibrationResult or None
        The fit of the tracker frames, when registered.
    start : Geometry
        The geometry given (before registration).
    """

    geometry: Geometry
    poses: np.ndarray
    fk_converged: np.ndarray
    readings: dict
    trackers: dict
    limbs: dict
    registration: CalibrationResult | None = None
    start: Geometry | None = None
    labels: tuple[str, ...] = field(default_factory=tuple)

    @property
    def prediction_rms(self) -> float:
        """rms of every distance-sensor and tracker-position reading predicted at the FK poses, length units.

        What :func:`hexcal.crossval.prediction_rms` gives for the data (orientations left out), pooled
        from :attr:`readings`; NaN when nothing was predicted.
        """
        layout = RowLayout.of(self.geometry)
        kinds = dict(zip(layout.names, layout.kinds, strict=True))
        parts = [entry for name, entry in self.readings.items()
                 if kinds[name] in ("sensor", "tracker-position") and entry["count"]]
        count = sum(entry["count"] for entry in parts)
        return float(np.sqrt(sum(entry["count"] * entry["rms"] ** 2 for entry in parts) / count)) if count else \
            float("nan")

    def summary(self) -> dict:
        """The ``--json`` object: every statistic above, plus the registration's frames."""
        registration = None
        if self.registration is not None:
            registration = {"converged": self.registration.converged, "message": self.registration.message,
                            "iterations": self.registration.iterations, "frames": {}, "moved": {}}
            for before, after in zip(self.start.trackers, self.geometry.trackers, strict=True):
                registration["frames"][after.name] = file_pose(after.frame)
                shift, turn = frame_move(before.frame, after.frame)
                registration["moved"][after.name] = {"position": shift, "angle_deg": turn}
        return {"units": self.geometry.units, "poses": len(self.poses),
                "fk_failed": int(np.sum(~self.fk_converged)), "registered": self.registration is not None,
                "registration": registration, "readings": self.readings, "trackers": self.trackers,
                "limbs": self.limbs}


def encoder_poses(geometry: Geometry, data: Measurements, initial: np.ndarray | None = None) -> FKResult:
    """Forward kinematics of the encoder readings, in the assembly mode the trackers see.

    Without ``initial``, FK starts from a pose that fits the legs (along the data's sequence). The legs
    alone cannot tell the platform from its mirror image through the base joints' plane (exactly so
    when the base joints and the platform joints each lie in a plane); the trackers can, even set up
    elsewhere, for a reflection is no rigid motion: when a rigid motion maps the tracked points better
    onto the points that the mirror images of the solutions predict than onto those the solutions
    predict, FK is run again from the mirror images. Otherwise, and without trackers or with
    ``initial``, FK runs once.

    Parameters
    ----------
    geometry : Geometry
    data : Measurements
    initial : numpy.ndarray, shape (n, 6), optional
        Start poses.

    Returns
    -------
    FKResult
    """
    fk = forward_kinematics(geometry, data.encoders, initial, sequence=True)
    tracked = [t for t in geometry.trackers if t.name in data.trackers]
    if initial is not None or not tracked:
        return fk
    solved = fk.converged[:, None]
    images = _mirror_images(geometry, np.where(solved, fk.poses, 0.0))

    def misfit(poses: np.ndarray) -> float:
        return sum(_rigid_misfit(t, np.where(solved, poses, np.nan), data.trackers[t.name]) for t in tracked)

    if not misfit(images) < misfit(fk.poses):
        return fk  # the trackers see the solutions, not their mirror images
    mirrored = forward_kinematics(geometry, data.encoders, np.where(solved, images, fk.poses))
    kept = ~mirrored.converged & fk.converged  # a pose only the first start solved
    return FKResult(**{name: np.where(kept[:, None] if name == "poses" else kept, getattr(fk, name),
                                      getattr(mirrored, name))
                       for name in ("poses", "status", "residuals", "iterations")})


def _mirror_images(geometry: Geometry, poses: np.ndarray) -> np.ndarray:
    """The poses reflected through the base joints' plane, the platform through its joints' plane, (n, 6).

    ``R' = M R N``, ``h' = M h + M R d + c`` (:mod:`hexcal.calibration.mirror`) for the best-fit planes:
    every joint keeps its place, so every leg its length when the joints lie in the planes.
    """
    reflections = []
    for joints in (geometry.base_joints, geometry.platform_joints):
        centre = joints.mean(axis=0)
        normal = np.linalg.svd(joints - centre)[2][-1]
        reflections.append((np.eye(3) - 2.0 * np.outer(normal, normal), 2.0 * normal * (normal @ centre)))
    (base, base_shift), (platform, platform_shift) = reflections
    rotation = rotation_matrix(poses[:, 3:])
    position = poses[:, :3] @ base.T + (rotation @ platform_shift) @ base.T + base_shift
    return np.concatenate([position, angles_from_matrix(base @ rotation @ platform)], axis=1)


def _rigid_misfit(tracker: Tracker, poses: np.ndarray, readings: np.ndarray) -> float:
    """Mean squared distance left after the rigid fit of the tracked points onto those ``poses`` predict."""
    present = ~np.isnan(readings[:, :3]).any(axis=1) & ~np.isnan(poses).any(axis=1)
    if present.sum() < 3:
        return 0.0
    points = readings[present, :3]
    predicted = poses[present, :3] + rotation_matrix(poses[present, 3:]) @ tracker.tool[:3]
    rotation, position = rigid_fit(points, predicted)
    return float(np.mean(np.sum((points @ rotation.T + position - predicted) ** 2, axis=1)))


def moved_trackers(geometry: Geometry, data: Measurements, fk: FKResult) -> list[str]:
    """Notes on trackers whose readings a rigid move of their frame fits far better: set up again?

    Each tracker's frame is fitted (Kabsch) to map its readings onto the points the FK poses (n, 6)
    predict; when that lowers the rms distance between predicted and read positions
    :data:`~hexcal.model.trackers.MOVED_TRACKER` times or more (:func:`~hexcal.model.trackers.moved_frame`),
    the data were likely taken with the tracker elsewhere, and the comparison says more about the
    set-up than the calibration (``register`` fits the frame first).
    """
    poses = np.where(fk.converged[:, None], fk.poses, np.nan)
    notes = []
    for tracker in geometry.trackers:
        found = moved_frame(tracker, poses, data.trackers[tracker.name]) if tracker.name in data.trackers else None
        if found is not None:
            frame, before, after = found
            shift, turn = frame_move(tracker.frame, frame)
            notes.append(f"the {tracker.name} readings fit {before / after:.3g} times better with its frame moved "
                         f"{shift:.4g} {geometry.units} and turned {turn:.3g} degrees (position rms {before:.4g} -> "
                         f"{after:.4g} {geometry.units}): was the tracker set up again since the calibration? "
                         "--register (register=True) fits its frame to these data first")
    return notes


def register_trackers(geometry: Geometry, data: Measurements, **sigmas) -> CalibrationResult:
    """Fit only the tracker frames and displacement-sensor zeros of ``geometry`` to ``data`` (set up again).

    A rigid fit of each tracker's readings to the points predicted at the FK poses gives the start;
    :func:`hexcal.calibrate` with ``free="tracker-frames,sensor-zeros"`` (poses as unknowns) refines it.

    Parameters
    ----------
    geometry : Geometry
        The calibrated robot; only its tracker frames and sensor zeros change.
    data : Measurements
    **sigmas
        ``sigma_encoder``, ``sigma_sensor``, ``sigma_tracker`` as for :func:`hexcal.calibrate`.

    Returns
    -------
    CalibrationResult
        ``.geometry`` has the registered frames and zeros.
    """
    free = [group for group in ("tracker-frames", "sensor-zeros") if geometry.layout.indices([group]).size]
    if not free:
        raise UsageError("registration fits the tracker frames and displacement-sensor zeros, but the geometry "
                         "has neither")
    fk = encoder_poses(geometry, data)
    poses = np.where(fk.converged[:, None], fk.poses, np.nan)
    trackers = tuple(dataclasses.replace(t, frame=registered_frame(t, poses, data.trackers[t.name]))
                     if t.name in data.trackers else t for t in geometry.trackers)
    return calibrate(geometry.replace(trackers=trackers), data, free=free, **sigmas)


def prediction_errors(geometry: Geometry, data: Measurements, fk: FKResult | None = None,
                      initial: np.ndarray | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Every reading predicted at the pose forward kinematics gives from the encoders, minus the measured.

    Parameters
    ----------
    geometry : Geometry
    data : Measurements
    fk : FKResult, optional
        Forward kinematics of ``data``'s encoders with ``geometry``, when already computed.
    initial : numpy.ndarray, shape (n, 6), optional
        Start poses for the forward kinematics (default: :func:`encoder_poses`' starts).

    Returns
    -------
    errors : numpy.ndarray, shape (n, m)
        Per row and equation (:class:`~hexcal.model.evaluation.RowLayout` order), length units
        (radians for tracker orientations); NaN where the reading is missing or FK failed (the encoder
        rows are zero: FK fits them).
    kinds : tuple of str
        The kind of each equation (``"encoder"``, ``"sensor"``, ``"tracker-position"`` ...).
    """
    layout = RowLayout.of(geometry)
    fk = encoder_poses(geometry, data, initial) if fk is None else fk
    rows = np.flatnonzero(fk.converged)
    errors = np.full((data.count, len(layout)), np.nan)
    evaluation = evaluate(geometry, fk.poses[rows], data.subset(rows), jacobians=False)
    errors[rows] = np.where(evaluation.valid, evaluation.residuals, np.nan)
    return errors, layout.kinds


def _reading_statistics(geometry: Geometry, data: Measurements, fk: FKResult):
    """Per sensor and tracker row, and per tracker, the errors of the readings predicted at the FK poses."""
    layout = RowLayout.of(geometry)
    errors, _ = prediction_errors(geometry, data, fk)
    readings = {}
    for k, (name, kind) in enumerate(zip(layout.names, layout.kinds, strict=True)):
        if kind == "encoder":
            continue
        readings[name] = _statistics(np.degrees(errors[:, k]) if kind == "tracker-orientation" else errors[:, k])
    trackers = {}
    for tracker in geometry.trackers:
        first = layout.names.index(f"{tracker.name}.x")
        entry = {"position": _statistics(np.linalg.norm(errors[:, first:first + 3], axis=1))}
        if tracker.kind == "pose":
            entry["angle_deg"] = _statistics(np.degrees(np.linalg.norm(errors[:, first + 3:first + 6], axis=1)))
        trackers[tracker.name] = entry
    return readings, trackers


def _limb_statistics(geometry: Geometry, data: Measurements) -> dict:
    """Per pose tracker: limb lengths predicted at the measured poses minus the measured ones."""
    measured_lengths = geometry.offsets + geometry.encoder_scale * data.encoders
    limbs = {}
    for tracker, readings in pose_tracker_readings(geometry, data):
        poses = tracker_platform_poses(tracker, readings)
        present = ~np.isnan(poses).any(axis=1)
        errors = np.full(measured_lengths.shape, np.nan)
        errors[present] = leg_lengths(geometry, poses[present]) - measured_lengths[present]
        entry = {f"l{i + 1}": _statistics(errors[:, i]) for i in range(errors.shape[1])}
        entry["all"] = _statistics(errors)
        limbs[tracker.name] = entry
    return limbs


def validate(geometry: Geometry, data: Measurements, register: bool = False, *,
             sigma_encoder: float | str | None = None, sigma_sensor: float | str | None = None,
             sigma_tracker: tuple[float, float] | str | None = None) -> ValidationResult:
    """Check a calibrated geometry on data it was not fitted to.

    Parameters
    ----------
    geometry : Geometry
        The calibrated geometry.
    data : Measurements
        Held-out readings (columns matching ``geometry``).
    register : bool
        First fit the tracker frames and sensor zeros (only them) to ``data``, see :func:`register_trackers`.
    sigma_encoder, sigma_sensor, sigma_tracker
        Noise for the registration fit, as for :func:`hexcal.calibrate`: a number (a tracker's
        ``(position, orientation)``), ``"auto"`` (estimated from ``data``) or None (the geometry's
        stated sigma, else estimated).

    Returns
    -------
    ValidationResult

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import random_poses, simulate
    >>> g = example_geometry()
    >>> result = validate(g, simulate(g, random_poses(g, 10, rng=1), noise_sensor=0.001, rng=1))
    >>> result.readings["bb1"]["count"], result.readings["bb1"]["rms"] < 0.01
    (10, True)
    """
    data.check_matches(geometry)
    require_readings(data)  # nothing to compare with
    check_units(geometry, data)
    registration = None
    start = geometry
    if register:
        registration = register_trackers(geometry, data, sigma_encoder=sigma_encoder, sigma_sensor=sigma_sensor,
                                         sigma_tracker=sigma_tracker)
        geometry = registration.geometry
    fk = encoder_poses(geometry, data)
    if not register:
        for note in moved_trackers(geometry, data, fk):
            logger.warning(note)
    readings, trackers = _reading_statistics(geometry, data, fk)
    return ValidationResult(geometry=geometry, poses=np.where(fk.converged[:, None], fk.poses, np.nan),
                            fk_converged=fk.converged, readings=readings, trackers=trackers,
                            limbs=_limb_statistics(geometry, data), registration=registration, start=start,
                            labels=data.labels)
