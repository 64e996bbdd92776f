"""hexcal reproduce: the paper's metrics, the executors, and a --quick run end to end."""

import json
import logging
import math
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from hexcal.cli import main
from hexcal.errors import UsageError
from hexcal.executor import InlineExecutor, make_executor, run_tasks, task_seeds
from hexcal.reproduce import (
    QUICK,
    Context,
    Settings,
    Task,
    coincident_start,
    correction_metrics,
    paper_published,
    point_errors,
    reproduce,
    run_task,
)
from hexcal.simulation import paper_sequence, simulate

CALIBRATION_KEYS = {"parameters", "method", "iterations", "seconds", "mean_correction_mm", "mean_relative_percent",
                    "max_relative_percent", "converged", "free"}
FILES = ("summary.json", "tables.csv", "tables.md", "studies.csv", "report.html", "fig7_convergence.png",
         "fig8_poses.png", "geometry_plan.png", "joint_errors.png", "geometry_3d.png", "residuals.png",
         "residuals_by_pose.png")


#: Random multistart starts of the tests' reproduction (far starts are most of its time).
QUICK_RUN_STARTS = 3


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``hexcal reproduce --quick`` with fewer far starts, in this process (two workers): directory, summary."""
    directory = tmp_path_factory.mktemp("reproduce")
    status = main(["reproduce", "-o", str(directory), "--quick", "--starts", str(QUICK_RUN_STARTS),
                   "--subsets", "2", "--workers", "2", "--quiet"])
    assert status == 0
    return directory, json.loads((directory / "summary.json").read_text())


# -- metrics ----------------------------------------------------------------------------------------


def test_a_1_mm_shift_in_x_is_a_mean_correction_of_1_mm(freehex):
    shifted = freehex.replace(base_joints=freehex.base_joints + np.array([1.0, 0.0, 0.0]))
    metrics = correction_metrics(shifted, freehex, "base")
    norms = np.linalg.norm(freehex.base_joints, axis=1)
    assert metrics["mean_correction_mm"] == pytest.approx(1.0, abs=1e-12)
    assert metrics["mean_relative_percent"] == pytest.approx(np.mean(100.0 / norms))
    assert metrics["max_relative_percent"] == pytest.approx(100.0 / norms.min())


def test_metrics_cover_only_the_points_of_the_free_groups(freehex):
    moved = freehex.replace(platform_joints=freehex.platform_joints + np.array([0.0, 0.0, 2.0]),
                            offsets=freehex.offsets + 5.0)
    assert correction_metrics(moved, freehex, "base")["mean_correction_mm"] == 0.0
    assert correction_metrics(moved, freehex, "base,platform")["mean_correction_mm"] == pytest.approx(1.0)
    errors, _, names = point_errors(moved, freehex, "base,platform,sensors,targets,offsets")
    assert len(errors) == 18 and names[6] == "M1" and names[-1] == "T3"


def test_metrics_in_metres_are_reported_in_mm(freehex):
    metres = freehex.replace(base_joints=freehex.base_joints / 1000, platform_joints=freehex.platform_joints / 1000,
                             offsets=freehex.offsets / 1000, units="m")
    shifted = metres.replace(base_joints=metres.base_joints + np.array([0.001, 0.0, 0.0]))
    assert correction_metrics(shifted, metres, "base")["mean_correction_mm"] == pytest.approx(1.0)


def test_the_metric_definition_reproduces_the_papers_own_figures():
    """The paper's text (Section 5) against its Tables 3-5 vs Table 1, through correction_metrics."""
    for published in paper_published():
        for key in ("mean_correction_mm", "mean_relative_percent", "max_relative_percent"):
            assert published["recomputed"][key] == pytest.approx(published[key], abs=0.006), (published["table"], key)


def test_coincident_start_puts_two_base_joints_at_one_point(freehex_start):
    start = coincident_start(freehex_start)
    assert np.array_equal(start.base_joints[0], start.base_joints[1])
    assert np.array_equal(start.base_joints[2:], freehex_start.base_joints[2:])


