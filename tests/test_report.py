"""HTML reports: self-contained pages whose embedded images are real PNGs, written by the library and the CLI."""

import base64
import dataclasses
import html
import re
import struct

import numpy as np
import pytest

from hexcal import __version__, io
from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.report import calibration_header, calibration_page, calibration_report, plots, point_changes
from hexcal.report.html import page, table
from hexcal.simulation import paper_sequence, simulate
from test_sessions import two_sessions
from test_trackers import with_trackers

_IMAGE = re.compile(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"')


def png_sizes(text: str) -> list[tuple[int, int]]:
    """Width and height of every embedded PNG, read from its IHDR chunk (independent of matplotlib)."""
    sizes = []
    for encoded in _IMAGE.findall(text):
        data = base64.b64decode(encoded, validate=True)
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
        sizes.append(struct.unpack(">II", data[16:24]))
    return sizes


def assert_self_contained(text: str) -> None:
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    for external in ("http://", "https://", "<link", "<script", "url(", "src=\"file:", "@import"):
        assert external not in text, external
    assert len(re.findall(r"<img ", text)) == len(_IMAGE.findall(text)), "an image that is not an embedded PNG"


@pytest.fixture(scope="module")
def result():
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=5)
    # the true noise stated: the sigma used is then 1 µm exactly (unstated, it would be estimated)
    return calibrate(example_geometry("start"), data, free="base,platform,sensors,targets", sigma_encoder=0.001,
                     sigma_sensor=0.001)


@pytest.fixture(scope="module")
def text(result):
    return calibration_page(result)


_MADE = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC")


def cells(text: str, row: str) -> list[str]:
    """The cells of the table row whose first cell is ``row``."""
    match = re.search(rf"<tr><td[^>]*>{re.escape(row)}</td>(.*?)</tr>", text)
    assert match, row
    return [html.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", match.group(1))]


def test_calibration_page_embeds_full_width_figures_and_every_parameter(result, text):
    assert_self_contained(text)
    sizes = png_sizes(text)
    # convergence, plan, corrections, 3D, residuals, residuals against pose
    assert len(sizes) == 6 and all(w == plots.WIDTH * plots.DPI and h > 300 for w, h in sizes)
    for name in result.parameter_names:
        assert f">{name}</td>" in text
    assert "held by the frame" in text  # the 54-parameter set leaves both frames free
    assert html.escape(result.frame) in text
    for sensor in ("bb1", "bb2", "bb3", "l6"):
        assert f">{sensor}</td>" in text


def test_calibration_report_is_written_atomically(result, text, tmp_path):
    target = tmp_path / "report.html"
    calibration_report(result, target)
    assert _MADE.sub("", target.read_text()) == _MADE.sub("", text)
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


def test_html_cells_are_escaped():
    text = page("a <b>", [table(["x"], [["<script>"], [float("nan")], [True]])])
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert "<td></td>" in text and "<td>yes</td>" in text


def test_calibrate_command_writes_the_report(tmp_path):
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=6)
    start_path, data_path = tmp_path / "start.toml", tmp_path / "data.csv"
    io.save_geometry(example_geometry("start"), start_path)
    io.save_measurements(data, truth, data_path)
    report = tmp_path / "report.html"
    status = main(["calibrate", str(start_path), str(data_path), "--free", "base", "-o", str(tmp_path / "out.toml"),
                   "--report", str(report), "--quiet"])
    assert status == 0
    text = report.read_text()
    assert_self_contained(text)
    assert len(png_sizes(text)) == 6
    assert "limb6.base.z" in text
    assert cells(text, "inputs") == [f"{start_path}, {data_path}"]


def test_the_header_states_fit_noise_version_and_date(result):
    text = calibration_header(result, inputs=["start.toml", "day1.csv"])
    assert cells(text, "χ²/dof (about 1 when the σ used are right)") == [f"{result.chi2_per_dof:.4g}"]
    assert cells(text, "inputs") == ["start.toml, day1.csv"]
    assert cells(text, "hexcal") == [__version__]
    assert _MADE.fullmatch(cells(text, "made")[0])
    # the stated σ, 0.001 mm, beside the data's own estimate of it, its std and the replicate scatter
    assert cells(text, "encoder")[0] == "1 µm" and cells(text, "sensor")[0] == "1 µm"
    estimated = result.summary()["estimated_sigmas"]
    assert cells(text, "encoder")[1] == f"{1000 * estimated['encoder']:.3g} µm"
    assert cells(text, "encoder")[-1] == cells(text, "sensor")[-1] == "command line"  # the σ stated in calibrate()


def test_estimated_sigmas_are_shown_when_the_summary_has_them(result):
    estimated = dataclasses.replace(result, extra={"estimated_sigmas": {"encoder": 0.0012, "sensor": 0.0021},
                                                   "estimated_sigmas_std": {"encoder": 0.0001, "sensor": 0.0002}})
    text = calibration_header(estimated)
    assert ">estimated σ</th>" in text
    assert cells(text, "encoder") == ["1 µm", "1.2 µm", "0.1 µm"]
    assert cells(text, "sensor") == ["1 µm", "2.1 µm", "0.2 µm"]


