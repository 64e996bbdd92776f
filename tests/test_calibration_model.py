"""The calibration measurement model, the Schur elimination of the poses, and the rank decision.

Each is checked against an independent route: central finite differences of the residuals, the dense
(non-eliminated) normal equations, and matrices built with a known null space.
"""

import numpy as np
import pytest

from conftest import central_differences
from hexcal.geometry import GROUPS, Tracker, pack, unpack
from hexcal.measurements import Measurements
from hexcal.model import evaluation
from hexcal.model.evaluation import ParameterJacobian, RowLayout, column_map, evaluate
from hexcal.model.schur import _inverse_factor, reduce_poses
from hexcal.model.uncertainty import covariance, spectrum
from hexcal.simulation import perturb, random_poses, simulate

GEOMETRY_GROUPS = [g for g in GROUPS if not g.startswith("tracker")]  # base ... targets, incl. offsets, scale


def distorted(geometry, rng):
    """``geometry`` with every point moved up to 5 % of its size and scales off by up to 2 %.

    Every other sensor (the first, third, ...) is made a displacement sensor with a zero of 60 % of
    its length, so the ``sensor-zeros`` columns are checked too.
    """
    moved = perturb(geometry, "base,platform,offsets,sensors,targets", 0.05 * geometry.size, rng)
    kinds = tuple("displacement" if j % 2 == 0 else "distance" for j in range(moved.sensor_count))
    lengths = np.linalg.norm(moved.sensor_platform_points - moved.sensor_base_points, axis=1)
    zeros = np.where(np.array(kinds) == "displacement", 0.6 * lengths, 0.0)
    return perturb(moved.replace(sensor_kinds=kinds, sensor_zeros=zeros), "scale", 0.02, rng)


def readings_with_gaps(geometry, poses, rng, fraction=0.2):
    """Readings of a *different* robot at ``poses`` (so residuals are not zero), some sensors missing."""
    other = perturb(geometry, "base,platform,offsets,sensors,targets", 0.01 * geometry.size, rng)
    data = simulate(other, poses)
    sensors = np.array(data.sensors)
    sensors[rng.random(sensors.shape) < fraction] = np.nan
    return Measurements(encoders=data.encoders, sensors=sensors)


def all_columns(geometry, groups=GEOMETRY_GROUPS):
    indices = geometry.layout.indices(groups)
    return indices, column_map(geometry, indices)


@pytest.fixture(params=["freehex", "large_hexapod"])
def case(request, rng):
    """A perturbed geometry, random poses (up to 15 degrees) and readings with missing sensor cells."""
    geometry = distorted(request.getfixturevalue(request.param), rng)
    poses = random_poses(geometry, 12, rng, angle_range=np.radians(15.0))
    return geometry, poses, readings_with_gaps(geometry, poses, rng)


def test_parameter_jacobian_matches_central_differences(case):
    geometry, poses, data = case
    indices, columns = all_columns(geometry)
    evaluation = evaluate(geometry, poses, data, columns)
    analytic = evaluation.parameter_jacobian
    assert analytic.shape == (len(poses), len(RowLayout.of(geometry)), indices.size)
    steps = np.where(np.array(geometry.layout.groups) == "scale", 1e-6, 1e-4 * geometry.size)
    numeric = central_differences(
        lambda values: evaluate(unpack(geometry, values), poses, data, jacobians=False).residuals,
        pack(geometry), steps, indices)
    groups = np.array(geometry.layout.groups)[indices]
    for group in GEOMETRY_GROUPS:
        block = groups == group
        error = np.max(np.abs(analytic[..., block] - numeric[..., block]))
        assert error < 1e-6 * np.max(np.abs(analytic[..., block])), f"{group}: error {error:.2e}"


def test_pose_jacobian_matches_central_differences(case):
    geometry, poses, data = case
    analytic = evaluate(geometry, poses, data).pose_jacobian
    steps = np.array([1e-4 * geometry.size] * 3 + [1e-5] * 3)
    numeric = central_differences(lambda moved: evaluate(geometry, moved, data, jacobians=False).residuals,
                                  poses, steps)
    scale = np.array([1.0] * 3 + [geometry.size] * 3)  # angular columns in length per radian
    error = np.max(np.abs(analytic - numeric) / scale)
    assert error < 1e-6 * np.max(np.abs(analytic) / scale)


def test_missing_readings_give_zero_rows_and_invalid(case):
    geometry, poses, data = case
    _, columns = all_columns(geometry)
    evaluation = evaluate(geometry, poses, data, columns)
    missing = np.isnan(data.sensors)
    assert missing.any() and (~missing).any()
    sensor_rows = np.arange(6, 6 + geometry.sensor_count)
    np.testing.assert_array_equal(evaluation.valid[:, sensor_rows], ~missing)
    assert evaluation.valid[:, :6].all()
    for array in (evaluation.residuals[..., None], evaluation.pose_jacobian, evaluation.parameter_jacobian):
        assert np.all(array[:, sensor_rows][missing] == 0.0)
        assert np.all(np.isfinite(array))
    # the valid rows are exactly those of the complete data
    complete = Measurements(encoders=data.encoders, sensors=np.where(missing, 1.0, data.sensors))
    full = evaluate(geometry, poses, complete, columns)
    valid = evaluation.valid
    np.testing.assert_array_equal(evaluation.residuals[valid], full.residuals[valid])
    np.testing.assert_array_equal(evaluation.parameter_jacobian[valid], full.parameter_jacobian[valid])