def test_a_task_collects_its_warnings_and_leaves_the_logger_as_it_was(freehex, freehex_start):
    data = simulate(freehex, paper_sequence(freehex), noise_encoder=0.001, noise_sensor=0.001, rng=2)
    logger = logging.getLogger("hexcal")
    handlers, propagate = logger.handlers[:], logger.propagate
    record = run_task((Task("multistart", 0, "ml", ("base", "platform"), max_iterations=3),
                       Context(truth=freehex, start=freehex_start, data=data)))
    assert record["warnings"] >= 1  # the start's coincident joints
    assert logger.handlers == handlers and logger.propagate == propagate
    assert record["start_error_mm"] == pytest.approx(
        np.linalg.norm(freehex_start.base_joints[0] - freehex.base_joints[1]))


# -- executors --------------------------------------------------------------------------------------


def test_inline_executor_delivers_errors_through_the_future():
    future = InlineExecutor().submit(math.sqrt, -1.0)
    with pytest.raises(ValueError):
        future.result()


def test_run_tasks_keeps_the_task_order_on_a_process_pool():
    with ProcessPoolExecutor(max_workers=2) as executor:
        assert run_tasks(math.factorial, [7, 1, 5, 3, 0], executor) == [5040, 1, 120, 6, 1]


def test_run_tasks_raises_the_first_task_error():
    with pytest.raises(ValueError, match="math domain"):
        run_tasks(math.sqrt, [1.0, -1.0, 4.0], InlineExecutor())
    with ProcessPoolExecutor(max_workers=2) as executor, pytest.raises(ValueError, match="math domain"):
        run_tasks(math.sqrt, [1.0, -1.0, 4.0], executor)


def test_make_executor_checks_its_arguments():
    assert isinstance(make_executor(workers=1), InlineExecutor)
    with make_executor(workers=2) as executor:
        assert isinstance(executor, ProcessPoolExecutor)
    with pytest.raises(UsageError, match="not both"):
        make_executor(workers=2, scheduler="tcp://127.0.0.1:1")
    with pytest.raises(UsageError, match="workers"):
        make_executor(workers=0)


def test_task_seeds_are_reproducible_and_distinct():
    first = [np.random.default_rng(s).random() for s in task_seeds(3, 4)]
    again = [np.random.default_rng(s).random() for s in task_seeds(np.random.SeedSequence(3), 4)]
    assert first == again and len(set(first)) == 4


def test_a_dask_scheduler_runs_the_same_tasks():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster, \
            make_executor(scheduler=cluster.scheduler_address) as executor:
        assert run_tasks(math.factorial, [4, 2, 6], executor) == [24, 2, 720]


# -- studies ----------------------------------------------------------------------------------------


def _without_times(value):
    """``value`` with every timing and executor field removed (they differ between runs)."""
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if "seconds" not in k and k != "executor"}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def test_one_worker_and_two_workers_give_identical_numbers():
    settings = Settings(starts=2, pose_counts=(60, 241), subsets=2, max_iterations=60)
    inline = reproduce(settings, InlineExecutor(), progress=False).summary()
    with ProcessPoolExecutor(max_workers=2) as executor:
        pooled = reproduce(settings, executor, progress=False).summary()
    assert _without_times(inline) == _without_times(pooled)
    assert len(inline["calibrations"]) == 6 and inline["multistart"]["starts"] == 3


def test_figures_drawn_on_a_process_pool_are_the_ones_drawn_here():
    from hexcal.report.reproduction import reproduction_figures

    small = Settings(methods=("ml",), starts=1, pose_counts=(45,), subsets=1)
    reproduction = reproduce(small, progress=False)
    here = reproduction_figures(reproduction)
    with ProcessPoolExecutor(2) as pool:
        assert reproduction_figures(reproduction, pool) == here
    assert sorted(here) == sorted(name for name in FILES if name.endswith(".png"))


def test_settings_are_checked():
    with pytest.raises(UsageError, match="pose counts"):
        reproduce(Settings(pose_counts=(3,)), progress=False)
    with pytest.raises(UsageError, match="methods"):
        reproduce(Settings(methods=("newton",)), progress=False)
    with pytest.raises(UsageError, match="seed"):
        reproduce(Settings(seed=-1), progress=False)


