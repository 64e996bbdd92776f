"""docs/formats.md is the reference of every file hexcal reads and writes: every key the code reads or
writes is documented there, and its examples load."""

import inspect
import json
import re
from pathlib import Path

import numpy as np
import pytest

from hexcal import calibrate, io
from hexcal.calibration import CalibrationResult
from hexcal.cli import main
from hexcal.kinematics import encoder_readings
from hexcal.simulation import paper_sequence, simulate
from test_sessions import two_sessions
from test_trackers import with_trackers

ROOT = Path(__file__).resolve().parents[1]
DOCUMENT = (ROOT / "docs" / "formats.md").read_text(encoding="utf-8")


def part(title: str) -> str:
    """The text of the section (``## title``) or subsection (``### title``) of the document, up to the
    next heading (a ``#`` line inside a code block is not one)."""
    lines, inside, fenced = [], False, False
    for line in DOCUMENT.splitlines(keepends=True):
        fenced ^= line.startswith("```")
        heading = not fenced and re.match(r"#{1,3} ", line)
        if heading:
            if inside:
                break
            inside = line.rstrip("\n").split(" ", 1)[1] == title
        elif inside:
            lines.append(line)
    assert lines, title
    return "".join(lines)


def table_keys(text: str) -> set[str]:
    """The keys a markdown table of ``text`` documents: the backquoted first cell of each row."""
    return set(re.findall(r"^\| `([^`]+)` \|", text, re.MULTILINE))


def code_blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, re.DOTALL)


# -- the summary --------------------------------------------------------------------------------------


def _extra_keys() -> set[str]:
    """Summary keys written only in some cases (through ``extra``, or conditionally by ``summary()``),
    read from the source."""
    keys = set(re.findall(r'\*\*\(\{"(\w+)":', inspect.getsource(CalibrationResult.summary)))
    for path in (ROOT / "src" / "hexcal").rglob("*.py"):
        source = path.read_text(encoding="utf-8")
        keys.update(re.findall(r'extra\["(\w+)"\]', source))
        for literal in re.findall(r"extra = \{(.*?)\}", source, re.DOTALL):
            keys.update(re.findall(r'"(\w+)":', literal))
        for call in re.findall(r"dict\(result\.extra, (.*?)\)", source, re.DOTALL):
            keys.update(re.findall(r"(\w+)=", call))
    return keys


@pytest.fixture(scope="module")
def summaries(freehex, freehex_start, freehex_paper_data):
    """Summaries of an ml and a paper-method calibration, of one with a fixed parameter and of one with
    per-session tracker frames."""
    rng = np.random.default_rng(15)
    found = [calibrate(freehex_start, freehex_paper_data, free="base", method=method).summary()
             for method in ("ml", "paper")]
    found.append(calibrate(freehex_start, freehex_paper_data, free="base", fix="limb1.base.z").summary())
    truth = with_trackers(freehex, rng, kinds=("pose",))
    data, _ = two_sessions(truth, rng, count=20)
    found.append(calibrate(truth, data, free="tracker-frames", per_session=("tracker-frames",)).summary())
    return found


def test_every_summary_key_is_documented(summaries, freehex_start, freehex_paper_data, tmp_path):
    documented = table_keys(part("Summary JSON"))
    # the command line adds its own keys
    io.save_geometry(freehex_start, tmp_path / "start.toml")
    io.save_measurements(freehex_paper_data, freehex_start, tmp_path / "data.csv")
    main(["calibrate", str(tmp_path / "start.toml"), str(tmp_path / "data.csv"), "--free", "base", "--quiet",
          "--cross-validate", "2", "-o", str(tmp_path / "out.toml"), "--summary", str(tmp_path / "summary.json")])
    command = json.loads((tmp_path / "summary.json").read_text())
    assert "cross_validation" in command
    written = set(command).union(*(set(summary) for summary in summaries))
    assert {"session_frames", "paper_std", "fixed", "cost_history"} <= written  # each kind of run did run
    assert {"priors", "fixed", "mirror", "step_halvings"} <= _extra_keys()  # the source scan sees the rare ones
    missing = sorted((written | _extra_keys()) - documented)
    assert not missing, f"summary keys not documented in docs/formats.md: {missing}"


