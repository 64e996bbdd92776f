"""``hexcal validate``: how well a calibrated geometry predicts a data file it was not fitted to."""

from __future__ import annotations

import argparse

from .. import io
from ..crossval import generalisation_verdict, verdict_lines
from ..validate import ValidationResult, validate
from . import add_sigma_arguments, print_table
from .calibrate_command import add_tracker_sigma_argument

__all__ = ["register", "run_validate"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "validate", help="check a calibrated geometry on data it was not fitted to",
        description="Predict the distance-sensor and tracker readings at the poses that forward kinematics "
                    "gives from the encoder readings, and (for pose trackers) the limb lengths at the poses "
                    "the tracker measured, and compare them with DATA (rms and max per sensor, tracker "
                    "component and limb). Lengths in the geometry's units, angles in degrees. Exit 0, or 2 "
                    "on bad input.")
    parser.add_argument("geometry", metavar="CALIBRATED", help="calibrated geometry file (TOML or JSON)")
    parser.add_argument("data", metavar="DATA", help="measurement CSV file not used for the calibration")
    parser.add_argument("--register", action="store_true",
                        help="first fit only the tracker frames and displacement-sensor zeros to DATA (the "
                             "instruments were set up again; the robot did not change); the --sigma options "
                             "are the noise of that fit")
    parser.add_argument("--json", metavar="OUT.json", help="write the numbers as JSON")
    parser.add_argument("--calibration-summary", metavar="SUMMARY.json",
                        help="the summary hexcal calibrate wrote for CALIBRATED: compare DATA's prediction rms "
                             "with the calibration's own and say whether the calibration generalises")
    add_sigma_arguments(parser, auto=True)
    add_tracker_sigma_argument(parser, auto=True)
    parser.set_defaults(handler=run_validate)


def _number(value: float) -> str:
    return f"{value:.4g}"


def _print(result: ValidationResult, args) -> None:
    summary = result.summary()
    units = result.geometry.units
    failed = f", forward kinematics failed for {summary['fk_failed']}" if summary["fk_failed"] else ""
    print(f"{args.geometry} on {args.data}: {summary['poses']} poses{failed}")
    registration = summary["registration"]
    if registration is not None:
        state = "converged" if registration["converged"] else "NOT converged"
        print(f"registration of the tracker frames {state}: {registration['message']}")
        for name, moved in registration["moved"].items():
            print(f"  {name}: frame moved {moved['position']:.4g} {units}, turned {moved['angle_deg']:.4g} deg")
    rows = [[name, _number(s["rms"]), _number(s["max"]), s["count"], "deg" if name.endswith((".rx", ".ry", ".rz"))
             else units] for name, s in summary["readings"].items()]
    for name, entry in summary["trackers"].items():
        rows.append([f"{name} |position|", _number(entry["position"]["rms"]), _number(entry["position"]["max"]),
                     entry["position"]["count"], units])
        if "angle_deg" in entry:
            angle = entry["angle_deg"]
            rows.append([f"{name} angle", _number(angle["rms"]), _number(angle["max"]), angle["count"], "deg"])
    print_table(rows, ["readings at FK poses (predicted - measured)", "rms", "max", "count", "unit"])
    for name, limbs in summary["limbs"].items():
        print_table([[limb, _number(s["rms"]), _number(s["max"]), s["count"], units] for limb, s in limbs.items()],
                    [f"limb lengths at {name} poses (predicted - measured)", "rms", "max", "count", "unit"])


def _generalisation(result: ValidationResult, calibration_rms: float) -> dict:
    """DATA's prediction rms against the calibration's own: ratio and verdict (the JSON's ``generalisation``)."""
    return {"prediction_rms": result.prediction_rms, "calibration_prediction_rms": calibration_rms,
            **generalisation_verdict(result.prediction_rms, calibration_rms, "later session's prediction")}


def run_validate(args: argparse.Namespace) -> int:
    io.check_outputs([args.json], [args.geometry, args.data, args.calibration_summary])
    geometry = io.load_geometry(args.geometry)
    data = io.load_measurements(args.data, geometry)
    calibration_rms = (io.load_summary_rms(args.calibration_summary, geometry.units)
                       if args.calibration_summary else None)
    result = validate(geometry, data, register=args.register, sigma_encoder=args.sigma_encoder,
                      sigma_sensor=args.sigma_sensor, sigma_tracker=args.sigma_tracker)
    summary = result.summary()
    if calibration_rms is not None:
        summary["generalisation"] = _generalisation(result, calibration_rms)
    if args.json:
        io.write_json(args.json, summary)
    _print(result, args)
    if calibration_rms is not None:
        verdict = summary["generalisation"]
        units = geometry.units
        print("\n".join(verdict_lines(f"prediction rms {verdict['prediction_rms']:.4g} {units} against the "
                                      f"calibration's {calibration_rms:.4g} {units}", verdict, " to this session")))
    return 0
