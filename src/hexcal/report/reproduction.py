"""The paper's Section 5 reproduced (:func:`hexcal.reproduce.reproduce`), rendered: Tables 3-5 beside
the paper, the multistart and poses studies, as CSV, Markdown (:func:`write_results`) and an HTML page
with its figures (:func:`reproduction_report`).

:mod:`hexcal.reproduce` runs the experiment and knows nothing of how it is shown; this module reads
its :class:`~hexcal.reproduce.Reproduction`.
"""

from __future__ import annotations

import csv
import io as _io
import math
from concurrent.futures import Executor
from pathlib import Path

from .. import __version__, io
from ..executor import InlineExecutor, run_tasks
from ..model.frames import align_rigid
from ..reproduce import LAYOUT_COUNT, LAYOUT_MOVE, TRUTH_SIGMAS, Reproduction
from . import _LENGTH_UNIT, _now, plots, point_changes, residual_panels
from .html import Number, image, page, paragraph, section, table, text

__all__ = ["LABELS", "LAYOUT_HEADERS", "STUDY_HEADERS", "TABLE_HEADERS", "csv_text", "markdown_report",
           "markdown_table", "reproduction_figures", "reproduction_page", "reproduction_report", "results_table",
           "study_rows", "write_results"]


TABLE_HEADERS = ("table", "parameters", "source", "method", "compared", "converged", "iterations", "seconds",
                 "mean_correction_mm", "mean_relative_percent", "max_relative_percent", "max_error_mm")

#: Readable column titles for the Markdown and HTML tables.
LABELS = {"mean_correction_mm": "mean correction (mm)", "mean_relative_percent": "mean relative (%)",
          "max_relative_percent": "max relative (%)", "max_error_mm": "max joint error (mm)",
          "mean_error_mm": "mean joint error (mm)", "worst_max_error_mm": "worst subset's max (mm)",
          "solver_converged": "solver converged", "coincident_joints_converged": "coincident joints ok",
          "tolerance_mm": "tolerance (mm)", "max_iterations": "max iterations (converged)",
          "median_seconds": "median seconds", "converged": "converged",
          "platform_error_mm": "platform max error (mm)", "platform_std_mm": "platform max σ (mm)",
          "feet_error_mm": "feet max error (mm)", "feet_std_mm": "feet max σ (mm)"}


def results_table(reproduction: Reproduction) -> list[dict]:
    """Rows of Tables 3-5: the paper's reported values, the same recomputed from its tables, and hexcal's."""
    rows = []
    for published in reproduction.paper:
        parameters = published["parameters"]
        base = {"table": published["table"], "parameters": parameters}
        rows.append({**base, "source": "paper, real Free-Hex", "method": "paper", "compared": "as reported",
                     "converged": True, "iterations": published["iterations"], "seconds": published["seconds"],
                     **{k: published[k] for k in TABLE_HEADERS[8:11]}, "max_error_mm": math.nan})
        rows.append({**base, "source": "paper's table, recomputed", "method": "paper",
                     "compared": "directly", "converged": "", "iterations": math.nan, "seconds": math.nan,
                     **published["recomputed"], "max_error_mm": math.nan})
        for record in reproduction.calibrations:
            if record["parameters"] == parameters:
                rows.append({**base, "source": "hexcal, simulated", "method": record["method"],
                             "compared": "after align_rigid" if record["aligned"] else "directly",
                             **{k: record[k] for k in TABLE_HEADERS[5:]}})
    return rows


def csv_text(rows: list[dict], headers) -> str:
    """``rows`` as CSV text with the given columns (numbers in full precision, NaN empty)."""
    buffer = _io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(headers)
    for row in rows:
        writer.writerow(["" if isinstance(row[h], float) and math.isnan(row[h]) else row[h] for h in headers])
    return buffer.getvalue()


