"""hexcal: calibration of Gough-Stewart hexapods from encoder and distance-sensor readings.

The root package is lazy (PEP 562): ``import hexcal`` or ``import hexcal.rotation`` loads no other
module, and ``hexcal.calibrate`` imports the calibration package on first use. The public names and
the module each comes from are listed in ``_EXPORTS``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: Public name -> the submodule that defines it.
_EXPORTS = {
    "Analysis": "analysis", "analyze": "analysis",
    "CalibrationResult": "calibration", "calibrate": "calibration",
    "CrossValidation": "crossval", "cross_validate": "crossval",
    "Design": "design", "design_poses": "design",
    "diagnose": "diagnostics",
    "DataError": "errors", "GeometryError": "errors", "HexcalError": "errors", "UsageError": "errors",
    "GROUPS": "geometry", "Geometry": "geometry", "Tracker": "geometry", "degeneracy_warnings": "geometry",
    "pack": "geometry", "parameter_layout": "geometry", "unpack": "geometry",
    "check_outputs": "io", "geometry_from_dict": "io", "geometry_to_dict": "io", "load_geometry": "io",
    "load_measurements": "io", "save_geometry": "io", "save_measurements": "io",
    "write_bytes_atomic": "io", "write_json": "io", "write_text_atomic": "io",
    "FKResult": "kinematics", "FKStatus": "kinematics", "encoder_readings": "kinematics",
    "forward_kinematics": "kinematics", "leg_jacobian": "kinematics", "leg_lengths": "kinematics",
    "sensor_distances": "kinematics", "sensor_jacobian": "kinematics", "sensor_readings": "kinematics",
    "Measurements": "measurements",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """Import the submodule that defines ``name`` on first access, and cache the name here."""
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'hexcal' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
