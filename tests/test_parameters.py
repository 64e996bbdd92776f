"""Single parameters free or fixed: names beside groups in ``free``, ``fix``, and their errors.

A start that is off only in some named parameters, calibrated with exactly those free, must reach the
truth from noise-free data; with one of them left out it must not (so the names do select).
"""

import json
import logging

import numpy as np
import pytest

from hexcal import UsageError
from hexcal.analysis import analyze
from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.io import save_geometry, save_measurements
from hexcal.simulation import paper_sequence, simulate


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR, logger="hexcal")


@pytest.fixture(scope="module")
def truth():
    return example_geometry("reference")


@pytest.fixture(scope="module")
def data(truth):
    return simulate(truth, paper_sequence(truth, steps=5))


def _moved(geometry, changes: dict):
    """``geometry`` with the named parameters moved by the given amounts (length units)."""
    layout = geometry.layout
    values = pack(geometry)
    for name, change in changes.items():
        values[layout.index(name)] += change
    return unpack(geometry, values)


def test_parse_orders_groups_then_names_and_drops_names_inside_groups(truth):
    layout = truth.layout
    assert layout.parse(" limb3.platform.z, offsets,base ,limb2.base.y") == ("base", "offsets", "limb3.platform.z")
    assert layout.parse(["limb4.offset", "limb3.platform.z"]) == ("limb3.platform.z", "limb4.offset")


def test_select_removes_the_fixed_and_complete_groups_see_it(truth):
    layout = truth.layout
    chosen = layout.select("base,platform,limb2.offset", fix="limb1.base.z,platform")
    names = [layout.names[k] for k in chosen]
    assert len(names) == 18 and "limb1.base.z" not in names and "limb2.offset" in names
    assert not any(".platform." in n for n in names)
    assert layout.complete_groups(chosen) == ()
    assert layout.complete_groups(layout.select("base,limb2.offset")) == ("base",)
    assert layout.groups_of(chosen) == ("base", "offsets")


@pytest.mark.parametrize(("free", "fix", "fragments"), [
    ("base,limb3.platfrom.z", (), ("'limb3.platfrom.z'", "did you mean 'limb3.platform.z'")),
    ("bases", (), ("unknown parameter group 'bases'", "did you mean 'base'")),
    ("base", "limb1.platform.x", ("fix: 'limb1.platform.x' is not free",)),
    ("base", "limb9.base.x", ("fix: unknown parameter group 'limb9.base.x'",)),
    ("limb1.base.z", "base", ("every free parameter is fixed",)),
])
def test_unknown_or_inconsistent_names_are_refused_with_a_hint(truth, data, free, fix, fragments):
    with pytest.raises(UsageError) as raised:
        calibrate(truth, data, free=free, fix=fix)
    assert all(f in str(raised.value) for f in fragments), str(raised.value)


def test_named_parameters_recover_the_truth_and_the_fixed_stay(truth, data):
    # the base joints off by up to 2 mm, except limb1.base.z (true, and fixed), and limb3.platform.z off
    rng = np.random.default_rng(3)
    changes = {name: float(rng.uniform(-2, 2)) for name in truth.layout.names[:18] if name != "limb1.base.z"}
    start = _moved(truth, {**changes, "limb3.platform.z": 0.8})
    result = calibrate(start, data, free=("base", "limb3.platform.z"), fix=("limb1.base.z",))
    assert result.converged
    assert len(result.parameter_names) == 18 and "limb1.base.z" not in result.parameter_names
    assert result.free == ("base", "limb3.platform.z") and result.fixed == ("limb1.base.z",)
    assert np.abs(pack(result.geometry) - pack(truth)).max() < 1e-6
    assert result.geometry.base_joints[0, 2] == start.base_joints[0, 2]
    summary = result.summary()
    assert summary["free"] == ["base", "limb3.platform.z"] and summary["fixed"] == ["limb1.base.z"]
    # without the single name the platform joint's error stays: the fit is then far worse
    without = calibrate(start, data, free="base", fix="limb1.base.z")
    assert without.summary()["rms_residual"] > 100 * max(summary["rms_residual"], 1e-9)


def test_fixing_a_frame_coordinate_leaves_no_frame_convention(truth, data):
    # base and targets free: the base frame is invisible; fixing limb1.base.x pins one translation only
    result = calibrate(truth, data, free="base,targets", fix="limb1.base.x")
    assert result.held == () and "no frame convention" in result.frame
    assert len(result.unidentifiable) == 5 == len(result.undetermined)
    assert result.free_groups == ("targets",)


def test_analyze_takes_single_names_and_fix(truth, data):
    poses = paper_sequence(truth, steps=5)
    full = analyze(truth, poses, "base,platform")
    fixed = analyze(truth, poses, "base,platform", fix="limb3.platform.z,limb4.platform.z")
    assert len(fixed.parameters) == 34 and "limb3.platform.z" not in fixed.parameters
    full_std, fixed_std = full.std_by_name(), fixed.std_by_name()
    # the information of the others can only grow when some parameters are known
    assert all(fixed_std[n] <= full_std[n] * (1 + 1e-9) for n in fixed.parameters)
    assert fixed_std["limb5.platform.z"] < full_std["limb5.platform.z"]
    single = analyze(truth, poses, ["limb1.offset", "limb3.platform.z"])
    assert single.parameters == ("limb3.platform.z", "limb1.offset")


def test_cli_free_and_fix_names(tmp_path, truth, data, monkeypatch):
    monkeypatch.chdir(tmp_path)
    start = _moved(truth, {"limb3.platform.z": 0.5, "limb2.base.x": -0.7})
    save_geometry(start, "start.toml")
    save_measurements(data, truth, "data.csv")
    code = main(["calibrate", "start.toml", "data.csv", "-o", "cal.toml", "--free", "base,limb3.platform.z",
                 "--fix", "limb1.base.z", "--summary", "summary.json", "--quiet"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 0 and summary["parameters"] == 18 and summary["fixed"] == ["limb1.base.z"]
    assert "limb1.base.z" not in summary["std"] and "limb3.platform.z" in summary["std"]
    code = main(["analyze", "start.toml", "data.csv", "--free", "base,limb3.platform.z", "--fix", "limb1.base.z",
                 "--json", "analysis.json"])
    analysis = json.loads((tmp_path / "analysis.json").read_text())
    assert code == 0 and len(analysis["parameters"]) == 18 and "limb1.base.z" not in analysis["parameters"]
