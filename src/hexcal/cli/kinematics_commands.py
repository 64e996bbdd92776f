"""``hexcal simulate``, ``hexcal ik`` and ``hexcal fk``: readings from poses and poses from readings.

Poses on the command line and in files are ``x, y, z`` (platform frame origin in the base frame,
the geometry's length units) and ``alpha, beta, gamma`` in degrees, with
``R = Ry(beta) Rx(alpha) Rz(gamma)``; file columns ``x, y, z, alpha_deg, beta_deg, gamma_deg``.
"""

from __future__ import annotations

import argparse
import csv
import logging
from dataclasses import dataclass

import numpy as np

from .. import io
from ..errors import DataError, UsageError
from ..kinematics import FKStatus, encoder_readings, forward_kinematics, sensor_readings
from ..simulation import outside_strokes, paper_sequence, random_poses, simulate
from ..units import check_encoder_units
from . import finite_float, nonnegative_float, positive_float, positive_int

logger = logging.getLogger(__name__)

POSE_COLUMNS = ("x", "y", "z", "alpha_deg", "beta_deg", "gamma_deg")
ENCODER_COLUMNS = tuple(f"l{i}" for i in range(1, 7))

_POSE_CONVENTION = (
    "A pose is x y z (the platform frame's origin in the base frame, in the geometry's length units) "
    "and alpha beta gamma in degrees, R = Ry(beta) Rx(alpha) Rz(gamma) (rotate about the base Z by "
    "gamma, then X by alpha, then Y by beta); the platform frame coincides with the base frame at the "
    "zero pose.")


def register(subparsers) -> None:
    """Add the ``simulate``, ``ik`` and ``fk`` commands."""
    _register_simulate(subparsers)
    _register_ik(subparsers)
    _register_fk(subparsers)


def _register_simulate(subparsers) -> None:
    parser = subparsers.add_parser(
        "simulate", help="simulate encoder and sensor readings of a robot",
        description="Write the readings a robot of GEOMETRY would give (encoders l1..l6 in encoder "
                    "units, one column per distance sensor in length units) with the true pose "
                    "columns x, y, z, alpha_deg, beta_deg, gamma_deg. " + _POSE_CONVENTION)
    parser.add_argument("geometry", metavar="GEOMETRY", help="the true robot (TOML or JSON geometry file)")
    parser.add_argument("-o", "--output", required=True, metavar="DATA.csv", help="measurement file to write")
    parser.add_argument("--poses", choices=("paper", "random"), default="paper",
                        help="paper: the paper's sequence (the zero pose, then each motor alone at "
                             "+1..+STEPS and -1..-STEPS times STEP from its zero-pose reading, repeated "
                             "REPEATS times); random: COUNT poses uniform in a box around the zero pose "
                             "(+-5%% of the mean limb length, +-5 degrees), inside the strokes "
                             "(default: paper)")
    add_paper_sequence_arguments(parser)
    parser.add_argument("--count", type=positive_int, metavar="N",
                        help="random poses: how many (default 241)")
    parser.add_argument("--noise-encoder", type=nonnegative_float, default=0.0, metavar="SIGMA",
                        help="encoder noise standard deviation, length units (default 0)")
    parser.add_argument("--noise-sensor", type=nonnegative_float, default=0.0, metavar="SIGMA",
                        help="distance-sensor noise standard deviation, length units (default 0)")
    parser.add_argument("--noise-tracker", type=_tracker_noise, default=(0.0, 0.0), metavar="POS[,DEG]",
                        help="tracker noise standard deviations: position per axis (length units) and, for "
                             "pose trackers, orientation per axis (degrees) (default 0)")
    parser.add_argument("--seed", type=int, metavar="N",
                        help="random seed for poses and noise (default: fresh entropy each run)")
    parser.set_defaults(handler=run_simulate)


