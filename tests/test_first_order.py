"""The first-order start: the measured influence of the legs on the sensors, and the start it gives."""

import logging

import numpy as np
import pytest

from hexcal.calibration import calibrate, initial_poses
from hexcal.calibration.first_order import (
    PLANAR,
    _influence_fit,
    _reference_row,
    first_order_start,
    measured_influence,
    response_mismatch,
)
from hexcal.geometry import Tracker, pack
from hexcal.kinematics import forward_kinematics, sensor_distances
from hexcal.measurements import Measurements
from hexcal.simulation import perturb

FREE = "base,platform"


@pytest.fixture(scope="module")
def freehex_data(freehex, freehex_paper_data):
    return freehex, freehex_paper_data


def test_measured_influence_matches_forward_kinematics(freehex_data):
    # independent route: lengthen one leg by a micrometre at the zero pose, solve FK, read the sensors
    truth, data = freehex_data
    influence, amplitude = measured_influence(truth, data, reference=0)
    step = 1e-3
    expected = np.empty((6, truth.sensor_count))
    for limb in range(6):
        encoders = data.encoders[0].copy()
        encoders[limb] += step
        pose = forward_kinematics(truth, encoders[None, :]).poses[0]
        expected[limb] = (sensor_distances(truth, pose) - data.sensors[0]) / step
    assert amplitude > 1.0
    # the fit sees motions of up to 10 mm, so third-order terms bias it by a few per cent; a transposed
    # or sign-flipped influence would be off by the size of the entries
    np.testing.assert_allclose(influence, expected, rtol=0, atol=2e-2 * np.max(np.abs(expected)))


def test_the_far_start_checks_joint_fit_is_the_per_sensor_fit(freehex_data, freehex_start):
    # independent route: the per-sensor solves of measured_influence; with a missing reading the check
    # falls back to them (equal to the bit), without one it solves for all sensors at once (to rounding)
    _, data = freehex_data
    reference = _reference_row(data)
    separate = measured_influence(freehex_start, data, reference)
    joint = _influence_fit(freehex_start, data, reference, jointly=True)
    np.testing.assert_allclose(joint[0], separate[0], rtol=0, atol=1e-10 * np.max(np.abs(separate[0])))
    assert joint[1] == separate[1]
    sensors = data.sensors.copy()
    sensors[reference + 1, 1] = np.nan
    gappy = Measurements(encoders=data.encoders, sensors=sensors)
    np.testing.assert_array_equal(_influence_fit(freehex_start, gappy, reference, jointly=True)[0],
                                  measured_influence(freehex_start, gappy, reference)[0])
    assert 0.5 < response_mismatch(freehex_start, data, initial_poses(freehex_start, data)[0]) < 1.2


def test_the_truth_barely_moves(freehex_data):
    # the truth meets the first-order equations up to the curvature the influence fit leaves; a wrong
    # model of the influence (transposed, a sign) would move it by tens of millimetres
    truth, data = freehex_data
    moved = first_order_start(truth, data, truth.layout.indices(FREE.split(",")))
    assert np.max(np.abs(pack(moved) - pack(truth))) < 5.0


