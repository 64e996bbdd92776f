"""HTML reports with figures: one calibration (:func:`calibration_report`) or the paper's Section 5
reproduced (:func:`reproduction_report`).

Each report is one self-contained page (images embedded, no external resource), written atomically.
The figures need matplotlib (the ``plot`` extra), imported only when a report is made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io
from ..calibration import CalibrationResult
from ..calibration.frames import align_free_frames, align_rigid
from ..geometry import pack
from . import plots
from .html import image, page, paragraph, section, table

__all__ = ["calibration_figures", "calibration_page", "calibration_report", "reproduction_figures", "reproduction_page",
           "reproduction_report"]

_ANGULAR = ("alpha", "beta", "gamma")


def _file_value(name: str, value: float) -> float:
    """A parameter value in file units: degrees for angles, length units otherwise."""
    return float(np.degrees(value)) if name.rsplit(".", 1)[-1] in _ANGULAR else float(value)


def _parameter_rows(result: CalibrationResult) -> list[list]:
    layout = result.start.layout
    start, calibrated = pack(result.start), pack(result.geometry)
    std = result.std_by_name()
    held = set(result.held)
    rows = []
    for name in result.parameter_names:
        k = layout.index(name)
        before, after = _file_value(name, start[k]), _file_value(name, calibrated[k])
        rows.append([name, before, after, after - before, "held by the frame" if name in held else std[name]])
    return rows


def _directions(directions: list) -> str:
    if not directions:
        return paragraph("none")
    rows = [[k + 1, " ".join(f"{e['coefficient']:+.2f} {e['parameter']}" for e in direction)]
            for k, direction in enumerate(directions)]
    return table(["direction", "dominant parameters"], rows)


def calibration_figures(result: CalibrationResult) -> dict[str, bytes]:
    """The PNG figures of one calibration: convergence, plan view, 3D view, residuals per equation."""
    title = f"{result.method}, free {','.join(result.free)}"
    # a result whose frames were free is in the convention's frames: drawn there it would not
    # overlay the start
    shown, aligned = align_free_frames(result.geometry, result.start, result.free_groups)
    if aligned:
        geometries = {"start": result.start, "calibrated (frames aligned for display)": shown}
    else:
        geometries = {"start": result.start, "calibrated": result.geometry}
    scale = 1000.0 * result.geometry.millimetres_per_unit
    return {
        "convergence": plots.convergence_figure([(title, {result.method: result.history})]),
        "plan": plots.plan_figure([("Plan view (XY)", geometries)]),
        "3d": plots.geometry_3d_figure(geometries),
        "residuals": plots.residuals_figure([(title, result.row_names, result.residuals, scale)]),
    }


def calibration_page(result: CalibrationResult) -> str:
    """The HTML page of one calibration (see :func:`calibration_report`)."""
    summary = result.summary()
    units = result.geometry.units
    figures = calibration_figures(result)
    state = ("good", "converged") if result.converged else ("bad", "NOT converged")
    overview = [["status", result.status], ["message", result.message], ["method", result.method],
                ["free", ", ".join(result.free)], ["fixed", ", ".join(result.fixed) or "none"],
                ["parameters", summary["parameters"]],
                ["identifiable (rank)", result.rank], ["poses", len(result.poses)],
                ["iterations", result.iterations], ["seconds", result.seconds],
                [f"rms residual ({units})", summary["rms_residual"]],
                [f"max residual ({units})", summary["max_residual"]], ["frame", result.frame],
                ["outliers flagged", len(result.outliers)]]
    statistics = [[name, s["rms"], s["max"], s["count"]] for name, s in result.residual_statistics().items()]
    outliers = [[o["pose"], o["sensor"], o["residual"], o["normalized"]] for o in result.outliers[:100]]
    sections = [
        section("Result", paragraph(state[1], state[0]), table(["quantity", "value"], overview)),
        section("Convergence", image(figures["convergence"], "Cost against iteration (log scale)")),
        section("Geometry before and after",
                image(figures["plan"], "Plan view: base joints F, platform joints M (zero pose), targets T; "
                                       "start and calibrated"),
                image(figures["3d"], "3D view at the zero pose, start and calibrated")),
        section("Residuals per sensor",
                image(figures["residuals"], "Residual (predicted minus measured) per encoder and sensor"),
                table(["equation", f"rms ({units})", f"max |residual| ({units})", "readings"], statistics)),
        section("Parameters and standard deviations",
                paragraph(f"Lengths in {units}, angles in degrees; σ from the errors-in-variables covariance "
                          "at the stated noise."),
                table(["parameter", "start", "calibrated", "change", "σ"], _parameter_rows(result))),
        section("What the data cannot see",
                paragraph(f"Frame: {result.frame}. Directions of the free set the data cannot see "
                          f"({len(result.unidentifiable)}):"),
                _directions(result.unidentifiable),
                paragraph(f"Still undetermined after the frame convention ({len(result.undetermined)}):"),
                _directions(result.undetermined)),
    ]
    if outliers:
        sections.append(section("Outliers", table(["pose", "sensor", f"residual ({units})", "normalized"],
                                                  outliers)))
    return page(f"hexcal calibration: {result.start.name or 'hexapod'}", sections,
                subtitle=f"{result.method} method, free {','.join(result.free)}, {len(result.poses)} poses")


def calibration_report(result: CalibrationResult, path) -> None:
    """Write the HTML report of one calibration to ``path`` (atomically).

    The page holds the status, the convergence plot, the geometry before and after (plan and 3D
    views), the residuals per encoder and sensor, every free parameter with its change and σ, the
    frame convention and the directions the data cannot see.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from hexcal.calibration import calibrate
    >>> from hexcal.simulation import example_geometry, paper_sequence, simulate
    >>> truth = example_geometry()
    >>> result = calibrate(example_geometry("start"), simulate(truth, paper_sequence(truth)), free="base")
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "report.html"
    >>> calibration_report(result, target)
    >>> "data:image/png;base64," in target.read_text()
    True
    """
    io.write_text_atomic(path, calibration_page(result))


# --------------------------------------------------------------------------------------------------
# The reproduction of the paper's Section 5


def _by_set(reproduction) -> dict[int, dict[str, dict]]:
    """``{parameters: {method: record}}`` of Tables 3-5."""
    sets: dict[int, dict[str, dict]] = {}
    for record in reproduction.calibrations:
        sets.setdefault(record["parameters"], {})[record["method"]] = record
    return sets


def reproduction_figures(reproduction) -> dict[str, bytes]:
    """The PNG figures of a reproduction, by file name.

    ``fig7_convergence.png`` (cost per iteration of each calibration, both methods), ``fig8_poses.png``
    (joint error against the number of poses), ``geometry_plan.png`` (truth, start and calibrated, one
    panel per calibration of the first method), ``geometry_3d.png`` (the 36-parameter calibration)
    and ``residuals.png`` (per encoder and sensor, 36 parameters, each method).
    """
    sets = _by_set(reproduction)
    first = reproduction.settings.methods[0]
    truth = reproduction.truth

    def calibrated(record):
        geometry = record["result"].geometry
        return align_rigid(geometry, truth) if record["aligned"] else geometry

    convergence = [(f"{n} parameters", {m: r["result"].history for m, r in records.items()})
                   for n, records in sets.items()]
    plan = [(f"{n} parameters ({first})",
             {"truth": truth, "start": reproduction.start, "calibrated": calibrated(records[first])})
            for n, records in sets.items()]
    middle = sets[36] if 36 in sets else next(iter(sets.values()))
    scale = 1000.0 * truth.millimetres_per_unit
    residuals = [(f"{m}, 36 parameters", r["result"].row_names, r["result"].residuals, scale)
                 for m, r in middle.items()]
    poses = reproduction.summary()["poses_study_by_method"]
    return {
        "fig7_convergence.png": plots.convergence_figure(convergence),
        "fig8_poses.png": plots.poses_figure(poses),
        "geometry_plan.png": plots.plan_figure(plan),
        "geometry_3d.png": plots.geometry_3d_figure({"truth": truth, "start": reproduction.start,
                                                     "calibrated": calibrated(middle[first])}),
        "residuals.png": plots.residuals_figure(residuals),
    }


def reproduction_page(reproduction, figures: dict[str, bytes]) -> str:
    """The HTML page of a reproduction (see :func:`reproduction_report`)."""
    from ..reproduce import LABELS, TABLE_HEADERS, results_table

    summary = reproduction.summary()
    settings = summary["settings"]
    count = len(reproduction.calibrations) + len(reproduction.multistart) + len(reproduction.poses)
    rows = [[row[h] for h in TABLE_HEADERS] for row in results_table(reproduction)]
    multistart = list(summary["multistart_by_method"].values())
    poses = [[m, r["poses"], r["subsets"], r["converged"], r["mean_error_mm"], r["max_error_mm"],
              r["worst_max_error_mm"]] for m, rows_ in summary["poses_study_by_method"].items() for r in rows_]
    setup = (f"Truth: the paper's Table 1 (Free-Hex); start: its Table 2; {settings['sequence_poses']} poses of "
             f"the paper's sequence; simulated noise σ {1000 * settings['noise_sensor']:g} µm on the ball-bars and "
             f"{1000 * settings['noise_encoder']:g} µm on the encoders; seed {settings['seed']}"
             f"{' (quick run)' if settings['quick'] else ''}. {count} calibrations in {summary['seconds']:.1f} s "
             f"on {summary['executor']}.")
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
                          f"one point; converged = every joint within {reproduction.truth_tolerance:.3g} mm of the "
                          "truth at the end."),
                table(["method", "starts", "converged to the truth", "solver converged", "coincident joints ok",
                       "max iterations (converged)", "median seconds"],
                      [[m["method"], m["starts"], m["converged"], m["solver_converged"],
                        m["coincident_joints_converged"], m["max_iterations"], m["median_seconds"]]
                       for m in multistart])),
        section("Fig. 8: number of poses",
                image(figures["fig8_poses.png"], "Mean and maximum joint error against the number of poses"),
                table(["method", "poses", "subsets", "converged", "mean error (mm)", "max error (mm)",
                       "worst subset's max (mm)"], poses)),
        section("Geometry before and after",
                image(figures["geometry_plan.png"], "Plan view (XY): truth, start (Table 2) and calibrated"),
                image(figures["geometry_3d.png"], "3D view at the zero pose, 36 parameters")),
        section("Residuals per sensor", image(figures["residuals.png"],
                                              "Residuals per encoder and ball-bar, 36 parameters")),
    ]
    return page("hexcal: the paper's Section 5 reproduced", sections, subtitle=setup)


def reproduction_report(reproduction, directory) -> dict[str, Path]:
    """Write ``report.html`` and its figures as PNG files into ``directory``.

    Returns
    -------
    dict of str to pathlib.Path
        The files written, by name.
    """
    directory = Path(directory)
    figures = reproduction_figures(reproduction)
    paths = {}
    for name, png in figures.items():
        paths[name] = directory / name
        io.write_bytes_atomic(paths[name], png)
    paths["report.html"] = directory / "report.html"
    io.write_text_atomic(paths["report.html"], reproduction_page(reproduction, figures))
    return paths
