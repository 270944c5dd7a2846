"""The CANopen profile's constants: the three devices, their EDS files, the objects they use, the
EMCY codes, and how a valve terminal's outputs map to the plant's solenoids.

One home for every number both sides use: the plant's devices (``plant.canopen``) and the
controller as their master (``firmware_sim.canopen``) take them from here, and
``tests/test_canopen_eds.py`` checks that every object named here is in its device's EDS.

The valve terminal maps its solenoids as a Festo CPV terminal does: valve position ``n`` takes
two outputs, ``2n`` (solenoid 14) and ``2n + 1`` (solenoid 12), in 0x6200 "write digital output
8-bit" (sub-index 1 holds outputs 0..7, sub-index 2 outputs 8..15):

| plant valve (dbc.valves) | position 0 | position 1 | position 2 | position 3 | position 4 |
|---|---|---|---|---|---|
| 4/2 (monostable) | 14: ValveY | | | | |
| 5/2, 5/3 (two solenoids) | 14: ValveY, 12: ValveY2 | | | | |
| 2/2 ports | 14: S1 | 14: E1 | 14: S2 | 14: E2 | 14: X |

ValveY is the solenoid towards retract (chamber 2 to the supply), ValveY2 towards extend, as in
``dbc/pneumohil.dbc``.  An output without a solenoid (the 12 of a monostable valve, a position
the topology does not have) is *not fitted*: a write that sets it is refused with an EMCY.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

from ..errors import ParameterError
from ..valves import PORT_SIGNALS, PORTS, VALVE_NAMES

__all__ = ["EDS_DIR", "DEVICES", "DeviceSpec", "eds_path", "DEFAULT_NODE_IDS", "Obj", "EMCY", "ERROR_REGISTER",
           "solenoid_bits", "fitted_outputs", "outputs_of_signals", "signals_of_outputs", "SOLENOID_SIGNALS",
           "POSITION", "STEPS", "SPEED", "AREA_STATE", "AREA_LOW", "AREA_HIGH", "CYCLIC_TIMER", "SIM_TIME", "SYNC_ECHO",
           "IMPACT", "OUTPUTS", "TOPOLOGY", "FITTED", "PRESSURES", "TEMPERATURES", "PRESSURE_STEP", "AIR", "AIR_STEP",
           "AREA_RETRACTED",
           "AREA_EXTENDED", "parse_node_ids", "parse_eds_defaults", "HEARTBEAT", "COMM_CYCLE", "EMCY_INHIBIT", "ENCODER", "VALVES",
           "PRESSURE", "SYNC_COB_ID", "RESTRICTED_COB_IDS", "restricted_cob_id", "EMCY_COB_IDS", "device_cob_ids", "device_profile", "IMPACT_COUNT_MOD", "output_bytes", "with_output_byte"]

EDS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "eds")

ENCODER, VALVES, PRESSURE = "encoder", "valves", "pressures"


@dataclass(frozen=True)
class DeviceSpec:
    name: str          #: the device's name on the command line (--node-id NAME=ID)
    eds: str           #: its EDS file in dbc/canopen/eds/
    profile: str       #: what it is
    noun: str = ""     #: how a message names it


#: the plant's devices, in the order the master boots them
DEVICES = {
    ENCODER: DeviceSpec(ENCODER, "pneumohil_encoder.eds", "CiA 406 linear encoder (position, speed, end switches)",
                        "encoder"),
    VALVES: DeviceSpec(VALVES, "pneumohil_valves.eds", "CiA 401 valve terminal (the solenoids)", "valve terminal"),
    PRESSURE: DeviceSpec(PRESSURE, "pneumohil_pressures.eds", "CiA 401 analogue inputs (p1, p2, supply)",
                         "pressure inputs"),
}
DEFAULT_NODE_IDS = {ENCODER: 1, VALVES: 2, PRESSURE: 3}


def eds_path(device: str) -> str:
    return os.path.join(EDS_DIR, DEVICES[device].eds)


@dataclass(frozen=True)
class Obj:
    """An object of a device's dictionary: (index, sub-index) and the device it belongs to."""
    device: str | None       #: None: every device has it (CiA 301)
    index: int
    sub: int = 0


