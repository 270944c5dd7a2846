"""The valve types, one home for their names and codes.

Every layer speaks of the same four valves: the plant's model (``CylinderParams.valve``, the
kernels' connections), the controller's outputs (which solenoids a wanted position needs) and a
table image (made for one valve, ``metadata.params.valve``).  The codes are the numbers the
model and the image hold; the names are what a user writes (``--valve``, ``--param valve=5/2``).
"""
from __future__ import annotations

from .errors import ParameterError

__all__ = ["VALVE_TYPES", "VALVE_NAMES", "valve_code", "describe_valves"]

#: valve type name -> code
VALVE_TYPES = {"4/2": 0, "5/2": 1, "5/3-closed": 2, "5/3-exhaust": 3}
#: code -> valve type name
VALVE_NAMES = {v: k for k, v in VALVE_TYPES.items()}


def describe_valves() -> str:
    """'0 (4/2), 1 (5/2), 2 (5/3-closed), 3 (5/3-exhaust)', for messages."""
    return ", ".join(f"{code} ({name})" for code, name in VALVE_NAMES.items())


def valve_code(value, field: str = "valve") -> int:
    """The code of a valve given by name (case and spaces aside) or by code; ParameterError
    naming ``field`` otherwise."""
    if isinstance(value, int) and not isinstance(value, bool) and value in VALVE_NAMES:
        return value
    code = VALVE_TYPES.get(str(value).strip().lower()) if isinstance(value, str) else None
    if code is None:
        raise ParameterError(f"{field} must be one of {', '.join(VALVE_TYPES)}, got {value!r}")
    return code
