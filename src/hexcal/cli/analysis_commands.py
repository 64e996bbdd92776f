"""``hexcal analyze``, ``hexcal design`` and ``hexcal plan``: what a set of poses can identify, which
poses to command, and the checked motion program for a sequence.

Pose files (design output, plan input) have the columns ``x, y, z, alpha_deg, beta_deg, gamma_deg``
(length units, degrees, ``R = Ry(beta) Rx(alpha) Rz(gamma)``) and an optional ``pose`` label. The
files written are measurement files (``pose, l1..l6``, one empty column per sensor, the pose
columns): the encoder targets to command, with the sensor readings still to be taken.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging

import numpy as np

from .. import io
from ..analysis import Analysis, analyze
from ..design import CRITERIA, JOINT_ANGLE_MARGIN, MAX_CONDITION, check_poses, design_for_target, design_poses
from ..errors import UsageError
from ..geometry import Geometry
from ..measurements import Measurements
from ..model.evaluation import DEFAULT_ORIENTATION_SIGMA
from ..model.sessions import session_starts
from ..simulation import paper_sequence
from . import (
    add_free_argument,
    add_prior_argument,
    add_sigma_arguments,
    positive_float,
    positive_int,
    print_priors,
    print_table,
)
from .calibrate_command import (
    add_layout_arguments,
    add_per_session_argument,
    add_tracker_sigma_argument,
    load_layouts,
    split_layouts,
)
from .kinematics_commands import (
    POSE_COLUMNS,
    _read_table,
    add_paper_sequence_arguments,
    paper_sequence_poses,
    pose_radians,
    refuse_paper_sequence_arguments,
)

__all__ = ["register", "run_analyze", "run_design", "run_plan"]

logger = logging.getLogger(__name__)


def register(subparsers) -> None:
    """Add the ``analyze``, ``design`` and ``plan`` commands."""
    _register_analyze(subparsers)
    _register_design(subparsers)
    _register_plan(subparsers)


def _register_analyze(subparsers) -> None:
    parser = subparsers.add_parser(
        "analyze", help="identifiability and predicted uncertainty of a calibration",
        description="At GEOMETRY and the poses of DATA (forward kinematics of its encoder readings; "
                    "missing sensor readings are left out), report what calibrating --free can "
                    "identify: the numerical rank, the directions the data cannot see (rigid motions "
                    "of the base or platform frame first), singular values and observability indices "
                    "of the weighted, column-scaled reduced Jacobian, the paper's count rule "
                    "n_r (n_p - 6) > 36, and the predicted standard deviation of every parameter "
                    "(the errors-in-variables Fisher information, frames fixed by the paper's "
                    "convention as in calibrate). Lengths in the geometry's units, angles in degrees.")
    add_layout_arguments(parser)
    add_free_argument(parser)
    add_sigma_arguments(parser)
    add_tracker_sigma_argument(parser)
    add_prior_argument(parser)
    add_per_session_argument(parser)
    parser.add_argument("--json", metavar="OUT.json", help="write the analysis as JSON")
    parser.set_defaults(handler=run_analyze)


def _add_feasibility_arguments(parser) -> None:
    parser.add_argument("--max-condition", type=positive_float, default=MAX_CONDITION, metavar="K",
                        help="largest condition number of the leg Jacobian (angular columns scaled by "
                             f"the robot's size) for a pose away from singularities (default {MAX_CONDITION:g})")
    parser.add_argument("--max-joint-angle", type=positive_float, metavar="DEG",
                        help="largest angle between a limb and the base normal or the platform normal "
                             "(default: the geometry's max_joint_angle, else the zero pose's largest joint "
                             f"angle + {JOINT_ANGLE_MARGIN:g}); where the geometry states a leg_diameter, no "
                             "two leg axes may pass closer")


def _register_design(subparsers) -> None:
    parser = subparsers.add_parser(
        "design", help="choose the poses that make a calibration most precise",
        description="Choose COUNT poses, among random feasible candidates (encoder readings inside "
                    "each stroke, away from singularities, inside a joint-angle limit and, where the "
                    "geometry states a leg diameter, with the legs clear of each other), that "
                    "minimise the predicted worst joint position std of calibrating --free (or maximise "
                    "a D- or A-optimal criterion). Writes the poses to command (pose, l1..l6, empty "
                    "sensor columns to fill in, x, y, z, alpha_deg, beta_deg, gamma_deg) and prints the "
                    "predicted std beside the paper's sequence on the same robot.")
    parser.add_argument("geometry", metavar="GEOMETRY", help="geometry file (TOML or JSON) with strokes")
    parser.add_argument("-o", "--output", required=True, metavar="POSES.csv", help="pose file to write")
    size = parser.add_mutually_exclusive_group(required=True)
    size.add_argument("--count", type=positive_int, metavar="N", help="poses to choose")
    size.add_argument("--target-std", type=positive_float, metavar="LENGTH",
                      help="instead of --count: the fewest poses whose predicted worst joint std (sqrt of the "
                           "trace of its position covariance, length units) is at most LENGTH, e.g. the new "
                           "feet after a move with --free base and the platform known")
    add_free_argument(parser)
    add_sigma_arguments(parser)
    parser.add_argument("--seed", type=int, metavar="N", help="random seed for the candidates")
    parser.add_argument("--criterion", choices=CRITERIA, default="worst-joint",
                        help="worst-joint: smallest largest joint position std (default); D: largest "
                             "determinant of the information; A: smallest trace of the covariance")
    parser.add_argument("--candidates", type=positive_int, default=3000, metavar="M",
                        help="candidate poses drawn (default 3000)")
    _add_feasibility_arguments(parser)
    parser.set_defaults(handler=run_design)


def _register_plan(subparsers) -> None:
    parser = subparsers.add_parser(
        "plan", help="a checked motion program (encoder targets) for a pose sequence",
        description="Write the encoder targets l1..l6 of every pose of the paper's sequence or of a "
                    "pose file (columns x, y, z, alpha_deg, beta_deg, gamma_deg, optional pose label; "
                    "e.g. from design), with the pose columns and empty sensor columns, after checking "
                    "every pose against the limits design keeps (strokes, singularities, joint angles, leg "
                    "clearance): any pose that violates them is named (label, limb, what it breaks), exit "
                    "2, and nothing is written.")
    parser.add_argument("geometry", metavar="GEOMETRY", help="geometry file (TOML or JSON) with strokes")
    parser.add_argument("--poses", required=True, metavar="paper|FILE",
                        help="paper: the paper's sequence; otherwise a pose CSV file")
    parser.add_argument("-o", "--output", required=True, metavar="PROGRAM.csv", help="program file to write")
    add_paper_sequence_arguments(parser)
    _add_feasibility_arguments(parser)
    parser.set_defaults(handler=run_plan)


# --------------------------------------------------------------------------------------------------
# analyze


def _print_analysis(analysis: Analysis) -> None:
    units = analysis.units
    print(analysis.verdict())
    print(f"{len(analysis.parameters)} parameters, {analysis.identifiable} identifiable, {analysis.poses} poses; "
          f"frame: {analysis.frame}")
    rule = analysis.count_rule
    print(f"count rule {rule['rule']}: {rule['value']} > 36 {'holds' if rule['holds'] else 'FAILS'} "
          f"(n_r = {rule['n_r']}, n_p = {rule['n_p']})")
    indices = analysis.observability
    print(f"condition number {analysis.condition_number:.4g}; observability (column-scaled): "
          + ", ".join(f"{key} {value:.4g}" for key, value in indices.items()))
    std = analysis.std_by_name()
    held = set(analysis.held)
    print_table([[name, "held by the frame convention" if name in held else f"{value:.3g}",
                  analysis.layout.unit(name, angles="deg") or "dimensionless"] for name, value in std.items()],
                ["parameter", "predicted std", "unit"])
    if analysis.joints:
        worst = analysis.worst_joint
        print(f"worst joint: {worst[0]} ±{worst[1]:.3g} {units} (sqrt of the trace of its position covariance)")
    for entry in analysis.unidentifiable:
        terms = " ".join(f"{e['coefficient']:+.3f} {e['parameter']}" for e in entry["parameters"])
        print(f"unidentifiable: {entry['label']}: {terms}")
    for direction in analysis.undetermined:
        terms = " ".join(f"{e['coefficient']:+.3f} {e['parameter']}" for e in direction)
        print(f"undetermined after the frame convention: {terms}")
    print_priors(analysis.priors, analysis.units)
    correlations = analysis.correlations(5)
    if correlations:
        print("strongest correlations: " + ", ".join(f"{c['a']} ~ {c['b']} {c['correlation']:+.3f}"
                                                     for c in correlations))


def run_analyze(args: argparse.Namespace) -> int:
    """``hexcal analyze``: identifiability and predicted std at the data's poses (of every layout)."""
    io.check_outputs([args.json], [args.geometry, *args.data])
    starts, sessions, prior = load_layouts(split_layouts(args.geometry, args.data), args.prior)
    if args.sigma_tracker is not None:
        starts = [_with_tracker_sigma(start, args.sigma_tracker) for start in starts]
    analysis = analyze(session_starts(starts, len(sessions)), sessions, args.free, args.sigma_encoder,
                       args.sigma_sensor, fix=args.fix, prior=prior, per_session=args.per_session)
    if analysis.planned:
        print(f"{', '.join(args.data)} has no sensor reading at all (a plan, as design and plan write it): "
              "predicted as if every sensor reading at its poses will be taken")
    _print_analysis(analysis)
    unstated = _unstated_noise(starts[0], args)
    if unstated:
        print(f"note: no noise stated for {', '.join(unstated)}: the predicted std are at the default (1 µm, "
              "0.01 degree) and scale with it; state --sigma-encoder, --sigma-sensor, --sigma-tracker (hexcal "
              "calibrate estimates them: its summary's estimated_sigmas)")
    if args.json:
        io.write_json(args.json, analysis.to_dict())
    return 0


