"""``hexcal analyze``, ``design`` and ``plan`` run in-process through ``hexcal.cli.main``."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from hexcal import io
from hexcal.cli import main
from hexcal.design import design_poses
from hexcal.examples import example_geometry
from hexcal.geometry import Tracker
from hexcal.kinematics import encoder_readings
from hexcal.measurements import Measurements
from hexcal.simulation import outside_strokes, paper_sequence, paper_sequence_readings, simulate

POSE_COLUMNS = ["x", "y", "z", "alpha_deg", "beta_deg", "gamma_deg"]
ENCODERS = [f"l{i}" for i in range(1, 7)]


@pytest.fixture
def geometry_file(tmp_path):
    path = tmp_path / "freehex.toml"
    io.save_geometry(example_geometry(), path)
    return path


@pytest.fixture
def data_file(tmp_path):
    geometry = example_geometry()
    path = tmp_path / "data.csv"
    io.save_measurements(simulate(geometry, paper_sequence(geometry), 0.001, 0.001, rng=2), geometry, path)
    return path


def rows_of(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(line for line in file if not line.startswith("#")))


def columns(rows, names):
    return np.array([[float(row[name]) for name in names] for row in rows])


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_analyze_full_set_json(tmp_path, geometry_file, data_file, capsys):
    output = tmp_path / "analysis.json"
    code, out, err = run(capsys, "analyze", geometry_file, data_file, "--free", "base,platform,offsets,sensors,targets",
                         "--json", output)
    assert (code, err) == (0, "")
    assert out.startswith("48 of 60 identifiable")
    assert "unidentifiable: base frame rotation about z:" in out
    summary = json.loads(output.read_text())
    for key in ("parameters", "identifiable", "unidentifiable", "std", "singular_values", "condition_number",
                "observability", "count_rule", "correlations", "worst_joint_std", "failed_poses"):
        assert key in summary
    assert (summary["identifiable"], len(summary["parameters"]), len(summary["unidentifiable"])) == (48, 60, 12)
    assert summary["std"]["limb1.base.x"] == 0.0  # held by the paper convention
    assert summary["count_rule"]["holds"] and summary["failed_poses"] == []
    assert set(summary["observability"]) == {"O1", "O2", "O3", "O4"}


def test_analyze_shows_each_parameter_in_its_unit(tmp_path, data_file, capsys):
    # an encoder scale is dimensionless, a joint a length, a tracker frame's angle in degrees
    geometry = example_geometry().replace(trackers=(Tracker("mocap", "pose", [0.0] * 6, [0.0, 0.0, 50.0, 0, 0, 0]),))
    path = tmp_path / "tracked.toml"
    io.save_geometry(geometry, path)
    data = tmp_path / "tracked.csv"
    io.save_measurements(simulate(geometry, paper_sequence(geometry)), geometry, data)
    code, out, err = run(capsys, "analyze", path, data, "--free", "base,scale,tracker-frames")
    assert (code, err) == (0, "")
    units = {line.split()[0]: line.split()[-1] for line in out.splitlines()
             if line.split() and line.split()[0] in geometry.layout.names}
    assert (units["limb1.base.x"], units["limb1.scale"], units["mocap.frame.gamma"]) == ("mm", "dimensionless", "deg")
    assert [units[f"limb{i}.scale"] for i in range(1, 7)] == ["dimensionless"] * 6
    code, out, _ = run(capsys, "analyze", path, data, "--free", "scale")
    assert code == 0 and re.search(r"least certain limb\d\.scale \(±[0-9.]+e-0\d\)$", out.splitlines()[0])


def test_analyze_leaves_out_poses_that_fk_cannot_solve(tmp_path, geometry_file, capsys):
    geometry = example_geometry()
    data = simulate(geometry, paper_sequence(geometry, steps=5, repeats=1))
    encoders = data.encoders.copy()
    encoders[3, 0] = 500.0  # no pose has these limb lengths
    path = tmp_path / "bad.csv"
    io.save_measurements(Measurements(encoders=encoders, sensors=data.sensors), geometry, path)
    output = tmp_path / "a.json"
    code, _, err = run(capsys, "analyze", geometry_file, path, "--free", "base", "--json", output)
    assert code == 0
    assert err.startswith("hexcal: warning: forward kinematics failed for 1 of 61 poses")
    assert "pose 4 (line 5)" in err
    summary = json.loads(output.read_text())
    assert summary["failed_poses"] == ["4"] and summary["count_rule"]["n_p"] == 60


def test_analyze_bad_input(tmp_path, geometry_file, data_file, capsys):
    code, _, err = run(capsys, "analyze", geometry_file, data_file, "--free", "elbows")
    assert code == 2 and err.startswith("hexcal: error: unknown parameter group 'elbows'") and err.count("\n") == 1
    code, _, err = run(capsys, "analyze", geometry_file, data_file, "--free", "base", "--json", data_file)
    assert code == 2 and "refusing to overwrite" in err


def test_design_writes_commandable_poses_and_compares_with_the_paper(tmp_path, geometry_file, capsys):
    output = tmp_path / "poses.csv"
    code, out, err = run(capsys, "design", geometry_file, "--count", 20, "--free", "base,platform", "--seed", 3,
                         "--candidates", 600, "-o", output)
    assert (code, err) == (0, "")
    assert "wrote 20 poses" in out and "paper sequence (241 poses)" in out
    ratio = float(out.split("worst joint std is ")[1].split(" times")[0])
    assert ratio > 5
    rows = rows_of(output)
    assert list(rows[0]) == ["pose", *ENCODERS, "bb1", "bb2", "bb3", *POSE_COLUMNS]
    assert {row["bb1"] for row in rows} == {""}  # to be measured
    geometry = example_geometry()
    poses = columns(rows, POSE_COLUMNS)
    poses[:, 3:] = np.radians(poses[:, 3:])
    readings = columns(rows, ENCODERS)
    assert np.allclose(readings, encoder_readings(geometry, poses), atol=1e-9)
    assert not np.any(outside_strokes(geometry, readings))
    # the design's file is a valid measurement file and a valid plan input
    program = tmp_path / "program.csv"
    code, out, err = run(capsys, "plan", geometry_file, "--poses", output, "-o", program)
    assert (code, err) == (0, "")
    assert np.allclose(columns(rows_of(program), ENCODERS), readings, atol=1e-9)
    assert io.load_measurements(output, geometry).count == 20


def test_design_bad_input(tmp_path, geometry_file, capsys):
    code, _, err = run(capsys, "design", geometry_file, "--count", 5, "--free", "base,platform", "--candidates", 100,
                       "-o", tmp_path / "p.csv")
    assert code == 2 and "at least 12 poses" in err
    assert not (tmp_path / "p.csv").exists()
    code, _, err = run(capsys, "design", geometry_file, "--count", 0, "--free", "base", "-o", tmp_path / "p.csv")
    assert code == 2 and "--count" in err


def test_plan_paper_sequence(tmp_path, geometry_file, capsys):
    program = tmp_path / "program.csv"
    code, out, err = run(capsys, "plan", geometry_file, "--poses", "paper", "-o", program)
    assert (code, err) == (0, "")
    assert out.startswith("wrote 241 poses (paper sequence)")
    rows = rows_of(program)
    geometry = example_geometry()
    assert np.allclose(columns(rows, ENCODERS), paper_sequence_readings(geometry), atol=1e-9)
    assert rows[0]["pose"] == "1" and len(rows) == 241


def test_plan_names_every_pose_outside_the_strokes(tmp_path, geometry_file, capsys):
    program = tmp_path / "program.csv"
    code, out, err = run(capsys, "plan", geometry_file, "--poses", "paper", "--step", 4, "--max-joint-angle", 89,
                       "-o", program)
    assert code == 2 and not program.exists()
    # one short error line: the count, the first pose's problem, the next poses by name, where the rest are
    error = err.strip().splitlines()[-1]
    assert error.startswith("hexcal: error: paper sequence: 72 of 241 poses cannot be commanded")
    assert "pose row 9: limb 1 reads 62, outside its stroke [0, 60]; also poses row 10, row 11" in error
    assert "and 67 more (every pose that cannot be commanded is listed on stdout" in error
    assert len(error) < 400
    listed = out.splitlines()
    assert len(listed) == 72 and listed[0].startswith("pose row 9: limb 1 reads 62")
    assert listed[-1].startswith("pose row 241: limb 6 reads -10")


def test_plan_pose_file_errors_name_label_and_line(tmp_path, geometry_file, capsys):
    poses = tmp_path / "poses.csv"
    poses.write_text("# two poses\npose,x,y,z,alpha_deg,beta_deg,gamma_deg\n"
                     "home,0,0,0,0,0,0\nhigh,0,0,45,0,0,0\n")
    program = tmp_path / "program.csv"
    code, _, err = run(capsys, "plan", geometry_file, "--poses", poses, "-o", program)
    assert code == 2 and not program.exists()
    assert "1 of 2 poses cannot be commanded" in err and "pose high (line 4): limb 1 reads" in err
    code, _, err = run(capsys, "plan", geometry_file, "--poses", poses, "--max-joint-angle", 20, "-o", program)
    assert code == 2 and "pose home (line 3): limb 1 at" in err
    assert "deg to the base normal (limit 20 deg: given)" in err
    assert "the joint-angle limit 20 deg is below the zero pose's own largest joint angle (32.5 deg" in err
    code, _, err = run(capsys, "plan", geometry_file, "--poses", poses, "--steps", 3, "-o", program)
    assert code == 2 and "--steps applies to --poses paper only" in err
    code, _, err = run(capsys, "plan", geometry_file, "--poses", poses, "-o", poses)
    assert code == 2 and "refusing to overwrite" in err


def test_analyze_on_a_plan_predicts_what_design_predicted(tmp_path, geometry_file, capsys):
    # the plan's sensor cells are readings still to be taken, not missing ones
    plan, output = tmp_path / "plan.csv", tmp_path / "analysis.json"
    code, out, _ = run(capsys, "design", geometry_file, "--count", 20, "--free", "base,platform", "--seed", 3,
                       "--candidates", 600, "-o", plan)
    assert code == 0
    predicted = design_poses(example_geometry(), 20, "base,platform", rng=3, candidates=600).analysis
    assert f"{predicted.worst_joint[1]:.3g}" in out  # what the design command printed
    code, out, err = run(capsys, "analyze", geometry_file, plan, "--free", "base,platform", "--json", output)
    assert (code, err) == (0, "")
    assert "has no sensor reading at all" in out and "predicted as if every" in out
    summary = json.loads(output.read_text())
    assert summary["planned"] is True and summary["identifiable"] == 36
    assert summary["worst_joint_std"] == pytest.approx(predicted.worst_joint[1], rel=1e-6)
    np.testing.assert_allclose(list(summary["std"].values()), list(predicted.std_by_name().values()), rtol=1e-6)
    # and calibrating the plan as it is says what is wrong with it
    code, _, err = run(capsys, "calibrate", geometry_file, plan, "--free", "base,platform", "-o", tmp_path / "c.toml")
    assert code == 2 and "no sensor or tracker reading at all" in err and "take more poses" not in err


def test_analyze_leaves_out_the_missing_readings_of_a_partly_measured_plan(tmp_path, geometry_file, capsys):
    geometry = example_geometry()
    poses = paper_sequence(geometry, steps=5, repeats=1)
    data = simulate(geometry, poses)
    sensors = np.array(data.sensors)
    sensors[30:] = np.nan  # half measured
    path, output = tmp_path / "half.csv", tmp_path / "a.json"
    io.save_measurements(Measurements(encoders=data.encoders, sensors=sensors), geometry, path)
    code, out, _ = run(capsys, "analyze", geometry_file, path, "--free", "base,platform", "--json", output)
    assert code == 0 and "no sensor reading" not in out
    half = json.loads(output.read_text())
    io.save_measurements(data, geometry, path)
    run(capsys, "analyze", geometry_file, path, "--free", "base,platform", "--json", output)
    full = json.loads(output.read_text())
    assert half["planned"] is False and half["worst_joint_std"] > 1.5 * full["worst_joint_std"]


def test_plan_keeps_to_the_limits_design_keeps_to(tmp_path, geometry_file, capsys):
    # a design drawn beyond the default joint-angle limit is refused by plan with its default limit
    reaching, program = tmp_path / "reaching.csv", tmp_path / "program.csv"
    code, out, _ = run(capsys, "design", geometry_file, "--count", 20, "--free", "base", "--seed", 3,
                       "--candidates", 600, "--max-joint-angle", 89, "-o", reaching)
    assert code == 0 and "limits: strokes, leg Jacobian condition <= 100, joint angles <= 89 deg: given" in out
    code, _, err = run(capsys, "plan", geometry_file, "--poses", reaching, "-o", program)
    assert code == 2 and not program.exists()
    assert "(limit 47.5 deg: the zero pose's largest joint angle (32.5 deg) + 15 deg)" in err
    code, _, _ = run(capsys, "plan", geometry_file, "--poses", reaching, "--max-joint-angle", 89, "-o", program)
    assert code == 0
    code, _, err = run(capsys, "design", geometry_file, "--count", 20, "--free", "base", "--max-joint-angle", 20,
                       "-o", tmp_path / "low.csv")
    assert code == 2 and "below the zero pose's own largest joint angle (32.5 deg" in err
    assert "draw more" not in err and not (tmp_path / "low.csv").exists()


def test_analyze_takes_a_tracker_sigma_and_says_when_none_is_stated(tmp_path, capsys):
    """The shipped real-like case (encoders in revolutions, motion capture, nothing stated): analyze
    says its std are at the default noise; every sigma doubled (--sigma-tracker included) doubles
    every predicted std, as the Fisher information says."""
    examples = Path(__file__).parent.parent / "examples"
    common = ["analyze", str(examples / "reallike_start.toml"), str(examples / "reallike_session1.csv"),
              "--free", "base,platform,offsets,scale"]
    stds = []
    for noise in ([], ["--sigma-encoder", "0.002", "--sigma-tracker", "0.002,0.02"]):
        out = tmp_path / f"a{len(noise)}.json"
        assert main([*common, *noise, "--json", str(out)]) == 0
        text = capsys.readouterr().out
        assert ("no noise stated for the encoders, mocap" in text) == (not noise)
        stds.append(np.array(list(json.loads(out.read_text())["std"].values())))
    np.testing.assert_allclose(stds[1], 2 * stds[0], rtol=1e-6)
