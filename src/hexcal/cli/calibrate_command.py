"""``hexcal calibrate``: identify the geometry from a start estimate and one or more data files."""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import replace
from datetime import UTC, datetime

import numpy as np

from .. import __version__, io
from ..calibration import LOSSES, METHODS, calibrate
from ..calibration.gross import reading_place
from ..crossval import cross_validate, prediction_rms, verdict_lines
from ..errors import UsageError
from ..model.frames import CONVENTIONS
from ..progress import Progress
from ..report.plots import require_matplotlib
from . import (
    add_free_argument,
    add_prior_argument,
    add_sigma_arguments,
    positive_float,
    positive_int,
    print_priors,
    print_table,
)

__all__ = ["add_layout_arguments", "add_per_session_argument", "add_tracker_sigma_argument", "load_layouts",
           "noise_lines", "register", "run_calibrate", "split_layouts", "tracker_sigma"]


def _joints(text: str) -> tuple[int, int, int]:
    try:
        joints = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three limb numbers like 1,2,3, got {text!r}") from None
    if len(joints) != 3 or len(set(joints)) != 3 or not all(1 <= j <= 6 for j in joints):
        raise argparse.ArgumentTypeError(f"expected three different limb numbers in 1..6, got {text!r}")
    return joints


def tracker_sigma(text: str) -> tuple[float, ...] | str:
    """Argparse type for ``--sigma-tracker POS[,DEG]``: (position, orientation in radians), or ``auto``."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected POS or POS,DEG (positive numbers) or auto, got {text!r}") from None
    if len(values) not in (1, 2) or not all(np.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected POS or POS,DEG (positive numbers) or auto, got {text!r}")
    return values[:1] + tuple(np.radians(values[1:]).tolist())


def add_tracker_sigma_argument(parser: argparse.ArgumentParser, auto: bool = False) -> None:
    """Add ``--sigma-tracker POS[,DEG]`` (overrides the geometry file's tracker sigmas); ``auto`` too if asked."""
    parser.add_argument("--sigma-tracker", type=tracker_sigma if auto else _stated_tracker_sigma,
                        metavar="POS[,DEG]|auto" if auto else "POS[,DEG]",
                        help="tracker noise: position standard deviation (length units) and, for pose "
                             "trackers, orientation standard deviation (degrees); overrides the geometry "
                             "file's tracker sigmas" + ("; auto: estimated from the data (the default where "
                                                       "the file states none)" if auto else ""))


def _stated_tracker_sigma(text: str) -> tuple[float, ...]:
    value = tracker_sigma(text)
    if isinstance(value, str):
        raise argparse.ArgumentTypeError("expected POS or POS,DEG (positive numbers), got 'auto'")
    return value


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate", help="calibrate a hexapod from encoder and sensor readings",
        description="Identify the hexapod's geometry (joints, offsets, sensors, targets...) that best "
                    "explains the readings. GEOMETRY is the start estimate; parameters outside --free keep "
                    "its values. Lengths are in the geometry's units, angles in degrees. Exit 0 when "
                    "converged, 1 when not (the summary is still written and says why; the calibrated "
                    "geometry is then written only with --write-unconverged), 2 on bad input.")
    add_layout_arguments(parser)
    parser.add_argument("-o", "--output", metavar="CALIBRATED", required=True, action="append",
                        help="calibrated geometry file to write: TOML (.toml) or JSON (.json), by its suffix; "
                             "once per GEOMETRY file, in the same order (several layouts)")
    add_free_argument(parser)
    parser.add_argument("--method", choices=METHODS, default="ml",
                        help="ml: maximum likelihood with the poses as unknowns (default); "
                             "paper: the paper's algorithm (FK, then a pseudo-inverse correction)")
    add_sigma_arguments(parser, auto=True)
    add_tracker_sigma_argument(parser, auto=True)
    add_prior_argument(parser)
    add_per_session_argument(parser)
    parser.add_argument("--loss", choices=LOSSES, default="linear",
                        help="robust loss for the ml method (readings far off are down-weighted); the "
                             "scale is --f-scale times each reading's sigma")
    parser.add_argument("--f-scale", type=positive_float, default=2.0, metavar="K",
                        help="robust loss scale, in sigmas (default 2)")
    parser.add_argument("--frame", choices=CONVENTIONS, default="paper",
                        help="how to fix frames the data cannot see (base joints and targets both free, or "
                             "platform joints and sensor points both free): paper = Section 4 convention "
                             "(origin at joint a, X axis through b, c in the XY plane); start = closest fit "
                             "to the start estimate")
    parser.add_argument("--frame-joints", type=_joints, default=(1, 2, 3), metavar="A,B,C",
                        help="limbs a,b,c of the paper frame convention (default 1,2,3)")
    parser.add_argument("--tolerance", type=positive_float, metavar="LENGTH",
                        help="stop when the largest parameter correction is below this (length units; "
                             "default 1e-6 mm)")
    parser.add_argument("--max-iterations", type=positive_int, metavar="N",
                        help="iteration budget of the calibration (default 200 for ml, 500 for paper), counted "
                             "over all its restarts (ml) and the re-fits with estimated sigmas")
    parser.add_argument("--cross-validate", type=_folds, metavar="K",
                        help="also calibrate K times, each time without one K-th of the poses (replicates of a "
                             "pose together), and predict those poses' readings: the held-out rms beside the "
                             "in-sample one, with a warning when the calibration does not generalise")
    parser.add_argument("--keep-gross", action="store_true",
                        help="fit gross readings too: by default a reading far off what its pose's other readings "
                             "give (a mistyped cell, a wild instrument), or one the fit was pulled to, is left out "
                             "as a missing reading (an encoder's whole pose) and named; kept, a fit ending far off "
                             "one is a misfit (exit 1)")
    parser.add_argument("--summary", metavar="SUMMARY.json", help="write the calibration summary as JSON")
    parser.add_argument("--report", metavar="REPORT.html", help="write an HTML report with plots")
    parser.add_argument("--residuals", metavar="RESIDUALS.csv",
                        help="write the residual of every reading (predicted minus measured) as CSV")
    parser.add_argument("--write-unconverged", action="store_true",
                        help="write the calibrated geometry even when the calibration did not converge")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    parser.set_defaults(handler=run_calibrate)