def test_residuals_vanish_at_the_truth(large_hexapod, rng):
    poses = random_poses(large_hexapod, 10, rng)
    residuals = evaluate(large_hexapod, poses, simulate(large_hexapod, poses), jacobians=False).residuals
    assert np.max(np.abs(residuals)) < 1e-9 * large_hexapod.size


def dense_system(pose_jacobian, parameter_jacobian):
    """The full block Jacobian ``[blockdiag(A_1 .. A_n) | P]``, shape (n m, 6 n + c)."""
    count, rows, width = parameter_jacobian.shape
    dense = np.zeros((count * rows, 6 * count + width))
    for k in range(count):
        dense[k * rows:(k + 1) * rows, 6 * k:6 * k + 6] = pose_jacobian[k]
    dense[:, 6 * count:] = parameter_jacobian.reshape(count * rows, width)
    return dense


def test_schur_reduction_matches_dense_normal_equations(large_hexapod, rng):
    geometry = distorted(large_hexapod, rng)
    poses = random_poses(geometry, 10, rng, angle_range=np.radians(10.0))
    data = readings_with_gaps(geometry, poses, rng, fraction=0.1)
    _, columns = all_columns(geometry, "base,platform")
    evaluation = evaluate(geometry, poses, data, columns)
    weights = evaluation.valid / np.array([1e-3] * 6 + [2e-3] * geometry.sensor_count)
    pose_jacobian = evaluation.pose_jacobian * weights[..., None]
    parameter_jacobian = evaluation.parameter_jacobian * weights[..., None]
    residuals = evaluation.residuals * weights
    reduced = reduce_poses(pose_jacobian, parameter_jacobian, residuals)

    dense = dense_system(pose_jacobian, parameter_jacobian)
    assert np.linalg.matrix_rank(dense) == dense.shape[1]  # the test problem is well posed
    normal = dense.T @ dense
    gradient = dense.T @ residuals.ravel()
    full_step = -np.linalg.solve(normal, gradient)
    count, width = len(poses), columns.max() + 1
    parameter_step = np.linalg.solve(reduced.information, -reduced.gradient)

    def relative(a, b):
        return np.max(np.abs(a - b)) / np.max(np.abs(b))

    assert relative(parameter_step, full_step[6 * count:]) < 1e-9
    assert relative(reduced.pose_steps(parameter_step), full_step[:6 * count].reshape(count, 6)) < 1e-9
    # the same system with other residuals on the right (the geodesic acceleration's) solves as the dense one
    other = rng.normal(size=residuals.shape) * (weights > 0)
    swapped = reduced.with_residuals(other)
    other_step = -np.linalg.solve(normal, dense.T @ other.ravel())
    swapped_step = np.linalg.solve(swapped.information, -swapped.gradient)
    assert relative(swapped_step, other_step[6 * count:]) < 1e-9
    assert relative(swapped.pose_steps(swapped_step), other_step[:6 * count].reshape(count, 6)) < 1e-9
    # the information is the Schur complement of the pose block (the inverse of the dense
    # covariance's parameter block)
    qq, qp, pp = normal[:6 * count, :6 * count], normal[:6 * count, 6 * count:], normal[6 * count:, 6 * count:]
    schur = pp - qp.T @ np.linalg.solve(qq, qp)
    assert reduced.information.shape == (width, width)
    assert relative(reduced.information, schur) < 1e-9
    assert relative(np.linalg.inv(reduced.information), np.linalg.inv(normal)[6 * count:, 6 * count:]) < 1e-8


def with_pose_tracker(geometry, rng):
    """``geometry`` with a pose tracker: its frame and tool parameters each touch six rows."""
    frame = np.concatenate([rng.uniform(-200, 200, 3), rng.uniform(-np.pi, np.pi, 3)])
    tool = np.concatenate([rng.uniform(-100, 100, 3), rng.uniform(-np.pi, np.pi, 3)])
    return geometry.replace(trackers=(Tracker("mocap", "pose", frame, tool),))


@pytest.mark.parametrize("groups", ["base,platform", "base,platform,offsets,scale,sensors,targets", "targets",
                                    "base,tracker-frames,tracker-tools"])
