"""The CANopen profile: the plant's devices (CiA 406 encoder, CiA 401 valve terminal and analogue
inputs) with their EDS files, and the device layer around the ``canopen`` library
(:mod:`dbc.canopen.device`) that both the plant and the controller build on (docs/canopen.md).
"""
from .profile import (DEFAULT_NODE_IDS, DEVICES, EDS_DIR, EMCY, eds_path, fitted_outputs, outputs_of_signals,
                      parse_eds_defaults, parse_node_ids, signals_of_outputs, solenoid_bits)
from .device import Device, DeviceNetwork, NmtCommand, NmtState, SdoAbortedError

__all__ = ["check_profile_options", "DEFAULT_NODE_IDS", "DEVICES", "EDS_DIR", "EMCY", "eds_path", "fitted_outputs", "outputs_of_signals",
           "parse_eds_defaults", "parse_node_ids", "signals_of_outputs", "solenoid_bits", "Device", "DeviceNetwork",
           "NmtCommand", "NmtState", "SdoAbortedError", "add_canopen_options", "PROFILES"]

PROFILES = ("dbc", "canopen")


def add_canopen_options(p, devices: bool = False) -> None:
    """--profile and the CANopen options of a node command (``devices``: the plant's, which
    also takes --eds-default)."""
    g = p.add_argument_group("wire profile (docs/canopen.md)")
    g.add_argument("--profile", choices=PROFILES, default="dbc",
                   help="dbc: our contract dbc/pneumohil.dbc (default); canopen: CiA 406 encoder, CiA 401 valve "
                        "terminal and pressure inputs with the EDS files of dbc/canopen/eds")
    g.add_argument("--node-id", action="append", default=[], metavar="DEVICE=ID",
                   help="CANopen: a device's node id (1..127; defaults " +
                        ", ".join(f"{k}={v}" for k, v in DEFAULT_NODE_IDS.items()) + ")")
    if devices:
        g.add_argument("--eds-default", action="append", default=[], metavar="DEVICE:INDEX[:SUB]=VALUE",
                       help="CANopen: replace a default value of a device's EDS, e.g. encoder:0x6200=2 (checked "
                            "against the EDS: the object exists, the value within its limits)")


def check_profile_options(args, names) -> None:
    """The CANopen options (``names``: attribute, option) given with the DBC profile are refused
    by name (they would be ignored)."""
    from ..errors import ParameterError
    if getattr(args, "profile", "dbc") == "canopen":
        return
    given = [opt for attr, opt in names if getattr(args, attr, None)]
    if given:
        raise ParameterError(f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} for --profile canopen")
