"""``hexcal export``: a calibrated geometry for the controller (LinuxCNC genhexkins HAL, flat JSON)."""

from __future__ import annotations

import argparse
import os

from .. import __version__, io
from ..errors import UsageError
from ..export import FORMATS, flat_parameters, genhexkins_hal

__all__ = ["register", "run_export"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "export", help="write a calibrated geometry for a controller (LinuxCNC genhexkins, flat JSON)",
        description="Write the joints of CALIBRATED for a controller; the geometry file stays the master. "
                    "linuxcnc: HAL commands setting LinuxCNC's genhexkins joint coordinates (setp "
                    "genhexkins.base.N.x ... for strut N = limb N+1), with each limb's offset, scale and "
                    "stroke as the joint's HOME_OFFSET, HOME and limits in comments. json: one flat "
                    "name: value per parameter (lengths in the geometry's units, angles in degrees) and each "
                    "limb's length at the zero pose, for a ROS-style parameter server.")
    parser.add_argument("geometry", metavar="CALIBRATED", help="calibrated geometry file (TOML or JSON)")
    parser.add_argument("-o", "--output", required=True, metavar="FILE",
                        help="file to write (.hal for linuxcnc, .json for json)")
    parser.add_argument("--format", choices=tuple(FORMATS),
                        help="linuxcnc or json (default: from the suffix of FILE)")
    parser.set_defaults(handler=run_export)


def _format(args: argparse.Namespace) -> str:
    if args.format is not None:
        return args.format
    suffix = os.path.splitext(args.output)[1].lower()
    by_suffix = {ending: name for name, ending in FORMATS.items()}
    if suffix not in by_suffix:
        raise UsageError(f"{args.output}: give --format ({', '.join(FORMATS)}); the suffix "
                         f"{suffix or '(none)'} names neither")
    return by_suffix[suffix]


def run_export(args: argparse.Namespace) -> int:
    io.check_outputs([args.output], [args.geometry])
    kind = _format(args)
    geometry = io.load_geometry(args.geometry)
    if kind == "linuxcnc":
        header = f"Exported by hexcal {__version__} from {args.geometry} ({geometry.name or 'no name'})"
        io.write_text_atomic(args.output, genhexkins_hal(geometry, header))
    else:
        io.write_json(args.output, {"source": args.geometry, **flat_parameters(geometry)})
    print(f"wrote the {kind} export of {args.geometry} to {args.output}")
    return 0
