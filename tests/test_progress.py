"""Progress of long steps: silent when short, lines on the log when piped, a bar only on a terminal."""

import logging
import re

import numpy as np
import pytest

from hexcal import io, kinematics, progress
from hexcal.cli import main
from hexcal.examples import example_geometry
from hexcal.executor import InlineExecutor, run_tasks
from hexcal.progress import Progress


@pytest.fixture
def at_once(monkeypatch):
    """Every step counts as long and every update as due for a line."""
    monkeypatch.setattr(progress, "DELAY", 0.0)
    monkeypatch.setattr(progress, "INTERVAL", 0.0)


def lines(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "hexcal.progress"]


def test_a_long_step_logs_its_count_and_a_last_line(caplog, at_once):
    with caplog.at_level(logging.INFO, logger="hexcal.progress"), \
            Progress("solving", 3, "poses", note=lambda: "cost 2") as step:
        step.update()
        step.set(3)
    shown = lines(caplog)
    assert len(shown) == 3
    assert re.fullmatch(r"solving: 1 of 3 poses \(\d+\.\d s\), cost 2", shown[0])
    assert re.fullmatch(r"solving: 3 poses in \d+\.\d s, cost 2", shown[2])


def test_a_short_step_is_silent_and_so_is_a_library_user_who_did_not_ask(caplog, monkeypatch):
    with caplog.at_level(logging.INFO, logger="hexcal.progress"), Progress("quick", 2, "poses") as step:
        step.update(2)  # within DELAY
    assert lines(caplog) == []
    monkeypatch.setattr(progress, "DELAY", 0.0)
    logging.getLogger("hexcal.progress").setLevel(logging.WARNING)
    try:
        step = Progress("unasked", 2, "poses")
        assert step._bar is None
        step.update(2)
        step.close()
    finally:
        logging.getLogger("hexcal.progress").setLevel(logging.NOTSET)
    assert [m for m in lines(caplog) if "unasked" in m] == []


def test_no_bar_without_a_terminal_even_with_tqdm(caplog, at_once):
    pytest.importorskip("tqdm")
    with caplog.at_level(logging.INFO, logger="hexcal.progress"):
        step = Progress("piped", 1, "rows")
        assert step._bar is None  # pytest's stderr is not a terminal
        step.close()


def test_run_tasks_reports_the_tasks_done_and_not_the_ones_of_an_interrupted_run(caplog, at_once):
    with caplog.at_level(logging.INFO, logger="hexcal.progress"):
        assert run_tasks(abs, [-1, 2, -3], InlineExecutor(), "work") == [1, 2, 3]
    shown = lines(caplog)
    assert shown[:3] == [m for m in shown[:3] if re.fullmatch(r"work: \d of 3 tasks \(\d+\.\d s\)", m)]
    assert re.fullmatch(r"work: 3 tasks in \d+\.\d s", shown[-1])
    caplog.clear()

    def interrupted(value):
        if value == 2:
            raise KeyboardInterrupt
        return value

    with caplog.at_level(logging.INFO, logger="hexcal.progress"), pytest.raises(KeyboardInterrupt):
        run_tasks(interrupted, [1, 2, 3], InlineExecutor(), "work")
    [shown] = lines(caplog)  # the task done, and no last line claiming the step ended
    assert re.fullmatch(r"work: 1 of 3 tasks \(\d+\.\d s\)", shown)


def test_a_piped_calibration_shows_reading_and_iterations(tmp_path, capsys, at_once):
    truth, start, data = tmp_path / "truth.toml", tmp_path / "start.toml", tmp_path / "data.csv"
    io.save_geometry(example_geometry("reference"), truth)
    io.save_geometry(example_geometry("start"), start)
    assert main(["simulate", str(truth), "-o", str(data), "--seed", "1", "--noise-sensor", "0.001"]) == 0
    capsys.readouterr()
    argv = ["calibrate", str(start), str(data), "--free", "base", "-o", str(tmp_path / "c.toml")]
    assert main(argv) == 0
    shown = capsys.readouterr().err.splitlines()
    assert any(re.fullmatch(rf"hexcal: reading {re.escape(str(data))}: \d+ lines in \d+\.\d s", line)
               for line in shown), shown
    assert any(re.fullmatch(r"hexcal: calibrating: \d+ iterations \(\d+\.\d s\), cost \S+", line) for line in shown)
    assert main([*argv, "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: no progress either


def test_forward_kinematics_of_many_poses_reports_each_block(caplog, at_once, monkeypatch):
    monkeypatch.setattr(kinematics, "FK_BLOCK", 100)
    geometry = example_geometry()
    readings = np.tile(kinematics.encoder_readings(geometry, np.zeros(6)), (250, 1))
    with caplog.at_level(logging.INFO, logger="hexcal.progress"):
        assert kinematics.forward_kinematics(geometry, readings).all_converged
    shown = [re.sub(r"\(.*", "", m).strip() for m in lines(caplog)]
    assert shown[:3] == ["forward kinematics: 100 of 250 poses", "forward kinematics: 200 of 250 poses",
                         "forward kinematics: 250 of 250 poses"]
