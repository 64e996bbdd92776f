"""HTML reports with figures: one calibration (:func:`calibration_report`) or, in
:mod:`hexcal.report.reproduction`, the paper's Section 5 reproduced (its tables, Markdown and page).

Each report is one self-contained page (images embedded, no external resource), written atomically.
The figures need matplotlib (the ``plot`` extra), imported only when a report is made.
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence

import numpy as np

from .. import __version__, io
from ..calibration import CalibrationResult
from ..geometry import LIMBS, Geometry, pack
from ..model.frames import align_free_frames
from . import plots
from .html import Number, decimals_for, image, page, paragraph, section, table

__all__ = ["calibration_figures", "calibration_header", "calibration_page", "calibration_report", "point_changes",
           "residual_panels"]

#: How residuals and noise are shown: lengths in µm, tracker orientations (radians inside) in mdeg.
_LENGTH_UNIT, _ANGLE_UNIT = "µm", "mdeg"

#: Summary keys of estimated noise, rendered beside the σ used when a summary has them.
_ESTIMATE_KEYS = {"estimated_sigmas": "estimated σ", "estimated_sigmas_std": "± (std of the estimate)",
                  "replicate_sigmas": "from repeated poses"}


def _fixed(value: float, decimals: int | None) -> Number:
    """``value`` to ``decimals`` (None: 10 significant digits, a file's value in full); no ``-0``.

    Examples
    --------
    >>> _fixed(212.664, 2), _fixed(-0.00003, 4), _fixed(-105.2505, None)
    ('212.66', '0.0000', '-105.2505')
    """
    text = f"{value:.10g}" if decimals is None else f"{value:.{decimals}f}"
    return Number(text[1:] if text.startswith("-") and not text.strip("-0.") else text)


def _parameter_rows(result: CalibrationResult) -> list[list]:
    """One row per free parameter: the calibrated value to its σ's second significant digit."""
    layout = result.start.layout
    start = pack(result.start)
    std = result.std_by_name()
    held = set(result.held)
    rows = []
    for name, after_value in zip(result.parameter_names, result.parameters, strict=True):
        before, after = layout.file_value(name, start[layout.index(name)]), layout.file_value(name, after_value)
        decimals = None if name in held else decimals_for(std[name])
        sigma = "held by the frame" if name in held else _fixed(std[name], decimals)
        rows.append([name, layout.unit(name, angles="deg"), _fixed(before, None),
                     _fixed(after, decimals), sigma, _fixed(after - before, decimals)])
    return rows


def _directions(directions: list) -> str:
    if not directions:
        return paragraph("none")
    rows = [[k + 1, " ".join(f"{e['coefficient']:+.2f} {e['parameter']}" for e in direction)]
            for k, direction in enumerate(directions)]
    return table(["direction", "dominant parameters"], rows)


def _display(kind: str, geometry: Geometry) -> tuple[float, str]:
    """Factor and unit that show a reading of ``kind`` (file units, radians for orientations)."""
    if kind == "tracker-orientation":
        return float(np.degrees(1.0)) * 1000.0, _ANGLE_UNIT
    return 1000.0 * geometry.millimetres_per_unit, _LENGTH_UNIT


def residual_panels(title: str, result: CalibrationResult) -> list[plots.ResidualPanel]:
    """The residuals of ``result`` in display units: one panel of lengths, one of orientations if any."""
    panels = []
    for unit in (_LENGTH_UNIT, _ANGLE_UNIT):
        columns = [k for k, kind in enumerate(result.row_kinds) if _display(kind, result.geometry)[1] == unit]
        if not columns:
            continue
        factors = np.array([_display(result.row_kinds[k], result.geometry)[0] for k in columns])
        name = title if unit == _LENGTH_UNIT else f"{title}, orientations"
        panels.append(plots.ResidualPanel(name, [result.row_names[k] for k in columns],
                                          result.residuals[:, columns] * factors, result.sigmas[columns] * factors,
                                          unit))
    return panels


def _instrument(name: str, kind: str) -> str:
    """The instrument group of an equation, as the summary's noise keys name it."""
    if kind == "encoder":
        return "encoder"
    if kind.startswith("tracker"):
        return name.split(".")[0]
    return "sensor"


def _sigma_text(value: float, kind: str, geometry: Geometry, degrees: bool) -> str:
    """A σ of ``kind`` in display units; orientations given in degrees when ``degrees``, else radians."""
    factor, unit = _display(kind, geometry)
    if kind == "tracker-orientation" and degrees:
        factor = 1000.0
    return f"{value * factor:.3g} {unit}"


def _estimate_text(value, kinds: Sequence[str], geometry: Geometry) -> str:
    """A summary's noise estimate of one instrument group: a length, or ``[position, degrees]``."""
    values = list(value) if isinstance(value, list | tuple) else [value]
    if not all(v is None or isinstance(v, int | float) for v in values):
        return str(value)
    return ", ".join("n/a" if v is None else _sigma_text(float(v), kind, geometry, degrees=True)
                     for v, kind in zip(values, kinds, strict=False))


def _noise_rows(result: CalibrationResult, summary: dict) -> tuple[list[str], list[list]]:
    """The σ used per instrument group, with the estimated σ where the summary has them."""
    groups: dict[str, dict[str, set[float]]] = {}
    for name, kind, sigma in zip(result.row_names, result.row_kinds, result.sigmas, strict=True):
        groups.setdefault(_instrument(name, kind), {}).setdefault(kind, set()).add(float(sigma))
    estimates = [key for key in _ESTIMATE_KEYS if isinstance(summary.get(key), dict)]
    # noise groups ("mocap.position", "sensor (stated)") by instrument: where each σ used came from
    sources: dict[str, dict[str, None]] = {}
    for name, source in summary.get("sigma_sources", {}).items():
        sources.setdefault(name.split(".")[0].split(" ")[0], {})[source] = None
    rows = []
    for group, by_kind in groups.items():
        used = [" to ".join(dict.fromkeys(_sigma_text(s, kind, result.geometry, degrees=False)
                                          for s in (min(sigmas), max(sigmas))))
                for kind, sigmas in by_kind.items()]
        row = [group, ", ".join(used)]
        row += [_estimate_text(summary[key][group], list(by_kind), result.geometry) if group in summary[key] else ""
                for key in estimates]
        rows.append(row + ([", ".join(sources.get(group, {}))] if sources else []))
    headers = ["instrument", "σ used", *(_ESTIMATE_KEYS[key] for key in estimates)]
    return headers + (["σ from"] if sources else []), rows


def _overview(result: CalibrationResult, summary: dict, inputs: Sequence[str], created: str) -> list[list]:
    factor = _display("encoder", result.geometry)[0]
    rows = [["status", result.status], ["message", result.message], ["method", result.method],
            ["free", ", ".join(result.free)], ["fixed", ", ".join(result.fixed) or "none"],
            ["parameters (identifiable)", f"{summary['parameters']} ({result.rank})"],
            ["poses", len(result.poses)], ["iterations", result.iterations], ["seconds", f"{result.seconds:.3g}"],
            ["χ²/dof (about 1 when the σ used are right)", f"{result.chi2_per_dof:.4g}"],
            [f"rms residual, lengths ({_LENGTH_UNIT})", f"{summary['rms_residual'] * factor:.3g}"],
            [f"max residual, lengths ({_LENGTH_UNIT})", f"{summary['max_residual'] * factor:.3g}"],
            ["frame", result.frame], ["outliers flagged", len(result.outliers)],
            ["inputs", ", ".join(inputs) if inputs else "not given (made from Python)"],
            ["hexcal", __version__], ["made", created]]
    return [[name, str(value)] for name, value in rows]  # a list of facts: left-aligned


def _residual_rows(panels: Sequence[plots.ResidualPanel]) -> list[list]:
    rows = []
    for panel in panels:
        for name, column, sigma in zip(panel.names, panel.values.T, panel.sigmas, strict=True):
            column = column[~np.isnan(column)]
            if column.size:
                rows.append([name, panel.unit, Number(f"{np.sqrt(np.mean(column**2)):.3g}"),
                             Number(f"{np.max(np.abs(column)):.3g}"), Number(f"{sigma:.3g}"), column.size])
    return rows


def _points(geometry: Geometry) -> list[tuple[str, str, np.ndarray]]:
    """``(label, parameter stem, point (3,))`` of every joint and distance-sensor end."""
    points = [(f"F{i + 1}", f"limb{i + 1}.base", geometry.base_joints[i]) for i in range(LIMBS)]
    points += [(f"M{i + 1}", f"limb{i + 1}.platform", geometry.platform_joints[i]) for i in range(LIMBS)]
    for j, name in enumerate(geometry.sensor_names):
        points += [(f"S {name}", f"{name}.platform", geometry.sensor_platform_points[j]),
                   (f"T {name}", f"{name}.base", geometry.sensor_base_points[j])]
    return points


def point_changes(reference: Geometry, moved: Geometry, std: dict[str, float]):
    """The free points' change from ``reference`` to ``moved`` beside their σ.

    Parameters
    ----------
    reference, moved : Geometry
        Same layout, same frames.
    std : {name: float}
        The free parameters' std (``CalibrationResult.std_by_name``): a point is free when its
        ``.x`` is there.

    Returns
    -------
    names : list of str
        ``F1`` … ``M6``, ``S bb1``, ``T bb1`` ...
    changes, sigmas : numpy.ndarray, shape (k,)
        ``|moved - reference|`` and the root-sum-square of the point's three std, length units.
    """
    names, changes, sigmas = [], [], []
    for (label, stem, before), (_, _, after) in zip(_points(reference), _points(moved), strict=True):
        if f"{stem}.x" not in std:
            continue
        names.append(label)
        changes.append(float(np.linalg.norm(after - before)))
        sigmas.append(float(np.sqrt(sum(std.get(f"{stem}.{axis}", 0.0) ** 2 for axis in "xyz"))))
    return names, np.array(changes), np.array(sigmas)


def calibration_figures(result: CalibrationResult) -> dict[str, bytes]:
    """The PNG figures of one calibration: convergence, plan view, corrections, 3D view, residuals."""
    title = f"{result.method}, free {','.join(result.free)}"
    # a result whose frames were free is in the convention's frames: drawn there it would not
    # overlay the start
    shown, aligned = align_free_frames(result.geometry, result.start, result.free_groups)
    label = "calibrated (frames aligned for display)" if aligned else "calibrated"
    names, changes, sigmas = point_changes(result.start, shown, result.std_by_name())
    residuals = residual_panels(title, result)
    return {
        "convergence": plots.convergence_figure([(title, {result.method: result.history})]),
        "plan": plots.plan_figure([plots.PlanView(title, ("start", result.start), (label, shown))]),
        "corrections": plots.corrections_figure(
            [(f"{title}: change of each free point from the start", names, changes, sigmas,
              f"|calibrated − start| ({result.geometry.units})")]),
        "3d": plots.geometry_3d_figure({"start": result.start, label: shown}),
        "residuals": plots.residuals_figure(residuals),
        **{f"residuals by pose {k}": plots.residuals_by_pose_figure(panel) for k, panel in enumerate(residuals)},
    }


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def calibration_header(result: CalibrationResult, inputs: Sequence[str] = (), created: str | None = None) -> str:
    """The first section of a calibration's page: status, χ²/dof, residuals, the σ used (and
    estimated, when the summary has them), the input files, hexcal's version, the date (``created``,
    default now)."""
    summary = result.summary()
    state = ("good", "converged") if result.converged else ("bad", "misfit" if result.status == "misfit"
                                                             else "NOT converged")
    noise_headers, noise_rows = _noise_rows(result, summary)
    return section("Result", paragraph(state[1], state[0]),
                   table(["quantity", "value"], _overview(result, summary, inputs, created or _now())),
                   table(noise_headers, noise_rows))


def calibration_page(result: CalibrationResult, inputs: Sequence[str] = (), created: str | None = None) -> str:
    """The HTML page of one calibration (see :func:`calibration_report`)."""
    units = result.geometry.units
    figures = calibration_figures(result)
    residuals = residual_panels("", result)
    outliers = [[o["pose"], o["sensor"], Number(f"{o['residual'] * _display('sensor', result.geometry)[0]:.3g}"),
                 o["normalized"]] for o in result.outliers[:100]]
    by_pose = [image(png, "Residual (predicted minus measured) against pose, per equation; the grey band is ±2σ "
                          "of the σ used: noise fills it evenly, a model error shows as a trend or steps")
               for name, png in figures.items() if name.startswith("residuals by pose")]
    sections = [
        calibration_header(result, inputs, created),
        section("Convergence", image(figures["convergence"], "Cost against iteration (log scale)")),
        section("Geometry before and after",
                image(figures["plan"], "Plan view at the zero pose, start and calibrated: each point's in-plane "
                                       "correction is an arrow from the start, magnified by the factor in the "
                                       "panel's title (the vertical part is in the bars below)"),
                image(figures["corrections"], "Length of each free point's 3D correction (log scale) beside its σ: "
                                              "a correction well above σ is what the data moved"),
                image(figures["3d"], "3D view at the zero pose, start and calibrated")),
        section("Residuals",
                paragraph(f"Residuals are predicted minus measured readings, in {_LENGTH_UNIT} for lengths and "
                          f"{_ANGLE_UNIT} for tracker orientations (the summary JSON and the residuals CSV keep "
                          f"the geometry's unit, {units}, and radians).", "note"),
                image(figures["residuals"], "Residuals per encoder and sensor"),
                table(["equation", "unit", "rms", "max |residual|", "σ used", "readings"],
                      _residual_rows(residuals)),
                *by_pose),
        section("Parameters and standard deviations",
                paragraph(f"Lengths in {units}, angles in degrees; σ from the errors-in-variables covariance "
                          "at the σ used; calibrated values and changes are rounded to the second significant "
                          "digit of their σ.", "note"),
                table(["parameter", "unit", "start", "calibrated", "σ", "change"], _parameter_rows(result))),
        section("What the data cannot see",
                paragraph(f"Frame: {result.frame}. Directions of the free set the data cannot see "
                          f"({len(result.unidentifiable)}):"),
                _directions(result.unidentifiable),
                paragraph(f"Still undetermined after the frame convention ({len(result.undetermined)}):"),
                _directions(result.undetermined)),
    ]
    if result.extra.get("layouts"):
        sections.insert(4, _layouts_section(result.extra["layouts"], _display("sensor", result.geometry)[0]))
    mirror = result.extra.get("mirror")
    if mirror is not None:
        sections.append(_mirror_section(mirror, units))
    if outliers:
        sections.append(section("Outliers", table(["pose", "sensor", f"residual ({_LENGTH_UNIT})", "normalized"],
                                                  outliers)))
    return page(f"hexcal calibration: {result.start.name or 'hexapod'}", sections,
                subtitle=f"{result.method} method, free {','.join(result.free)}, {len(result.poses)} poses")


def _layouts_section(layouts: list[dict], factor: float) -> str:
    """Each session's (layout's) residuals (length units times ``factor``: µm); its own parameters are the
    ``~k`` rows of the parameter table."""
    rows = [[layout["session"], layout["source"] or "", layout["poses"],
             Number(f"{layout['rms_residual'] * factor:.3g}"), Number(f"{layout['max_residual'] * factor:.3g}"),
             len(layout["parameters"])] for layout in layouts]
    return section("Layouts (sessions)",
                   paragraph("Each session has its own values of the per-session groups (named with the session, "
                             "limb1.base.x~2 for the second; the first keeps the plain names) and shares the rest."),
                   table(["session", "data", "poses", f"rms residual ({_LENGTH_UNIT})",
                          f"max residual ({_LENGTH_UNIT})", "own parameters"], rows))


def _mirror_section(mirror: dict, units: str) -> str:
    """The result and its mirror image (same readings) side by side: where the platform and the targets are."""
    rows = [[f"platform joints over the base joints' plane, mean pose ({units})", mirror["platform_height"],
             mirror["mirror_platform_height"]],
            [f"sensor targets over that plane ({units})", mirror["targets_height"], mirror["mirror_targets_height"]]]
    return section("Mirror image", paragraph(mirror["note"], "bad" if mirror["warning"] else None),
                   table(["", "this result", "its mirror image"], rows))


def calibration_report(result: CalibrationResult, path, inputs: Sequence[str] = ()) -> None:
    """Write the HTML report of one calibration to ``path`` (atomically).

    The page holds the status with χ²/dof, the σ used (and estimated, when the summary has them),
    the input files, hexcal's version and the date; the convergence plot; the geometry before and
    after (plan view with magnified correction arrows, each point's correction beside its σ, 3D
    view); the residuals per equation and against pose; every free parameter with its σ, rounded to
    it; the frame convention and the directions the data cannot see.

    Parameters
    ----------
    result : CalibrationResult
    path : str or os.PathLike
    inputs : sequence of str
        The files the calibration read (geometry, data), named in the header.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from hexcal.calibration import calibrate
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> truth = example_geometry()
    >>> result = calibrate(example_geometry("start"), simulate(truth, paper_sequence(truth)), free="base")
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "report.html"
    >>> calibration_report(result, target, inputs=["start.toml", "data.csv"])
    >>> "data:image/png;base64," in target.read_text()
    True
    """
    io.write_text_atomic(path, calibration_page(result, inputs))


# --------------------------------------------------------------------------------------------------
# The reproduction of the paper's Section 5