def test_parameters_are_shown_to_their_sigma(result, text):
    std = result.std_by_name()
    held = set(result.held)
    calibrated = dict(zip(result.parameter_names, result.parameters, strict=True))
    for name in result.parameter_names:
        unit, start, shown, sigma, change = cells(text, name)
        if name in held:
            assert sigma == "held by the frame"
            continue
        # rounded to the second significant digit of sigma, at least: off by at most sigma / 20
        assert abs(float(shown) - calibrated[name]) <= std[name] / 20, (name, shown, std[name])
        assert abs(float(sigma) - std[name]) <= std[name] / 20
        assert abs(float(change) - (calibrated[name] - float(start))) <= std[name] / 20
        assert unit == "mm"


def test_per_session_parameters_are_shown_with_their_session(freehex):
    rng = np.random.default_rng(4)
    truth = with_trackers(freehex, rng, kinds=("pose",))
    data, second = two_sessions(truth, rng, count=20)
    result = calibrate(truth, data, free="tracker-frames", per_session=("tracker-frames",))
    text = calibration_page(result)
    # the second session's frame starts where its readings put the tracker (set up again: it is far
    # from the start's), the first's where the start geometry has it
    starts = (truth.trackers[0].frame[0], second.trackers[0].frame[0])
    for session, name in enumerate(("mocap.frame.x", "mocap.frame.x~2")):
        unit, start, shown, _sigma, _change = cells(text, name)
        assert unit == "mm" and float(start) == pytest.approx(starts[session], abs=1e-3)
        assert float(shown) == pytest.approx(result.session_geometries[session].trackers[0].frame[0], abs=1e-3)
    assert float(cells(text, "mocap.frame.x~2")[2]) == pytest.approx(second.trackers[0].frame[0], abs=1e-3)


def test_residuals_are_in_micrometres_in_the_table(result, text):
    statistics = result.residual_statistics()
    for name in ("l1", "bb2"):
        unit, rms, largest, sigma, count = cells(text, name)
        assert unit == "µm" and float(sigma) == 1.0 and int(count) == statistics[name]["count"]
        assert float(rms) == pytest.approx(1000 * statistics[name]["rms"], rel=5e-3)
        assert float(largest) == pytest.approx(1000 * statistics[name]["max"], rel=5e-3)


@pytest.fixture
def figures(monkeypatch):
    """The plots module returning its matplotlib figures instead of PNG bytes."""
    monkeypatch.setattr(plots, "_png", lambda figure: figure)
    return plots


def test_iterations_are_on_integer_ticks(figures):
    figure = figures.convergence_figure([("three iterations", {"ml": np.array([10.0, 1.0, 0.1, 0.09])})])
    ticks = figure.axes[0].get_xticks()
    assert len(ticks) >= 3 and np.all(ticks == np.round(ticks))


def test_the_plan_view_magnifies_corrections_and_labels_joints(figures):
    start = example_geometry("reference")
    moved_joints = start.platform_joints.copy()
    moved_joints[2] += [0.3, 0.4, 0.0]  # 0.5 mm on M3, invisible to scale on a 200 mm platform
    calibrated = start.replace(platform_joints=moved_joints)
    figure = figures.plan_figure([plots.PlanView("test", ("start", start), ("calibrated", calibrated))])
    base, platform = figure.axes
    assert "arrows: none" in base.get_title()
    factor = float(re.search(r"correction × (\d+)", platform.get_title()).group(1))
    assert 0.5 * factor >= 10  # the magnified arrow is visible: at least 10 mm on the plot
    labels = {t.get_text() for t in platform.texts}
    assert {f"M{i}" for i in range(1, 7)} <= labels and "S bb1" in labels
    joints, sensor_points = [c for c in platform.collections if hasattr(c, "U")]
    assert joints.U[2] == pytest.approx(0.3 * factor) and joints.V[2] == pytest.approx(0.4 * factor)  # as stated
    assert np.allclose(np.delete(joints.U, 2), 0) and np.allclose(sensor_points.U, 0)


def test_magnification_is_a_round_factor_that_makes_the_largest_visible():
    for largest in (1e-4, 3e-3, 0.07, 0.5, 4.0):
        factor = plots.magnification(np.array([[largest, 0.0], [largest / 10, 0.0]]), 200.0)
        assert f"{factor:g}"[0] in "125" and set(f"{factor:g}"[1:]) <= {"0"}
        assert 0.15 * 200.0 / 5 < largest * factor <= 0.15 * 200.0
    assert plots.magnification(np.array([[50.0, 0.0]]), 200.0) == 1.0


def test_point_changes_are_each_points_3d_change_with_its_sigma():
    start = example_geometry("reference")
    base = start.base_joints.copy()
    base[3] += [0.0, 2.0, 0.0]
    moved = start.replace(base_joints=base)
    std = {f"limb{i}.base.{a}": 0.1 * i for i in range(1, 7) for a in "xyz"}
    names, changes, sigmas = point_changes(start, moved, std)
    assert names == [f"F{i}" for i in range(1, 7)]  # only the free points
    assert changes == pytest.approx([0, 0, 0, 2.0, 0, 0])
    assert sigmas == pytest.approx([0.1 * i * np.sqrt(3) for i in range(1, 7)])