HEARTBEAT = Obj(None, 0x1017)
COMM_CYCLE = Obj(None, 0x1006)            #: [us]; the SYNC consumer's supervision (0: off)
EMCY_INHIBIT = Obj(None, 0x1015)          #: [100 us]; the least time between two EMCYs (0: none)
POSITION = Obj(ENCODER, 0x6004)           #: INTEGER32, in the step of STEPS:1
STEPS = Obj(ENCODER, 0x6005, 1)           #: position step [nm]
SPEED_STEP = Obj(ENCODER, 0x6005, 2)      #: speed step [um/s]
SPEED = Obj(ENCODER, 0x6030, 1)           #: INTEGER16, in the step of 0x6005:2
CYCLIC_TIMER = Obj(ENCODER, 0x6200)       #: [ms]: TPDO1's event timer (CiA 406)
AREA_STATE = Obj(ENCODER, 0x6400, 1)      #: bit 1: end switch extended, bit 2: end switch retracted
AREA_LOW = Obj(ENCODER, 0x6401, 1)
AREA_HIGH = Obj(ENCODER, 0x6402, 1)
SIM_TIME = Obj(ENCODER, 0x2000)           #: simulated time [100 us]
IMPACT = Obj(ENCODER, 0x2001)             #: sub 1 count, 2 velocity [0.1 mm/s], 3 stop
SYNC_ECHO = Obj(ENCODER, 0x2002)          #: the counter of the SYNC the TPDOs answer (lockstep)
OUTPUTS = Obj(VALVES, 0x6200)             #: sub 1 outputs 0..7, sub 2 outputs 8..15
TOPOLOGY = Obj(VALVES, 0x2000)
FITTED = Obj(VALVES, 0x2001)
PRESSURES = Obj(PRESSURE, 0x6401)         #: sub 1 p1, 2 p2, 3 supply [100 Pa]
TEMPERATURES = Obj(PRESSURE, 0x2000)      #: sub 1 T1, 2 T2 [0.01 K]
PRESSURE_STEP = 100.0                     #: [Pa] a digit of 0x6401
#: sub 1 air taken from the supply, 2 vented: running totals [AIR_STEP kg] (TPDO2 every 10 ms and at
#: each change of the valve outputs, with the totals of the instant before it acts: the contract's
#: PlantAir, which the DBC plant sends at each stroke's start)
AIR = Obj(PRESSURE, 0x2001)
AIR_STEP = 1e-7                           #: [kg] a digit of 0x2001 (PlantAir's scale)
AREA_EXTENDED, AREA_RETRACTED = 1 << 1, 1 << 2
SPEED_STEP_DEFAULT = 100                  #: [um/s]

#: the EMCY codes the devices send (CiA 301 where it has one)
EMCY = {
    "reset": 0x0000,
    "sync_lost": 0x8100,          #: communication: no SYNC within 1.5 x 0x1006
    "pdo_length": 0x8210,         #: PDO not processed: length error
    "pdo_too_long": 0x8220,       #: PDO length exceeded
    "sync_length": 0x8240,        #: unexpected SYNC data length
    "not_fitted": 0xFF01,         #: device specific: an output that has no solenoid was set
    "contradiction": 0xFF02,      #: device specific: supply and exhaust of one chamber both on
}
#: 0x1001 bits
ERROR_REGISTER = {"generic": 1 << 0, "communication": 1 << 4, "manufacturer": 1 << 7}

#: the solenoid signals (dbc/pneumohil.dbc's names) of each valve type, by output bit
SOLENOID_SIGNALS = {0: {"ValveY": 0}, 1: {"ValveY": 0, "ValveY2": 1}, 2: {"ValveY": 0, "ValveY2": 1},
                    3: {"ValveY": 0, "ValveY2": 1}, PORTS: {sig: 2 * i for i, sig in enumerate(PORT_SIGNALS)}}


def solenoid_bits(valve_type: int) -> dict:
    """{solenoid signal: output bit} of a valve type (the module's table)."""
    try:
        return SOLENOID_SIGNALS[int(valve_type)]
    except (KeyError, ValueError, TypeError):
        raise ParameterError(f"valve type must be one of {', '.join(map(str, VALVE_NAMES))}, got {valve_type!r}") \
            from None


def fitted_outputs(valve_type: int) -> int:
    """The outputs that have a solenoid, as a 16-bit mask (0x2001 of the valve terminal)."""
    return sum(1 << b for b in solenoid_bits(valve_type).values())


def outputs_of_signals(signals: dict, valve_type: int) -> int:
    """The 16 outputs (bit n = output n) for the solenoid signals of a ValveCommand's kind."""
    return sum(1 << b for s, b in solenoid_bits(valve_type).items() if int(signals.get(s, 0)))


def signals_of_outputs(word: int, valve_type: int) -> dict:
    """The solenoid signals the outputs command (the others 0); ParameterError naming the output
    that is set but has no solenoid."""
    bits = solenoid_bits(valve_type)
    stray = int(word) & ~fitted_outputs(valve_type) & 0xFFFF
    if stray:
        n = (stray & -stray).bit_length() - 1
        raise ParameterError(f"output {n} (valve position {n // 2}, solenoid {14 if n % 2 == 0 else 12}) is set but "
                             f"has no solenoid on a {VALVE_NAMES[int(valve_type)]} valve")
    return {s: (int(word) >> b) & 1 for s, b in bits.items()}


#: CiA 301's COB-ID of the SYNC (the EDS's 0x1005 default)
SYNC_COB_ID = 0x080


#: CiA 301 7.3.5: the COB-IDs no configurable object (SYNC, TIME, EMCY, PDO) may take: NMT, the
#: predefined SDO and NMT error control ids and the ranges kept for them and for LSS
RESTRICTED_COB_IDS = ((0x000, 0x000), (0x001, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F),
                      (0x6E0, 0x6FF), (0x701, 0x77F), (0x780, 0x7FF))