#: File name endings of geometry files: among the positional files, these start a new layout.
GEOMETRY_SUFFIXES = (".toml", ".json")


def add_layout_arguments(parser: argparse.ArgumentParser) -> None:
    """The positional ``GEOMETRY DATA... [GEOMETRY DATA...]`` of calibrate and analyze."""
    parser.add_argument("geometry", metavar="GEOMETRY", help="start estimate (TOML or JSON geometry file)")
    parser.add_argument("data", metavar="DATA", nargs="+",
                        help="measurement CSV file(s); several files are sessions sharing the geometry. "
                             "A further geometry file (.toml, .json) starts another layout: it applies to "
                             "the data files after it (a reconfigurable hexapod's feet put down elsewhere)")


def add_per_session_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--per-session", metavar="GROUPS", default="",
                        help="with several sessions (DATA files, or layouts: GEOMETRY files): groups that get "
                             "one value per session, e.g. base (each layout's feet), tracker-frames (the "
                             "instrument was set up again); they must be free too; default: all shared")


def split_layouts(geometry: str, files: list[str]) -> list[tuple[str, list[str]]]:
    """``[(geometry file, [its data files])]`` from the positional files, in order.

    Examples
    --------
    >>> split_layouts("A.toml", ["A.csv", "A2.csv", "B.toml", "B.csv"])
    [('A.toml', ['A.csv', 'A2.csv']), ('B.toml', ['B.csv'])]
    """
    layouts = [(geometry, [])]
    for path in files:
        if path.lower().endswith(GEOMETRY_SUFFIXES):
            layouts.append((path, []))
        else:
            layouts[-1][1].append(path)
    empty = [g for g, data in layouts if not data]
    if empty:
        raise UsageError(f"{empty[0]}: a geometry file with no data file after it (each layout's data files "
                         "follow its geometry file)")
    return layouts


