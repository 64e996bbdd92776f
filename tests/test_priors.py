"""Priors from the drawing: tolerances as weighted equations ``(p - start) / tolerance`` in the ml fit.

Independent routes: a vanishing tolerance is the parameter fixed, an enormous one no prior at all; in
between, at small noise the estimate and covariance are the linear-Gaussian combination of the
unconstrained fit and the prior (``C = (H + Λ)^-1``, ``p = C (H p_ls + Λ p0)``), computed here from
the unconstrained fit alone. The rank stays the data's.
"""

import json
import logging

import numpy as np
import pytest

from hexcal.analysis import analyze
from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.errors import UsageError
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.io import load_geometry, save_geometry, save_measurements
from hexcal.simulation import paper_sequence, simulate

SIGMAS = {"sigma_encoder": 1e-3, "sigma_sensor": 1e-3}


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")


@pytest.fixture(scope="module")
def case():
    """The Free-Hex truth, a start 0.3-1 mm off in every joint, 1 µm noise on the paper's sequence."""
    truth = example_geometry("reference")
    rng = np.random.default_rng(11)
    values = pack(truth)
    values[:36] += rng.uniform(0.3, 1.0, 36) * rng.choice([-1, 1], 36)
    data = simulate(truth, paper_sequence(truth, steps=5), noise_encoder=1e-3, noise_sensor=1e-3, rng=5)
    return truth, unpack(truth, values), data


def test_a_vanishing_tolerance_fixes_and_an_enormous_one_changes_nothing(case):
    _, start, data = case
    free = "base,platform"
    plain = calibrate(start, data, free=free, **SIGMAS)
    fixed = calibrate(start, data, free=free, fix="limb3.platform.z", **SIGMAS)
    pinned = calibrate(start, data, free=free, prior={"limb3.platform.z": 1e-9}, **SIGMAS)
    loose = calibrate(start, data, free=free, prior={"platform": 1e6}, **SIGMAS)
    assert np.abs(pack(pinned.geometry) - pack(fixed.geometry)).max() < 1e-6
    assert pinned.priors["limb3.platform.z"]["share"] > 1 - 1e-6
    assert np.abs(pack(loose.geometry) - pack(plain.geometry)).max() < 1e-6
    assert max(entry["share"] for entry in loose.priors.values()) < 1e-6
    assert set(loose.priors) == {f"limb{i}.platform.{a}" for i in range(1, 7) for a in "xyz"}


def test_the_estimate_and_covariance_combine_data_and_prior_as_gaussians(case):
    _, start, data = case
    plain = calibrate(start, data, free="base,platform", **SIGMAS)
    tolerances = {"platform": 0.3, "limb2.platform.z": 0.05, "limb4.base.x": 0.2}
    result = calibrate(start, data, free="base,platform", prior=tolerances, **SIGMAS)
    names = list(plain.parameter_names)
    tolerance = np.full(len(names), np.inf)
    tolerance[[names.index(n) for n in names if ".platform." in n]] = 0.3
    tolerance[names.index("limb2.platform.z")] = 0.05
    tolerance[names.index("limb4.base.x")] = 0.2
    precision = np.diag(1 / tolerance**2)
    information = np.linalg.inv(plain.covariance)
    posterior = np.linalg.inv(information + precision)
    centre = pack(start)[:36]
    expected = posterior @ (information @ plain.parameters + precision @ centre)
    # both are linearisations at points 16 σ apart (the fit with and without the priors): they agree to
    # their curvature, a few per mille of the largest variance and a few hundredths of a σ
    std = np.sqrt(np.diag(posterior))
    assert np.abs(result.covariance - posterior).max() < 0.02 * np.diag(posterior).max()
    assert np.abs((result.parameters - expected) / std).max() < 0.1
    assert np.abs((plain.parameters - expected) / std).max() > 5
    shares = {n: result.priors[n]["share"] for n in result.priors}
    k = names.index("limb2.platform.z")
    assert np.isclose(shares["limb2.platform.z"], result.covariance[k, k] / 0.05**2, rtol=1e-9)
    assert shares["limb2.platform.z"] > shares["limb1.platform.x"]
    assert result.rank == plain.rank == 36


def test_priors_pin_what_the_data_cannot_see_without_hiding_it(case):
    truth, _, data = case
    free = "base,platform,sensors,targets"
    result = calibrate(truth, data, free=free, prior={"base": 1.0, "platform": 1.0, "sensors": 1.0, "targets": 1.0},
                       **SIGMAS)
    # 54 parameters, both frames invisible to the data: 42 identifiable, whatever the priors pin
    assert result.converged and result.rank == 42 and len(result.unidentifiable) == 12
    assert result.summary()["identifiable"] == 42 and result.undetermined == []
    assert all(0 < entry["share"] < 1 for entry in result.priors.values() if entry["std"] > 0)


