"""Noise estimated from the data: Helmert's matrix against the dense hat matrix, recovery of known sigmas,
replicates, noise-free data, too little redundancy, the CLI and the report."""

import dataclasses
import json
import logging

import numpy as np
import pytest

from hexcal import io
from hexcal.calibration import calibrate, variance
from hexcal.calibration.variance import (
    hat_pieces,
    helmert_matrix,
    instrument_values,
    misfit,
    noise_model,
    replicate_sets,
    replicate_sigmas,
    variance_components,
)
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.geometry import Tracker, pack
from hexcal.measurements import Measurements
from hexcal.model.evaluation import column_map, evaluate
from hexcal.model.schur import reduce_poses
from hexcal.model.uncertainty import covariance
from hexcal.simulation import paper_sequence, paper_sequence_readings, random_poses, simulate, with_joint_play

FREE = "base,platform"


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")  # the paper sequence's repeated poses


def dense_residual_projector(evaluation, weights):
    """``I - J J^+`` of the full weighted Jacobian (poses and parameters), built densely."""
    count, rows = weights.shape
    parameters = evaluation.parameter_jacobian * weights[..., None]
    poses = evaluation.pose_jacobian * weights[..., None]
    jacobian = np.zeros((count * rows, 6 * count + parameters.shape[2]))
    for k in range(count):
        jacobian[k * rows:(k + 1) * rows, 6 * k:6 * k + 6] = poses[k]
        jacobian[k * rows:(k + 1) * rows, 6 * count:] = parameters[k]
    return np.eye(count * rows) - jacobian @ np.linalg.pinv(jacobian)


def test_hat_pieces_of_weights_scaled_alike_are_the_pieces_scaled(freehex):
    """Every weight times f: projectors unchanged, P times f, the information's spectrum that of f^2 H; and the
    pieces from a given pose reduction."""
    poses = random_poses(freehex, 60, rng=3)
    data = simulate(freehex, poses, noise_encoder=0.001, noise_sensor=0.001, rng=1)
    free = freehex.layout.indices(["base"])
    evaluation = evaluate(freehex, poses, data, column_map(freehex, free))
    weights = np.ones((60, 9)) / np.array([0.001] * 6 + [0.003] * 3)
    pieces = hat_pieces(evaluation, weights)
    scaled, fresh = pieces.scaled(0.7), hat_pieces(evaluation, 0.7 * weights)
    np.testing.assert_array_equal(scaled.present, fresh.present)
    np.testing.assert_allclose(scaled.projector, fresh.projector, atol=1e-12)
    np.testing.assert_allclose(scaled.parameters.values, fresh.parameters.values, rtol=1e-14)
    np.testing.assert_allclose(covariance(scaled.information), covariance(pieces.information) / 0.49, rtol=1e-13)
    # the fresh decomposition differs by rounding times the condition
    np.testing.assert_allclose(covariance(scaled.information), covariance(fresh.information), rtol=1e-8)
    assert scaled.information.rank == fresh.information.rank == 18
    # the solver's pose reduction of the same evaluation and weights gives the same pieces
    reduced = reduce_poses(evaluation.pose_jacobian * weights[..., None], evaluation.parameters.scaled(weights))
    given = hat_pieces(evaluation, weights, information=pieces.information, reduced=reduced)
    np.testing.assert_array_equal(given.projector, pieces.projector)
    np.testing.assert_array_equal(given.parameters.values, pieces.parameters.values)


@pytest.mark.parametrize("block", [None, 7])
def test_helmert_matrix_and_redundancies_equal_those_of_the_dense_hat_matrix(freehex, block, monkeypatch):
    if block is not None:  # the sums over blocks of poses: 7 + 7 + 7 + 7 + 2
        monkeypatch.setattr(variance, "POSE_BLOCK", block)
    poses = random_poses(freehex, 30, rng=3)
    data = simulate(freehex, poses, noise_encoder=0.001, noise_sensor=0.001, rng=1)
    free = freehex.layout.indices(["base", "platform"])
    evaluation = evaluate(freehex, poses, data, column_map(freehex, free))
    weights = np.ones((30, 9)) / np.array([0.001] * 6 + [0.003] * 3)
    groups = noise_model(freehex, data).groups
    matrix, redundancies = helmert_matrix(evaluation, weights, groups)
    projector = dense_residual_projector(evaluation, weights)
    member = np.tile(np.r_[np.zeros(6), np.ones(3)], 30).astype(int)
    expected = np.array([[np.sum(projector[np.ix_(member == a, member == b)] ** 2) for b in (0, 1)] for a in (0, 1)])
    np.testing.assert_allclose(matrix, expected, rtol=1e-6)
    np.testing.assert_allclose(redundancies, [np.trace(projector[np.ix_(member == a, member == a)]) for a in (0, 1)],
                               rtol=1e-6)  # (the pose blocks are regularised by 1e-14)
    # the rows of Helmert's matrix add up to the redundancies, which add up to the degrees of freedom
    np.testing.assert_allclose(matrix.sum(axis=1), redundancies, rtol=1e-6)
    # the redundancies alone (every sigma stated) are the same
    np.testing.assert_allclose(helmert_matrix(evaluation, weights, groups, cross_terms=False)[1], redundancies,
                               rtol=1e-12)
    assert redundancies.sum() == pytest.approx(30 * 9 - 6 * 30 - free.size, rel=1e-6)


