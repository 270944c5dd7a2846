"""The bench over CANopen (``pneumohil bench --profile canopen``, docs/canopen.md): what the bench
does differently on the CANopen profile, in one place.

Both nodes run with ``--profile canopen``: the plant as its devices, the controller as their
master, with ``--image-frame`` so that its output image (the DBC profile's ValveCommand: its
direction, phase, state and scan counter, which no CANopen frame carries) is on the recording.
The bench's tap reads the recording through :class:`dbc.canopen.translate.ContractView`, so the
run is reported by the same code as the DBC profile's.  Not on this profile: faults on the wire
(the relay knows our contract's frames), compensation (a CiA 401 terminal switches when its RPDO
arrives), a plant latency, simulated log times, and the air bill (no CANopen object carries it).
"""
from __future__ import annotations

from dbc.errors import ParameterError

__all__ = ["PROFILES", "check", "NODE_FLAGS", "view"]

PROFILES = ("dbc", "canopen")

#: (nodes, option, value of the scenario) rows of tools.bench.NODE_FLAGS for the profile
NODE_FLAGS = (
    (("plant", "controller"), "--profile", lambda sc: None if sc.profile == "dbc" else sc.profile),
    (("controller",), "--image-frame", lambda sc: sc.profile == "canopen" or None),
)


def check(sc) -> None:
    """The scenario's profile, and what it cannot combine with, refused by name."""
    if sc.profile not in PROFILES:
        raise ParameterError(f"profile must be one of {', '.join(PROFILES)}, got {sc.profile!r}")
    if sc.profile == "dbc":
        return
    for what, on in (("faults on the wire", sc.faults.any_on_the_wire), ("--compensate", sc.compensate),
                     ("--latency", bool(sc.lockstep_latency)), ("--log-time simulated", sc.log_time == "simulated")):
        if on:
            raise ParameterError(f"{what} is not on the CANopen profile (docs/canopen.md): use --profile dbc")


def view(sc):
    """The tap's reading of the recording: None on the DBC profile."""
    if sc.profile == "dbc":
        return None
    from dbc.canopen.translate import ContractView
    return ContractView(lockstep=sc.clock == "lockstep")
