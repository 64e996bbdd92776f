"""hexcal: calibration of Gough-Stewart hexapods from encoder and distance-sensor readings."""

from .errors import DataError, GeometryError, HexcalError, UsageError
from .geometry import GROUPS, Geometry, Tracker, degeneracy_warnings, pack, parameter_layout, unpack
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
    "DataError",
    "FKResult",
    "FKStatus",
    "Geometry",
    "GeometryError",
    "HexcalError",
    "Measurements",
    "Tracker",
    "UsageError",
    "degeneracy_warnings",
    "encoder_readings",
    "forward_kinematics",
    "leg_jacobian",
    "leg_lengths",
    "pack",
    "parameter_layout",
    "sensor_distances",
    "sensor_jacobian",
    "unpack",
]