def markdown_table(rows: list[dict], headers) -> str:
    """``rows`` as a Markdown table (4 significant digits), columns titled by :data:`LABELS`."""
    lines = ["| " + " | ".join(LABELS.get(h, h) for h in headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(text(row[h]) for h in headers) + " |" for row in rows]
    return "\n".join(lines) + "\n"


STUDY_HEADERS = ("study", "index", "method", "parameters", "poses", "status", "converged", "at_truth",
                 "iterations", "seconds", "mean_error_mm", "max_error_mm", "start_error_mm", "mean_correction_mm",
                 "mean_relative_percent", "max_relative_percent", "max_std_mm", "aligned", "warnings")


def study_rows(reproduction: Reproduction) -> list[dict]:
    """Every calibration of every study, one row each (columns :data:`STUDY_HEADERS`)."""
    records = reproduction.calibrations + reproduction.multistart + reproduction.poses
    return [{h: record.get(h, "") for h in STUDY_HEADERS} for record in records]


def markdown_report(reproduction: Reproduction) -> str:
    """The results as Markdown: Tables 3-5 beside the paper, the multistart counts, the poses study."""
    summary = reproduction.summary()
    headers = ("table", "parameters", "source", "method", "compared", "iterations", "seconds", "mean_correction_mm",
               "mean_relative_percent", "max_relative_percent")
    parts = ["## Tables 3-5\n", markdown_table(results_table(reproduction), headers), "\n## Multistart\n"]
    multistart = list(summary["multistart_by_method"].values())
    parts.append(markdown_table(multistart, ("method", "starts", "converged", "solver_converged",
                                             "coincident_joints_converged", "tolerance_mm", "max_iterations")))
    parts.append("\n## Poses vs error (36 parameters)\n")
    poses = [{**row, "method": method} for method, rows in summary["poses_study_by_method"].items() for row in rows]
    parts.append(markdown_table(poses, ("method", "poses", "subsets", "converged", "mean_error_mm", "max_error_mm",
                                        "worst_max_error_mm")))
    if reproduction.layouts:
        parts.append(f"\n## Layouts ({LAYOUT_COUNT} layouts, feet moved {LAYOUT_MOVE:g} mm; alone and together)\n")
        parts.append(markdown_table(reproduction.layouts, LAYOUT_HEADERS))
    return "".join(parts)


LAYOUT_HEADERS = ("fit", "layout", "parameters", "converged", "iterations", "platform_error_mm", "platform_std_mm",
                  "feet_error_mm", "feet_std_mm", "seconds")


def write_results(reproduction: Reproduction, directory) -> dict[str, Path]:
    """Write ``summary.json``, ``tables.csv``, ``tables.md`` (all results as Markdown) and ``studies.csv``.

    Returns
    -------
    dict of str to pathlib.Path
        The files written, by name.
    """
    directory = Path(directory)
    paths = {name: directory / name for name in ("summary.json", "tables.csv", "tables.md", "studies.csv")}
    io.write_json(paths["summary.json"], reproduction.summary())
    io.write_text_atomic(paths["tables.csv"], csv_text(results_table(reproduction), TABLE_HEADERS))
    io.write_text_atomic(paths["tables.md"], markdown_report(reproduction))
    io.write_text_atomic(paths["studies.csv"], csv_text(study_rows(reproduction), STUDY_HEADERS))
    return paths


def _by_set(reproduction) -> dict[int, dict[str, dict]]:
    """``{parameters: {method: record}}`` of Tables 3-5."""
    sets: dict[int, dict[str, dict]] = {}
    for record in reproduction.calibrations:
        sets.setdefault(record["parameters"], {})[record["method"]] = record
    return sets


def _calibrated(reproduction, record):
    """A Tables 3-5 calibration's geometry in the truth's frames."""
    geometry = record["result"].geometry
    return align_rigid(geometry, reproduction.truth) if record["aligned"] else geometry


def _convergence(reproduction) -> bytes:
    return plots.convergence_figure([(f"{n} parameters", {m: r["result"].history for m, r in records.items()})
                                     for n, records in _by_set(reproduction).items()])


def _poses(reproduction) -> bytes:
    return plots.poses_figure(reproduction.summary()["poses_study_by_method"])


def _plan(reproduction) -> bytes:
    first = reproduction.settings.methods[0]
    return plots.plan_figure([
        plots.PlanView(f"{n} parameters ({first})", ("truth", reproduction.truth),
                       ("calibrated", _calibrated(reproduction, records[first])), arrows="error",
                       context={"start (Table 2)": reproduction.start})
        for n, records in _by_set(reproduction).items()])


def _joint_errors(reproduction) -> bytes:
    first, truth = reproduction.settings.methods[0], reproduction.truth
    return plots.corrections_figure([
        (f"{n} parameters ({first}): error of each calibrated point",
         *point_changes(truth, _calibrated(reproduction, records[first]), records[first]["result"].std_by_name()),
         f"|calibrated − truth| ({truth.units})") for n, records in _by_set(reproduction).items()], bars="error")


def _middle(reproduction) -> dict[str, dict]:
    """The 36-parameter calibrations by method (the first set when there is none)."""
    sets = _by_set(reproduction)
    return sets[36] if 36 in sets else next(iter(sets.values()))


def _geometry_3d(reproduction) -> bytes:
    first = reproduction.settings.methods[0]
    return plots.geometry_3d_figure({"truth": reproduction.truth, "start": reproduction.start,
                                     "calibrated": _calibrated(reproduction, _middle(reproduction)[first])})


def _residuals(reproduction) -> bytes:
    return plots.residuals_figure([panel for m, r in _middle(reproduction).items()
                                   for panel in residual_panels(f"{m}, 36 parameters", r["result"])])


def _residuals_by_pose(reproduction) -> bytes:
    first = reproduction.settings.methods[0]
    return plots.residuals_by_pose_figure(
        residual_panels(f"{first}, 36 parameters", _middle(reproduction)[first]["result"])[0])


#: The figures of a reproduction: file name, what draws it; the slowest first (CPU, 2-core machine:
#: 1.1, 0.8, 0.4, 0.4, 0.3, 0.25, 0.2 s), so that on several workers the last to finish is a short one.
_FIGURES = {
    "geometry_plan.png": _plan,
    "fig7_convergence.png": _convergence,
    "residuals_by_pose.png": _residuals_by_pose,
    "joint_errors.png": _joint_errors,
    "geometry_3d.png": _geometry_3d,
    "residuals.png": _residuals,
    "fig8_poses.png": _poses,
}


def _figure(item) -> bytes:
    """One figure of :data:`_FIGURES` from ``(reproduction, file name)`` (a task for an executor)."""
    reproduction, name = item
    return _FIGURES[name](reproduction)


def reproduction_figures(reproduction, executor: Executor | None = None) -> dict[str, bytes]:
    """The PNG figures of a reproduction, by file name.

    ``fig7_convergence.png`` (cost per iteration of each calibration, both methods), ``fig8_poses.png``
    (joint error against the number of poses), ``geometry_plan.png`` (truth, start and calibrated, a
    row per calibration of the first method, the errors as magnified arrows), ``joint_errors.png``
    (each calibrated point's error beside its σ), ``geometry_3d.png`` (the 36-parameter calibration),
    ``residuals.png`` (per encoder and sensor, 36 parameters, each method) and
    ``residuals_by_pose.png`` (36 parameters, the first method).

    Parameters
    ----------
    reproduction : Reproduction
    executor : concurrent.futures.Executor, optional
        Where to draw them, one task per figure (:func:`hexcal.executor.run_tasks`); default in this
        process.
    """
    names = list(_FIGURES)
    figures = run_tasks(_figure, [(reproduction, name) for name in names], executor or InlineExecutor())
    return dict(zip(names, figures, strict=True))


def _multistart_rows(reproduction) -> list[list]:
    """Per method: how many starts reached the truth, how many the solver called converged, and both."""
    rows = []
    for method, summary in reproduction.summary()["multistart_by_method"].items():
        records = [r for r in reproduction.multistart if r["method"] == method]
        budget = sum(r["at_truth"] and not r["converged"] for r in records)
        elsewhere = sum(r["converged"] and not r["at_truth"] for r in records)
        rows.append([method, summary["starts"], summary["converged"], summary["solver_converged"], budget, elsewhere,
                     summary["coincident_joints_converged"], summary["max_iterations"],
                     Number(f"{summary['median_seconds']:.3g}")])
    return rows


def reproduction_page(reproduction, figures: dict[str, bytes]) -> str:
    """The HTML page of a reproduction (see :func:`reproduction_report`)."""
    summary = reproduction.summary()
    settings = summary["settings"]
    count = len(reproduction.calibrations) + len(reproduction.multistart) + len(reproduction.poses)
    rows = [[row[h] for h in TABLE_HEADERS] for row in results_table(reproduction)]
    poses = [[m, r["poses"], r["subsets"], r["converged"], r["mean_error_mm"], r["max_error_mm"],
              r["worst_max_error_mm"]] for m, rows_ in summary["poses_study_by_method"].items() for r in rows_]
    setup = (f"Truth: the paper's Table 1 (Free-Hex); start: its Table 2; {settings['sequence_poses']} poses of "
             f"the paper's sequence; simulated noise σ {1000 * settings['noise_sensor']:g} µm on the ball-bars and "
             f"{1000 * settings['noise_encoder']:g} µm on the encoders; seed {settings['seed']}"
             f"{' (quick run)' if settings['quick'] else ''}. {count} calibrations in {summary['seconds']:.1f} s "
             f"on {summary['executor']}; hexcal {__version__}, {_now()}.")
    tolerance = f"{reproduction.truth_tolerance:.3g} mm"
    if settings["truth_tolerance"] is None:
        tolerance += f" ({TRUTH_SIGMAS:g} times the largest σ of the Table-2 calibration)"
    sections = [
        section("Tables 3-5",
                paragraph("Corrections are |calibrated − reference| per calibrated point (mean, in mm) and the "
                          "same relative to the reference point's norm (mean and max, in %), as in the paper. "
                          "The paper's reference is its best measurement of the real robot; here it is the "
                          "simulated truth, so hexcal's 'correction' is its error. The 54-parameter set leaves "
                          "both frames free: it is compared after a rigid alignment to the truth (align_rigid)."),
                table([LABELS.get(h, h) for h in TABLE_HEADERS], rows)),
        section("Fig. 7: convergence", image(figures["fig7_convergence.png"],
                                             "Cost against iteration (log scale) for each calibration, both methods")),
        section("Multistart",
                paragraph(f"{settings['starts']} starts with base and platform joints displaced up to "
                          f"{settings['displacement']:g} mm from the truth, plus one start with two base joints at "
                          f"one point, each run for at most {settings['multistart_iterations']} iterations."),
                paragraph(f"Reached the truth: every joint ends within {tolerance} of the truth. Solver "
                          "converged: the solver stopped on its own convergence test "
                          "(its step fell below the tolerance), not on the iteration budget or a failure. The two "
                          "differ: a start can reach the truth while still taking small steps when the budget "
                          "ends (counted in 'truth, stopped by the budget'), and a solver can converge in a wrong "
                          "minimum ('converged elsewhere'). Max iterations: the most any start that reached the "
                          "truth took.", "note"),
                table(["method", "starts", "reached the truth", "solver converged", "truth, stopped by the budget",
                       "converged elsewhere", "coincident joints reached the truth", "max iterations",
                       "median seconds"], _multistart_rows(reproduction))),
        section("Fig. 8: number of poses",
                image(figures["fig8_poses.png"], "Mean and maximum joint error against the number of poses"),
                table(["method", "poses", "subsets", "converged", "mean error (mm)", "max error (mm)",
                       "worst subset's max (mm)"], poses)),
        section("Geometry before and after",
                image(figures["geometry_plan.png"],
                      "Plan view at the zero pose: truth, start (Table 2, faint) and calibrated; each point's "
                      "in-plane error (calibrated − truth) is an arrow from the truth, magnified by the factor in "
                      "the panel's title"),
                image(figures["joint_errors.png"], "Error of each calibrated point (3D length, log scale) beside its "
                                                   "σ: errors of about σ are what the noise allows"),
                image(figures["geometry_3d.png"], "3D view at the zero pose, 36 parameters")),
        section("Residuals",
                paragraph(f"Predicted minus measured readings, in {_LENGTH_UNIT}.", "note"),
                image(figures["residuals.png"], "Residuals per encoder and ball-bar, 36 parameters"),
                image(figures["residuals_by_pose.png"],
                      "Residual against pose, 36 parameters: the paper's sequence moves one motor at a time, so "
                      "a model error would show as a pattern repeating in each motor's sweep")),
    ]
    if reproduction.layouts:
        sections.append(_layouts_study_section(reproduction.layouts))
    return page("hexcal: the paper's Section 5 reproduced", sections, subtitle=setup)


def _layouts_study_section(rows: list[dict]) -> str:
    return section("Layouts: a reconfigurable hexapod",
                   paragraph(f"The Free-Hex in {LAYOUT_COUNT} layouts (Table 1, then its feet put down "
                             f"{LAYOUT_MOVE:g} mm elsewhere), each calibrated alone (base and platform, 36 "
                             "parameters) and all together (the platform shared, the feet per layout). Errors "
                             "are the largest joint distance from the truth; σ the largest predicted joint std "
                             "(sqrt of the trace of its position covariance)."),
                   table([LABELS.get(h, h) for h in LAYOUT_HEADERS],
                         [[row[h] for h in LAYOUT_HEADERS] for row in rows]))


def reproduction_report(reproduction, directory, executor: Executor | None = None) -> dict[str, Path]:
    """Write ``report.html`` and its figures as PNG files into ``directory``.

    Parameters
    ----------
    reproduction : Reproduction
    directory : str or pathlib.Path
    executor : concurrent.futures.Executor, optional
        Where the figures are drawn (:func:`reproduction_figures`); default in this process.

    Returns
    -------
    dict of str to pathlib.Path
        The files written, by name.
    """
    directory = Path(directory)
    figures = reproduction_figures(reproduction, executor)
    paths = {}
    for name, png in figures.items():
        paths[name] = directory / name
        io.write_bytes_atomic(paths[name], png)
    paths["report.html"] = directory / "report.html"
    io.write_text_atomic(paths["report.html"], reproduction_page(reproduction, figures))
    return paths
