"""Robust calibration: gross sensor errors are flagged and, with a robust loss, do not move the result.

Monte-Carlo set-up of issue 6: the Free-Hex paper sequence (241 poses), sigma = 1 um on encoders and
sensors, free ``base,platform`` (36 parameters) from the Table 2 start; 3 % of the sensor readings
off by 0.3-1 mm. The reference is the calibration of the same data without the gross errors; the
comparison is per parameter in units of the reference's standard deviation.
"""

import logging
import warnings
from dataclasses import replace

import numpy as np
import pytest

from hexcal import calibrate
from hexcal.calibration.ml import loss_weights
from hexcal.cli import main
from hexcal.io import load_measurements, save_geometry, save_measurements
from hexcal.simulation import paper_sequence, simulate

SIGMA = 1e-3  # mm
FREE = "base,platform"
SEEDS = range(5)
ROBUST = ("huber", "soft_l1", "cauchy")


def _corrupt(data, rng, fraction=0.03, low=0.3, high=1.0):
    """``data`` with ``fraction`` of its sensor readings off by ``low..high`` (either sign).

    Returns the corrupted data and the set of ``(pose label, sensor index)`` that were changed.
    """
    sensors = data.sensors.copy()
    count = round(fraction * sensors.size)
    cells = rng.choice(sensors.size, count, replace=False)
    sensors.flat[cells] += rng.choice([-1.0, 1.0], count) * rng.uniform(low, high, count)
    rows, columns = np.unravel_index(cells, sensors.shape)
    return replace(data, sensors=sensors), set(zip(rows.tolist(), columns.tolist(), strict=True))


def _flagged(result, geometry):
    """``(row, sensor index)`` of every flagged sensor reading, and the number of flagged encoders."""
    row_of = {label: k for k, label in enumerate(result.labels)}
    sensors, encoders = set(), 0
    for entry in result.outliers:
        if entry["sensor"] in geometry.sensor_names:
            sensors.add((row_of[entry["pose"]], geometry.sensor_names.index(entry["sensor"])))
        else:
            encoders += 1
    return sensors, encoders


@pytest.fixture(scope="module")
def campaigns(freehex, freehex_start):
    """Per seed: the calibration of clean data, corrupted data, the corrupted cells, the clean data."""
    poses = paper_sequence(freehex)
    runs = []
    for seed in SEEDS:
        rng = np.random.default_rng(1000 + seed)
        clean = simulate(freehex, poses, noise_encoder=SIGMA, noise_sensor=SIGMA, rng=rng)
        reference = calibrate(freehex_start, clean, free=FREE, sigma_encoder=SIGMA, sigma_sensor=SIGMA)
        assert reference.converged, reference.message
        assert reference.outliers == []  # no false flags on clean data
        bad, cells = _corrupt(clean, rng)
        runs.append((reference, bad, cells, clean))
    return runs


@pytest.mark.parametrize("loss", ROBUST)
def test_robust_loss_resists_gross_errors(campaigns, freehex_start, loss):
    hits = bad_total = false_flags = good_total = 0
    worst = 0.0
    for reference, bad, cells, _ in campaigns:
        result = calibrate(freehex_start, bad, free=FREE, sigma_encoder=SIGMA, sigma_sensor=SIGMA, loss=loss)
        assert result.converged, result.message
        std = reference.std
        held = std == 0  # fixed by the frame convention in both
        assert np.array_equal(held, result.std == 0)
        worst = max(worst, float(np.max(np.abs(result.parameters - reference.parameters)[~held] / std[~held])))
        sensors, encoders = _flagged(result, freehex_start)
        hits += len(sensors & cells)
        bad_total += len(cells)
        false_flags += len(sensors - cells) + encoders
        good_total += result.residuals.size - len(cells)
    print(f"{loss}: max |error| / std {worst:.2f}, flagged {hits}/{bad_total} bad readings, "
          f"false flags {false_flags}/{good_total}")
    assert worst < 3.0
    assert hits >= 0.9 * bad_total
    assert false_flags <= 0.01 * good_total