def load_layouts(layouts: list[tuple[str, list[str]]], prior: dict):
    """The start geometries and data sets of the positional files, and the ``--prior`` tolerances.

    One geometry file: that start and every data file as its own session (as before). Several: one
    start per geometry file, each with the data files after it stacked into one session (a layout).

    Parameters
    ----------
    layouts : list of (str, list of str)
        :func:`split_layouts` of the positional files.
    prior : dict
        ``--prior`` as given (:func:`~hexcal.cli.prior_entries`; empty: none).

    Returns
    -------
    starts : list of Geometry
        One per layout.
    data : list of Measurements
        One per session.
    prior : dict or None
        The tolerances of ``prior`` (:func:`hexcal.io.tolerances_from_file` against the first start).
    """
    from ..model.evaluation import stack_sessions
    from ..model.sessions import check_layouts

    starts = [io.load_geometry(path) for path, _ in layouts]
    check_layouts(starts, [path for path, _ in layouts])
    loaded = [[io.load_measurements(path, start) for path in files]
              for start, (_, files) in zip(starts, layouts, strict=True)]
    tolerances = io.tolerances_from_file(starts[0], prior, "--prior") if prior else None
    if len(layouts) == 1:
        return starts, loaded[0], tolerances
    return starts, [parts[0] if len(parts) == 1 else stack_sessions(parts)[0] for parts in loaded], tolerances


def _folds(text: str) -> int:
    folds = positive_int(text)
    if folds < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2 folds, got {text!r}")
    return folds


def _generalisation(result, sessions, start, options: dict, args) -> dict:
    """The summary's ``prediction_rms`` and, with ``--cross-validate``, its ``cross_validation``."""
    rms = prediction_rms(result.geometry, sessions, getattr(result, "session_geometries", ()), result.poses)
    keys = {"prediction_rms": rms}
    if args.cross_validate:
        check = cross_validate(start, sessions if len(sessions) > 1 else sessions[0], args.cross_validate,
                               result=result, **options)
        keys["cross_validation"] = check.summary()
    return keys


def _calibration_options(args, prior: dict | None) -> dict:
    """The :func:`hexcal.calibrate` keyword arguments the command line gives (the progress aside)."""
    return dict(free=args.free, fix=args.fix, prior=prior, method=args.method, sigma_encoder=args.sigma_encoder,
                sigma_sensor=args.sigma_sensor, sigma_tracker=args.sigma_tracker, per_session=args.per_session,
                loss=args.loss, f_scale=args.f_scale, frame=args.frame, frame_joints=args.frame_joints,
                tolerance=args.tolerance, max_iterations=args.max_iterations, keep_gross=args.keep_gross)


def _print_generalisation(keys: dict, units: str) -> None:
    check = keys.get("cross_validation")
    if check is None:
        return
    print("\n".join(verdict_lines(
        f"cross-validation ({check['folds']} folds over poses): held-out rms {check['held_out_rms']:.4g} {units}, "
        f"in-sample {check['in_sample_rms']:.4g} {units}, fit residual rms {check['residual_rms']:.4g} {units}",
        check)))


def _iteration_progress(progress: Progress):
    """The calibration's ``progress(iteration, cost)`` callback, shown through ``progress``."""
    latest = {"cost": math.nan}
    progress.note = lambda: f"cost {latest['cost']:.6g}"

    def show(iteration: int, cost: float) -> None:
        latest["cost"] = cost
        progress.set(iteration)

    return show