def test_quick_run_writes_every_file_with_the_documented_keys(quick_run):
    directory, summary = quick_run
    for name in FILES:
        assert (directory / name).stat().st_size > 0, name
    assert len(summary["calibrations"]) == 6
    for calibration in summary["calibrations"]:
        assert set(calibration) >= CALIBRATION_KEYS
    assert sorted(c["parameters"] for c in summary["calibrations"]) == [18, 18, 36, 36, 54, 54]
    assert {"starts", "converged", "method"} <= set(summary["multistart"])
    assert summary["multistart"]["method"] == "ml"
    assert set(summary["multistart_by_method"]) == {"ml", "paper"}
    assert summary["multistart"]["starts"] == QUICK_RUN_STARTS + 1
    assert [row["poses"] for row in summary["poses_study"]] == sorted(QUICK.pose_counts)
    for row in summary["poses_study"]:
        assert {"poses", "mean_error_mm", "max_error_mm"} <= set(row)
    assert set(summary["poses_study_by_method"]) == {"ml", "paper"}
    assert "Tables 3-5" in (directory / "tables.md").read_text()
    header = (directory / "studies.csv").read_text().splitlines()[0]
    assert header.startswith("study,index,method")


def test_quick_run_layouts_study(quick_run):
    """Three layouts: together the shared platform is known better than from any layout alone, and every
    error is within a few of its predicted σ."""
    directory, summary = quick_run
    rows = summary["layouts_study"]
    assert [(r["fit"], r["layout"]) for r in rows] == [("alone", 1), ("alone", 2), ("alone", 3),
                                                      ("together", 1), ("together", 2), ("together", 3)]
    assert all(r["converged"] for r in rows) and {r["parameters"] for r in rows} == {36, 72}
    together = rows[3]["platform_std_mm"]
    assert all(together <= 0.75 * r["platform_std_mm"] for r in rows[:3])
    for row in rows:
        assert row["platform_error_mm"] < 5 * row["platform_std_mm"]
        assert row["feet_error_mm"] < 5 * row["feet_std_mm"]
    assert "## Layouts" in (directory / "tables.md").read_text()
    assert "Layouts: a reconfigurable hexapod" in (directory / "report.html").read_text()


def test_quick_run_calibrations_from_table_2_recover_the_truth(quick_run):
    """At 1 µm noise every ml calibration ends near the truth, within a few of its own σ."""
    _, summary = quick_run
    for calibration in summary["calibrations"]:
        if calibration["method"] == "ml":
            assert calibration["converged"], calibration["parameters"]
            assert calibration["max_error_mm"] < 5 * calibration["max_std_mm"] + 1e-3, calibration["parameters"]
    assert summary["calibrations"][-1]["compared"].startswith("after align_rigid")


def test_quick_run_ml_multistart_converges_from_every_start(quick_run):
    _, summary = quick_run
    multistart = summary["multistart_by_method"]["ml"]
    assert multistart["converged"] == multistart["starts"]


def test_the_report_counts_starts_by_where_they_ended_and_why_they_stopped(quick_run):
    """Reaching the truth and the solver's own convergence test are different things: the report says
    how many starts had one without the other, counted here from studies.csv."""
    directory, _ = quick_run
    text = (directory / "report.html").read_text()
    assert "truth, stopped by the budget" in text and "Solver converged: the solver stopped on its own" in text
    lines = (directory / "studies.csv").read_text().splitlines()
    header = lines[0].split(",")
    rows = [dict(zip(header, line.split(","), strict=False)) for line in lines[1:]]
    for method in ("ml", "paper"):
        mine = [r for r in rows if r["study"] == "multistart" and r["method"] == method]
        expected = [len(mine), sum(r["at_truth"] == "True" for r in mine), sum(r["converged"] == "True" for r in mine),
                    sum(r["at_truth"] == "True" and r["converged"] == "False" for r in mine),
                    sum(r["at_truth"] == "False" and r["converged"] == "True" for r in mine)]
        row = re.search(rf'<tr><td class="text">{method}</td>((?:<td>\d+</td>){{5}})', text)
        assert row, method
        assert [int(v) for v in re.findall(r"\d+", row.group(1))] == expected


