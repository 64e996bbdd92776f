"""HTML reports: self-contained pages whose embedded images are real PNGs, written by the library and the CLI."""

import base64
import html
import re
import struct

import pytest

from hexcal import io
from hexcal.calibration import calibrate
from hexcal.cli import main
from hexcal.report import calibration_page, calibration_report
from hexcal.report.html import page, table
from hexcal.simulation import example_geometry, paper_sequence, simulate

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
    return calibrate(example_geometry("start"), data, free="base,platform,sensors,targets")


def test_calibration_page_embeds_four_figures_and_every_parameter(result):
    text = calibration_page(result)
    assert_self_contained(text)
    sizes = png_sizes(text)
    assert len(sizes) == 4 and all(w > 100 and h > 100 for w, h in sizes)
    for name in result.parameter_names:
        assert f">{name}</td>" in text
    assert "held by the frame" in text  # the 54-parameter set leaves both frames free
    assert html.escape(result.frame) in text
    for sensor in ("bb1", "bb2", "bb3", "l6"):
        assert f">{sensor}</td>" in text


def test_calibration_report_is_written_atomically(result, tmp_path):
    target = tmp_path / "report.html"
    calibration_report(result, target)
    assert target.read_text() == calibration_page(result)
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
    assert len(png_sizes(text)) == 4
    assert "limb6.base.z" in text