def test_redundancies_leave_out_missing_readings(freehex):
    poses = random_poses(freehex, 30, rng=4)
    data = simulate(freehex, poses, rng=1)
    sensors = data.sensors.copy()
    sensors[::3, 1] = np.nan
    data = type(data)(encoders=data.encoders, sensors=sensors)
    free = freehex.layout.indices(["base"])
    evaluation = evaluate(freehex, poses, data, column_map(freehex, free))
    weights = evaluation.valid / 0.001
    groups = noise_model(freehex, data).groups
    _, redundancies = helmert_matrix(evaluation, weights, groups)
    assert redundancies.sum() == pytest.approx(int(evaluation.valid.sum()) - 6 * 30 - free.size, rel=1e-6)


@pytest.fixture(scope="module")
def pure_noise():
    """The paper's target: the paper sequence, 5 µm encoders, 2 µm ball-bars."""
    truth = example_geometry("reference")
    return truth, [simulate(truth, paper_sequence(truth), noise_encoder=0.005, noise_sensor=0.002, rng=seed)
                   for seed in range(4)]


def test_pure_noise_sigmas_within_20_percent_and_errors_at_the_cramer_rao_bound(pure_noise, freehex_start):
    truth, draws = pure_noise
    normalized, ratios = [], []
    for data in draws:
        estimated = calibrate(freehex_start, data, free=FREE)
        stated = calibrate(freehex_start, data, free=FREE, sigma_encoder=0.005, sigma_sensor=0.002)
        assert estimated.converged and stated.converged
        sigmas = estimated.summary()["estimated_sigmas"]
        assert sigmas["encoder"] == pytest.approx(0.005, rel=0.2)
        assert sigmas["sensor"] == pytest.approx(0.002, rel=0.2)
        # the same estimate and the same predicted std as with the true sigmas stated ...
        ratios.append(estimated.std / stated.std)
        shift = (estimated.parameters - stated.parameters) / stated.std
        assert np.max(np.abs(shift)) < 0.2
        # ... and errors the size of that std (the Cramér-Rao bound, the inverse Fisher information)
        normalized.append((estimated.parameters - pack(truth)[truth.layout.indices(["base", "platform"])])
                          / stated.std)
    assert np.all(np.abs(np.array(ratios) - 1.0) < 0.15)
    mean_square = float(np.mean(np.square(normalized)))
    assert 0.5 < mean_square < 1.6  # 144 normalized errors: chi-square / dof within its spread


def test_replicates_of_the_paper_sequence_give_the_pure_error(pure_noise):
    truth, draws = pure_noise
    sets = replicate_sets(draws[0].encoders)
    assert np.bincount(sets[sets >= 0]).min() == 2 and np.sum(sets >= 0) == 240  # the zero pose is read once
    values = replicate_sigmas(truth, draws[0], noise_model(truth, draws[0]))
    assert values["encoder"][0] == pytest.approx(0.005, rel=0.1) and values["encoder"][1] == 720
    assert values["sensor"][0] == pytest.approx(0.002, rel=0.1) and values["sensor"][1] == 360
    random = simulate(truth, random_poses(truth, 40, rng=2), noise_encoder=0.005, rng=1)
    assert np.all(replicate_sets(random.encoders) == -1)
    assert replicate_sigmas(truth, random, noise_model(truth, random)) == {}