#: CiA 301's default EMCY COB-IDs (0x080 + node id 1..127)
EMCY_COB_IDS = range(0x081, 0x100)


def restricted_cob_id(cob: int) -> bool:
    """A COB-ID (11 bits) that CiA 301 7.3.5 keeps from SYNC, TIME, EMCY and PDOs."""
    return any(lo <= int(cob) <= hi for lo, hi in RESTRICTED_COB_IDS)


def device_cob_ids(od, node_id: int, value=None) -> dict:
    """{COB-ID: what} of every frame a device with this dictionary and node id sends or takes:
    its SDO server's two (0x1200, else the predefined 0x600/0x580 + id), boot-up and heartbeat
    (0x700 + id), EMCY (0x1014) and every PDO's (0x1400..0x15FF, 0x1800..0x19FF sub 1), valid or
    not (a master may enable it).  ``value(index, sub)`` gives an object's value (default: the
    dictionary's default), None where it is absent."""
    nid = int(node_id)
    out = {0x600 + nid: "SDO request", 0x580 + nid: "SDO response", 0x700 + nid: "heartbeat"}

    def default(index, sub):
        if value is not None:
            return value(index, sub)
        if index not in od:
            return None
        obj = od[index]
        try:
            var = obj if sub == 0 and not hasattr(obj, "subindices") else obj[sub]
        except (KeyError, TypeError):
            return None
        try:
            return int(var.default)
        except (TypeError, ValueError):
            return None
    for what, index, sub in (("SDO request", 0x1200, 1), ("SDO response", 0x1200, 2), ("EMCY", 0x1014, 0)):
        v = default(index, sub)
        if v is not None and not v & 0x80000000:
            out[v & 0x7FF] = what
    for base, kind in ((0x1400, "RPDO"), (0x1800, "TPDO")):
        for index in range(base, base + 0x200):
            v = default(index, 1)
            if v is not None:
                out[v & 0x7FF] = f"{kind}{index - base + 1}"
    return out


def device_profile(device_type: int) -> int:
    """The CiA profile number of a device type (0x1000's low 16 bits: 0x196 = CiA 406)."""
    return int(device_type) & 0xFFFF


#: 0x2001:01 counts impacts modulo this (an UNSIGNED8)
IMPACT_COUNT_MOD = 1 << 8


def output_bytes(word: int) -> tuple[int, int]:
    """The 16 outputs as 0x6200:01 (outputs 0..7) and 0x6200:02 (outputs 8..15)."""
    return int(word) & 0xFF, (int(word) >> 8) & 0xFF


def with_output_byte(word: int, sub: int, value: int) -> int:
    """``word`` with 0x6200:``sub`` (1 or 2) replaced by ``value``."""
    shift = 8 * (sub - 1)
    return (int(word) & ~(0xFF << shift)) | ((int(value) & 0xFF) << shift)


def parse_node_ids(items, option: str = "--node-id") -> dict:
    """['encoder=5', ...] -> the node ids of the devices (the others their defaults), each 1..127,
    no two equal; ParameterError naming the item."""
    ids = dict(DEFAULT_NODE_IDS)
    for item in items or ():
        name, sep, val = str(item).partition("=")
        name = name.strip().lower()
        if not sep or name not in DEVICES:
            raise ParameterError(f"{option} expects DEVICE=ID with DEVICE one of {', '.join(DEVICES)}, got {item!r}")
        try:
            n = int(val.strip(), 0)
        except ValueError:
            n = None
        if n is None or not 1 <= n <= 127:
            raise ParameterError(f"{option} {name}: a node id is 1..127, got {val.strip()!r}")
        ids[name] = n
    seen = {}
    for name, n in ids.items():
        if n in seen:
            raise ParameterError(f"{option}: {seen[n]} and {name} both have node id {n}")
        seen[n] = name
    return ids


def parse_eds_defaults(items, option: str = "--eds-default") -> dict:
    """['encoder:0x6200=2', 'valves:0x1017:0=50', ...] -> {device: {(index, sub): value}}; the
    object and its range are checked when the device is built (``Device``)."""
    out: dict = {}
    for item in items or ():
        head, sep, val = str(item).partition("=")
        parts = head.split(":")
        try:
            if not sep or len(parts) not in (2, 3) or parts[0].strip().lower() not in DEVICES:
                raise ValueError
            index = int(parts[1], 16 if not parts[1].strip().lower().startswith("0x") else 0)
            sub = int(parts[2], 0) if len(parts) == 3 else 0
            value = int(val.strip(), 0)
        except ValueError:
            raise ParameterError(f"{option} expects DEVICE:INDEX[:SUB]=VALUE (e.g. encoder:0x6200=2) with DEVICE one "
                                 f"of {', '.join(DEVICES)} and whole numbers, got {item!r}") from None
        out.setdefault(parts[0].strip().lower(), {})[(index, sub)] = value
    return out