def _tracker_noise(text: str) -> tuple[float, float]:
    """Argparse type for ``--noise-tracker POS[,DEG]``: (position, orientation in radians), zero allowed."""
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or not all(np.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected POS or POS,DEG (non-negative numbers), got {text!r}")
    return values[0], float(np.radians(values[1])) if len(values) > 1 else 0.0


def _register_ik(subparsers) -> None:
    parser = subparsers.add_parser(
        "ik", help="inverse kinematics: encoder and sensor readings at a pose",
        usage="hexcal ik [-h] GEOMETRY (x y z alpha beta gamma | --input POSES.csv -o OUT.csv)",
        description="Print the encoder readings l1..l6 (encoder units) on one line, then the "
                    "distance-sensor readings (length units), at one pose; or, with --input, write "
                    "them for every row of a CSV file with columns x, y, z, alpha_deg, beta_deg, "
                    "gamma_deg (and optionally pose, a label that is copied). " + _POSE_CONVENTION)
    _add_single_or_table_arguments(parser, "x y z alpha beta gamma",
                                   "the pose: lengths in the geometry's units, angles in degrees", "POSES.csv",
                                   "pose columns x, y, z, alpha_deg, beta_deg, gamma_deg",
                                   "columns l1..l6 and one per sensor")
    parser.set_defaults(handler=run_ik)


def _register_fk(subparsers) -> None:
    parser = subparsers.add_parser(
        "fk", help="forward kinematics: the pose from encoder readings",
        usage="hexcal fk [-h] GEOMETRY (l1 l2 l3 l4 l5 l6 | --input READINGS.csv -o OUT.csv)",
        description="Print the platform pose x y z alpha beta gamma (length units, degrees) for six "
                    "encoder readings (encoder units), then the solver status; or, with --input, write "
                    "the pose, status and largest leg-length error (length units) for every row of a "
                    "CSV file with columns l1..l6 (a measurement file will do; a pose column is "
                    "copied). Exit status 1 when some pose did not converge (the least-squares pose "
                    "is given for unreachable readings, nan for singular ones). " + _POSE_CONVENTION)
    _add_single_or_table_arguments(parser, "l1 l2 l3 l4 l5 l6", "encoder readings, encoder units", "READINGS.csv",
                                   "columns l1..l6", "pose columns, status and residual")
    parser.set_defaults(handler=run_fk)


def _add_single_or_table_arguments(parser, values: str, meaning: str, metavar: str, columns: str,
                                   written: str) -> None:
    """``GEOMETRY``, six ``values`` and ``--input``/``-o``: the arguments :func:`_single_or_table` reads."""
    parser.add_argument("geometry", metavar="GEOMETRY", help="geometry file (TOML or JSON)")
    parser.add_argument("values", nargs="*", type=finite_float, metavar=values, help=meaning)
    parser.add_argument("--input", metavar=metavar,
                        help=f"CSV file with {columns} (lines starting # are comments)")
    parser.add_argument("-o", "--output", metavar="OUT.csv",
                        help=f"CSV file to write ({written}); needs --input")


def add_paper_sequence_arguments(parser) -> None:
    """Add ``--step``, ``--steps`` and ``--repeats`` (None when not given) for :func:`paper_sequence_poses`."""
    parser.add_argument("--step", type=positive_float, metavar="MM",
                        help="paper sequence: motor increment in the geometry's length units (default 1.0)")
    parser.add_argument("--steps", type=positive_int, metavar="N",
                        help="paper sequence: increments each way per motor (default 10)")
    parser.add_argument("--repeats", type=positive_int, metavar="N",
                        help="paper sequence: times the 12 * STEPS motor moves are repeated (default 2)")


def paper_sequence_poses(geometry, args) -> np.ndarray:
    """The paper's sequence (length units, radians) with the ``--step``, ``--steps`` and ``--repeats`` given."""
    return paper_sequence(geometry, step=1.0 if args.step is None else args.step,
                          steps=10 if args.steps is None else args.steps,
                          repeats=2 if args.repeats is None else args.repeats)


def refuse_paper_sequence_arguments(args, command: str) -> None:
    """``--step``, ``--steps`` or ``--repeats`` given to ``command`` for poses that are not the paper's: an error."""
    given = [name for name, value in (("--step", args.step), ("--steps", args.steps), ("--repeats", args.repeats))
             if value is not None]
    if given:
        raise UsageError(f"{command}: {given[0]} applies to --poses paper only")


def pose_radians(values) -> np.ndarray:
    """Poses (n, 6), length units and radians, from rows of x, y, z and three angles in degrees."""
    poses = np.array(values, dtype=float)
    poses[:, 3:] = np.radians(poses[:, 3:])
    return poses


def run_simulate(args: argparse.Namespace) -> int:
    """``hexcal simulate``: readings along the paper's sequence or at random poses."""
    if args.poses == "random":
        refuse_paper_sequence_arguments(args, "simulate")
    elif args.count is not None:
        raise UsageError("simulate: --count applies to --poses random only")
    io.check_outputs([args.output], [args.geometry])
    geometry = io.load_geometry(args.geometry)
    rng = np.random.default_rng(args.seed)
    if args.poses == "paper":
        poses = paper_sequence_poses(geometry, args)
    else:
        poses = random_poses(geometry, 241 if args.count is None else args.count, rng)
    if any(args.noise_tracker) and not geometry.trackers:
        raise UsageError(f"simulate: --noise-tracker, but {args.geometry} has no tracker")
    data = simulate(geometry, poses, noise_encoder=args.noise_encoder, noise_sensor=args.noise_sensor,
                    noise_tracker=args.noise_tracker, rng=rng)
    io.save_measurements(data, geometry, args.output)
    print(f"wrote {data.count} poses ({args.poses}) to {args.output}")
    return 0


def run_ik(args: argparse.Namespace) -> int:
    """``hexcal ik``: encoder and sensor readings at one pose or at every pose of a file."""
    table = _single_or_table(args, "ik", "x y z alpha beta gamma", POSE_COLUMNS)
    geometry = io.load_geometry(args.geometry)
    poses = pose_radians(table.values)
    readings = encoder_readings(geometry, poses)
    sensors = sensor_readings(geometry, poses)
    _warn_outside_strokes(geometry, readings, table)
    if args.input is None:
        print(" ".join(f"{value:.9f}" for value in readings[0]))
        print("sensors: " + " ".join(f"{name}={value:.9f}"
                                     for name, value in zip(geometry.sensor_names, sensors[0], strict=True)))
        return 0
    _write_table(args.output, table, ENCODER_COLUMNS + geometry.sensor_names, np.hstack([readings, sensors]))
    print(f"wrote {len(poses)} rows to {args.output}")
    return 0


def run_fk(args: argparse.Namespace) -> int:
    """``hexcal fk``: the pose for one set of encoder readings or for every row of a file."""
    table = _single_or_table(args, "fk", "l1 l2 l3 l4 l5 l6", ENCODER_COLUMNS)
    geometry = io.load_geometry(args.geometry)
    if args.input is not None:
        check_encoder_units(geometry, table.values, table.source)
    _warn_outside_strokes(geometry, table.values, table)
    # rows of a file are usually a motion sequence: a failed row is retried from its predecessor
    result = forward_kinematics(geometry, table.values, sequence=True)
    poses = result.poses.copy()
    poses[:, 3:] = np.degrees(poses[:, 3:])
    if args.input is None:
        status = FKStatus(result.status[0]).name.lower().replace("_", " ")
        print(" ".join(f"{value:.9f}" for value in poses[0]))
        print(f"status: {status} (largest leg-length error {result.residuals[0]:.3g} {geometry.units}, "
              f"{result.iterations[0]} iterations)")
    else:
        names = [FKStatus(s).name.lower() for s in result.status]
        values = np.column_stack([poses, np.zeros(len(poses)), result.residuals]).astype(object)
        values[:, 6] = names
        _write_table(args.output, table, (*POSE_COLUMNS, "status", "residual"), values)
        print(f"wrote {len(poses)} poses to {args.output}: {result.describe()}")
    if result.all_converged:
        return 0
    first = int(np.flatnonzero(~result.converged)[0])
    logger.warning("forward kinematics did not converge: %s (first: %s)", result.describe(),
                   _row_name(table, first))
    return 1


@dataclass(frozen=True)
class _Table:
    """Numeric columns read from the command line (one row) or from a CSV file."""

    values: np.ndarray
    labels: tuple[str, ...] | None = None
    lines: tuple[int, ...] | None = None
    source: str = ""


def _single_or_table(args, command: str, names: str, columns: tuple[str, ...]) -> _Table:
    """The rows to work on: the six command-line values, or the columns of ``--input``."""
    if args.input is None:
        if args.output is not None:
            raise UsageError(f"{command}: -o needs --input")
        if len(args.values) != 6:
            raise UsageError(f"{command}: expected six values ({names}) or --input FILE.csv, "
                             f"got {len(args.values)} value(s)")
        return _Table(values=np.array([args.values], dtype=float))
    if args.values:
        raise UsageError(f"{command}: give either six values or --input, not both")
    if args.output is None:
        raise UsageError(f"{command}: --input needs -o OUT.csv")
    io.check_outputs([args.output], [args.geometry, args.input])
    return _read_table(args.input, columns)


def _read_table(path: str, columns: tuple[str, ...]) -> _Table:
    """Required numeric ``columns`` (and the optional ``pose`` label) of a CSV file."""
    # the measurement reader's text helper: a file that is not UTF-8 is a DataError naming the line
    text = io._read_text(path, DataError)
    numbered = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
                if line.strip() and not line.lstrip().startswith("#")]
    if not numbered:
        raise DataError(f"{path}: no header row")
    rows = list(csv.reader(line for _, line in numbered))
    header = [name.strip() for name in rows[0]]
    missing = [name for name in columns if name not in header]
    if missing:
        raise DataError(f"{path}, line {numbered[0][0]}: missing column(s) {', '.join(missing)}")
    index = [header.index(name) for name in columns]
    values = np.empty((len(rows) - 1, len(columns)))
    for k, ((line, _), row) in enumerate(zip(numbered[1:], rows[1:], strict=True)):
        if len(row) != len(header):
            raise DataError(f"{path}, line {line}: expected {len(header)} fields, got {len(row)}")
        for c, column in enumerate(index):
            try:
                values[k, c] = float(row[column])
            except ValueError:
                values[k, c] = np.nan
            if not np.isfinite(values[k, c]):
                raise DataError(f"{path}, line {line}, column {columns[c]}: expected a number, "
                                f"got {row[column]!r}")
    if not len(values):
        raise DataError(f"{path}: no data rows")
    labels = None
    if "pose" in header:
        labels = tuple(row[header.index("pose")].strip() for row in rows[1:])
    return _Table(values=values, labels=labels, lines=tuple(n for n, _ in numbered[1:]), source=path)


def _write_table(path: str, table: _Table, columns, values) -> None:
    """Write ``values`` (rows x columns) as CSV, with the input's pose labels first when it had them."""
    header = (["pose"] if table.labels is not None else []) + list(columns)
    lines = [",".join(header)]
    for k, row in enumerate(values):
        cells = [repr(float(v)) if isinstance(v, float | np.floating) else str(v) for v in row]
        if table.labels is not None:
            cells.insert(0, table.labels[k])
        lines.append(",".join(cells))
    io.write_text_atomic(path, "\n".join(lines) + "\n")


def _row_name(table: _Table, row: int) -> str:
    if table.lines is None:
        return "the given readings"
    label = f" (pose {table.labels[row]})" if table.labels is not None else ""
    return f"{table.source}, line {table.lines[row]}{label}"


def _warn_outside_strokes(geometry, readings: np.ndarray, table: _Table) -> None:
    outside = outside_strokes(geometry, readings)
    if np.any(outside):
        first = int(np.argmax(outside))
        logger.warning("%d of %d encoder reading sets leave the strokes (first: %s)",
                       int(outside.sum()), len(outside), _row_name(table, first))
