"""Bad files and arguments on the command line: one line naming what and where, exit 2, no outputs.

Also: an input is never overwritten, outputs are complete or absent, and a calibration that did not
converge exits 1 with a summary that says why and no calibrated geometry.
"""

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from hexcal import DataError
from hexcal.cli import calibrate_command, main
from hexcal.io import save_geometry, save_measurements
from hexcal.simulation import paper_sequence, simulate


@pytest.fixture
def files(tmp_path, freehex, freehex_start, monkeypatch):
    """A working directory with start.toml, truth.toml and data.csv (37 poses, noise 1 um)."""
    monkeypatch.chdir(tmp_path)
    save_geometry(freehex_start, "start.toml")
    save_geometry(freehex, "truth.toml")
    data = simulate(freehex, paper_sequence(freehex, steps=3, repeats=1), noise_encoder=1e-3,
                    noise_sensor=1e-3, rng=1)
    save_measurements(data, freehex, "data.csv")
    return tmp_path


def _digest(paths):
    return {path: hashlib.sha256(Path(path).read_bytes()).hexdigest() for path in paths}


def _one_error_line(capsys, *fragments):
    """The single stderr line, checked to hold every fragment and no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and "error:" in lines[0], err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _replace_line(path, number, text):
    lines = Path(path).read_text().splitlines()
    lines[number - 1] = text
    Path(path).write_text("\n".join(lines) + "\n")


def _edit_cell(path, line, column, value):
    lines = Path(path).read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    Path(path).write_text("\n".join(lines) + "\n")


CALIBRATE = ["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml",
             "--summary", "summary.json", "--residuals", "residuals.csv", "--quiet"]
OUTPUTS = ("out.toml", "summary.json", "residuals.csv")


def _assert_no_outputs():
    assert [name for name in OUTPUTS if os.path.exists(name)] == []
    assert [name for name in os.listdir(".") if name.endswith(".tmp")] == []


# --------------------------------------------------------------------------------------------------
# reader errors


def _bad_encoder_text(_):
    _edit_cell("data.csv", 5, "l3", "abc")
    return ("data.csv", "line 5", "column l3", "'abc'")


def _infinite_encoder(_):
    _edit_cell("data.csv", 7, "l6", "inf")
    return ("data.csv", "line 7", "column l6", "not finite")


def _missing_encoder(_):
    _edit_cell("data.csv", 4, "l1", "")
    return ("data.csv", "line 4", "column l1", "missing")


def _short_row(_):
    _replace_line("data.csv", 9, "1,2,3")
    return ("data.csv", "line 9", "cells")


def _missing_sensor_column(freehex):
    lines = Path("data.csv").read_text().splitlines()
    name = freehex.sensor_names[1]
    lines[0] = lines[0].replace(f",{name},", ",other,")
    Path("data.csv").write_text("\n".join(lines) + "\n")
    return ("data.csv", "line 1", name)


def _unknown_geometry_key(_):
    text = Path("start.toml").read_text().replace("[[limb]]\n", "[[limb]]\nbogus = 1\n", 1)
    Path("start.toml").write_text(text)
    return ("start.toml", "[[limb]] 1", "'bogus'")


def _toml_syntax(_):
    Path("start.toml").write_text(Path("start.toml").read_text() + "units = = 3\n")
    return ("start.toml", "line")


def _wrong_count(_):
    text = Path("start.toml").read_text()
    start = text.index("base = [")
    end = text.index("]", start)
    Path("start.toml").write_text(text[:start] + "base = [1.0, 2.0" + text[end:])
    return ("start.toml", "[[limb]] 1", "'base'", "3 numbers")


def _no_geometry(_):
    os.remove("start.toml")
    return ("start.toml",)


def _binary_data(_):
    Path("data.csv").write_bytes(b"l1,l2\n\xff\xfe\n")
    return ("data.csv", "line 2", "UTF-8")


READER_ERRORS = [_bad_encoder_text, _infinite_encoder, _missing_encoder, _short_row, _missing_sensor_column,
                 _unknown_geometry_key, _toml_syntax, _wrong_count, _no_geometry, _binary_data]


@pytest.mark.parametrize("damage", READER_ERRORS, ids=lambda f: f.__name__.strip("_"))
def test_reader_error_names_file_and_place(files, freehex, capsys, damage):
    fragments = damage(freehex)
    kept = _digest([p for p in ("start.toml", "data.csv") if os.path.exists(p)])
    assert main(CALIBRATE) == 2
    _one_error_line(capsys, *fragments)
    _assert_no_outputs()
    assert _digest(list(kept)) == kept


@pytest.mark.parametrize("damage", [_bad_encoder_text, _infinite_encoder, _short_row, _binary_data],
                         ids=lambda f: f.__name__.strip("_"))
def test_fk_reader_error_names_file_and_place(files, freehex, capsys, damage):
    fragments = damage(freehex)
    assert main(["fk", "truth.toml", "--input", "data.csv", "-o", "poses.csv"]) == 2
    _one_error_line(capsys, *fragments[:2])
    assert not os.path.exists("poses.csv")


# --------------------------------------------------------------------------------------------------
# inputs are never overwritten


@pytest.mark.parametrize("option,target", [
    ("-o", "start.toml"), ("-o", "./data.csv"), ("--summary", "data.csv"), ("--summary", "start.toml"),
    ("--residuals", "data.csv"), ("--report", "start.toml"), ("-o", "link.csv")])
def test_output_equal_to_an_input_is_refused(files, capsys, option, target):
    os.symlink("data.csv", "link.csv")
    kept = _digest(["start.toml", "data.csv"])
    argv = ["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml"]
    argv = argv[:-2] + [option, target] + ([] if option == "-o" else ["-o", "out.toml"])
    assert main(argv) == 2
    _one_error_line(capsys, "refusing to overwrite input file")
    assert _digest(["start.toml", "data.csv"]) == kept
    assert not os.path.exists("out.toml")


def test_two_outputs_with_one_name_are_refused(files, capsys):
    assert main(["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml",
                 "--summary", "out.toml"]) == 2
    _one_error_line(capsys, "different")
    assert not os.path.exists("out.toml")


# --------------------------------------------------------------------------------------------------
# outputs are complete or absent


def test_output_in_missing_directory_is_refused_before_anything_is_written(files, capsys):
    argv = ["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml",
            "--summary", "nowhere/summary.json"]
    assert main(argv) == 2
    _one_error_line(capsys, "nowhere", "does not exist")
    assert not os.path.exists("out.toml")



@pytest.mark.parametrize("argv", [
    ["simulate", "truth.toml", "-o", "nowhere/data.csv"],
    ["analyze", "start.toml", "data.csv", "--free", "base", "--json", "nowhere/a.json"],
    ["validate", "truth.toml", "data.csv", "--json", "nowhere/v.json"],
    ["fk", "truth.toml", "--input", "data.csv", "-o", "nowhere/poses.csv"],
    ["design", "start.toml", "--count", "8", "--free", "base", "-o", "nowhere/poses.csv"],
    ["export", "truth.toml", "-o", "nowhere/robot.hal"],
])
def test_every_command_refuses_an_output_in_a_missing_directory_before_any_work(files, capsys, argv):
    """The same check as calibrate's, before the work (it was an OSError at the end, after it)."""
    assert main(argv) == 2
    _one_error_line(capsys, f"{argv[-1]}: cannot write: directory", "does not exist")
    assert not os.path.exists("nowhere")

