"""The PDO maps of the CANopen profile as a DBC, so that ``cantools decode`` reads a CANopen log
as it reads ours (docs/canopen.md).

The maps are those the controller configures (``firmware_sim.canopen``) on the devices of the
EDS files, exported by the ``canopen`` library through canmatrix (its ``db_export`` extra).
canopen 2.4 hands canmatrix 1.3 a signal without limits when the object has none in its EDS,
which canmatrix's DBC writer cannot compare; the type's own range is given instead.

    python -m dbc.canopen.export OUT.dbc [--node-id DEVICE=ID ...] [--valve 2/2] [--lockstep]

``dbc/canopen/pneumohil_canopen.dbc`` is this file for the default node ids and the 4/2 valve on
the realtime clock, ``dbc/canopen/pneumohil_canopen_lockstep.dbc`` with ``--lockstep`` (the
bench's default clock: the encoder's TPDO1 then carries the SYNC echo 0x2002 as an 8th byte, and
cantools refuses a frame of another length than its DBC's, so the two maps are two files);
tests/test_canopen_eds.py checks that both are what the EDS files give.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

from .profile import (AIR, DEFAULT_NODE_IDS, DEVICES, ENCODER, OUTPUTS, PRESSURE, SYNC_ECHO, VALVES, eds_path,
                      fitted_outputs)

__all__ = ["pdo_database", "DBC_PATH", "LOCKSTEP_DBC_PATH", "main"]

DBC_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pneumohil_canopen.dbc")
#: the lockstep map (the bench's default clock): the encoder's TPDO1 with the SYNC echo
LOCKSTEP_DBC_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pneumohil_canopen_lockstep.dbc")
#: the pressure inputs' TPDO1 goes out on every 10th SYNC (firmware_sim.canopen.PRESSURE_EVERY)
_PRESSURE_EVERY = 10


def _scales(od) -> dict:
    """{device: {(index, sub): (factor, unit)}}: the physical value of each object the profile
    defines, device by device (a manufacturer index means another object on each; the encoder's
    by its EDS's measuring steps)."""
    from decimal import Decimal     # canmatrix writes a float's every binary digit, a Decimal as it is
    step_mm = Decimal(od[0x6005][1].default) / Decimal(10 ** 6)
    speed = Decimal(od[0x6005][2].default if _speed_step_in_eds(od) else 100) / Decimal(10 ** 6)
    tenth = Decimal("0.0001")
    return {ENCODER: {(0x6004, 0): (step_mm, "mm"), (0x6030, 1): (speed, "m/s"), (0x2000, 0): (tenth, "s"),
                      (0x2001, 2): (tenth, "m/s")},
            PRESSURE: {(0x6401, 1): (tenth, "MPa"), (0x6401, 2): (tenth, "MPa"), (0x6401, 3): (tenth, "MPa"),
                       (AIR.index, 1): (tenth, "g"), (AIR.index, 2): (tenth, "g")}}   # 1e-7 kg a digit


def _speed_step_in_eds(od) -> bool:
    return 0x6005 in od and 2 in od[0x6005]


def _typed_limits(pdo_map, scales: dict) -> None:
    from canopen import objectdictionary as cod
    for var in pdo_map.map:
        od = var.od
        factor, unit = scales.get((od.index, od.subindex), (1, ""))
        od.factor, od.unit = factor, unit
        bits = len(od)
        signed = od.data_type in cod.SIGNED_TYPES
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        od.min = lo if od.min is None else od.min
        od.max = hi if od.max is None else od.max


def pdo_database(node_ids: dict | None = None, valve_type: int = 0, lockstep: bool = False) -> str:
    """The DBC text of every PDO the profile's devices send or receive (``lockstep``: as the
    controller maps them on the lockstep clock, the encoder's TPDO1 with the SYNC echo)."""
    import canopen
    import canmatrix
    from canmatrix import formats
    ids = dict(DEFAULT_NODE_IDS, **(node_ids or {}))
    net = canopen.Network()
    combined = canmatrix.CanMatrix()
    scales = _scales(canopen.import_od(eds_path(ENCODER), ids[ENCODER]))
    for name in DEVICES:
        node = canopen.RemoteNode(ids[name], eds_path(name))
        net.add_node(node)
        for maps in (node.tpdo, node.rpdo):
            maps.read(from_od=True)
        if name == VALVES:
            r = node.rpdo[1]
            r.clear()
            for sub in ((1, 2) if fitted_outputs(valve_type) > 0xFF else (1,)):
                r.add_variable(OUTPUTS.index, sub)
        if name == PRESSURE:
            node.tpdo[1].trans_type = _PRESSURE_EVERY
        if name == ENCODER and lockstep:
            node.tpdo[1].add_variable(SYNC_ECHO.index)     # as firmware_sim.canopen maps it
        for maps in (node.tpdo, node.rpdo):
            for m in maps.map.values():
                _typed_limits(m, scales.get(name, {}))
            if not any(m.enabled and m.map for m in maps.map.values()):
                continue
            with tempfile.TemporaryDirectory() as d:
                db = maps.export(os.path.join(d, "x.dbc"))
            for frame in db.frames:
                frame.name = f"{name}_{frame.name}"
                pdo = next(m for m in maps.map.values() if m.cob_id == frame.arbitration_id.id)
                for sig, var in zip(frame.signals, pdo.map):   # the object's own name: unique in its frame
                    sig.name = "".join(c if c.isalnum() else "_" for c in var.od.name)[:32]
                combined.add_frame(frame)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "pdo.dbc")
        formats.dumpp({"": combined}, path)
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read()


def main(argv=None) -> int:
    from ..canopen.profile import parse_node_ids
    from ..errors import PneumohilError
    from ..valves import VALVE_TYPES, valve_code
    p = argparse.ArgumentParser(prog="python -m dbc.canopen.export", description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="the DBC file to write")
    p.add_argument("--node-id", action="append", default=[], metavar="DEVICE=ID")
    p.add_argument("--valve", default="4/2", choices=tuple(VALVE_TYPES))
    p.add_argument("--lockstep", action="store_true",
                   help="the lockstep map (the bench's default clock): the encoder's TPDO1 with the SYNC echo 0x2002")
    args = p.parse_args(argv)
    try:
        text = pdo_database(parse_node_ids(args.node_id), valve_code(args.valve), lockstep=args.lockstep)
    except PneumohilError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(text)
    return 0


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())