def test_reproduce_rejects_bad_arguments(tmp_path, capsys):
    assert main(["reproduce", "-o", str(tmp_path), "--pose-counts", "30,x"]) == 2
    target = tmp_path / "file"
    target.write_text("")
    assert main(["reproduce", "-o", str(target), "--quick"]) == 2
    assert "not a directory" in capsys.readouterr().err


@pytest.mark.parametrize("workers", ["1", "2"])
def test_ctrl_c_stops_reproduce_at_once_and_writes_nothing(tmp_path, workers):
    """SIGINT while the calibrations run: the queue is dropped, exit 130 within seconds, no output.

    The child takes Ctrl-C as a foreground command does, whatever the shell that started the tests
    did: one that starts them in the background without job control ignores SIGINT, which its
    children inherit (and Python then never raises KeyboardInterrupt)."""
    output = tmp_path / "out"
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from hexcal.cli import main; sys.exit(main(sys.argv[1:]))")
    command = [sys.executable, "-c", code, "reproduce", "-o", str(output), "--workers", workers]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(120, process.kill)
    watchdog.start()
    try:
        lines = []
        while not any("calibrations on" in line for line in lines):
            line = process.stderr.readline()
            assert line, f"reproduce ended before its calibrations began: {lines}"
            lines.append(line)
        time.sleep(1.0)  # into the calibrations (370 of them: minutes of work)
        interrupted = time.monotonic()
        process.send_signal(signal.SIGINT)
        rest = process.stderr.read()
        status = process.wait()
        stopped = time.monotonic() - interrupted
    finally:
        watchdog.cancel()
        process.kill()
    assert status == 130, rest
    assert stopped < 15, stopped
    assert rest.strip().splitlines()[-1] == "hexcal: interrupted"
    assert "Traceback" not in rest
    assert list(tmp_path.iterdir()) == []  # neither the directory nor a staging directory


def test_an_unreachable_scheduler_fails_fast_and_leaves_no_folder(tmp_path, capsys):
    pytest.importorskip("distributed")
    output = tmp_path / "study"
    began = time.monotonic()
    assert main(["reproduce", "-o", str(output), "--quick", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert time.monotonic() - began < 20  # was 30 s of waiting
    assert "cannot connect to the Dask scheduler at tcp://127.0.0.1:1 within 5 s" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_experiment_imports_nothing_of_its_rendering():
    # one direction: hexcal.report.reproduction renders a Reproduction; hexcal.reproduce never imports the report
    code = "import sys, hexcal.reproduce; print(' '.join(m for m in sys.modules if m.startswith('hexcal.report')))"
    loaded = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert loaded == []


def test_the_poses_studys_whole_sequence_is_table_4s_calibration_not_run_again(monkeypatch):
    import hexcal.reproduce as reproduce_module

    ran = []
    monkeypatch.setattr(reproduce_module, "run_task", lambda item: ran.append(item[0]) or run_task(item))
    settings = Settings(methods=("ml",), starts=1, pose_counts=(45, 241), subsets=1)
    reproduction = reproduce(settings, progress=False)
    assert sorted((t.study, t.poses) for t in ran if t.study == "poses") == [("poses", 45)]
    assert len(ran) == 2 + 3 + 1  # multistart (one start and the coincident one), Tables 3-5, one subset
    whole = next(r for r in reproduction.poses if r["poses"] == 241)
    table_4 = next(r for r in reproduction.calibrations if r["parameters"] == 36)
    assert whole["max_error_mm"] == table_4["max_error_mm"] and whole["iterations"] == table_4["iterations"]
    assert whole["study"] == "poses" and "result" not in whole
    # the longest first: the far starts before Table 2's calibrations, the subset last
    assert [t.study for t in ran] == ["multistart", "multistart", "tables", "tables", "tables", "poses"]