def test_the_paper_method_refuses_priors(case):
    _, start, data = case
    with pytest.raises(UsageError, match="paper method has no prior"):
        calibrate(start, data, free="base", method="paper", prior={"base": 0.5})


def test_analyze_predicts_what_the_prior_pins(case):
    truth, _, _ = case
    poses = paper_sequence(truth)
    plain = analyze(truth, poses, "base,platform", **SIGMAS)
    pinned = analyze(truth, poses, "base,platform", prior={"platform": 0.1}, **SIGMAS)
    worst = max(plain.std_by_name()[f"limb{i}.platform.z"] for i in range(1, 7))
    assert worst > 0.3  # the paper's sequence barely sees the platform joints' z
    assert all(pinned.std_by_name()[f"limb{i}.platform.z"] < 0.1 for i in range(1, 7))
    assert all(pinned.priors[f"limb{i}.platform.z"]["share"] > 0.5 for i in range(1, 7))
    assert pinned.identifiable == plain.identifiable and pinned.to_dict()["priors"]


def test_the_geometry_files_table_applies_and_the_command_line_overrides_it(tmp_path, case, monkeypatch):
    truth, start, data = case
    monkeypatch.chdir(tmp_path)
    save_geometry(start.replace(tolerances={"platform": 0.2, "limb1.platform.z": 0.05}), "start.toml")
    save_measurements(data, truth, "data.csv")
    assert load_geometry("start.toml").tolerances == (("platform", (0.2, 0.2)), ("limb1.platform.z", (0.05, 0.05)))
    common = ["calibrate", "start.toml", "data.csv", "--free", "base,platform", "--sigma-encoder", "0.001",
              "--sigma-sensor", "0.001", "--quiet"]
    assert main([*common, "-o", "a.toml", "--summary", "a.json"]) == 0
    assert main([*common, "-o", "b.toml", "--summary", "b.json", "--prior", "limb1.platform.z=0.5,base=2"]) == 0
    first, second = (json.loads((tmp_path / f"{n}.json").read_text())["priors"] for n in "ab")
    assert first["limb1.platform.z"]["tolerance"] == 0.05 and first["limb2.platform.z"]["tolerance"] == 0.2
    assert second["limb1.platform.z"]["tolerance"] == 0.5 and second["limb2.base.x"]["tolerance"] == 2
    assert first["limb1.platform.z"]["share"] > second["limb1.platform.z"]["share"]
    assert main([*common, "-o", "c.toml", "--method", "paper", "--prior", "base=1"]) == 2
    assert main([*common, "-o", "d.toml", "--prior", "base=-1"]) == 2
    assert main(["analyze", "start.toml", "data.csv", "--free", "base,platform", "--prior", "limb1.platfrom.z=1"]) == 2
    # a geometry file without the table stays valid, and the calibrated file keeps the table
    assert load_geometry("a.toml").tolerances == load_geometry("start.toml").tolerances


def test_a_later_sessions_copy_takes_its_originals_tolerance_about_its_own_start():
    from hexcal.model.priors import prior_for
    from hexcal.model.sessions import SessionGeometry

    first = example_geometry()
    moved = first.replace(base_joints=first.base_joints + 5.0)
    work = SessionGeometry.from_sessions([first, moved], ("base",))
    free = np.array([work.layout.index("limb2.base.x"), work.layout.index("limb2.base.x~2"),
                     work.layout.index("limb1.platform.y")])
    prior = prior_for(first, free, {"base": 0.5, "limb1.platform.y": 0.2}, work=work)
    np.testing.assert_allclose(prior.tolerance, [0.5, 0.5, 0.2])
    np.testing.assert_allclose(prior.center, [first.base_joints[1, 0], moved.base_joints[1, 0],
                                              first.platform_joints[0, 1]])
    # one session: the start's own values and tolerances, the same with or without ``work``
    alone = prior_for(first, free[[0, 2]], {"base": 0.5, "limb1.platform.y": 0.2})
    same = prior_for(first, free[[0, 2]], {"base": 0.5, "limb1.platform.y": 0.2}, work=first)
    np.testing.assert_array_equal(alone.center, same.center)
    np.testing.assert_array_equal(alone.tolerance, same.tolerance)