def test_replicate_sets_group_rows_by_their_grid_cells_in_lexicographic_order(rng):
    """Rows in one grid cell share a set; sets numbered by their cells' lexicographic order, as numpy.unique does."""
    commanded = rng.integers(0, 4, size=(300, 6)) * 10.0  # 4^6 commanded readings: most rows repeat another's
    encoders = commanded + rng.normal(scale=1e-6, size=commanded.shape)
    sets = replicate_sets(encoders)
    _, cell = np.unique(commanded, axis=0, return_inverse=True)
    cell = cell.ravel()
    repeated = np.bincount(cell)[cell] > 1
    expected = np.full(len(cell), -1)
    expected[repeated] = np.unique(cell[repeated], return_inverse=True)[1].ravel()
    assert repeated.any() and not repeated.all()
    np.testing.assert_array_equal(sets, expected)



def test_a_mistyped_encoder_cell_makes_no_replicates_of_different_poses(pure_noise):
    """One gross reading must not widen the grid: before, l1 = 530 (about 30) in one row of the paper
    sequence made 5 mm cells, pairing poses a 1 mm step apart (replicate scatter 0.7 mm, the noise
    estimated 600 times too large, a calibration 333 mm off reported converged)."""
    truth, draws = pure_noise
    clean = replicate_sets(draws[0].encoders)
    encoders = draws[0].encoders.copy()
    encoders[4, 0] += 500.0
    sets = replicate_sets(encoders)
    partner = np.flatnonzero(clean == clean[4])
    assert sets[4] == -1 and len(partner) == 2 and np.all(sets[partner] == -1)
    others = np.setdiff1d(np.arange(len(sets)), partner)
    # the other rows are paired exactly as in the clean data (same partition, sets renumbered)
    same = clean[others][:, None] == clean[others][None, :]
    np.testing.assert_array_equal(sets[others][:, None] == sets[others][None, :], same)
    mistyped = dataclasses.replace(draws[0], encoders=encoders)
    values = replicate_sigmas(truth, mistyped, noise_model(truth, mistyped))
    assert values["encoder"][0] == pytest.approx(0.005, rel=0.1) and values["encoder"][1] == 714


def test_distinct_poses_that_share_a_grid_cell_by_chance_are_no_replicates(freehex):
    """24,100 random poses: two of them 0.45 mm apart shared a grid cell, and their scatter (0.23 mm, 230
    times the 1 µm noise) became the encoders' replicate sigma. Commanded repeats added to the same data are
    still found, and their scatter is the noise."""
    poses = random_poses(freehex, 24100, rng=1)
    data = simulate(freehex, poses, noise_encoder=0.001, noise_sensor=0.001, rng=1)
    # the neighbours, checked from the true poses and readings: distinct poses, closer than a grid cell
    pair = [6977, 15492]
    cell = variance.REPLICATE_TOLERANCE * np.ptp(data.encoders, axis=0).max()
    apart = np.abs(np.diff(data.encoders[pair], axis=0)).max()
    assert np.abs(np.diff(poses[pair], axis=0)).max() > 0.1 and 100 * 0.001 < apart < cell
    assert np.all(replicate_sets(data.encoders) == -1)
    assert noise_model(freehex, data).replicates == {}
    # the first 20 poses read again (fresh noise): 20 pairs, the chance neighbours still apart
    again = simulate(freehex, poses[:20], noise_encoder=0.001, noise_sensor=0.001, rng=2)
    both = Measurements(encoders=np.vstack([data.encoders, again.encoders]),
                        sensors=np.vstack([data.sensors, again.sensors]))
    sets = replicate_sets(both.encoders)
    assert np.array_equal(np.flatnonzero(sets >= 0), np.r_[0:20, 24100:24120])
    np.testing.assert_array_equal(sets[:20], sets[24100:])
    assert replicate_sigmas(freehex, both, noise_model(freehex, both))["encoder"][0] == pytest.approx(0.001, rel=0.25)


def paired_readings(spreads, keep=None):
    """The paper sequence's commanded readings (reference robot), pair k (rows 1 + k and 121 + k) apart by
    ``spreads[k]`` grid cells (the spread of :func:`replicate_sets`: rms deviation from the pair's mean per
    degree of freedom), each encoder by as much, signs drawn; only the second-pass rows ``keep`` kept."""
    commanded = paper_sequence_readings(example_geometry("reference"))
    cell = variance.REPLICATE_TOLERANCE * np.ptp(commanded, axis=0).max()
    signs = np.random.default_rng(4).choice([-1.0, 1.0], size=(120, 6))
    # deviations +-d from the mean in all six readings: s^2 = 2 * 6 d^2 / 6
    deviation = (np.asarray(spreads, dtype=float)[:, None] / np.sqrt(2.0)) * cell * signs
    encoders = commanded.copy()
    encoders[1:121] += deviation
    encoders[121:] -= deviation
    rows = np.r_[0:121, 121 + np.arange(120)[keep if keep is not None else slice(None)]]
    return encoders[rows]


