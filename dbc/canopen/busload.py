"""The CANopen profile's bus load, counted as :func:`dbc.busload.bus_load` counts the DBC
profile's: worst-case bit stuffing, every frame at its period (docs/canopen.md).

Per scan (the SYNC period): the SYNC (its counter byte in lockstep), the valve terminal's RPDO1
(1 byte, 2 for the 2/2 ports' ten outputs) and the encoder's TPDO1 (7 bytes).  Besides: the
pressure inputs' TPDO1 every 10th SYNC (6 bytes) and their TPDO2, the air totals, at its event
timer (8 bytes, 10 ms; and at each change of the valve outputs), the encoder's TPDO2 at its event
timer (8 bytes, 100 ms), three heartbeats at 100 ms (1 byte), and the controller's own ControllerStatus and
ControllerLearning frames of our contract (8 bytes, 100 ms).
"""
from __future__ import annotations

from ..busload import frame_bits_worst_case
from ..contract import message
from ..face import cycle_time
from .profile import fitted_outputs

__all__ = ["canopen_bus_load"]


def canopen_bus_load(period: float = 1e-3, bitrate: int = 500_000, valve_type: int = 0,
                     sync_counter: bool = False, heartbeat: float = 0.1, pressure_every: int = 10,
                     tpdo2_timer: float = 0.1, air_timer: float = 0.01) -> dict:
    """{'total': fraction, 'frames': {name: fraction}, 'bitrate': bit/s} at a SYNC of ``period`` [s]."""
    if bitrate <= 0 or period <= 0:
        raise ValueError(f"bitrate and period must be > 0, got {bitrate!r} bit/s, {period!r} s")
    frames = {  # name: (data bytes, period [s])
        "SYNC": (1 if sync_counter else 0, period),
        "valves RPDO1": (2 if fitted_outputs(valve_type) > 0xFF else 1, period),
        "encoder TPDO1": (7, period),
        "pressures TPDO1": (6, pressure_every * period),
        "encoder TPDO2": (8, tpdo2_timer),
        "pressures TPDO2 (air)": (8, air_timer),
        "heartbeats (3)": (1, heartbeat / 3),
        "ControllerStatus": (message("ControllerStatus").length, cycle_time("ControllerStatus")),
        "ControllerLearning": (message("ControllerLearning").length, cycle_time("ControllerLearning")),
    }
    per = {name: frame_bits_worst_case(n) / t / bitrate for name, (n, t) in frames.items()}
    return {"total": sum(per.values()), "frames": per, "bitrate": bitrate}