def _print_result(result, args) -> None:
    summary = result.summary()
    units = result.geometry.units
    state = "converged" if result.converged else ("MISFIT" if result.status == "misfit" else "NOT converged")
    print(f"{state}: {result.message}")
    fixed = f" less {','.join(result.fixed)}" if result.fixed else ""
    print(f"method {result.method}, free {','.join(result.free)}{fixed}: {summary['parameters']} parameters, "
          f"{result.rank} identifiable, {len(result.poses)} poses, {result.seconds:.3f} s")
    print(f"residuals: rms {summary['rms_residual']:.4g} {units}, max {summary['max_residual']:.4g} {units}")
    print(f"frame: {result.frame}")
    noise = noise_lines(summary, units)
    if noise:
        print("noise: " + "; ".join(noise))
    for layout in summary.get("layouts", []):
        print(f"session {layout['session']} ({layout['source'] or 'data'}): {layout['poses']} poses, residuals rms "
              f"{layout['rms_residual']:.4g} {units}, max {layout['max_residual']:.4g} {units}")
    mirror = result.extra.get("mirror")
    if mirror is not None and mirror["note"] not in result.message:
        print(mirror["note"])
    for name, frames in summary.get("session_frames", {}).items():
        for k, pose in enumerate(frames, start=1):
            print(f"{name} frame in session {k}: " + " ".join(f"{v:.6g}" for v in pose) + " (x y z, degrees)")
    if result.unidentifiable and len(result.unidentifiable) <= 12:
        print(f"{len(result.unidentifiable)} direction(s) the data cannot see (fixed by the frame convention "
              "where it applies)")
    if result.undetermined:
        print(f"warning: {len(result.undetermined)} direction(s) remain undetermined; their values stay at "
              "the start estimate:")
        for direction in result.undetermined:
            print("  " + " ".join(f"{e['coefficient']:+.2f} {e['parameter']}" for e in direction))
    print_priors(result.priors, units)
    if result.outliers:
        left = [entry for entry in result.outliers if entry.get("left_out")]
        gross = [entry for entry in result.outliers if entry.get("gross") and not entry.get("left_out")]
        print(f"{len(result.outliers)} reading(s) flagged as outliers, e.g. {reading_place(result.outliers[0])}: "
              f"{result.outliers[0]['residual']:.4g} {units}")
        for entry in left[:5]:
            read = "" if entry.get("read") is None else f"reads {entry['read']:.6g}, "
            print(f"  LEFT OUT of the fit (gross): {reading_place(entry)} {read}the calibrated model gives "
                  f"{entry['residual']:+.4g} {units} from it at the pose the other readings give (a mistyped cell "
                  "or a wild instrument? correct the file; --keep-gross fits it)")
        for entry in gross[:5]:
            print(f"  gross: {reading_place(entry)}, {abs(entry['residual']):.4g} {units} off what the pose's other "
                  "readings give (a mistyped cell or a wild instrument? correct it or leave it out)")
    std = result.std_by_name()
    lengths = {name: value for name, value in std.items() if result.start.layout.kind(name) == "length"}
    worst = sorted(lengths.items(), key=lambda item: -item[1])[:5]
    if worst:
        print_table([[name, f"{value:.3g}"] for name, value in worst],
                    ["least certain lengths", f"std ({units})"])


def noise_lines(summary: dict, units: str) -> list[str]:
    """Per instrument group, in words: the sigma used and where from, the data's estimate, the replicates."""
    lines = []
    for group in summary.get("noise_groups", []):
        unit = "deg" if group["unit"] == "degrees" else units

        def show(value, unit=unit):
            return "n/a" if value is None else f"{value:.3g} {unit}"

        if group["source"] == "estimated":
            text = f"{group['group']} {show(group['sigma'])} estimated"
            if group["std"] is not None:
                text += f" (± {group['std']:.2g})"
        else:
            text = (f"{group['group']} {show(group['sigma'])} stated in the {group['source']} "
                    f"(data: {show(group['estimate'])})")
        if group["replicate"] is not None:
            text += f", replicate scatter {show(group['replicate'])}"
        lines.append(text)
    return lines