def test_replicate_sets_are_as_tight_as_a_commanded_repeat_or_as_the_other_sets():
    """A set a fifth of a cell wide: a replicate where 120 sets repeat alike (noisy encoders), not where it
    is one of two; a set a third of a cell wide among sets 0.01 wide is a chance neighbour, sets 9 times as
    wide as the others (backlash) are not."""
    sets = replicate_sets(paired_readings(np.full(120, 0.15)))
    assert sets.max() == 119 and np.all(sets[1:121] == sets[121:]) and sets[0] == -1
    assert np.all(replicate_sets(paired_readings(np.full(120, 0.15), keep=[3, 70])) == -1)
    two = replicate_sets(paired_readings(np.full(120, 0.05), keep=[3, 70]))
    assert np.array_equal(np.flatnonzero(two >= 0), [4, 71, 121, 122])
    spreads = np.full(120, 0.01)
    spreads[::6] = 0.09  # approached from the other side: 9 times the others
    spreads[50] = 0.3  # a pose 0.3 of a cell from another
    sets = replicate_sets(paired_readings(spreads))
    assert np.array_equal(np.flatnonzero(sets == -1), [0, 51, 171]) and sets.max() == 118


def test_gross_readings_too_far_apart_to_pack_the_cells_into_one_key_give_the_same_sets(pure_noise):
    """A row read 10^5 off in every encoder: the six cell ranges overflow one int64 key; the lexsort route
    pairs the other rows as before."""
    _, draws = pure_noise
    clean = replicate_sets(draws[0].encoders)
    sets = replicate_sets(np.vstack([draws[0].encoders, draws[0].encoders[:1] + 1e5]))
    assert sets[-1] == -1
    np.testing.assert_array_equal(sets[:-1], clean)


def test_stated_sigmas_are_kept_and_checked(pure_noise, freehex_start):
    _, draws = pure_noise
    result = calibrate(freehex_start, draws[0], free=FREE, sigma_encoder=0.005)
    summary = result.summary()
    assert summary["sigma_sources"] == {"encoder": "command line", "sensor": "estimated"}
    assert np.all(result.sigmas[:6] == 0.005)
    assert summary["estimated_sigmas"]["sensor"] == pytest.approx(0.002, rel=0.2)
    # the encoders' own estimate is reported beside the stated value
    assert summary["estimated_sigmas"]["encoder"] == pytest.approx(0.005, rel=0.2)
    assert json.dumps(summary)  # no NaN or numpy type in the summary


def test_partly_stated_sensors_report_the_estimated_part_as_the_sensors_value():
    geometry = dataclasses.replace(example_geometry(), sensor_sigmas=np.array([0.002, np.nan, np.nan]))
    data = simulate(geometry, paper_sequence(geometry, steps=2, repeats=1))
    model = noise_model(geometry, data)
    assert [(g.name, g.rows.tolist(), g.stated_part) for g in model.groups if g.instrument == "sensor"] == [
        ("sensor", [7, 8], False), ("sensor (stated)", [6], True)]
    # the stated part's value (a factor over its stated sigma) does not stand for the sensors
    values = instrument_values(model, {"encoder": 0.005, "sensor": 0.003, "sensor (stated)": 1.4})
    assert values == {"encoder": 0.005, "sensor": 0.003}


def test_noise_free_data_estimate_at_the_rounding_floor(freehex, freehex_start):
    data = simulate(freehex, paper_sequence(freehex))
    result = calibrate(freehex_start, data, free=FREE)
    assert result.converged, result.message
    assert np.max(np.abs(pack(result.geometry) - pack(freehex))) < 1e-6
    summary = result.summary()
    for value in summary["estimated_sigmas"].values():
        assert value == pytest.approx(1e-9 * freehex.size)
    assert np.all(np.isfinite(result.std)) and np.isfinite(result.chi2_per_dof)