def test_linear_loss_flags_but_is_biased_and_says_so(campaigns, freehex_start, caplog):
    reference, bad, cells, _ = campaigns[0]
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = calibrate(freehex_start, bad, free=FREE, sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    sensors, _ = _flagged(result, freehex_start)
    assert len(sensors & cells) >= 0.9 * len(cells)
    held = reference.std == 0
    bias = np.abs(result.parameters - reference.parameters)[~held] / reference.std[~held]
    assert bias.max() > 3.0  # the reason the warning exists
    assert "--loss huber" in result.message
    assert result.summary()["message"] == result.message
    assert any("--loss huber" in record.getMessage() for record in caplog.records)


def test_no_warning_without_outliers(campaigns, freehex_start):
    reference = campaigns[0][0]
    assert "warning" not in reference.message


def test_outlier_entries_name_pose_label_and_sensor(freehex, freehex_start):
    poses = paper_sequence(freehex, steps=3, repeats=1)
    labels = [f"p{k:02d}" for k in range(len(poses))]
    data = simulate(freehex, poses, noise_encoder=SIGMA, noise_sensor=SIGMA, rng=3, labels=labels)
    sensors = data.sensors.copy()
    sensors[7, 1] += 0.5
    result = calibrate(freehex_start, replace(data, sensors=sensors), free="base", sigma_encoder=SIGMA,
                       sigma_sensor=SIGMA, loss="huber")
    assert result.converged, result.message
    entry = {(o["pose"], o["sensor"]): o for o in result.outliers}[("p07", freehex.sensor_names[1])]
    assert entry["residual"] == pytest.approx(-0.5, abs=0.01)  # predicted minus measured
    assert entry["normalized"] == pytest.approx(entry["residual"] / SIGMA)
    assert len(result.outliers) == 1


def test_cli_robust_summary(tmp_path, freehex, freehex_start, capsys):
    import json

    data = simulate(freehex, paper_sequence(freehex, steps=4, repeats=1), noise_encoder=SIGMA,
                    noise_sensor=SIGMA, rng=5)
    sensors = data.sensors.copy()
    sensors[10, 0] -= 0.8
    save_geometry(freehex_start, tmp_path / "start.toml")
    save_measurements(replace(data, sensors=sensors), freehex, tmp_path / "data.csv")
    common = [str(tmp_path / "start.toml"), str(tmp_path / "data.csv"), "--free", "base",
              "--sigma-encoder", "0.001", "--sigma-sensor", "0.001"]
    code = main(["calibrate", *common, "-o", str(tmp_path / "out.toml"), "--loss", "cauchy",
                 "--summary", str(tmp_path / "summary.json"), "--quiet"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(o["pose"], o["sensor"]) for o in summary["outliers"]] == [("11", freehex.sensor_names[0])]
    assert summary["outliers"][0]["residual"] == pytest.approx(0.8, abs=0.01)
    capsys.readouterr()
    code = main(["calibrate", *common, "-o", str(tmp_path / "linear.toml")])
    assert code == 0
    captured = capsys.readouterr()
    assert "--loss huber" in captured.err
    assert "Traceback" not in captured.err


def test_paper_method_refuses_robust_loss(tmp_path, freehex, freehex_start, capsys):
    save_geometry(freehex_start, tmp_path / "start.toml")
    save_measurements(simulate(freehex, paper_sequence(freehex, steps=2, repeats=1)), freehex,
                      tmp_path / "data.csv")
    code = main(["calibrate", str(tmp_path / "start.toml"), str(tmp_path / "data.csv"), "--free", "base",
                 "-o", str(tmp_path / "out.toml"), "--method", "paper", "--loss", "huber"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "robust loss" in err and "Traceback" not in err
    assert not (tmp_path / "out.toml").exists()



@pytest.mark.parametrize("loss", ROBUST)
def test_robust_loss_on_clean_data_agrees_with_linear(campaigns, freehex_start, loss):
    """Without gross errors a robust loss flags nothing and stays within a fraction of a sigma."""
    reference, _, _, clean = campaigns[1]
    result = calibrate(freehex_start, clean, free=FREE, sigma_encoder=SIGMA, sigma_sensor=SIGMA, loss=loss)
    assert result.converged, result.message
    assert result.outliers == []
    held = reference.std == 0
    assert np.max(np.abs(result.parameters - reference.parameters)[~held] / reference.std[~held]) < 0.5


def test_outlier_label_is_the_row_without_a_pose_column(tmp_path, freehex, freehex_start):
    data = simulate(freehex, paper_sequence(freehex, steps=3, repeats=1), noise_encoder=SIGMA,
                    noise_sensor=SIGMA, rng=8)
    sensors = data.sensors.copy()
    sensors[20, 2] += 0.6
    save_measurements(replace(data, sensors=sensors), freehex, tmp_path / "with.csv")
    lines = (tmp_path / "with.csv").read_text().splitlines()
    (tmp_path / "without.csv").write_text("\n".join(line.split(",", 1)[1] for line in lines) + "\n")
    loaded = load_measurements(tmp_path / "without.csv", freehex)
    result = calibrate(freehex_start, loaded, free="base", sigma_encoder=SIGMA, sigma_sensor=SIGMA, loss="huber")
    assert [(o["pose"], o["sensor"]) for o in result.outliers] == [("21", freehex.sensor_names[2])]


@pytest.mark.parametrize("loss", ["huber", "soft_l1", "cauchy"])
def test_loss_weights_are_scipys_losses_and_stay_finite_at_any_scale(loss):
    """Against the textbook formulas in z = (r / f)^2 where those are safe; no overflow at 1e-300 or 1e300."""
    textbook = {"huber": (lambda z: np.where(z <= 1, z, 2 * np.sqrt(z) - 1),
                          lambda z: np.where(z <= 1, 1.0, 1 / np.sqrt(np.maximum(z, 1)))),
                "soft_l1": (lambda z: 2 * (np.sqrt(1 + z) - 1), lambda z: 1 / np.sqrt(1 + z)),
                "cauchy": (lambda z: np.log1p(z), lambda z: 1 / (1 + z))}
    residuals = np.array([0.0, 0.3, -1.0, 1.999, 2.0, 2.5, -7.0, 1e3, 1e8])
    rho, derivative = textbook[loss]
    for scale in (0.5, 2.0, 10.0):
        weights, cost = loss_weights(residuals, loss, scale)
        z = (residuals / scale) ** 2
        np.testing.assert_allclose(cost, scale**2 * rho(z), rtol=1e-12)
        np.testing.assert_allclose(weights, np.sqrt(derivative(z)), rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        weights, cost = loss_weights(residuals, loss, 1e300)  # a scale far above every residual: linear
        np.testing.assert_allclose(cost, residuals**2, rtol=1e-12)
        assert np.all(weights == 1.0)
        weights, cost = loss_weights(residuals, loss, 1e-300)  # every residual an outlier
        assert np.all(np.isfinite(cost)) and np.all(weights[1:] < 1e-140)