def test_the_entries_of_the_summary_lists_and_tables_are_documented(summaries):
    text = part("Summary JSON")
    summary = summaries[0]
    entries = set(next(iter(summary["residuals"].values())))
    entries |= set(summary["unidentifiable"][0][0]) if summary["unidentifiable"] else {"parameter", "coefficient"}
    # an outlier's (result, diagnostics)
    entries |= {"pose", "line", "sensor", "residual", "normalized", "gross", "left_out", "read"}
    missing = sorted(key for key in entries if f"`{key}`" not in text and f'"{key}"' not in text)
    assert not missing, missing


def test_the_summary_example_is_json_with_documented_keys(summaries):
    example = json.loads(code_blocks(part("Summary JSON"), "json")[0])
    assert set(example) <= table_keys(part("Summary JSON"))
    assert set(example) <= set(summaries[0])  # every key of the example is one an ml calibration writes


# -- the geometry file --------------------------------------------------------------------------------


@pytest.mark.parametrize(("title", "keys"), [
    ("Geometry file (TOML or JSON)", set(io._TOP_KEYS)),
    ("`[[limb]]`", set(io._LIMB_KEYS)),
    ("`[[sensor]]`", set(io._SENSOR_KEYS)),
    ("`[encoder]`", set(io._ENCODER_KEYS)),
    ("`[[tracker]]`", set(io._TRACKER_ANY_KEYS)),
])
def test_every_geometry_key_is_documented(title, keys):
    documented = {key.strip("[]") for key in table_keys(part(title))}  # tables are written `[[limb]]`
    missing = sorted(keys - documented)
    assert not missing, f"geometry keys not documented in docs/formats.md ({title}): {missing}"


# -- the worked example -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tracker_example(tmp_path_factory):
    """The worked tracker example's geometry and data, loaded from the document's code blocks."""
    text = part("A worked tracker example")
    directory = tmp_path_factory.mktemp("formats")
    (geometry_text,), (data_text,) = code_blocks(text, "toml"), code_blocks(text, "csv")
    (directory / "robot.toml").write_text(geometry_text)
    (directory / "data.csv").write_text(data_text)
    geometry = io.load_geometry(directory / "robot.toml")
    return geometry, io.load_measurements(directory / "data.csv", geometry)


def test_the_tracker_example_loads(tracker_example):
    geometry, data = tracker_example
    assert geometry.units == "m" and [t.kind for t in geometry.trackers] == ["pose", "point"]
    assert np.allclose(geometry.encoder_scale, 5e-7)
    assert data.count == 2 and data.labels == ("zero", "p2")
    assert np.isnan(data.trackers["mocap"][1]).all() and not np.isnan(data.trackers["lt"]).any()


def test_the_tracker_example_readings_are_those_of_its_geometry(tracker_example):
    """At the zero pose: the counts, the rigid body and the reflector as the geometry predicts them."""
    geometry, data = tracker_example
    zero = np.zeros((1, 6))
    assert np.abs(data.encoders[0] - encoder_readings(geometry, zero)[0]).max() < 1.0  # whole counts
    predicted = simulate(geometry, zero)
    assert np.allclose(data.trackers["mocap"][0], predicted.trackers["mocap"][0], atol=1e-7)
    assert np.allclose(data.trackers["lt"][0], predicted.trackers["lt"][0], atol=1e-7)


def test_the_measurement_example_loads(freehex, tmp_path):
    (example,) = code_blocks(part("Measurement file (CSV)"), "csv")
    path = tmp_path / "data.csv"
    path.write_text(example)
    data = io.load_measurements(path, freehex)
    assert data.labels == ("zero", "m1+1") and np.isnan(data.sensors[1, 1])
    # the readings are the Free-Hex's at the paper's first two poses, to the digits shown
    assert np.abs(data.sensors[0] - simulate(freehex, paper_sequence(freehex)[:1]).sensors[0]).max() < 1e-3