def test_too_little_redundancy_keeps_the_start_value_and_says_so(freehex, freehex_start):
    poses = random_poses(freehex, 30, rng=5)
    data = simulate(freehex, poses, noise_encoder=0.001, noise_sensor=0.001, rng=2)
    sensors = np.full_like(data.sensors, np.nan)
    sensors[:2] = data.sensors[:2]  # six sensor readings: almost all taken up by their poses
    data = type(data)(encoders=data.encoders, sensors=sensors)
    result = calibrate(freehex, data, free="offsets")
    assert "too little redundancy to estimate the sensor sigma" in result.message
    summary = result.summary()
    assert summary["estimated_sigmas"]["sensor"] == pytest.approx(0.001)  # the 1 µm default, said so
    assert "default" in result.message
    assert all(np.isfinite(v) for v in summary["estimated_sigmas"].values())


def test_variance_components_iterated_at_the_truth_recover_the_sigmas(freehex):
    """Helmert steps at the true geometry (poses re-fitted each time) from sigmas 3 times off each way."""
    from hexcal.calibration.ml import refine_poses

    poses = random_poses(freehex, 200, rng=6)
    data = simulate(freehex, poses, noise_encoder=0.004, noise_sensor=0.001, rng=3)
    model = noise_model(freehex, data)
    free = freehex.layout.indices(["base"])
    sigmas = np.array([0.004 / 3] * 6 + [0.003] * 3)
    for _ in range(15):
        fitted = refine_poses(freehex, poses, data, np.ones((200, 9)) / sigmas)
        evaluation = evaluate(freehex, fitted, data, column_map(freehex, free))
        estimate = variance_components(evaluation, evaluation.valid / sigmas, model, sigmas)
        sigmas = np.array([estimate.sigmas["encoder"]] * 6 + [estimate.sigmas["sensor"]] * 3)
    assert estimate.sigmas["encoder"] == pytest.approx(0.004, rel=0.2)
    assert estimate.sigmas["sensor"] == pytest.approx(0.001, rel=0.2)


def test_cli_auto_sigmas_terminal_summary_and_report(tmp_path, capsys):
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.005, noise_sensor=0.002, rng=7)
    path = tmp_path / "data.csv"
    io.save_measurements(data, truth, path)
    start = str(tmp_path / "start.toml")
    io.save_geometry(example_geometry("start"), start)
    summary, report = tmp_path / "summary.json", tmp_path / "report.html"
    code = main(["calibrate", start, str(path), "-o", str(tmp_path / "out.toml"), "--free", FREE,
                 "--sigma-encoder", "auto", "--summary", str(summary), "--report", str(report)])
    out = capsys.readouterr().out
    assert code == 0
    assert "noise: encoder" in out and "estimated" in out and "replicate scatter" in out
    values = json.loads(summary.read_text())
    assert set(values["estimated_sigmas"]) == set(values["estimated_sigmas_std"]) == {"encoder", "sensor"}
    assert values["replicate_sigmas"]["encoder"] == pytest.approx(0.005, rel=0.1)
    assert values["estimated_sigmas"]["encoder"] == pytest.approx(0.005, rel=0.2)
    text = report.read_text()
    assert "estimated σ" in text and "from repeated poses" in text
    assert main(["calibrate", start, str(path), "-o", str(tmp_path / "x.toml"), "--free", FREE,
                 "--sigma-sensor", "fast"]) == 2
    assert "auto" in capsys.readouterr().err
    assert not (tmp_path / "x.toml").exists()


def test_a_stated_sigma_far_below_the_replicate_scatter_is_named(pure_noise, freehex_start):
    _, draws = pure_noise
    result = calibrate(freehex_start, draws[0], free=FREE, sigma_encoder=0.001)
    assert result.converged
    assert "the encoder readings repeat only to 0.00" in result.message and "'auto' estimates it" in result.message
    assert "repeat only" not in calibrate(freehex_start, draws[0], free=FREE, sigma_encoder=0.005).message


def test_a_misfit_exits_1_and_writes_no_geometry(tmp_path, capsys, monkeypatch):
    """The misfit path end to end, its threshold lowered below this good fit's residual ratio (about 1)."""
    from hexcal.calibration import variance

    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=1)
    path, start_path, output = tmp_path / "data.csv", tmp_path / "start.toml", tmp_path / "out.toml"
    io.save_measurements(data, truth, path)
    io.save_geometry(example_geometry("start"), start_path)
    monkeypatch.setattr(variance, "MISFIT_RATIO", 0.5)
    assert main(["calibrate", str(start_path), str(path), "-o", str(output), "--free", FREE]) == 1
    out = capsys.readouterr().out
    assert out.startswith("MISFIT: misfit: the encoder residuals are") and "times the replicate scatter" in out
    assert "largest residuals: l" in out and "not written" in out and not output.exists()
    assert main(["calibrate", str(start_path), str(path), "-o", str(output), "--free", FREE,
                 "--write-unconverged", "--quiet"]) == 1
    assert output.exists()


