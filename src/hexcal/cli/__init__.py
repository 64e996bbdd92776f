"""The ``hexcal`` command line: one subcommand per job, each a thin layer over the library.

Adding a command
----------------
Write a module in this package with a function ``register(subparsers)`` that adds its subparser(s)
(``subparsers.add_parser(name, help=..., description=...)``) and sets ``handler=function`` with
``set_defaults``; the handler takes the parsed ``argparse.Namespace`` and returns the exit status
(0, or 1 for "ran but did not succeed", e.g. not converged). Then append the module's name to
:data:`COMMAND_MODULES`.

Handlers raise :class:`hexcal.HexcalError` for bad input; :func:`main` turns it (and ``OSError`` for an
unreadable or unwritable path) into one line ``hexcal: error: ...`` on stderr and exit status 2, and
bad arguments into one line ``hexcal <command>: error: ...`` and exit 2. Warnings logged on the
``hexcal`` logger print as ``hexcal: warning: ...`` on stderr, and the progress of long steps
(:mod:`hexcal.progress`) as ``hexcal: ...`` lines unless the command has ``--quiet``.

Shared helpers for command modules: the argparse types :func:`positive_float`,
:func:`nonnegative_float`, :func:`finite_float` and :func:`positive_int`;
:func:`add_sigma_arguments`; :func:`print_table`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import re
import sys
from collections.abc import Sequence

from .. import __version__, progress
from ..errors import HexcalError
from ..geometry import GROUPS

__all__ = [
    "COMMAND_MODULES",
    "add_free_argument",
    "add_prior_argument",
    "add_sigma_arguments",
    "build_parser",
    "finite_float",
    "main",
    "nonnegative_float",
    "positive_float",
    "positive_float_or_auto",
    "positive_int",
    "print_priors",
    "print_table",
    "prior_entries",
]

#: Modules that each add subcommands through ``register(subparsers)``, in the order ``--help`` lists them.
COMMAND_MODULES = [
    "hexcal.cli.kinematics_commands",
    "hexcal.cli.calibrate_command",
    "hexcal.cli.analysis_commands",
    "hexcal.cli.validate_command",
    "hexcal.cli.reproduce_command",
    "hexcal.cli.export_command",
]

# Also a negative number in exponent notation, inf and nan: argparse's default pattern misses
# "-1e-3", and a pose on the command line has negative angles.
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class ArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line ``<prog>: error: <message>`` and exit 2.

    Values starting with a minus sign that read as numbers (``-1``, ``-0.5``, ``-1e-3``) are taken as
    values, not options.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {_one_line(message)}\n")


def _one_line(message: str) -> str:
    return "; ".join(part.strip() for part in str(message).splitlines() if part.strip())


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def finite_float(text: str) -> float:
    """Argparse type: any finite number (negative allowed), e.g. a pose coordinate."""
    value = _number(text, "a number")
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """Argparse type: a finite number > 0 (a step, a noise level); rejects 0, negatives, nan, inf."""
    value = _number(text, "a positive number")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    """Argparse type: a finite number >= 0 (e.g. a noise level that may be zero)."""
    value = _number(text, "a number >= 0")
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """Argparse type: an integer >= 1 (a count)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_free_argument(parser: argparse.ArgumentParser) -> None:
    """Add the required ``--free GROUPS`` and the optional ``--fix NAMES`` (groups or single parameters)."""
    parser.add_argument("--free", required=True, metavar="GROUPS",
                        help=f"comma-separated parameter groups to calibrate: {', '.join(GROUPS)} "
                             "(the paper's runs: base; base,platform; base,platform,sensors,targets), "
                             "and single parameters such as limb3.platform.z")
    parser.add_argument("--fix", default="", metavar="NAMES",
                        help="comma-separated parameters (or groups) among --free to hold at the "
                             "geometry file's values, e.g. limb1.base.z")


def prior_entries(text: str) -> dict[str, list[float]]:
    """Argparse type for ``--prior KEY=T[/DEG],...``: ``{key: [tolerance]}`` or ``{key: [length, degrees]}``."""
    entries = {}
    for item in (part.strip() for part in text.split(",")):
        key, equals, value = item.partition("=")
        try:
            numbers = [float(v) for v in value.split("/")]
        except ValueError:
            numbers = []
        if not (equals and key.strip() and len(numbers) in (1, 2)
                and all(math.isfinite(v) and v > 0 for v in numbers)):
            raise argparse.ArgumentTypeError(f"expected NAME=TOLERANCE entries such as base=0.5,limb1.base.z=0.1 "
                                             f"(LENGTH/DEGREES for a tracker's frame), got {item!r}")
        entries[key.strip()] = numbers if len(numbers) == 2 else numbers[0]
    return entries