def test_the_fit_runs_scipys_blas_on_one_thread(freehex_data, monkeypatch):
    # scipy's BLAS is loaded after calibrate limits the loaded libraries: the first-order fit limits it
    import scipy.optimize
    from threadpoolctl import threadpool_info

    solve = scipy.optimize.least_squares
    threads = []

    def watched(*args, **kwargs):
        threads.extend(pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas")
        return solve(*args, **kwargs)

    monkeypatch.setattr(scipy.optimize, "least_squares", watched)
    truth, data = freehex_data
    first_order_start(truth, data, truth.layout.indices(FREE.split(",")))
    assert threads and set(threads) == {1}, threads


def test_a_far_start_is_moved_towards_the_truth(freehex_data):
    truth, data = freehex_data
    rng = np.random.default_rng(11)
    free = truth.layout.indices(FREE.split(","))
    for _ in range(3):
        start = perturb(truth, FREE, 200.0, rng)
        moved = first_order_start(start, data, free)
        errors = [np.sqrt(np.mean((pack(g) - pack(truth)) ** 2)) for g in (start, moved)]
        assert errors[1] < 0.85 * errors[0], errors


def test_ml_restarts_from_the_first_order_start(freehex_data, caplog):
    # a start 200 mm off whose own fit ends in a wrong minimum (chi2/dof in the thousands): it is seen
    # to be far off (its forward kinematics fails on every pose), so the first-order start goes first
    truth, data = freehex_data
    rng = np.random.default_rng(2024)
    start = [perturb(truth, FREE, 200.0, rng) for _ in range(2)][1]
    with caplog.at_level(logging.INFO, logger="hexcal"):
        result = calibrate(start, data, free=FREE)
    assert "the start is far off, the first-order start goes first" in caplog.text
    assert result.converged, result.message
    assert "matched to the readings to first order" in result.message
    assert np.max(np.abs(pack(result.geometry) - pack(truth))) < 1e-6


def test_no_first_order_start_with_trackers_or_without_distance_sensors(freehex_data):
    truth, data = freehex_data
    free = truth.layout.indices(["base"])
    tracked = truth.replace(trackers=(Tracker("lt", "point", np.zeros(6), np.zeros(3)),))
    assert first_order_start(tracked, data, free) is None
    tracker_only = tracked.without_sensors()
    assert first_order_start(tracker_only, Measurements(encoders=data.encoders, sensors=np.zeros((data.count, 0))),
                             free) is None


@pytest.mark.parametrize("jitter", [0.0, 1e-12, -1e-12])
def test_coincident_limbs_are_moved_apart_whatever_the_last_digits(freehex_data, freehex_start, jitter):
    # limbs 1 and 2 on one line: the first-order equations are symmetric in them; whether the fit
    # separated them was left to rounding (the data's last digits)
    truth, data = freehex_data
    base, platform = freehex_start.base_joints.copy(), freehex_start.platform_joints.copy()
    base[1], platform[1] = base[0], platform[0]
    start = freehex_start.replace(base_joints=base, platform_joints=platform)
    shaken = Measurements(encoders=data.encoders + jitter, sensors=data.sensors)
    moved = first_order_start(start, shaken, truth.layout.indices(FREE.split(",")))
    for points, true_points in ((moved.base_joints, truth.base_joints),
                                (moved.platform_joints, truth.platform_joints)):
        separation = np.linalg.norm(points[1] - points[0])
        assert separation > 0.1 * np.linalg.norm(true_points[1] - true_points[0])
    assert forward_kinematics(moved, shaken.encoders).all_converged


def plane_offsets(points):
    """Largest distance of the points (k, 3) from their best-fit plane: an independent route (lstsq on z)."""
    design = np.column_stack([points[:, :2], np.ones(len(points))])
    coefficients, *_ = np.linalg.lstsq(design, points[:, 2], rcond=None)
    normal = np.array([-coefficients[0], -coefficients[1], 1.0])
    return np.max(np.abs(points[:, 2] - design @ coefficients)) / np.linalg.norm(normal)


def test_the_planar_pull_flattens_the_free_bodies_only(freehex_data):
    # a start 200 mm off has its joints up to ~200 mm out of any plane; the flattened pass brings each
    # free body near a plane and still meets the first-order equations (its mismatch stays small)
    truth, data = freehex_data
    start = perturb(truth, FREE, 200.0, np.random.default_rng(11))
    free = truth.layout.indices(FREE.split(","))
    plain, flat = first_order_start(start, data, free), first_order_start(start, data, free, planar=PLANAR)
    for name in ("base_joints", "platform_joints"):
        assert plane_offsets(getattr(flat, name)) < 0.2 * plane_offsets(getattr(plain, name)), name
    assert response_mismatch(flat, data, initial_poses(flat, data)[0]) < 0.1
    # the platform joints fixed: only the base is pulled to a plane, the platform stays as it is
    base_only = truth.layout.indices(["base"])
    moved = first_order_start(start, data, base_only, planar=PLANAR)
    np.testing.assert_array_equal(moved.platform_joints, start.platform_joints)
    assert plane_offsets(moved.base_joints) < 0.2 * plane_offsets(first_order_start(start, data, base_only).base_joints)