def test_a_fit_stopped_short_says_first_to_start_nearer(pure_noise, freehex):
    """Out of iterations 200 mm off: residuals hundreds of times the replicate scatter, which on a converged
    fit would be an unmodelled error or sensor zeros to check; here the start is what to change first."""
    from hexcal.simulation import perturb

    _, draws = pure_noise
    start = perturb(freehex, FREE, 200.0, np.random.default_rng(5))
    result = calibrate(start, draws[0], free=FREE, max_iterations=3)
    assert result.status == "iteration-limit", result.message
    note = result.message.index("the fit did not converge, its residuals ")
    assert "try a start estimate nearer the robot" in result.message[note:]
    for converged_fits_hint in ("an unmodelled error larger than the noise", "a zero of its own", "robust loss"):
        assert converged_fits_hint not in result.message[:note], result.message
    ratio = float(result.message[note:].split("its residuals ")[1].split(" times")[0])
    assert ratio > variance.MODEL_ERROR_RATIO
    assert "did not converge" not in calibrate(example_geometry("start"), draws[0], free=FREE).message


def test_unmodelled_joint_play_of_tenths_of_a_mm_is_not_a_misfit(pure_noise, freehex_start):
    """Each leg longer than its encoder says by up to 0.3 mm, following its force: a slightly wrong model."""
    truth, draws = pure_noise
    played = with_joint_play(truth, draws[1], 0.3, centre=(40.0, -20.0, 260.0), force=(0.4, 0.2, -1.0))
    result = calibrate(freehex_start, played, free=FREE)
    assert result.converged, result.message
    stated = calibrate(freehex_start, played, free=FREE, sigma_encoder=0.005, sigma_sensor=0.002)
    assert stated.converged, stated.message


def test_misfit_rule(pure_noise):
    """Far above a reference without a confirming start: misfit; confirmed: not; implausible: always."""
    truth, draws = pure_noise
    model = noise_model(truth, draws[0])
    evaluation = evaluate(truth, draws[0].true_poses, draws[0], column_map(truth, truth.layout.indices(["base"])))
    replicate = model.replicates["encoder"]

    def estimate(encoder, sensor):
        return type(variance_components(evaluation, evaluation.valid / model.sigmas, model))(
            sigmas={"encoder": encoder, "sensor": sensor}, std={}, redundancy={}, readings={})

    assert misfit(model, estimate(40 * replicate, 0.002), evaluation, truth, confirmed=False) is not None
    assert misfit(model, estimate(20 * replicate, 0.002), evaluation, truth, confirmed=False) is None
    assert misfit(model, estimate(40 * replicate, 0.002), evaluation, truth, confirmed=True) is None
    assert misfit(model, estimate(40 * replicate, 0.002), evaluation, truth, confirmed=None) is None
    # from a start judged far off, 10 times the noise unconfirmed is a wrong minimum already
    far = misfit(model, estimate(20 * replicate, 0.002), evaluation, truth, confirmed=False, far=True)
    assert far is not None and "from a start this far off" in far
    assert misfit(model, estimate(5 * replicate, 0.002), evaluation, truth, confirmed=False, far=True) is None
    assert misfit(model, estimate(20 * replicate, 0.002), evaluation, truth, confirmed=True, far=True) is None
    implausible = misfit(model, estimate(0.005, 0.02 * truth.size), evaluation, truth, confirmed=True)
    assert implausible is not None and "above any such instrument's noise" in implausible
    hinted = misfit(model, estimate(40 * replicate, 0.002), evaluation, truth, confirmed=False, hints=["look at bb2"])
    assert "; look at bb2; try " in hinted  # the sensors to look at (zero_notes), before the advice