def _with_tracker_sigma(geometry: Geometry, sigma: tuple[float, ...]) -> Geometry:
    """``geometry`` with every tracker's sigma ``(position[, orientation rad])`` as ``--sigma-tracker`` gives it.

    A pose tracker given a position only keeps its stated orientation sigma (else the default).
    """
    trackers = []
    for tracker in geometry.trackers:
        if tracker.kind == "point":
            trackers.append(dataclasses.replace(tracker, sigma=sigma[:1]))
            continue
        orientation = sigma[1] if len(sigma) > 1 else tracker.sigma[1] if tracker.sigma else DEFAULT_ORIENTATION_SIGMA
        trackers.append(dataclasses.replace(tracker, sigma=(sigma[0], orientation)))
    return geometry.replace(trackers=tuple(trackers))


def _unstated_noise(geometry: Geometry, args: argparse.Namespace) -> list[str]:
    """The instruments whose noise neither the geometry file nor the command line states."""
    unstated = []
    if args.sigma_encoder is None and geometry.encoder_sigma is None:
        unstated.append("the encoders")
    if geometry.sensor_count and args.sigma_sensor is None and np.isnan(geometry.sensor_sigmas).any():
        unstated.append("the distance sensors")
    unstated += [tracker.name for tracker in geometry.trackers if tracker.sigma is None]
    return unstated