def add_prior_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--prior KEY=TOLERANCE,...`` (the drawing's tolerances; over the geometry file's table)."""
    parser.add_argument("--prior", type=prior_entries, default={}, metavar="NAME=T,...",
                        help="tolerances from the drawing, per group or parameter (base=0.5,limb1.base.z=0.1; "
                             "length units, degrees for angles, LENGTH/DEGREES for tracker-frames): each "
                             "free parameter is pulled to its GEOMETRY value within its tolerance (ml "
                             "method); over the geometry file's [tolerance] table, key by key")


def positive_float_or_auto(text: str) -> float | str:
    """Argparse type: a finite number > 0, or ``auto`` (estimate it from the data)."""
    if text.strip().lower() == "auto":
        return "auto"
    value = _number(text, "a positive number or auto")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number or auto, got {text!r}")
    return value


def add_sigma_arguments(parser: argparse.ArgumentParser, auto: bool = False) -> None:
    """Add ``--sigma-encoder S`` and ``--sigma-sensor S`` (noise standard deviations, length units).

    Both default to None: the geometry file's ``sigma`` values, or the library's defaults. With
    ``auto`` (commands that fit data) each also takes ``auto``: estimated from the data, the default
    where the geometry file states nothing.
    """
    kind, metavar = (positive_float_or_auto, "S|auto") if auto else (positive_float, "S")
    default = ("; default: the geometry file's, else estimated from the data (auto)" if auto else "")
    parser.add_argument("--sigma-encoder", type=kind, metavar=metavar,
                        help="encoder noise standard deviation, in the geometry's length units "
                             "(overrides the geometry file's [encoder] sigma)" + default)
    parser.add_argument("--sigma-sensor", type=kind, metavar=metavar,
                        help="distance-sensor noise standard deviation, in the geometry's length units "
                             "(overrides the geometry file's sensor sigmas)" + default)


def print_table(rows: Sequence[Sequence], headers: Sequence[str], file=None) -> None:
    """Print rows as left-aligned text columns under a header line (to stdout by default).

    Cells are printed with ``str``; format numbers before passing them.

    Examples
    --------
    >>> print_table([["limb1.base.x", "0.12"]], ["parameter", "std"])
    parameter     std
    limb1.base.x  0.12
    """
    table = [[str(h) for h in headers]] + [[str(cell) for cell in row] for row in rows]
    widths = [max(len(row[k]) for row in table) for k in range(len(headers))]
    for row in table:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip(),
              file=file or sys.stdout)


def print_priors(priors: dict, units: str, count: int = 5) -> None:
    """The parameters that their prior rather than the data decided most, with their shares."""
    if not priors:
        return
    decided = sorted(priors.items(), key=lambda item: -item[1]["share"])
    strong = sum(entry["share"] > 0.5 for entry in priors.values())
    print(f"priors on {len(priors)} parameter(s); {strong} decided more by the prior than by the data")
    print_table([[name, f"{entry['tolerance']:.3g}", f"{entry['std']:.3g}", f"{100 * entry['share']:.0f}%"]
                 for name, entry in decided[:count]],
                ["most decided by the prior", f"tolerance ({units}/deg)", "std", "prior's share"])


def build_parser() -> ArgumentParser:
    """The ``hexcal`` parser with every command of :data:`COMMAND_MODULES`."""
    parser = ArgumentParser(
        prog="hexcal",
        description="Calibrate Gough-Stewart hexapods from encoder and distance-sensor readings. "
                    "Lengths are in the geometry file's units; angles on the command line and in "
                    "files are degrees.")
    parser.add_argument("--version", action="version", version=f"hexcal {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


class _WarningFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"hexcal: {record.levelname.lower()}: {_one_line(record.getMessage())}"


class _ProgressFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"hexcal: {_one_line(record.getMessage())}"


def _show_progress(shown: bool) -> logging.Handler:
    """Show the progress log (:mod:`hexcal.progress`) on stderr, or keep it quiet (``--quiet``)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_ProgressFormatter())
    handler.setLevel(logging.INFO)
    progress.logger.addHandler(handler)
    progress.logger.setLevel(logging.INFO if shown else logging.WARNING)
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``hexcal`` command; returns the exit status (0 ok, 1 not successful, 2 bad input)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version, or an argument error already printed
        return exit_.code if isinstance(exit_.code, int) else 2
    # a handler bound to the current stderr, removed afterwards: main may run many times in one process
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_WarningFormatter())
    handler.setLevel(logging.WARNING)
    package_logger = logging.getLogger("hexcal")
    package_logger.addHandler(handler)
    if package_logger.level == logging.NOTSET:
        package_logger.setLevel(logging.WARNING)
    progress_handler = _show_progress(not getattr(args, "quiet", False))
    try:
        return int(args.handler(args) or 0)
    except HexcalError as error:
        print(f"hexcal: error: {_one_line(error)}", file=sys.stderr)
    except BrokenPipeError:
        # the reader of our output went away (e.g. `| head`): nothing is wrong with the input; keep
        # Python from complaining again when it flushes stdout at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as error:
        where = f"{error.filename}: " if error.filename else ""
        print(f"hexcal: error: {where}{_one_line(error.strerror or error)}", file=sys.stderr)
    except KeyboardInterrupt:
        print("hexcal: interrupted", file=sys.stderr)
        return 130
    finally:
        package_logger.removeHandler(handler)
        progress.logger.removeHandler(progress_handler)
        progress.logger.setLevel(logging.NOTSET)
    return 2
