"""Bus load from the DBC's cycle times, counting worst-case bit stuffing."""
from __future__ import annotations

from .contract import database

__all__ = ["frame_bits_worst_case", "bus_load"]


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of a classic CAN data frame with the most stuffing possible.

    Standard: 47 + 8n + floor((34 + 8n - 1) / 4); extended: 67 + 8n + floor((54 + 8n - 1) / 4)
    (frame bits incl. 3 bits of interframe space; the stuffable part is SOF to CRC).
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC was {dlc} but it should be 0..8 for classic CAN")
    if extended:
        return 67 + 8 * dlc + (54 + 8 * dlc - 1) // 4
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def bus_load(bitrate: int = 500_000, cycle_overrides: dict | None = None) -> dict:
    """Worst-case load of every cyclic message at its ``GenMsgCycleTime`` [ms].

    Returns {'total': fraction, 'messages': {name: fraction}}; event messages count zero.
    ``cycle_overrides`` maps message names to other cycle times (e.g. a 0.5 ms scan).
    """
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate!r}")
    cycle_overrides = cycle_overrides or {}
    per = {}
    for m in database().messages:
        cyc = cycle_overrides.get(m.name, m.cycle_time)
        if not cyc:
            per[m.name] = 0.0
            continue
        bits = frame_bits_worst_case(m.length, m.is_extended_frame)
        per[m.name] = bits / (cyc * 1e-3) / bitrate
    return {"total": sum(per.values()), "messages": per, "bitrate": bitrate}