# --------------------------------------------------------------------------------------------------
# design and plan


def _write_program(path: str, geometry: Geometry, readings: np.ndarray, poses: np.ndarray, labels) -> None:
    """Encoder targets and poses as a measurement file whose sensor columns are still empty."""
    program = Measurements(encoders=readings, sensors=np.full((len(poses), geometry.sensor_count), np.nan),
                           labels=labels, true_poses=poses)
    io.save_measurements(program, geometry, path)


def _paper_analysis(geometry: Geometry, args) -> Analysis | str:
    """The analysis of the paper's sequence on this robot, or why there is none."""
    try:
        return analyze(geometry, paper_sequence(geometry), args.free, args.sigma_encoder, args.sigma_sensor,
                       fix=args.fix)
    except UsageError as error:
        return str(error)


def run_design(args: argparse.Namespace) -> int:
    """``hexcal design``: the poses that minimise the predicted uncertainty."""
    io.check_outputs([args.output], [args.geometry])
    geometry = io.load_geometry(args.geometry)
    options = dict(rng=args.seed, fix=args.fix, candidates=args.candidates, max_condition=args.max_condition,
                   max_joint_angle=args.max_joint_angle)
    if args.target_std is not None:
        if args.criterion != "worst-joint":
            raise UsageError("--target-std designs for the worst joint std: leave out --criterion")
        design = design_for_target(geometry, args.target_std, args.free, args.sigma_encoder, args.sigma_sensor,
                                   **options)
    else:
        design = design_poses(geometry, args.count, args.free, args.sigma_encoder, args.sigma_sensor,
                              criterion=args.criterion, **options)
    count = len(design.poses)
    _write_program(args.output, geometry, design.readings, design.poses, [str(k) for k in range(1, count + 1)])
    analysis, units = design.analysis, geometry.units
    print(f"wrote {count} poses to {args.output} (chosen from {design.candidates} feasible candidates, "
          f"criterion {design.criterion})")
    print(f"limits: {design.limits.describe(units)}")
    if args.target_std is not None:
        print(f"the fewest designed poses that reach the target std {args.target_std:g} {units}: {count}, "
              f"predicted worst joint std {analysis.worst_joint[1]:.3g} {units} ({analysis.worst_joint[0]})")
    print(f"design: {analysis.verdict()}")
    paper = _paper_analysis(geometry, args)
    if isinstance(paper, str):
        print(f"paper sequence: not available on this robot ({paper})")
        return 0
    print(f"paper sequence ({paper.poses} poses): {paper.verdict()}")
    rows = [["poses", analysis.poses, paper.poses],
            ["identifiable", analysis.identifiable, paper.identifiable],
            ["condition number", f"{analysis.condition_number:.4g}", f"{paper.condition_number:.4g}"]]
    if analysis.worst_joint and paper.worst_joint:
        ratio = paper.worst_joint[1] / analysis.worst_joint[1]
        rows.append([f"worst joint std ({units})", f"{analysis.worst_joint[1]:.3g}", f"{paper.worst_joint[1]:.3g}"])
        print_table(rows, ["", "design", "paper sequence"])
        print(f"the design's worst joint std is {ratio:.3g} times {'lower' if ratio >= 1 else 'higher'} "
              "than the paper sequence's")
    else:
        print_table(rows, ["", "design", "paper sequence"])
    return 0


