"""The bench over CANopen (``pneumohil bench --profile canopen``, docs/canopen.md): what the bench
does differently on the CANopen profile, in one place.

Both nodes run with ``--profile canopen``: the plant as its devices, the controller as their
master, with ``--image-frame`` so that its output image (the DBC profile's ValveCommand: its
direction, phase, state and scan counter, which no CANopen frame carries) is on the recording.
The bench's tap reads the recording through :class:`dbc.canopen.translate.ContractView`, so the
run is reported by the same code as the DBC profile's.  Not on this profile: faults on the wire
(the relay knows our contract's frames), compensation in lockstep (a CiA 401 terminal switches
when its RPDO arrives: the controller sends it at the edge's instant, which only the realtime
clock has) and the bench's learning (which compensates too), a plant latency and simulated log
times.  The air bill comes from the pressure inputs' TPDO2 (the air totals, 0x2001), read as the
contract's PlantAir.
"""
from __future__ import annotations

from dbc.errors import ParameterError

__all__ = ["PROFILES", "check", "NODE_FLAGS", "view", "amend"]

PROFILES = ("dbc", "canopen")

#: (nodes, option, value of the scenario) rows of tools.bench.NODE_FLAGS for the profile
NODE_FLAGS = (
    (("plant", "controller"), "--profile", lambda sc: None if sc.profile == "dbc" else sc.profile),
    (("controller",), "--image-frame", lambda sc: sc.profile == "canopen" or None),
    # the bench's ControllerCommand has CiA 301's SYNC id, 0x080: the SYNC goes on another
    (("controller",), "--sync-cob-id", lambda sc: SYNC_COB_ID if sc.profile == "canopen" else None),
)
#: the SYNC's COB-ID on the bench: not CiA 301's 0x080 (our contract's ControllerCommand, which
#: the bench sends), nor in a range CiA 301 7.3.5 restricts (0x001..0x07F among them), nor any
#: contract id (0x080, 0x100, 0x110..0x114, 0x120, 0x121, UDS 0x7E0/0x7E8), nor any device's:
#: 0x081..0x0FF are the EMCYs and 0x181..0x57F the default PDOs of nodes 1..127, and 0x200 is the
#: RPDO1 slot of node 0, which no device has; the highest-priority id left (it wins arbitration
#: over every RPDO and TPDO2..4 on a real bus)
SYNC_COB_ID = "0x200"


def check(sc) -> None:
    """The scenario's profile, and what it cannot combine with, refused by name (and why)."""
    if sc.profile not in PROFILES:
        raise ParameterError(f"profile must be one of {', '.join(PROFILES)}, got {sc.profile!r}")
    if sc.profile == "dbc":
        return
    for what, on in (("faults on the wire", sc.faults.any_on_the_wire),
                     ("--latency", bool(sc.lockstep_latency)), ("--log-time simulated", sc.log_time == "simulated")):
        if on:
            raise ParameterError(f"{what} is not on the CANopen profile (docs/canopen.md): use --profile dbc")
    if sc.clock == "lockstep":
        # a CiA 401 terminal switches when its RPDO arrives: a compensated edge is the instant the
        # controller sends it, which the lockstep plant (stepping on each SYNC) does not have
        why = ("a CiA 401 valve terminal switches when its RPDO arrives, so the controller sends it at the "
               "edge's instant, on the realtime clock; in lockstep the plant applies every RPDO at its SYNC")
        for what, on in (("--compensate", sc.compensate), ("--learn (the bench's learning compensates)", sc.learn)):
            if on:
                raise ParameterError(f"{what} in lockstep is not on the CANopen profile: {why} (docs/canopen.md): "
                                     "use --clock realtime, or --profile dbc")


def view(sc):
    """The tap's reading of the recording: None on the DBC profile."""
    if sc.profile == "dbc":
        return None
    from dbc.canopen.translate import ContractView
    return ContractView(lockstep=sc.clock == "lockstep")


def amend(rep: dict, sc, raw: list, nodes: dict | None = None) -> None:
    """The report of a CANopen run: which profile, and the CANopen wire's own figures beside the
    contract's (``rep["wire"]`` counts the frames as read, the image frame among them): the
    frames on the wire and their load without the image frame, and the profile's worst case at
    this SYNC period (dbc.canopen.busload)."""
    import dbc
    from dbc.canopen.busload import canopen_bus_load
    from dbc.canopen.profile import EMCY_COB_IDS
    image = dbc.message("ValveCommand").frame_id
    w = rep["wire"]
    dur = w["duration_simulated_s"] if w["duration_simulated_s"] is not None else w["duration_wall_s"]
    on_wire = [f for f in raw if f.arbitration_id != image and len(f.data) <= 8]
    bits = sum(dbc.frame_bits_worst_case(len(f.data), f.is_extended_id) for f in on_wire)
    rep["profile"] = "canopen"
    for node, key in (("plant", "devices"), ("controller", "canopen")):   # the nodes' CANopen figures
        got = ((nodes or {}).get(node) or {}).get(key)
        if got is not None and node in rep.get("nodes", {}):
            rep["nodes"][node][key] = got
    # the EMCYs on the wire (CiA 301's 0x080 + node id, 8 bytes; 0x0000 is a reset: the error gone)
    codes: dict = {}
    for f in on_wire:
        if f.arbitration_id in EMCY_COB_IDS and len(f.data) == 8:
            code = f"0x{int.from_bytes(bytes(f.data[:2]), 'little'):04X}"
            codes[code] = codes.get(code, 0) + 1
    w["canopen"] = {"frames": len(on_wire), "image_frames": len(raw) - len(on_wire),
                    "emcy": {"frames": sum(codes.values()), "errors": sum(n for c, n in codes.items() if c != "0x0000"),
                             "by_code": dict(sorted(codes.items()))},
                    "bus_load_percent": 100.0 * bits / dur / sc.bitrate if dur else 0.0,
                    "cyclic_bus_load_percent": 100.0 * canopen_bus_load(sc.period, sc.bitrate, sc.cylinder.valve,
                                                                           sync_counter=sc.clock == "lockstep")["total"]}