def test_dominant_readings_name_a_sensor_off_by_a_constant(pure_noise):
    """A displacement sensor read as a distance is off by its zero at every pose: it is named, with the hint."""
    from hexcal.calibration.variance import dominant_rows

    truth, draws = pure_noise
    sensors = draws[0].sensors.copy()
    sensors[:, 1] -= 40.0
    data = type(draws[0])(encoders=draws[0].encoders, sensors=sensors)
    evaluation = evaluate(truth, draws[0].true_poses, data, jacobians=False)
    words = dominant_rows(evaluation, truth)
    assert words.startswith("bb2 rms 40 mm (mostly a constant +40 mm: a displacement sensor given as a distance")
    assert "constant" not in dominant_rows(evaluate(truth, draws[0].true_poses, draws[0], jacobians=False), truth)


def test_a_ball_bar_read_without_its_zero_is_named_as_an_unmodelled_error(freehex, freehex_start):
    """25 mm missing from one ball-bar (a displacement sensor given as a distance), 1 µm noise: the joints
    absorb it down to a few µm, so the fit converges, but its sensor residuals are several times the scatter
    of the repeated poses, which the message says, naming the sensors; the same data without it do not.
    (With 5 µm encoders the joints hide it within 1.6 times the scatter: below the note's threshold.)"""
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=0.001, noise_sensor=0.001, rng=1)
    sensors = data.sensors.copy()
    sensors[:, 1] -= 25.0
    shifted = calibrate(freehex_start, dataclasses.replace(data, sensors=sensors), free=FREE)
    assert shifted.converged, shifted.message
    assert "the sensor residuals" in shifted.message and "times the scatter of repeated poses" in shifted.message
    assert "largest residuals: bb" in shifted.message
    assert "scatter of repeated poses" not in calibrate(freehex_start, data, free=FREE).message


@pytest.mark.parametrize("method", ["ml", "paper"])
def test_the_message_counts_the_refits_iterations_as_the_result_does(method, pure_noise, freehex_start):
    """The message's "converged in N iterations" is the first fit's; the re-fits with estimated sigmas are
    said too, with the total that the summary and the calibrated file's header give."""
    _, draws = pure_noise
    result = calibrate(freehex_start, draws[0], free=FREE, method=method)
    assert result.summary()["noise_rounds"] > 0
    assert f"with the estimated sigmas: {result.iterations} iterations in all)" in result.message
    stated = calibrate(freehex_start, draws[0], free=FREE, method=method, sigma_encoder=0.005, sigma_sensor=0.002)
    assert "iterations in all" not in stated.message and f"in {stated.iterations} iterations" in stated.message


def test_the_refits_share_the_calibrations_budget(pure_noise, freehex_start):
    """``max_iterations`` counts the re-fits with estimated sigmas too: one short of what they need, the fit
    before the last re-fit stands, within the budget, and the message says the sigmas had not settled."""
    _, draws = pure_noise
    full = calibrate(freehex_start, draws[0], free=FREE, method="paper")
    assert full.converged and full.summary()["noise_rounds"] > 0
    assert "had not settled" not in full.message
    budget = full.iterations - 1
    short = calibrate(freehex_start, draws[0], free=FREE, method="paper", max_iterations=budget)
    assert short.converged and short.iterations <= budget
    assert f"the estimated sigmas had not settled when the budget of {budget} iterations ran out" in short.message


def _without_zero(data, sensor=1, zero=25.0):
    """The readings of a displacement sensor whose zero the geometry leaves out: ``zero`` short at every pose."""
    sensors = data.sensors.copy()
    sensors[:, sensor] -= zero
    return dataclasses.replace(data, sensors=sensors)


@pytest.mark.parametrize("method", ["ml", "paper"])
def test_a_missing_zero_hidden_by_5_um_encoders_names_its_sensor(method, pure_noise, freehex_start):
    """5 µm encoders: the joints absorb a 25 mm zero missing from bb2 to 1.6 times the replicate scatter, but a
    zero of its own fits bb2 18-19 standard deviations better (correct data: at most 2, joint play of 0.3 mm: at
    most 6.6, over six draws); the message names bb2 and what to check."""
    _, draws = pure_noise
    result = calibrate(freehex_start, _without_zero(draws[0]), free=FREE, method=method)
    assert result.converged, result.message
    note = result.message.split("a zero of its own would fit this sensor far better than the noise allows")[1]
    zero = float(note.split("): bb2 ")[1].split(" mm")[0])
    assert 20.0 < zero < 26.0  # 25 mm, to first order from the absorbed fit
    assert "check the kind and zero of bb2 first: a displacement sensor given as a distance?" in note


