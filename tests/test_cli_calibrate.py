"""``hexcal calibrate`` in-process through ``hexcal.cli.main``: outputs, feeding back, exit codes."""

import hashlib
import json
import sys
import time
from datetime import UTC, datetime

import numpy as np
import pytest

import hexcal
from hexcal import io
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.geometry import pack


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The Free-Hex truth and Table 2 start as files, and noise-free paper-sequence data of the truth."""
    folder = tmp_path_factory.mktemp("calibrate")
    truth, start, data = folder / "truth.toml", folder / "start.toml", folder / "data.csv"
    io.save_geometry(example_geometry("reference"), truth)
    io.save_geometry(example_geometry("start"), start)
    assert main(["simulate", str(truth), "-o", str(data)]) == 0
    return truth, start, data


def digest(*paths):
    return [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]


def test_calibrate_writes_geometry_and_summary_and_feeds_back(files, tmp_path, capsys):
    truth, start, data = files
    capsys.readouterr()
    calibrated, summary = tmp_path / "calibrated.toml", tmp_path / "summary.json"
    code, out, _ = run(capsys, "calibrate", start, data, "-o", calibrated, "--free", "base,platform",
                       "--summary", summary)
    assert code == 0
    assert out.startswith("converged")
    result = io.load_geometry(calibrated)
    assert np.max(np.abs(pack(result) - pack(io.load_geometry(truth)))) < 1e-6
    report = json.loads(summary.read_text())
    assert report["converged"] is True and report["method"] == "ml" and report["free"] == ["base", "platform"]
    assert report["parameters"] == report["identifiable"] == 36
    assert set(report["std"]) == set(result.layout.names[:36])

    again, again_summary = tmp_path / "again.toml", tmp_path / "again.json"
    code, _, _ = run(capsys, "calibrate", calibrated, data, "-o", again, "--free", "base,platform",
                     "--summary", again_summary)
    assert code == 0
    assert json.loads(again_summary.read_text())["iterations"] <= 3
    assert np.max(np.abs(pack(io.load_geometry(again)) - pack(result))) < 1e-6


def test_not_converged_exits_1_and_writes_no_geometry(files, tmp_path, capsys):
    _, start, data = files
    calibrated, summary = tmp_path / "calibrated.toml", tmp_path / "summary.json"
    code, out, _ = run(capsys, "calibrate", start, data, "-o", calibrated, "--free", "base,platform",
                       "--max-iterations", 1, "--summary", summary)
    assert code == 1
    assert not calibrated.exists()
    assert "not written" in out
    report = json.loads(summary.read_text())
    assert report["converged"] is False and report["iterations"] == 1 and "limit" in report["message"]
    code, _, _ = run(capsys, "calibrate", start, data, "-o", calibrated, "--free", "base,platform",
                     "--max-iterations", 1, "--write-unconverged")
    assert code == 1 and calibrated.exists()


@pytest.mark.parametrize("change", [
    ("--free", "base,elbows"),
    ("--method", "magic"),
    ("--sigma-encoder", "-0.001"),
    ("--sigma-sensor", "0"),
    ("--max-iterations", "0"),
    ("-o", "DATA"),
    ("-o", "START"),
])
def test_bad_input_exits_2_with_one_line(files, tmp_path, capsys, change):
    _, start, data = files
    calibrated = tmp_path / "calibrated.toml"
    arguments = {"-o": str(calibrated), "--free": "base,platform"}
    option, value = change
    arguments[option] = {"DATA": str(data), "START": str(start)}.get(value, value)
    argv = ["calibrate", start, data] + [item for pair in arguments.items() for item in pair]
    before = digest(start, data)
    code, _, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in err
    assert digest(start, data) == before
    assert not calibrated.exists()


def test_unknown_group_is_named(files, tmp_path, capsys):
    _, start, data = files
    code, _, err = run(capsys, "calibrate", start, data, "-o", tmp_path / "c.toml", "--free", "base,elbows")
    assert code == 2 and "elbows" in err


def test_start_frame_leaves_nothing_undetermined(files, tmp_path, capsys):
    # both frames free: the fit to the start fixes the 12 directions the data cannot see
    _, start, data = files
    summary = tmp_path / "summary.json"
    code, out, _ = run(capsys, "calibrate", start, data, "-o", tmp_path / "c.toml", "--summary", summary,
                       "--free", "base,platform,sensors,targets", "--frame", "start")
    assert code == 0
    assert "12 direction(s) the data cannot see (fixed by the frame convention" in out
    assert "undetermined" not in out
    report = json.loads(summary.read_text())
    assert report["undetermined"] == [] and report["held"] == [] and report["identifiable"] == 42
    assert all(value > 0 for value in report["std"].values())


@pytest.mark.parametrize("command", [["calibrate", "{start}", "{data}", "-o", "{out}/c.toml", "--free", "base",
                                      "--summary", "{out}/s.json", "--report", "{out}/r.html"],
                                     ["reproduce", "-o", "{out}/study", "--quick", "--workers", "1"]])
def test_a_missing_plot_extra_is_found_before_any_work(files, tmp_path, capsys, monkeypatch, command):
    _, start, data = files
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed: import raises ImportError
    began = time.perf_counter()
    code, out, err = run(capsys, *[part.format(start=start, data=data, out=tmp_path) for part in command])
    assert code == 2
    assert err.strip() == "hexcal: error: plots need matplotlib: pip install 'hexcal[plot]'"
    assert out == "" and list(tmp_path.iterdir()) == []
    assert time.perf_counter() - began < 5  # refused at once, not after the calibrations


def test_the_calibrated_file_is_named_compact_and_says_how_it_was_made(files, tmp_path, capsys):
    _, start, data = files
    calibrated, summary = tmp_path / "calibrated.toml", tmp_path / "summary.json"
    before = datetime.now(UTC).replace(second=0, microsecond=0)
    code, _, err = run(capsys, "calibrate", start, data, "-o", calibrated, "--free", "base", "--summary", summary)
    assert code == 0, err
    text = calibrated.read_text()
    facts = json.loads(summary.read_text())
    header = [line[2:] for line in text.splitlines() if line.startswith("# ")]
    assert header[0].startswith(f"Calibrated by hexcal {hexcal.__version__} on ")
    stamp = datetime.strptime(header[0].split(" on ")[1], "%Y-%m-%d %H:%M UTC").replace(tzinfo=UTC)
    assert before <= stamp <= datetime.now(UTC)
    assert header[1].startswith("method ml, free base: 18 parameters, ")
    assert f"chi2/dof {facts['chi2_per_dof']:.4g}, rms residual {facts['rms_residual']:.4g} mm" in header[1]
    assert header[2:4] == [f"start: {start}", f"data: {data}"]
    geometry = io.load_geometry(calibrated)
    assert geometry.name == f"{io.load_geometry(start).name} calibrated"
    assert len(text.splitlines()) <= len(io.toml_text(io.geometry_to_dict(geometry)).splitlines()) + len(header)
    assert "base = [" in text and "],\n" not in text  # vectors on one line
    # calibrating the calibrated file again keeps one "calibrated"
    again = tmp_path / "again.toml"
    assert run(capsys, "calibrate", calibrated, data, "-o", again, "--free", "base")[0] == 0
    assert io.load_geometry(again).name == geometry.name


def test_output_suffix_and_repeated_data_files_are_refused_before_work(files, tmp_path, capsys):
    _, start, data = files
    code, _, err = run(capsys, "calibrate", start, data, "-o", tmp_path / "result.yaml", "--free", "base",
                       "--summary", tmp_path / "s.json")
    assert code == 2 and "result.yaml: a geometry file is written as TOML (.toml) or JSON (.json)" in err
    code, _, err = run(capsys, "calibrate", start, data, data.parent / "." / data.name, "-o", tmp_path / "c.toml",
                       "--free", "base", "--summary", tmp_path / "s.json")
    assert code == 2 and "data files:" in err and "given twice" in err
    assert list(tmp_path.iterdir()) == []
    code, _, err = run(capsys, "calibrate", start, data, "-o", tmp_path / "c.json", "--free", "base")
    assert code == 0, err
    assert json.loads((tmp_path / "c.json").read_text())["name"].endswith(" calibrated")