def _plan_poses(geometry: Geometry, args) -> tuple[np.ndarray, list[str], list[str], str]:
    """The poses to plan, their labels, their names in messages, and where they came from."""
    if args.poses == "paper":
        poses = paper_sequence_poses(geometry, args)
        labels = [str(k) for k in range(1, len(poses) + 1)]
        return poses, labels, [f"row {label}" for label in labels], "paper sequence"
    refuse_paper_sequence_arguments(args, "plan")
    io.check_outputs([args.output], [args.poses])
    table = _read_table(args.poses, POSE_COLUMNS)
    poses = pose_radians(table.values)
    labels = list(table.labels) if table.labels is not None else [str(k) for k in range(1, len(poses) + 1)]
    names = [f"{label} (line {line})" for label, line in zip(labels, table.lines, strict=True)]
    return poses, labels, names, args.poses


#: Poses named in ``plan``'s one-line error beside the first (whose problem is spelt out).
_OTHERS_NAMED = 4


def _summarise_problems(problems: list[str], names: list[str]) -> str:
    """The first problem in full and the next poses by name; with more, every problem goes to stdout.

    ``problems`` are the messages of the poses ``names`` (in the same order) that cannot be commanded.
    """
    if len(problems) == 1:
        return problems[0]
    print("\n".join(problems))
    others = names[1:1 + _OTHERS_NAMED]
    more = f" and {len(names) - 1 - len(others)} more" if len(names) > 1 + len(others) else ""
    return (f"{problems[0]}; also pose{'s' if len(names) > 2 else ''} {', '.join(others)}{more} "
            "(every pose that cannot be commanded is listed on stdout, one a line)")


def run_plan(args: argparse.Namespace) -> int:
    """``hexcal plan``: the checked encoder targets of a pose sequence."""
    io.check_outputs([args.output], [args.geometry])
    geometry = io.load_geometry(args.geometry)
    poses, labels, names, source = _plan_poses(geometry, args)
    check = check_poses(geometry, poses, args.max_condition, args.max_joint_angle)
    problems = check.problems(geometry, names)
    if problems:
        refused = [names[row] for row in np.flatnonzero(~check.ok)]
        conflict = check.limits.home_conflict()
        raise UsageError(f"{source}: {len(problems)} of {len(poses)} poses cannot be commanded, nothing "
                         f"written: " + ("" if conflict is None else f"{conflict}; ")
                         + _summarise_problems(problems, refused))
    _write_program(args.output, geometry, check.readings, poses, labels)
    print(f"wrote {len(poses)} poses ({source}) to {args.output}, within the limits: "
          f"{check.limits.describe(geometry.units)} (largest condition {check.condition.max():.3g}, largest "
          f"joint angle {check.joint_angles.max():.1f} deg)")
    return 0