def test_no_missing_zero_is_seen_in_correct_data_nor_in_joint_play(pure_noise, freehex_start):
    from hexcal.calibration.variance import ZERO_SIGNIFICANCE, missing_zeros

    truth, draws = pure_noise
    played = with_joint_play(truth, draws[0], 0.3, centre=(40.0, -20.0, 260.0), force=(0.4, 0.2, -1.0))
    for data in [*draws, played]:
        result = calibrate(freehex_start, data, free=FREE)
        assert "zero of its own" not in result.message
        # the statistic itself, at the final fit: its largest value well below the threshold on correct data
        indices = result.geometry.layout.indices(["base", "platform"])
        evaluation = evaluate(result.geometry, result.poses, data, column_map(result.geometry, indices))
        weights = np.where(evaluation.valid, 1.0 / result.sigmas, 0.0)
        assert missing_zeros(evaluation, weights, result.geometry, indices) == []
        if data is not played:
            import hexcal.calibration.variance as variance

            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(variance, "ZERO_SIGNIFICANCE", 0.0)
                largest = max(abs(z) / std for _, z, std in missing_zeros(evaluation, weights, result.geometry,
                                                                          indices))
            assert largest < ZERO_SIGNIFICANCE / 3


def test_a_displacement_sensor_with_a_wrong_fixed_zero_is_named_and_a_free_zero_is_not_tested(pure_noise,
                                                                                              freehex_start):
    from hexcal.calibration.variance import missing_zeros

    _, draws = pure_noise
    kinds = ("distance", "displacement", "distance")
    # bb2 declared a displacement sensor with zero 25 mm, but it reads the whole length (a ball-bar)
    declared = freehex_start.replace(sensor_kinds=kinds, sensor_zeros=[0.0, 25.0, 0.0])
    result = calibrate(declared, draws[1], free=FREE)
    assert "check the kind and zero of bb2 first: a wrong fixed zero" in result.message
    # with its zero free the fit takes the constant: nothing to test
    free = calibrate(declared, draws[1], free=FREE + ",sensor-zeros")
    assert free.converged and "zero of its own" not in free.message
    assert abs(free.geometry.sensor_zeros[1]) < 4 * free.std_by_name()["bb2.zero"]  # a ball-bar: no zero
    indices = free.geometry.layout.indices(["base", "platform", "sensor-zeros"])
    evaluation = evaluate(free.geometry, free.poses, draws[1], column_map(free.geometry, indices))
    import hexcal.calibration.variance as variance

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(variance, "ZERO_SIGNIFICANCE", 0.0)
        tested = [name for name, _, _ in missing_zeros(evaluation, np.where(evaluation.valid, 1.0 / free.sigmas, 0.0),
                                                       free.geometry, indices)]
    assert "bb2" not in tested and {"bb1", "bb3"} <= set(tested)
    # the declared fit's test with the hat-matrix pieces Helmert's matrix was formed from: the same sensors
    indices = result.geometry.layout.indices(["base", "platform"])
    evaluation = evaluate(result.geometry, result.poses, draws[1], column_map(result.geometry, indices))
    weights = np.where(evaluation.valid, 1.0 / result.sigmas, 0.0)
    found = missing_zeros(evaluation, weights, result.geometry, indices)
    assert found[0][0] == "bb2"
    shared = missing_zeros(evaluation, weights, result.geometry, indices, pieces=hat_pieces(evaluation, weights))
    assert [name for name, _, _ in shared] == [name for name, _, _ in found]
    np.testing.assert_allclose([item[1:] for item in shared], [item[1:] for item in found], rtol=1e-12)


def test_a_sigma_for_an_instrument_the_geometry_lacks_is_said_to_be_ignored(freehex, freehex_paper_data, caplog):
    truth, data = freehex, freehex_paper_data
    caplog.set_level(logging.WARNING, logger="hexcal")
    noise_model(truth, data, sigma_tracker=(0.02, 0.002))
    assert "a tracker sigma was given, but the geometry has no tracker: it is ignored" in caplog.text
    caplog.clear()
    noise_model(truth, data, sigma_encoder=0.001, sigma_sensor=0.001)  # both instruments present: silent
    assert "ignored" not in caplog.text
    tracked = truth.without_sensors(trackers=(Tracker("lt", "point", np.zeros(6), np.zeros(3)),))
    noise_model(tracked, simulate(tracked, paper_sequence(tracked)[:20]), sigma_sensor=0.001)
    assert "a sensor sigma was given, but the geometry has no distance sensor: it is ignored" in caplog.text
