"""A recording of the CANopen profile read as the contract's frames (dbc/pneumohil.dbc), so that
the bench's report (tools.report, which reads our contract only) reports a CANopen run the same
way (docs/canopen.md).

:class:`ContractView` is fed every frame in the order it was received and returns the contract
frames it means: the encoder's TPDO1 is a PlantKinematics (its Seq: in lockstep the low byte of
the ScanCounter + 1 of the controller's last ValveCommand image, as the DBC plant answers; in
realtime an alive counter), its TPDO2 a PlantStatus, the pressure inputs' TPDO1 a
PlantPressures (an 8th byte of TPDO1, the lockstep SYNC echo 0x2002, is not the contract's).
Frames of our contract (the controller's status, its ValveCommand image, the
tool's commands) pass as they are; CANopen's own (SYNC, RPDO, NMT, heartbeat, SDO, EMCY) mean
nothing of the contract.  The pressure inputs' TPDO2 (the air totals, 0x2001) is a PlantAir.
"""
from __future__ import annotations

import struct

import can

from ..contract import DecodeError, decode_message, encode, message
from ..face import modulus, saturate
from .profile import AIR_STEP, AREA_EXTENDED, AREA_RETRACTED, DEFAULT_NODE_IDS, ENCODER, PRESSURE, PRESSURE_STEP

__all__ = ["ContractView"]

_SEQ = modulus("PlantKinematics", "Seq")
_IMPACTS = modulus("PlantStatus", "ImpactCount")


class ContractView:
    """Stateful: one per recording (the Seq of a kinematics frame follows the frames before it)."""

    def __init__(self, node_ids: dict | None = None, lockstep: bool = True, position_step: float = 1e-5,
                 speed_step: float = 1e-4):
        ids = dict(DEFAULT_NODE_IDS, **(node_ids or {}))
        self.lockstep = lockstep
        self.steps = (position_step, speed_step)   #: [m], [m/s] a digit (0x6005:01, :02)
        self._tpdo1, self._tpdo2, self._pressures = 0x180 + ids[ENCODER], 0x280 + ids[ENCODER], 0x180 + ids[PRESSURE]
        self._air = 0x280 + ids[PRESSURE]
        self._counter = None
        self._alive = 0

    def _msg(self, like: can.Message, name: str, signals: dict) -> can.Message:
        m = message(name)
        return can.Message(timestamp=like.timestamp, arbitration_id=m.frame_id, is_extended_id=False,
                           data=encode(name, saturate(name, signals)[0]), channel=like.channel)

    def feed(self, frame: can.Message) -> list:
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        fid, data = frame.arbitration_id, bytes(frame.data)
        if fid == self._tpdo1 and len(data) in (7, 8):        # 8: with the lockstep SYNC echo
            pos, speed, area = struct.unpack_from("<ihB", data)
            if self.lockstep:
                seq = 0 if self._counter is None else (self._counter + 1) % _SEQ
            else:
                self._alive = (self._alive + 1) % _SEQ
                seq = self._alive
            return [self._msg(frame, "PlantKinematics", {
                "Position": round(pos * self.steps[0] * 1e3, 2), "Velocity": round(speed * self.steps[1], 4),
                "EndRetracted": int(bool(area & AREA_RETRACTED)), "EndExtended": int(bool(area & AREA_EXTENDED)),
                "Seq": seq})]
        if fid == self._tpdo2 and len(data) == 8:
            t, n, v, stop = struct.unpack("<IBHB", data)
            return [self._msg(frame, "PlantStatus", {"SimTime": round(t * 1e-4, 4), "ImpactVelocity": round(v * 1e-4, 4),
                                                     "ImpactStop": min(stop, 2), "ImpactCount": n % _IMPACTS,
                                                     "MalformedCount": 0})]
        if fid == self._pressures and len(data) == 6:
            p = [round(x * PRESSURE_STEP * 1e-6, 4) for x in struct.unpack("<hhh", data)]
            return [self._msg(frame, "PlantPressures", {"P1": max(p[0], 0.0), "P2": max(p[1], 0.0),
                                                        "Psupply": max(p[2], 0.0), "Seq": self._alive})]
        if fid == self._air and len(data) == 8:
            supply, vented = struct.unpack("<II", data)
            return [self._msg(frame, "PlantAir", {"SupplyAir": round(supply * AIR_STEP, 7),
                                                  "VentedAir": round(vented * AIR_STEP, 7)})]
        try:
            name, values = decode_message(frame)
        except DecodeError:
            return []                 # CANopen's own services
        if name == "ValveCommand":
            self._counter = int(values["ScanCounter"])
        return [frame]
