"""The CAN contract: ``pneumohil.dbc`` and its thin Python face.

Load the database once (:func:`database`), encode and decode by message name, strictly
(:func:`encode`, :func:`decode`), compute the worst-case bus load (:func:`bus_load`), and open a
python-can bus from interface/channel options (:func:`open_bus`).

``dbc`` is the ground floor: the wire and the few helpers every node process shares (the errors
and their exit statuses, the checks of options, the node command line) live here and import
nothing of ``plant``, ``firmware_sim`` or ``tools`` (docs/can.md).
"""
from .errors import (BenchError, BusError, FlashError, NetworkError, ParameterError, PneumohilError, TableError,
                     exit_status)
from .contract import (
    DBC_PATH,
    DecodeError,
    EncodeError,
    database,
    decode,
    decode_message,
    encode,
    make_message,
    message,
)
from .busload import bus_load, frame_bits_worst_case
from . import face
from .bus import (BITRATE_RANGE, DEFAULT_GROUP, DEFAULT_PORT, BusConfig, add_bus_options, bus_config_from_args,
                  frame_fault, open_bus, poll_spin_from_args, private_bus_config, recv_frame, validate_bus_table)
from .network import Network, Received

__all__ = [
    "PneumohilError",
    "ParameterError",
    "TableError",
    "BusError",
    "BenchError",
    "FlashError",
    "exit_status",
    "DBC_PATH",
    "DecodeError",
    "EncodeError",
    "database",
    "decode",
    "decode_message",
    "encode",
    "make_message",
    "message",
    "bus_load",
    "frame_bits_worst_case",
    "DEFAULT_GROUP",
    "DEFAULT_PORT",
    "BusConfig",
    "BITRATE_RANGE",
    "recv_frame",
    "frame_fault",
    "validate_bus_table",
    "open_bus",
    "private_bus_config",
    "add_bus_options",
    "bus_config_from_args",
    "poll_spin_from_args",
    "Network",
    "NetworkError",
    "Received",
]
