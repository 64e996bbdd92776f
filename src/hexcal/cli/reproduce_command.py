"""``hexcal reproduce``: the paper's Section 5 on a simulated Free-Hex, with tables, figures and a report."""

from __future__ import annotations

import argparse
import os
from dataclasses import replace

from .. import io
from ..errors import UsageError
from ..executor import available_cores, make_executor
from ..progress import stage
from ..report.plots import require_matplotlib
from ..report.reproduction import reproduction_report, write_results
from ..reproduce import QUICK, Settings, reproduce
from . import nonnegative_float, positive_float, positive_int, print_table

__all__ = ["register", "run_reproduce"]


def _methods(text: str) -> tuple[str, ...]:
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    if not methods or any(m not in ("ml", "paper") for m in methods) or len(set(methods)) != len(methods):
        raise argparse.ArgumentTypeError(f"expected ml, paper or ml,paper, got {text!r}")
    return methods


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated pose counts like 30,90,241, got {text!r}") from None
    return counts


def register(subparsers) -> None:
    full, quick = Settings(), QUICK
    parser = subparsers.add_parser(
        "reproduce", help="reproduce the paper's Section 5 (Tables 3-5, multistart, Fig. 7-8) on simulated data",
        description="Simulate the Free-Hex (the paper's Table 1 as the truth, its 241-pose sequence, Gaussian "
                    "noise), calibrate it from the paper's Table 2 start with the paper's three parameter sets "
                    "and both methods, run the multistart and poses-vs-error studies, and write summary.json, "
                    "tables.csv, tables.md, studies.csv, the figures (PNG) and report.html into DIR.")
    parser.add_argument("-o", "--output", metavar="DIR", required=True, help="directory to write (created)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a short run: {quick.starts} multistart starts, {quick.subsets} subsets of "
                             f"{','.join(map(str, quick.pose_counts))} poses (default {full.starts} starts, "
                             f"{full.subsets} subsets of {','.join(map(str, full.pose_counts))} poses)")
    parser.add_argument("--workers", type=positive_int, metavar="N",
                        help=f"local worker processes (default all {available_cores()} cores; 1: in this process)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the calibrations on a Dask distributed scheduler (tcp://host:8786; needs "
                             "pip install 'hexcal[dask]' here and hexcal on the workers)")
    parser.add_argument("--seed", type=int, default=full.seed, metavar="N",
                        help=f"seed of the noise, starts and subsets (default {full.seed})")
    parser.add_argument("--noise-sensor", type=nonnegative_float, default=full.noise_sensor, metavar="MM",
                        help=f"ball-bar noise σ in mm (default {full.noise_sensor:g}: 1 µm, the paper's ball-bar "
                             "accuracy)")
    parser.add_argument("--noise-encoder", type=nonnegative_float, default=full.noise_encoder, metavar="MM",
                        help=f"encoder noise σ in mm (default {full.noise_encoder:g})")
    parser.add_argument("--methods", type=_methods, default=full.methods, metavar="LIST",
                        help="calibration methods to compare (default ml,paper)")
    parser.add_argument("--starts", type=positive_int, metavar="N",
                        help="random multistart starts, plus one with two coincident joints (overrides --quick)")
    parser.add_argument("--displacement", type=positive_float, default=full.displacement, metavar="MM",
                        help=f"largest multistart joint displacement, mm (default {full.displacement:g})")
    parser.add_argument("--pose-counts", type=_counts, metavar="LIST",
                        help="subset sizes of the poses study (overrides --quick)")
    parser.add_argument("--subsets", type=positive_int, metavar="N", help="subsets per size (overrides --quick)")
    parser.add_argument("--truth-tolerance", type=positive_float, metavar="MM",
                        help="largest joint error for a multistart run to count as converged (default 5 times "
                             "the largest σ of the Table-2-start ml calibration)")
    parser.add_argument("--max-iterations", type=positive_int, metavar="N",
                        help="iteration limit of every calibration (default: the method's, and 100 for the multistart, "
                             "where the paper saw at most 90)")
    parser.add_argument("--no-report", action="store_true", help="skip report.html and the figures")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    parser.set_defaults(handler=run_reproduce)


def _settings(args: argparse.Namespace) -> Settings:
    base = QUICK if args.quick else Settings()
    changes = {"seed": args.seed, "noise_sensor": args.noise_sensor, "noise_encoder": args.noise_encoder,
               "methods": args.methods, "displacement": args.displacement,
               "truth_tolerance": args.truth_tolerance, "max_iterations": args.max_iterations}
    for name in ("starts", "pose_counts", "subsets"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    return replace(base, **changes)


def _print_summary(summary: dict, directory: str) -> None:
    rows = [[c["parameters"], c["method"], "yes" if c["converged"] else "no", c["iterations"], f"{c['seconds']:.2f}",
             f"{c['mean_correction_mm']:.4g}", f"{c['mean_relative_percent']:.4g}",
             f"{c['max_relative_percent']:.4g}"] for c in summary["calibrations"]]
    print_table(rows, ["parameters", "method", "converged", "iterations", "seconds", "mean correction (mm)",
                       "mean relative (%)", "max relative (%)"])
    for method, m in summary["multistart_by_method"].items():
        print(f"multistart {method}: {m['converged']} of {m['starts']} starts converged to the truth "
              f"(within {m['tolerance_mm']:.3g} mm)")
    print(f"{summary['seconds']:.1f} s on {summary['executor']}; results in {directory}")


def run_reproduce(args: argparse.Namespace) -> int:
    settings = _settings(args)
    if not args.no_report:
        require_matplotlib()
    if os.path.exists(args.output) and not os.path.isdir(args.output):
        raise UsageError(f"{args.output}: exists and is not a directory")
    describe = (f"Dask scheduler {args.scheduler}" if args.scheduler
                else f"{args.workers or available_cores()} local worker process(es)")
    # the files go to the directory only when all are written: an interrupt or a failure leaves none
    # the figures are drawn by the calibrations' local workers too (a Dask worker may have no matplotlib)
    with io.staged_directory(args.output) as staging, make_executor(workers=args.workers,
                                                                    scheduler=args.scheduler) as executor:
        reproduction = reproduce(settings, executor, describe=describe, progress=not args.quiet)
        if not args.quiet:
            stage(f"reproduce: writing the tables{'' if args.no_report else ', figures and report'}")
        write_results(reproduction, staging)
        if not args.no_report:
            reproduction_report(reproduction, staging, None if args.scheduler else executor)
    if not args.quiet:
        _print_summary(reproduction.summary(), args.output)
    return 0
