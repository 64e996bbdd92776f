"""Tracker readings: predictions, residual rows and their analytic Jacobians.

A tracker has a frame ``F = (p_F, R_F)`` in the base frame. At platform pose ``(h, R)``:

* a **point tracker** reads the platform point ``u`` (platform frame) in its own coordinates,
  ``y = R_F^T (h + R u - p_F)``;
* a **pose tracker** reads the pose of a tool frame ``T = (p_T, R_T)`` fixed to the platform:
  position ``y = R_F^T (h + R p_T - p_F)`` and orientation ``R_pred = R_F^T R R_T``, given as a unit
  quaternion (scalar last).

Residuals (predicted minus measured): three position rows ``y - y_meas`` (length units) and, for a
pose tracker, three orientation rows ``phi = log(R_meas^T R_pred)`` (rotation vector, radians): the
rotation that takes the measured body frame onto the predicted one, in body coordinates.

Jacobians. With ``E`` from :func:`hexcal.rotation.angular_velocity_matrix`, a change of the angles of
a rotation ``Q`` is ``dQ = [omega]x Q`` with ``omega = E d(angles)`` (in the frame ``Q`` maps to).
Let ``v = h + R u - p_F``. Then

* position rows:  ``d/dh = R_F^T``,  ``d/d(pose angles) = -R_F^T [R u]x E``,
  ``d/dp_F = -R_F^T``,  ``d/d(frame angles) = R_F^T [v]x E_F``,  ``d/du = R_F^T R``;
* orientation rows: a body-frame change ``dR_pred = R_pred [d theta]x`` moves the residual by
  ``d phi = J_r^{-1}(phi) d theta``, because ``exp(phi) exp(d theta) = exp(phi + J_r^{-1}(phi) d theta)``
  to first order, with the inverse right Jacobian of SO(3) (:func:`hexcal.rotation.inverse_right_jacobian`)

      J_r^{-1}(phi) = I + [phi]x / 2 + (1 / theta^2 - (1 + cos theta) / (2 theta sin theta)) [phi]x^2,

  ``theta = |phi|`` (the coefficient tends to 1/12 as theta -> 0). The body-frame changes are
  ``d theta = R_T^T R^T E d(pose angles)`` (from ``R_F^T [omega]x R R_T = R_pred [R_pred^T R_F^T omega]x``
  and ``R_pred^T R_F^T = R_T^T R^T``), ``d theta = -R_T^T R^T E_F d(frame angles)`` (``R_F^T`` turns
  the other way) and ``d theta = R_T^T E_T d(tool angles)``. Positions do not move the orientation.

A missing reading (NaN) gives zero rows and ``valid`` False.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np

from ..geometry import Geometry, Tracker
from ..measurements import Measurements
from ..rotation import (
    angles_from_matrix,
    angular_velocity_matrix,
    inverse_right_jacobian,
    rotation_matrix,
    skew,
    split_pose,
)
from .frames import rigid_fit
from .rows import RowLayout

__all__ = ["MOVED_TRACKER", "frame_move", "moved_frame", "pose_tracker_readings", "predict_tracker",
           "registered_frame", "tracked_poses", "tracker_platform_poses", "tracker_position_rms", "tracker_readings",
           "tracker_rows"]

#: A tracker whose readings fit this many times better (position rms) once its frame is moved rigidly
#: was set up elsewhere than its frame says (set up again since the calibration, or for another session).
MOVED_TRACKER = 10.0


def predict_tracker(tracker: Tracker, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """What a tracker reads at ``poses``: position in tracker coordinates and (pose tracker) rotation.

    Parameters
    ----------
    tracker : Tracker
    poses : numpy.ndarray, shape (n, 6)
        Platform poses, length units and radians.

    Returns
    -------
    position : numpy.ndarray, shape (n, 3)
        The tool origin (pose tracker) or the point (point tracker) in the tracker's frame.
    rotation : numpy.ndarray, shape (n, 3, 3) or None
        ``R_F^T R R_T``: the tool frame's orientation in the tracker's frame (None for a point tracker).
    """
    position, rotation = split_pose(np.asarray(poses, dtype=float))
    frame_position, frame_rotation = split_pose(tracker.frame)
    point = tracker.tool[:3]
    relative = position + rotation @ point - frame_position
    measured_position = relative @ frame_rotation  # R_F^T v, row vectors
    if tracker.kind == "point":
        return measured_position, None
    return measured_position, frame_rotation.T @ rotation @ rotation_matrix(tracker.tool[3:])


def registered_frame(tracker: Tracker, poses: np.ndarray, readings: np.ndarray) -> np.ndarray:
    """The frame that best maps the tracked points onto the points ``poses`` put them at (Kabsch).

    Parameters
    ----------
    tracker : Tracker
    poses : numpy.ndarray, shape (n, 6)
        Platform poses in the base frame (NaN rows are left out), e.g. forward kinematics of the encoders.
    readings : numpy.ndarray, shape (n, 3) or (n, 7)
        The tracker's readings (only the positions are used).

    Returns
    -------
    numpy.ndarray, shape (6,)
        ``x, y, z`` (length units) and angles (radians) of the frame in the base frame; the tracker's
        own frame when fewer than three readings, or readings all on one line, leave it undetermined.
    """
    present = ~np.isnan(readings).any(axis=1) & ~np.isnan(poses).any(axis=1)
    points = readings[present, :3]
    if len(points) < 3 or np.linalg.matrix_rank(points - points.mean(axis=0), tol=1e-9 * np.abs(points).max()) < 2:
        return tracker.frame
    rotation = rotation_matrix(poses[present, 3:])
    base_points = poses[present, :3] + rotation @ tracker.tool[:3]
    frame_rotation, frame_position = rigid_fit(points, base_points)
    return np.concatenate([frame_position, angles_from_matrix(frame_rotation)])


def frame_move(old: np.ndarray, new: np.ndarray) -> tuple[float, float]:
    """How far frame ``new`` (6,) lies from frame ``old`` (6,): shift (length units) and turn (degrees)."""
    relative = rotation_matrix(old[3:]).T @ rotation_matrix(new[3:])
    # the rotation angle from sin and cos alike: arccos of the trace alone loses small angles to rounding
    sine = 0.5 * np.linalg.norm(relative - relative.T) / np.sqrt(2.0)
    turn = np.degrees(np.arctan2(sine, (np.trace(relative) - 1.0) / 2.0))
    return float(np.linalg.norm(new[:3] - old[:3])), float(turn)


def tracker_position_rms(tracker: Tracker, poses: np.ndarray, readings: np.ndarray) -> float:
    """Rms distance (length units) between the positions a tracker read and those it would at ``poses``.

    Rows where a reading or a pose is NaN are left out; NaN when none is left.
    """
    predicted, _ = predict_tracker(tracker, poses)
    misses = np.sum((predicted - readings[:, :3]) ** 2, axis=1)
    misses = misses[np.isfinite(misses)]
    return float(np.sqrt(np.mean(misses))) if misses.size else float("nan")


def moved_frame(tracker: Tracker, poses: np.ndarray, readings: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """Where a tracker's readings put its frame, when it was clearly set up elsewhere than its frame says.

    The :func:`registered_frame` of the readings, taken when it fits their positions
    :data:`MOVED_TRACKER` times better (:func:`tracker_position_rms`) than the tracker's own frame.

    Parameters
    ----------
    tracker : Tracker
    poses : numpy.ndarray, shape (n, 6)
        Platform poses in the base frame (NaN rows are left out), e.g. forward kinematics of the encoders.
    readings : numpy.ndarray, shape (n, 3) or (n, 7)

    Returns
    -------
    (numpy.ndarray, float, float) or None
        The frame (6,) and the position rms with the tracker's frame and with it (length units); None
        when the tracker stands about where its frame says.
    """
    frame = registered_frame(tracker, poses, readings)
    before = tracker_position_rms(tracker, poses, readings)
    after = tracker_position_rms(dataclasses.replace(tracker, frame=frame), poses, readings)
    return (frame, before, after) if before > MOVED_TRACKER * after else None


def tracker_readings(geometry: Geometry, poses: np.ndarray) -> dict[str, np.ndarray]:
    """Noise-free readings of every tracker at ``poses``, as :attr:`Measurements.trackers` holds them.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)

    Returns
    -------
    dict of str to numpy.ndarray
        ``(n, 7)`` ``x, y, z, qx, qy, qz, qw`` (quaternion scalar last, ``qw >= 0``) per pose tracker,
        ``(n, 3)`` per point tracker.

    Examples
    --------
    >>> from hexcal.geometry import Tracker
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry().replace(trackers=(Tracker("lt", "point", np.zeros(6), [0, 0, 10.0]),))
    >>> tracker_readings(g, np.array([[1.0, 2.0, 3.0, 0, 0, 0]]))["lt"]
    array([[ 1.,  2., 13.]])
    """
    readings = {}
    for tracker in geometry.trackers:
        position, rotation = predict_tracker(tracker, poses)
        if rotation is None:
            readings[tracker.name] = position
            continue
        from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

        quaternion = Rotation.from_matrix(rotation).as_quat()
        quaternion *= np.where(quaternion[:, 3:] < 0, -1.0, 1.0)
        readings[tracker.name] = np.concatenate([position, quaternion], axis=1)
    return readings


def tracker_platform_poses(tracker: Tracker, readings) -> np.ndarray:
    """The platform poses one pose tracker read, through its frame and tool.

    Inverts :func:`predict_tracker`: ``R = R_F R_meas R_T^T``, ``h = R_F y + p_F - R p_T``.

    Parameters
    ----------
    tracker : Tracker
        A pose tracker.
    readings : array_like, shape (n, 7)
        ``x, y, z, qx, qy, qz, qw`` in the tracker's frame (length units, unit quaternion scalar last);
        a row with a NaN is missing.

    Returns
    -------
    numpy.ndarray, shape (n, 6)
        Platform poses in the base frame (length units, radians); NaN rows where the reading is missing.

    Examples
    --------
    >>> t = Tracker("mocap", "pose", np.zeros(6), [0, 0, 10.0, 0, 0, 0])
    >>> tracker_platform_poses(t, np.array([[1.0, 2.0, 13.0, 0, 0, 0, 1.0]]))
    array([[1., 2., 3., 0., 0., 0.]])
    """
    readings = np.asarray(readings, dtype=float)
    poses = np.full((len(readings), 6), np.nan)
    rows = np.flatnonzero(np.all(np.isfinite(readings), axis=1))
    if rows.size:
        from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

        frame_position, frame_rotation = split_pose(tracker.frame)
        rotation = frame_rotation @ Rotation.from_quat(readings[rows, 3:]).as_matrix() @ rotation_matrix(
            tracker.tool[3:]).T
        position = readings[rows, :3] @ frame_rotation.T + frame_position - rotation @ tracker.tool[:3]
        poses[rows] = np.concatenate([position, angles_from_matrix(rotation)], axis=1)
    return poses


def pose_tracker_readings(geometry: Geometry, data: Measurements) -> Iterator[tuple[Tracker, np.ndarray]]:
    """Each pose tracker of ``geometry`` that ``data`` has readings of, in order, with them: (tracker, (n, 7))."""
    for tracker in geometry.trackers:
        readings = data.trackers.get(tracker.name)
        if tracker.kind == "pose" and readings is not None:
            yield tracker, readings


def tracked_poses(geometry: Geometry, data: Measurements) -> np.ndarray:
    """The platform poses the pose trackers read (:func:`tracker_platform_poses`), one per row.

    A row takes the first pose tracker with a complete reading there.

    Returns
    -------
    numpy.ndarray, shape (n, 6)
        Length units and radians; NaN rows where no pose tracker read.
    """
    poses = np.full((data.count, 6), np.nan)
    for tracker, readings in pose_tracker_readings(geometry, data):
        rows = np.flatnonzero(np.isnan(poses[:, 0]))
        if rows.size == 0:
            break
        poses[rows] = tracker_platform_poses(tracker, readings[rows])
    return poses


def _orientation_error(predicted: np.ndarray, measured: np.ndarray, present: np.ndarray) -> np.ndarray:
    """``log(R_meas^T R_pred)`` per row (n, 3), zero where the reading is missing."""
    from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

    error = np.zeros((len(predicted), 3))
    if np.any(present):
        measured_rotation = Rotation.from_quat(measured[present])
        error[present] = (measured_rotation.inv() * Rotation.from_matrix(predicted[present])).as_rotvec()
    return error


def tracker_rows(geometry: Geometry, poses: np.ndarray, data: Measurements, layout: RowLayout,
                 want_parameters: bool, jacobians: bool, residuals: np.ndarray, valid: np.ndarray,
                 pose_jacobian: np.ndarray | None, parameter_entries: list) -> None:
    """Fill the tracker rows of :func:`hexcal.model.evaluation.evaluate`'s arrays, in place.

    Parameters
    ----------
    geometry : Geometry
    poses : numpy.ndarray, shape (n, 6)
    data : Measurements
        Tracker readings in ``data.trackers`` (a tracker without readings has all rows missing).
    layout : RowLayout
        Where each tracker's rows are (``name.x`` ... ``name.rz``).
    want_parameters : bool
        Append the parameter-Jacobian entries to ``parameter_entries``.
    jacobians : bool
        Fill ``pose_jacobian`` (and the parameter entries when ``want_parameters``).
    residuals, valid : numpy.ndarray, shape (n, m)
    pose_jacobian : numpy.ndarray, shape (n, m, 6), or None
    parameter_entries : list
        Receives ``(rows (k,), full-layout indices (k,), values (n, k))`` per tracker block.
    """
    poses = np.asarray(poses, dtype=float)
    count = len(poses)
    full = geometry.layout
    rotation = rotation_matrix(poses[:, 3:])
    rates = angular_velocity_matrix(poses[:, 3:])
    for tracker in geometry.trackers:
        width = 7 if tracker.kind == "pose" else 3
        measured = data.trackers.get(tracker.name, np.full((count, width), np.nan))
        present = ~np.isnan(measured).any(axis=1)
        first = layout.names.index(f"{tracker.name}.x")
        rows = np.arange(first, first + tracker.readings_per_pose)
        predicted_position, predicted_rotation = predict_tracker(tracker, poses)
        error = predicted_position - np.where(present[:, None], measured[:, :3], 0.0)
        if tracker.kind == "pose":
            error = np.concatenate([error, _orientation_error(predicted_rotation, measured[:, 3:], present)], axis=1)
        residuals[:, rows] = np.where(present[:, None], error, 0.0)
        valid[:, rows] = present[:, None]
        if not jacobians:
            continue
        pose_block, frame_block, tool_block = _position_blocks(tracker, poses[:, :3], rotation, rates)
        if tracker.kind == "pose":
            blocks = _orientation_blocks(tracker, error[:, 3:], rotation, rates)
            pose_block, frame_block, tool_block = (np.concatenate(pair, axis=1) for pair in zip(
                (pose_block, frame_block, tool_block), blocks, strict=True))
        mask = present[:, None, None]
        pose_jacobian[:, rows] = np.where(mask, pose_block, 0.0)
        if not want_parameters:
            continue
        frame_start = full.index(f"{tracker.name}.frame.x")
        tool_start = full.index(f"{tracker.name}.{'tool' if tracker.kind == 'pose' else 'point'}.x")
        for first_parameter, block in ((frame_start, frame_block), (tool_start, tool_block)):
            size = block.shape[2]
            parameter_entries.append((np.repeat(rows, size), np.tile(first_parameter + np.arange(size), len(rows)),
                                      np.where(mask, block, 0.0).reshape(count, len(rows) * size)))


def _position_blocks(tracker: Tracker, positions: np.ndarray, rotation: np.ndarray, rates: np.ndarray):
    """Derivatives of the position rows (n, 3, .) by pose (6), frame (6) and tool or point (6 or 3)."""
    count = len(positions)
    frame_position, frame_rotation = split_pose(tracker.frame)
    rotated_point = rotation @ tracker.tool[:3]                      # R u, (n, 3)
    relative = positions + rotated_point - frame_position           # v, (n, 3)
    pose_block = np.zeros((count, 3, 6))
    pose_block[:, :, :3] = frame_rotation.T
    pose_block[:, :, 3:] = -frame_rotation.T @ skew(rotated_point) @ rates
    frame_block = np.zeros((count, 3, 6))
    frame_block[:, :, :3] = -frame_rotation.T
    frame_block[:, :, 3:] = frame_rotation.T @ skew(relative) @ angular_velocity_matrix(tracker.frame[3:])
    tool_block = np.zeros((count, 3, tracker.tool.size))
    tool_block[:, :, :3] = frame_rotation.T @ rotation
    return pose_block, frame_block, tool_block


def _orientation_blocks(tracker: Tracker, phi: np.ndarray, rotation: np.ndarray, rates: np.ndarray):
    """Derivatives of a pose tracker's orientation rows (n, 3, 6) by pose, frame and tool."""
    count = len(phi)
    tool_rotation = rotation_matrix(tracker.tool[3:])
    inverse = inverse_right_jacobian(phi)
    body = inverse @ tool_rotation.T @ np.swapaxes(rotation, 1, 2)  # J_r^{-1} R_T^T R^T
    blocks = np.zeros((3, count, 3, 6))
    blocks[0, :, :, 3:] = body @ rates
    blocks[1, :, :, 3:] = -body @ angular_velocity_matrix(tracker.frame[3:])
    blocks[2, :, :, 3:] = inverse @ tool_rotation.T @ angular_velocity_matrix(tracker.tool[3:])
    return blocks[0], blocks[1], blocks[2]