def _write_residuals(path: str, result) -> None:
    lines = ["pose," + ",".join(result.row_names)]
    for label, row in zip(result.labels, result.residuals, strict=True):
        cells = ["" if np.isnan(v) else repr(float(v)) for v in row]
        lines.append(",".join([label, *cells]))
    io.write_text_atomic(path, "\n".join(lines) + "\n")


def _save_calibrated(result, args, starts, geometries) -> None:
    """The calibrated geometry of each layout, named as such, with a header saying how it was made."""
    summary = result.summary()
    header = [
        f"Calibrated by hexcal {__version__} on {datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
        + ("" if result.converged else " (NOT converged)"),
        f"method {result.method}, free {','.join(result.free)}"
        + (f", fixed {','.join(result.fixed)}" if result.fixed else "")
        + f": {summary['parameters']} parameters, "
        f"{result.iterations} iterations, chi2/dof {result.chi2_per_dof:.4g}, "
        f"rms residual {summary['rms_residual']:.4g} {result.geometry.units}",
        f"start: {args.geometry}",
        f"data: {', '.join(args.data)}",
        f"frame: {result.frame}"]
    # one geometry per layout; the same for all when nothing is per session
    calibrated = (getattr(result, "session_geometries", ()) if len(geometries) > 1 else ()) or \
        [result.geometry] * len(geometries)
    for k, (output, geometry, start) in enumerate(zip(args.output, calibrated, starts, strict=True)):
        layout = [f"layout {k + 1} of {len(geometries)}: {geometries[k]}"] if len(geometries) > 1 else []
        start_name = start.name or os.path.basename(geometries[k])
        name = start_name if start_name.endswith(" calibrated") else f"{start_name} calibrated"
        io.save_geometry(replace(geometry, name=name), output, header="\n".join(header + layout))


def run_calibrate(args: argparse.Namespace) -> int:
    if args.report:
        require_matplotlib()
    layouts = split_layouts(args.geometry, args.data)
    geometries = [path for path, _ in layouts]
    if len(args.output) != len(geometries):
        raise UsageError(f"{len(geometries)} geometry file(s) but {len(args.output)} -o output(s): give -o once per "
                         "geometry file, in the same order")
    outputs = [*args.output, args.summary, args.report, args.residuals]
    io.check_outputs(outputs, [args.geometry, *args.data])
    io.check_distinct_inputs([path for _, files in layouts for path in files], "data files")
    for output in args.output:
        io.geometry_format(output)
    named = [o for o in outputs if o]
    if len(set(named)) != len(named):
        raise UsageError("the output files must all be different")
    starts, sessions, prior = load_layouts(layouts, args.prior)
    start = starts[0] if len(starts) == 1 else starts
    options = _calibration_options(args, prior)
    with Progress("calibrating", None, "iterations") as iterations:
        result = calibrate(start, sessions, **options, progress=_iteration_progress(iterations))
    generalisation = _generalisation(result, sessions, start, options, args)
    if result.converged or args.write_unconverged:
        _save_calibrated(result, args, starts, geometries)
    if args.summary:
        io.write_json(args.summary, {**result.summary(), **generalisation})
    if args.residuals:
        _write_residuals(args.residuals, result)
    if args.report:
        from ..report import calibration_report

        calibration_report(result, args.report, inputs=[args.geometry, *args.data])
    if not args.quiet:
        _print_result(result, args)
        _print_generalisation(generalisation, result.geometry.units)
        if not result.converged and not args.write_unconverged:
            print(f"{', '.join(args.output)} not written (use --write-unconverged to write it anyway)")
    return 0 if result.converged else 1
