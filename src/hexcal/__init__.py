"""hexcal: calibration of Gough-Stewart hexapods from encoder and distance-sensor readings."""

from .analysis import Analysis, analyze
from .calibration import CalibrationResult, calibrate
from .design import Design, design_poses
from .diagnostics import diagnose
from .errors import DataError, GeometryError, HexcalError, UsageError
from .geometry import GROUPS, Geometry, Tracker, degeneracy_warnings, pack, parameter_layout, unpack
from .io import (
    check_outputs,
    geometry_from_dict,
    geometry_to_dict,
    load_geometry,
    load_measurements,
    save_geometry,
    save_measurements,
    write_bytes_atomic,
    write_json,
    write_text_atomic,
)
from .kinematics import (
    FKResult,
    FKStatus,
    encoder_readings,
    forward_kinematics,
    leg_jacobian,
    leg_lengths,
    sensor_distances,
    sensor_jacobian,
)
from .measurements import Measurements

__version__ = "0.1.0"

__all__ = [
    "GROUPS",
    "Analysis",
    "CalibrationResult",
    "DataError",
    "Design",
    "FKResult",
    "FKStatus",
    "Geometry",
    "GeometryError",
    "HexcalError",
    "Measurements",
    "Tracker",
    "UsageError",
    "analyze",
    "calibrate",
    "check_outputs",
    "degeneracy_warnings",
    "design_poses",
    "diagnose",
    "encoder_readings",
    "forward_kinematics",
    "geometry_from_dict",
    "geometry_to_dict",
    "leg_jacobian",
    "leg_lengths",
    "load_geometry",
    "load_measurements",
    "pack",
    "parameter_layout",
    "save_geometry",
    "save_measurements",
    "sensor_distances",
    "sensor_jacobian",
    "unpack",
    "write_bytes_atomic",
    "write_json",
    "write_text_atomic",
]