def test_parameter_entries_products_match_the_dense_array(case, rng, groups):
    """Every product of the entry form against the same product of the dense (n, m, c) array."""
    geometry, poses, data = case
    if "tracker" in groups:  # columns shared by several rows: the entries are summed into them
        geometry = with_pose_tracker(geometry, rng)
        data = simulate(geometry, poses)
    indices, columns = all_columns(geometry, groups)
    entries = evaluate(geometry, poses, data, columns).parameters
    dense = entries.dense()
    count, height, width = dense.shape
    assert width == indices.size and len(entries.rows) < height * width  # the entry form is smaller
    weights = rng.uniform(0.5, 2.0, size=(count, height))
    weighted = entries.scaled(weights)
    dense_weighted = dense * weights[..., None]
    step, residuals = rng.normal(size=width), rng.normal(size=(count, height))
    matrices = rng.normal(size=(count, 6, height))

    def close(a, b):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.max(np.abs(b)))

    close(weighted.dense(), dense_weighted)
    close(weighted.apply(step), dense_weighted @ step)
    close(weighted.normal(), np.einsum("nmi,nmj->ij", dense_weighted, dense_weighted))
    close(weighted.transpose_apply(residuals), np.einsum("nmi,nm->i", dense_weighted, residuals))
    products = matrices @ dense_weighted
    close(weighted.left_gram(matrices), np.einsum("nqi,nqj->ij", products, products))
    # and the dense array converted back to entries gives the same reduced system
    pose_jacobian = evaluate(geometry, poses, data).pose_jacobian * weights[..., None]
    by_entries = reduce_poses(pose_jacobian, weighted, residuals)
    by_dense = reduce_poses(pose_jacobian, ParameterJacobian.from_dense(dense_weighted), residuals)
    close(by_entries.information, by_dense.information)
    close(by_entries.gradient, by_dense.gradient)


def test_left_gram_sums_its_pose_blocks(case, rng, monkeypatch):
    """The blocked sum over poses equals the one-block sum (12 poses in blocks of 5: 5, 5, 2)."""
    geometry, poses, data = case
    _, columns = all_columns(geometry, "base,platform,sensors")
    entries = evaluate(geometry, poses, data, columns).parameters
    matrices = rng.normal(size=(len(poses), 6, entries.shape[1]))
    whole = entries.left_gram(matrices)
    monkeypatch.setattr(evaluation, "POSE_BLOCK", 5)
    np.testing.assert_allclose(entries.left_gram(matrices), whole, rtol=1e-12, atol=1e-12 * np.abs(whole).max())


def test_inverse_factor_inverts_regular_blocks_and_pseudo_inverts_an_indefinite_one(rng):
    """F F^T = V^-1 for regular blocks; a block that rounding left indefinite gets its PSD part's inverse."""
    jacobians = rng.normal(size=(4, 9, 6))
    normal = np.swapaxes(jacobians, 1, 2) @ jacobians
    factor = _inverse_factor(normal)
    np.testing.assert_allclose(factor @ np.swapaxes(factor, 1, 2), np.linalg.inv(normal), rtol=1e-10, atol=1e-14)
    # what rounding can do to a block singular to working precision: an eigenvalue of the wrong sign
    basis, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0, -1e-3])
    normal[2] = basis @ np.diag(values) @ basis.T
    factor = _inverse_factor(normal)
    assert np.all(np.isfinite(factor))
    expected = basis @ np.diag(np.clip(1 / values, 0.0, None)) @ basis.T
    np.testing.assert_allclose(factor[2] @ factor[2].T, expected, atol=1e-12)
    np.testing.assert_allclose(factor[0] @ factor[0].T, np.linalg.inv(normal[0]), rtol=1e-10, atol=1e-14)


def known_null_space(rng, size=10, null=3):
    """A PSD matrix in mixed units (diagonal scales 1e-3 .. 1e3) with a ``null``-dimensional null space."""
    basis, _ = np.linalg.qr(rng.normal(size=(size, size)))
    values = np.concatenate([np.logspace(0, -6, size - null), np.zeros(null)])
    core = basis @ np.diag(values) @ basis.T
    units = np.logspace(-3, 3, size)
    rng.shuffle(units)
    scaled = units[:, None] * core * units[None, :]
    null_space = basis[:, size - null:] / units[:, None]  # H @ (D^-1 Q_null) = 0
    return scaled, null_space


def test_spectrum_finds_the_known_null_space(rng):
    information, null_space = known_null_space(rng)
    result = spectrum(information)
    assert result.rank == 7
    directions = result.null_directions
    assert directions.shape == (10, 3)
    # the reported directions span the true null space: projecting them onto it loses nothing
    basis, _ = np.linalg.qr(null_space)
    np.testing.assert_allclose(np.linalg.norm(basis.T @ directions, axis=0), 1.0, atol=1e-9)
    # the minimum-norm solve satisfies H x = -g for g in the range of H
    target = rng.normal(size=10)
    gradient = -information @ target
    solution = result.solve(gradient)
    np.testing.assert_allclose(information @ solution, -gradient, atol=1e-9 * np.max(np.abs(gradient)))
    # the covariance is a generalised inverse: H C H = H
    product = information @ covariance(result) @ information
    np.testing.assert_allclose(product, information, atol=1e-8 * np.max(np.abs(information)))


def test_spectrum_full_rank_and_tolerance(rng):
    information, _ = known_null_space(rng, null=0)
    assert spectrum(information).rank == 10
    # eigenvalues down to 1e-6 of the largest count unless the tolerance says otherwise
    assert spectrum(information, tolerance=1e-3).rank < 10
    assert spectrum(np.zeros((4, 4))).rank == 0
