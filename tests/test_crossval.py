"""Cross-validation over poses: folds that keep replicates together, held-out against in-sample rms.

The held-out rms of a fold is checked against an independent route (calibrating that fold's training
poses directly and predicting the held-out file with ``hexcal.validate``); the verdict against the
two cases it must tell apart: noise only (generalises) and too many parameters for the poses (not).
"""

import json
import logging
import re

import numpy as np
import pytest

from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.crossval import GENERALISATION_RATIO, cross_validate, distinct_poses, fold_of_rows
from hexcal.errors import DataError, UsageError
from hexcal.examples import example_geometry
from hexcal.io import save_geometry, save_measurements
from hexcal.simulation import paper_sequence, random_poses, simulate
from hexcal.validate import validate

SIGMAS = {"sigma_encoder": 1e-3, "sigma_sensor": 1e-3}


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")


@pytest.fixture(scope="module")
def robots():
    return example_geometry("reference"), example_geometry("start")


@pytest.fixture(scope="module")
def sequence_data(robots):
    truth, _ = robots
    return simulate(truth, paper_sequence(truth, steps=4), noise_encoder=1e-3, noise_sensor=1e-3, rng=3)


def test_replicates_share_a_fold_and_the_folds_interleave(robots, sequence_data):
    truth, _ = robots
    groups = distinct_poses(truth, sequence_data)
    assert sequence_data.count == 97 and groups.max() + 1 == 49  # the sequence runs twice
    # the second run repeats the first: row k and row k + 48 are the same pose
    assert np.array_equal(groups[1:49], groups[49:97])
    fold = fold_of_rows(truth, sequence_data, 4)
    assert np.array_equal(fold[1:49], fold[49:97])
    assert all(len(set(fold[groups == g])) == 1 for g in range(49))
    assert np.bincount(fold[np.unique(groups, return_index=True)[1]]).tolist() == [13, 12, 12, 12]
    assert np.array_equal(fold[:9], [0, 1, 2, 3, 0, 1, 2, 3, 0])
    with pytest.raises(DataError, match="only 49 distinct poses"):
        fold_of_rows(truth, sequence_data, 50)


def test_a_folds_held_out_rms_is_the_prediction_of_a_fit_without_it(robots, sequence_data):
    truth, start = robots
    calls = []
    check = cross_validate(start, sequence_data, 4, free="base,platform", progress=lambda k, n: calls.append((k, n)),
                           **SIGMAS)
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)] and check.converged.all()
    fold = fold_of_rows(truth, sequence_data, 4)
    fit = calibrate(start, sequence_data.subset(fold != 2), free="base,platform", **SIGMAS)
    readings = validate(fit.geometry, sequence_data.subset(fold == 2)).readings
    counts = sum(s["count"] for s in readings.values())
    pooled = np.sqrt(sum(s["rms"] ** 2 * s["count"] for s in readings.values()) / counts)
    assert np.isclose(check.held_out_rms[2], pooled, rtol=1e-9)
    assert check.held_out_count[2] == 3 * np.sum(fold == 2)


def test_noise_only_generalises_and_too_many_parameters_do_not(robots, sequence_data):
    truth, start = robots
    noise = cross_validate(start, sequence_data, 4, free="base,platform", **SIGMAS)
    assert noise.ratio < GENERALISATION_RATIO and noise.warning is None and noise.summary()["generalises"]
    # 25 random poses for 36 parameters: the fits explain their own poses far better than the others
    few = simulate(truth, random_poses(truth, 25, rng=2), noise_encoder=1e-3, noise_sensor=1e-3, rng=2)
    over = cross_validate(start, few, 5, free="base,platform", **SIGMAS)
    assert over.ratio > GENERALISATION_RATIO and "does not generalise" in over.warning
    summary = over.summary()
    assert summary["units"] == "mm" and len(summary["per_fold"]) == 5 and not summary["generalises"]


def test_bad_fold_counts_are_refused(robots, sequence_data):
    _, start = robots
    with pytest.raises(UsageError, match="at least 2 folds"):
        cross_validate(start, sequence_data, 1, free="base")


def test_cli_cross_validation_and_the_later_session_verdict(tmp_path, robots, sequence_data, monkeypatch):
    truth, start = robots
    monkeypatch.chdir(tmp_path)
    save_geometry(start, "start.toml")
    save_measurements(sequence_data, truth, "data.csv")
    few = simulate(truth, random_poses(truth, 25, rng=2), noise_encoder=1e-3, noise_sensor=1e-3, rng=2)
    save_measurements(few, truth, "few.csv")
    later = simulate(truth, paper_sequence(truth, steps=3, repeats=1), noise_encoder=1e-3, noise_sensor=1e-3, rng=9)
    save_measurements(later, truth, "later.csv")
    common = ["--free", "base,platform", "--sigma-encoder", "0.001", "--sigma-sensor", "0.001", "--quiet"]
    assert main(["calibrate", "start.toml", "data.csv", "-o", "cal.toml", "--summary", "s.json",
                 "--cross-validate", "3", *common]) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["cross_validation"]["folds"] == 3 and summary["prediction_rms"] > 0
    assert summary["cross_validation"]["residual_rms"] == summary["rms_residual"]
    assert main(["validate", "cal.toml", "later.csv", "--calibration-summary", "s.json", "--json", "v.json"]) == 0
    verdict = json.loads((tmp_path / "v.json").read_text())["generalisation"]
    assert verdict["generalises"] and verdict["calibration_prediction_rms"] == summary["prediction_rms"]
    # the over-parametrised calibration predicts a later session far worse than its own poses
    assert main(["calibrate", "start.toml", "few.csv", "-o", "few.toml", "--summary", "few.json", *common]) == 0
    assert main(["validate", "few.toml", "later.csv", "--calibration-summary", "few.json", "--json", "w.json"]) == 0
    assert not json.loads((tmp_path / "w.json").read_text())["generalisation"]["generalises"]
    assert main(["calibrate", "start.toml", "data.csv", "-o", "x.toml", "--cross-validate", "1", *common]) == 2
    assert main(["validate", "cal.toml", "later.csv", "--calibration-summary", "later.csv"]) == 2