def test_output_naming_a_directory_is_refused(files, capsys):
    os.mkdir("results")
    assert main(["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "results"]) == 2
    _one_error_line(capsys, "results", "directory")


def test_calibration_failing_midway_leaves_no_output(files, capsys, monkeypatch):
    def failing(*args, **kwargs):
        raise DataError("simulated failure inside the solver")

    monkeypatch.setattr(calibrate_command, "calibrate", failing)
    assert main(CALIBRATE) == 2
    _one_error_line(capsys, "simulated failure")
    _assert_no_outputs()


def test_data_error_found_before_solving_leaves_no_output(files, capsys):
    _edit_cell("data.csv", 6, "bb2", "-3.5")
    assert main(CALIBRATE) == 2
    _one_error_line(capsys, "data.csv", "line 6", "bb2", "positive")
    _assert_no_outputs()


def test_existing_output_survives_a_failed_run(files, capsys):
    Path("out.toml").write_text("# an earlier result\n")
    _edit_cell("data.csv", 3, "l2", "x")
    assert main(["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml"]) == 2
    capsys.readouterr()
    assert Path("out.toml").read_text() == "# an earlier result\n"


def test_not_converged_writes_summary_with_reason_but_no_geometry(files, capsys):
    assert main(["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml",
                 "--summary", "summary.json", "--max-iterations", "2"]) == 1
    out = capsys.readouterr().out
    assert "NOT converged" in out and "iteration limit" in out and "out.toml not written" in out
    assert not os.path.exists("out.toml")
    summary = json.loads(Path("summary.json").read_text())
    assert summary["converged"] is False
    assert summary["status"] == "iteration-limit"
    assert "iteration limit 2" in summary["message"]


def test_not_converged_geometry_only_on_request(files, capsys):
    assert main(["calibrate", "start.toml", "data.csv", "--free", "base", "-o", "out.toml",
                 "--max-iterations", "2", "--write-unconverged", "--quiet"]) == 1
    assert os.path.exists("out.toml")
    assert capsys.readouterr().out == ""


def test_converged_writes_every_output(files, capsys):
    assert main(CALIBRATE) == 0
    assert all(os.path.getsize(name) > 0 for name in OUTPUTS)
    summary = json.loads(Path("summary.json").read_text())
    assert summary["converged"] is True
    rows = Path("residuals.csv").read_text().splitlines()
    assert len(rows) == 1 + summary["poses"]


# --------------------------------------------------------------------------------------------------
# bad arguments


BAD_ARGUMENTS = [
    (["--free", "base,foo"], ("unknown parameter group", "'foo'")),
    (["--free", ""], ("no parameter group",)),
    (["--free", "base,limb3.platfrom.z"], ("'limb3.platfrom.z'", "did you mean 'limb3.platform.z'")),
    (["--free", "base", "--fix", "limb1.platform.z"], ("fix", "'limb1.platform.z' is not free")),
    (["--free", "base", "--fix", "limb1.base.zz"], ("fix", "did you mean 'limb1.base.z'")),
    (["--free", "limb1.base.z", "--fix", "limb1.base.z"], ("every free parameter is fixed",)),
    (["--free", "base", "--method", "magic"], ("--method", "magic")),
    (["--free", "base", "--sigma-sensor", "-1"], ("--sigma-sensor", "-1")),
    (["--free", "base", "--sigma-sensor", "0"], ("--sigma-sensor",)),
    (["--free", "base", "--sigma-encoder", "nan"], ("--sigma-encoder", "nan")),
    (["--free", "base", "--sigma-encoder", "inf"], ("--sigma-encoder",)),
    (["--free", "base", "--frame-joints", "1,1,2"], ("--frame-joints", "1,1,2")),
    (["--free", "base", "--frame-joints", "1,2,7"], ("--frame-joints",)),
    (["--free", "base", "--frame-joints", "a,b,c"], ("--frame-joints",)),
    (["--free", "base", "--method", "paper", "--loss", "huber"], ("paper", "robust loss")),
    (["--free", "base", "--loss", "tukey"], ("--loss", "tukey")),
    (["--free", "base", "--f-scale", "-2"], ("--f-scale",)),
    (["--free", "base", "--max-iterations", "0"], ("--max-iterations",)),
    (["--free", "base", "--tolerance", "nan"], ("--tolerance",)),
    (["--free", "base", "--frame", "upside-down"], ("--frame",)),
    (["--free", "sensors,targets,tracker-frames"], ("tracker-frames",)),
]


@pytest.mark.parametrize("extra,fragments", BAD_ARGUMENTS, ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_bad_argument_is_one_clear_line(files, capsys, extra, fragments):
    assert main(["calibrate", "start.toml", "data.csv", "-o", "out.toml", *extra]) == 2
    _one_error_line(capsys, *fragments)
    assert not os.path.exists("out.toml")


@pytest.mark.parametrize("argv,fragment", [
    (["simulate", "truth.toml", "-o", "sim.csv", "--noise-sensor", "-1"], "--noise-sensor"),
    (["simulate", "truth.toml", "-o", "sim.csv", "--count", "5"], "--count"),
    (["simulate", "missing.toml", "-o", "sim.csv"], "missing.toml"),
    (["ik", "truth.toml", "1", "2", "3"], "six values"),
    (["ik", "truth.toml", "0", "0", "0", "0", "0", "nan"], "nan"),
    (["fk", "truth.toml", "--input", "data.csv"], "-o"),
    (["fk", "truth.toml", "--input", "data.csv", "-o", "data.csv"], "refusing to overwrite"),
    (["fk", "truth.toml", "--input", "absent.csv", "-o", "poses.csv"], "absent.csv"),
])
def test_kinematics_bad_arguments(files, capsys, argv, fragment):
    kept = _digest(["truth.toml", "data.csv"])
    assert main(argv) == 2
    _one_error_line(capsys, fragment)
    assert _digest(["truth.toml", "data.csv"]) == kept
    assert not os.path.exists("sim.csv") and not os.path.exists("poses.csv")


def test_sensor_sigma_from_geometry_file_must_be_positive(files, capsys):
    text = Path("start.toml").read_text().replace("[[sensor]]\n", "[[sensor]]\nsigma = -0.001\n", 1)
    Path("start.toml").write_text(text)
    assert main(CALIBRATE) == 2
    line = _one_error_line(capsys, "start.toml")
    assert "sigma" in line
    _assert_no_outputs()


def test_nan_cells_in_sensor_columns_are_not_errors(files, freehex, capsys):
    _edit_cell("data.csv", 4, freehex.sensor_names[0], "nan")
    _edit_cell("data.csv", 8, freehex.sensor_names[2], "")
    assert main(CALIBRATE) == 0
    residuals = Path("residuals.csv").read_text().splitlines()
    header = residuals[0].split(",")
    assert residuals[3].split(",")[header.index(freehex.sensor_names[0])] == ""
    assert np.isfinite(float(residuals[3].split(",")[header.index("l1")]))


# --------------------------------------------------------------------------------------------------
# the same checks in the library


@pytest.mark.parametrize("options,fragment", [
    ({"method": "magic"}, "method"), ({"frame": "x"}, "frame"), ({"frame_joints": (1, 1, 2)}, "frame joints"),
    ({"method": "paper", "loss": "huber"}, "robust loss"), ({"max_iterations": 0}, "max_iterations"),
    ({"f_scale": float("nan")}, "f_scale"), ({"f_scale": -1.0}, "f_scale"), ({"loss": "tukey"}, "loss"),
    ({"sigma_sensor": -1.0}, "sigma"), ({"sigma_encoder": 0.0}, "sigma"), ({"sigma_sensor": float("nan")}, "sigma"),
    ({"tolerance": -1e-6}, "tolerance"), ({"tolerance": float("nan")}, "tolerance"), ({"free": "foo"}, "'foo'"),
])
def test_library_argument_errors(freehex, freehex_start, options, fragment):
    from hexcal import UsageError, calibrate

    data = simulate(freehex, paper_sequence(freehex, steps=2, repeats=1))
    options = {"free": "base", **options}
    with pytest.raises(UsageError, match=fragment):
        calibrate(freehex_start, data, **options)