def test_validate_predicts_with_one_forward_kinematics_as_prediction_rms_does(robots, sequence_data, tmp_path,
                                                                               monkeypatch):
    """``validate --calibration-summary``: the later session's prediction rms pooled from the validation's own
    readings (forward kinematics once), equal to :func:`prediction_rms`'s own FK route."""
    import hexcal.validate as validation
    from hexcal.crossval import prediction_rms

    truth, _ = robots
    later = simulate(truth, paper_sequence(truth, steps=3, repeats=1), noise_encoder=1e-3, noise_sensor=1e-3, rng=9)
    assert validate(truth, later).prediction_rms == pytest.approx(prediction_rms(truth, later), rel=1e-12)
    save_geometry(truth, tmp_path / "cal.toml")
    save_measurements(later, truth, tmp_path / "later.csv")
    (tmp_path / "s.json").write_text(json.dumps({"units": "mm", "prediction_rms": 1e-3}))
    calls = []
    solve = validation.forward_kinematics
    monkeypatch.setattr(validation, "forward_kinematics", lambda *a, **k: calls.append(1) or solve(*a, **k))
    monkeypatch.chdir(tmp_path)
    assert main(["validate", "cal.toml", "later.csv", "--calibration-summary", "s.json", "--json", "v.json"]) == 0
    assert len(calls) == 1
    verdict = json.loads((tmp_path / "v.json").read_text())["generalisation"]
    assert verdict["prediction_rms"] == pytest.approx(prediction_rms(truth, later), rel=1e-12)


def test_fold_fits_warn_once_and_show_progress(robots, sequence_data, caplog, monkeypatch):
    """A warning every fold fit gives (here a stated encoder sigma far below the replicate scatter) is said
    once, with the number of folds; the folds' progress goes through :class:`hexcal.progress.Progress`."""
    from hexcal import progress

    _, start = robots
    monkeypatch.setattr(progress, "DELAY", 0.0)
    monkeypatch.setattr(progress, "INTERVAL", 0.0)
    caplog.set_level(logging.WARNING, logger="hexcal")
    caplog.set_level(logging.INFO, logger="hexcal.progress")
    cross_validate(start, sequence_data, 4, free="base,platform", sigma_encoder=1e-4, sigma_sensor=1e-3)
    repeated = [r.getMessage() for r in caplog.records if "repeat only to" in r.getMessage()]
    assert len(repeated) == 1 and repeated[0].startswith("cross-validation, 4 of 4 fold fits: the encoder readings")
    lines = [r.getMessage() for r in caplog.records if r.name == "hexcal.progress"]
    assert lines[0].startswith("cross-validation: 1 of 4 folds")
    assert lines[-1].startswith("cross-validation: 4 folds in")


def test_no_data_set_at_all_is_one_data_error_for_calibrate_and_cross_validate():
    start = example_geometry("start")
    with pytest.raises(DataError, match=r"^no measurements given$"):
        calibrate(start, [], free="base")
    with pytest.raises(DataError, match=r"^no measurements given$"):
        cross_validate(start, [], 3, free="base")



def test_inputs_that_are_not_geometries_or_measurements_are_usage_errors_naming_the_argument(freehex_paper_data):
    start = example_geometry("start")
    geometry_expected = "geometry: expected a Geometry (hexcal.load_geometry), or one per session, got "
    for geometry, got in (("start.toml", "str"), (None, "NoneType"), ([start, "b.toml"], "str")):
        with pytest.raises(UsageError, match="^" + re.escape(geometry_expected + got) + "$"):
            calibrate(geometry, freehex_paper_data, free="base")
    data_expected = "data: expected Measurements (hexcal.load_measurements), or one per session, got "
    for data, got in ((None, "NoneType"), (np.zeros((5, 9)), "ndarray"), ([freehex_paper_data, "b.csv"], "str")):
        with pytest.raises(UsageError, match="^" + re.escape(data_expected + got) + "$"):
            calibrate(start, data, free="base")
        with pytest.raises(UsageError, match="^" + re.escape(data_expected + got) + "$"):
            cross_validate(start, data, 3, free="base")
