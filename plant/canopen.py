"""The plant as CANopen devices (``pneumohil plant --profile canopen``, docs/canopen.md).

Three slaves of :mod:`dbc.canopen` on one bus, each built only from its EDS file: a CiA 406
linear encoder (position, speed, end switches; the simulated time and the last impact in its
TPDO2), a CiA 401 valve terminal (RPDO1 into 0x6200, the solenoids bit by bit as
``dbc.canopen.profile`` maps them for the plant's valve) and CiA 401 analogue inputs (p1, p2,
supply).  The model is :class:`plant.node.PlantModel`, the same as the DBC profile's.

``realtime``: the model runs with the wall clock; an asynchronous RPDO (transmission type 255)
acts the moment it arrives, a synchronous one (0..240) at the next SYNC; TPDOs go out on SYNC or
by their event timers.  ``lockstep``: each SYNC advances the model exactly one scan period
(the outputs the valve terminal holds act at its start) and is answered with the synchronous
TPDOs of the new instant; the first SYNC after the encoder entered OPERATIONAL, and a SYNC whose
counter repeats the one before (a master's resend), are answered without stepping.
"""
from __future__ import annotations

import logging
import threading
import time

from dbc.bus import recv_frame
from dbc.canopen import DEFAULT_NODE_IDS, Device, DeviceNetwork, NmtState, eds_path, fitted_outputs
from dbc.canopen.device import ABORT_RANGE, SdoAbortedError
from dbc.canopen import profile as P
from dbc.errors import ParameterError
from dbc.valves import PORTS, port_signals, port_state_of_signals

from .layout import MSI, MVE, P1, P2, T1, T2, V, X
from . import _kernels as K

__all__ = ["CanopenPlant", "node_of", "settings_from_args"]

log = logging.getLogger(__name__)


#: the encoder's TPDO1 event timer, which CiA 406's cyclic timer 0x6200 sets
_TPDO1_TIMER = (0x1800, 5)


def _clip(v: float, bits: int, signed: bool) -> int:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return max(lo, min(hi, int(round(v))))


class CanopenPlant:
    """A :class:`plant.node.PlantModel` behind three CANopen devices.  Context manager;
    ``run()`` returns on ``stop`` or after ``duration``."""

    def __init__(self, bus, model, clock: str = "realtime", period: float = 1e-3, node_ids: dict | None = None,
                 defaults: dict | None = None):
        if clock not in ("realtime", "lockstep"):
            raise ParameterError(f"clock must be realtime or lockstep, got {clock!r}")
        self.bus = bus
        self.model = model
        self.clock = clock
        self.period = period
        ids = dict(DEFAULT_NODE_IDS, **(node_ids or {}))
        defaults = {k: dict(v) for k, v in (defaults or {}).items()}
        prm = model.params
        steps = int(defaults.get(P.ENCODER, {}).get((P.STEPS.index, P.STEPS.sub), 10000))
        own = {P.VALVES: {(P.TOPOLOGY.index, 0): int(prm.valve), (P.FITTED.index, 0): fitted_outputs(prm.valve)},
               P.ENCODER: {(P.AREA_LOW.index, 1): int((prm.x_start + K.END_SWITCH_BAND) * 1e9 / steps),
                           (P.AREA_HIGH.index, 1): int((prm.x_end - K.END_SWITCH_BAND) * 1e9 / steps)}}
        for dev, vals in own.items():
            for key in vals:
                if key in defaults.get(dev, {}):
                    raise ParameterError(f"--eds-default {dev}:0x{key[0]:04X}:{key[1]}: set by the plant itself "
                                         "(from its valve and stroke), not configurable")
            defaults.setdefault(dev, {}).update(vals)
        self.net = DeviceNetwork(bus)
        self.devices = {name: Device(self.net, ids[name], eds_path(name), defaults.get(name), name, own_sync=False)
                        for name in P.DEVICES}
        self.enc, self.vt, self.pr = (self.devices[n] for n in (P.ENCODER, P.VALVES, P.PRESSURE))
        self.enc.on_write.append(self._cyclic_timer)
        timer = defaults.get(P.ENCODER, {}).get((P.CYCLIC_TIMER.index, 0))
        if timer is not None:                 # the EDS default of 0x6200 is TPDO1's event timer too
            self.enc.var(*_TPDO1_TIMER).default = timer
        self.vt.on_write.append(self._check_outputs)
        self.vt.on_rpdo.append(self._outputs_arrived)
        self.enc.on_state.append(self._encoder_state)
        for d in self.devices.values():
            d.on_write.append(self._sync_param)
        self._sync_subs: set = set()
        #: the outputs acting on the model now: at power-up those of the model's own start (the
        #: DBC profile's too: held retracted for an extend stroke), until the master writes others
        self._word = P.outputs_of_signals(self._signals_of_model(), prm.valve)
        for sub, b in enumerate(P.output_bytes(self._word), 1):
            self.vt.set(P.OUTPUTS.index, sub, b)
        self._impacts_sent = 0
        self._published_at = -1.0        #: when the dictionary last took the model's state (wall clock) [s]
        self._fresh = True               #: lockstep: no SYNC answered since the encoder became OPERATIONAL
        self._last_counter = None
        self._wall0 = None
        self.stats = {"steps": 0, "sync": 0, "sync_repeats": 0, "outputs_applied": 0, "outputs_refused": 0}

    # -- the devices' hooks ------------------------------------------------------------------
    def _check_outputs(self, index, sub, value) -> None:
        """A write of 0x6200 (SDO or RPDO): every output it sets has a solenoid, and no chamber
        gets its supply and exhaust at once; else EMCY and abort 0x06090030."""
        if index != P.OUTPUTS.index or sub not in (1, 2):
            return
        word = P.with_output_byte(self._stored_word(), sub, value)
        try:
            self._command_of(word)
        except ParameterError as e:
            self.stats["outputs_refused"] += 1
            what = "not_fitted" if "no solenoid" in str(e) else "contradiction"
            self.vt.emcy(what, data=word.to_bytes(2, "little"), once=False)
            log.info("valve terminal: %s", e)
            raise SdoAbortedError(ABORT_RANGE) from None
        self.vt.clear_fault("not_fitted")        # a write the terminal takes: the refused one is over
        self.vt.clear_fault("contradiction")

    def _cyclic_timer(self, index, sub, value) -> None:
        """CiA 406: the cyclic timer 0x6200 is TPDO1's event timer (0x1800:05), written either way."""
        if (index, sub) == (P.CYCLIC_TIMER.index, 0):
            self.enc.store(*_TPDO1_TIMER, value)
        elif (index, sub) == _TPDO1_TIMER:
            self.enc.store(P.CYCLIC_TIMER.index, 0, value)

    def _command_of(self, word: int):
        """(ValveY, ValveY2, port state or None) the outputs command; ParameterError if refused."""
        sig = P.signals_of_outputs(word, self.model.params.valve)
        if self.model.params.valve == PORTS:
            return (0, 0, port_state_of_signals(sig))
        return (int(sig.get("ValveY", 0)), int(sig.get("ValveY2", 0)), None)

    def _signals_of_model(self) -> dict:
        v, kind = self.model.valve, self.model.params.valve
        if kind == PORTS:
            return port_signals(int(v))
        return {"ValveY": int(v == 1.0), "ValveY2": int(kind != 0 and v == 0.0)}

    def _stored_word(self) -> int:
        return int(self.vt.get(P.OUTPUTS.index, 1)) | int(self.vt.get(P.OUTPUTS.index, 2)) << 8

    def _outputs_arrived(self, now: float) -> None:
        if self.clock == "realtime":
            self._advance_to(now)
            self._apply_outputs()
        # lockstep: they act at the start of the period the next SYNC advances

    def _apply_outputs(self) -> None:
        word = self._stored_word()
        if word == self._word:
            return
        try:
            cmd = self._command_of(word)
        except ParameterError:        # stored by a reset or a default: not acted upon
            return
        self._word = word
        self._air_report()
        self.model.command(*cmd)
        self.stats["outputs_applied"] += 1

    def _air_report(self) -> None:
        """The pressure inputs' TPDO2 (the air totals) at once when the valve outputs change, with
        the totals of the instant before the change acts (an event of its event-driven type
        254/255), as the DBC plant's PlantAir goes out at each stroke's start."""
        if self.pr.state != NmtState.OPERATIONAL:
            return
        m = self.pr.node.tpdo.map.get(2)
        if m in self.pr._tpdos and m.trans_type in (254, 255):
            self.publish_values()
            self.pr.transmit(m)

    def _encoder_state(self, state) -> None:
        if state == NmtState.OPERATIONAL:
            self._fresh = True

    def _sync_param(self, index, sub, value) -> None:
        if index == 0x1005:
            self._refresh_sync(extra=int(value) & 0x7FF)

    def _refresh_sync(self, extra: int | None = None) -> None:
        cobs = {d.sync_cob() for d in self.devices.values()} | ({extra} if extra is not None else set())
        for c in cobs - self._sync_subs:
            self.net.subscribe(c, self._on_sync)
        self._sync_subs |= cobs

    # -- values ------------------------------------------------------------------------------
    def _advance_to(self, now: float) -> None:
        if self._wall0 is not None:
            self.model.advance((now - self._wall0) - self.model.t)

    def publish_values(self) -> None:
        """The model's state into the devices' dictionaries (what their TPDOs and SDO read)."""
        m = self.model
        y = m.y.tolist()
        enc, pr = self.enc, self.pr
        steps = int(enc.cached(P.STEPS.index, P.STEPS.sub)) or 1
        speed_step = int(enc.cached(0x6005, 2)) or 1
        enc.set(P.POSITION.index, 0, _clip(y[X] * 1e9 / steps, 32, True))
        enc.set(P.SPEED.index, 1, _clip(y[V] * 1e6 / speed_step, 16, True))
        lo, hi = m.end_switches()
        m.switches_reported()
        enc.set(P.AREA_STATE.index, 1, (P.AREA_RETRACTED if lo else 0) | (P.AREA_EXTENDED if hi else 0))
        enc.set(P.SIM_TIME.index, 0, _clip(m.t * 1e4, 32, False))
        enc.set(P.IMPACT.index, 1, m.impacts % P.IMPACT_COUNT_MOD)
        enc.set(P.IMPACT.index, 2, _clip(m.impact_velocity * 1e4, 16, False))
        enc.set(P.IMPACT.index, 3, int(m.impact_stop))
        for sub, p in ((1, y[P1]), (2, y[P2]), (3, m.params.pm)):
            pr.set(P.PRESSURES.index, sub, _clip(p / P.PRESSURE_STEP, 16, True))
        pr.set(P.TEMPERATURES.index, 1, _clip(y[T1] * 100, 16, False))
        pr.set(P.TEMPERATURES.index, 2, _clip(y[T2] * 100, 16, False))
        for sub, kg in ((1, y[MSI]), (2, y[MVE])):      # running totals, wrapping as PlantAir's
            pr.set(P.AIR.index, sub, int(round(kg / P.AIR_STEP)) % (1 << 32))

    # -- SYNC --------------------------------------------------------------------------------
    def _on_sync(self, can_id, data, now) -> None:
        self.stats["sync"] += 1
        devs = [d for d in self.devices.values() if d.sync_cob() == can_id]
        due = [d for d in devs if d.sync_in(data, now)]
        if not due:
            return
        if self.clock == "lockstep":
            counter = data[0] if len(data) == 1 else None
            repeat = counter is not None and counter == self._last_counter and not self._fresh
            if repeat:
                self.stats["sync_repeats"] += 1
            elif not self._fresh:
                self._apply_outputs()
                self.model.advance(self.period)
                self.stats["steps"] += 1
            self._fresh = False
            self._last_counter = counter
            self.enc.set(P.SYNC_ECHO.index, 0, counter or 0)
        else:
            self._advance_to(now)
            self._apply_outputs()
        self.publish_values()
        self._published_at = now
        self._impact_report()
        if self.clock == "lockstep":
            # event timers by the simulated time, before the SYNC's TPDOs: the encoder's is the
            # step's last frame, as the DBC plant's kinematics (every frame of an instant, the air
            # totals too, is on the bus before the master's next SYNC, in the simulated time's order)
            for d in self.devices.values():
                d.tick(now, self.model.t)
        for d in sorted(due, key=lambda d: d is self.enc):   # the encoder's last: the master waits for it
            d.sync_out()

    def _impact_report(self) -> None:
        """The encoder's TPDO2 at once on an impact (an event of its event-driven type 254/255),
        as the DBC profile's PlantStatus goes out on one."""
        n = self.model.impacts
        if n == self._impacts_sent:
            return
        self._impacts_sent = n
        self.publish_values()
        if self.enc.state != NmtState.OPERATIONAL:
            return
        m = self.enc.node.tpdo.map.get(2)
        if m in self.enc._tpdos and m.trans_type in (254, 255):
            self.enc.transmit(m)

    # -- running -----------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def boot(self, now: float) -> None:
        for d in self.devices.values():
            d.boot(now)
        self._refresh_sync()
        self.publish_values()

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        stop = stop or threading.Event()
        wall0 = time.monotonic()
        self._wall0 = wall0 if self.clock == "realtime" else None
        self.boot(wall0)
        tick = 1e-3
        next_tick = wall0
        while not stop.is_set():
            now = time.monotonic()
            if duration is not None and now - wall0 >= duration:
                return
            frame, why = recv_frame(self.bus, max(0.0, min(next_tick - now, 0.02)), check=False)
            now = time.monotonic()
            if frame is not None:
                self.net.feed(frame, now)
            elif why is not None:
                self.net.count("malformed", why)
            if now >= next_tick:
                next_tick = max(next_tick + tick, now)
                if self.clock == "realtime":
                    self._advance_to(now)
                    self._apply_outputs()
                if now - self._published_at >= tick:    # a SYNC within the tick has just done it
                    self.publish_values()
                    self._published_at = now
                self._impact_report()
                for d in self.devices.values():
                    d.tick(now, None if self.clock == "realtime" else self.model.t)

    def report(self) -> dict:
        m = self.model
        return {"profile": "canopen", "t": m.t, "x": float(m.y[X]), "v": float(m.y[V]), "impacts": m.impacts,
                "impact_velocity": m.impact_velocity,
                "impact_log": [{"t": t, "stop": ("retracted", "extended")[s - 1], "velocity": v}
                               for t, s, v in m.impact_log],
                "stats": dict(self.stats),
                "devices": {n: {"node_id": d.id, "state": d.state.name, "stats": dict(d.stats),
                                "emcy": [f"0x{c:04X}" for c, _ in d.emcy_sent],      # the last EMCY_KEPT
                                "emcy_count": d.stats["emcy"] + d.stats["emcy_reset"],
                                # not sent: the inhibit time's queue (0x1015) was full, or dropped
                                "emcy_suppressed": d.stats["emcy_suppressed"]}
                            for n, d in self.devices.items()},
                "network": {"received": dict(self.net.counts), "reasons": dict(self.net.reasons),
                            "sent": {f"0x{k:03X}": v for k, v in sorted(self.net.sent.items())}}}


def settings_from_args(args) -> tuple[dict, dict]:
    """(node ids, EDS defaults) of --node-id and --eds-default, checked before anything opens."""
    from dbc.canopen import parse_eds_defaults, parse_node_ids
    if args.latency:
        raise ParameterError("--latency is for the DBC profile (a CANopen bus delays frames itself)")
    ids, defaults = parse_node_ids(args.node_id), parse_eds_defaults(args.eds_default)
    check_defaults(defaults, ids)
    return ids, defaults


#: what the plant sets in its devices' dictionaries itself: (device, index)
_OWN = {(P.VALVES, P.TOPOLOGY.index), (P.VALVES, P.FITTED.index), (P.ENCODER, P.AREA_LOW.index),
        (P.ENCODER, P.AREA_HIGH.index)}


def check_defaults(defaults: dict, ids: dict | None = None) -> None:
    """Each --eds-default against its device's EDS with the checks an SDO write gets
    (:func:`dbc.canopen.device.check_defaults`: the object, its type and limits, reserved
    values, the PDO mapping rules, restricted and colliding COB-IDs), and no two devices on one
    COB-ID (ParameterError naming it)."""
    import canopen
    from dbc.canopen.device import check_defaults as check_device
    ids = dict(DEFAULT_NODE_IDS, **(ids or {}))
    for dev, vals in defaults.items():
        for (index, sub) in vals:
            if (dev, index) in _OWN:
                raise ParameterError(f"--eds-default {dev}:0x{index:04X}:{sub}: set by the plant itself (from its valve "
                                     "and stroke), not configurable")
    taken: dict = {}
    for dev in P.DEVICES:
        od = canopen.import_od(eds_path(dev), ids[dev])
        vals = defaults.get(dev, {})
        check_device(od, ids[dev], vals, dev, eds_path(dev))
        for (index, sub), value in vals.items():
            od_var = od[index] if sub == 0 and not hasattr(od[index], "subindices") else od[index][sub]
            od_var.default = value
        for cob, what in P.device_cob_ids(od, ids[dev]).items():
            if cob in taken and taken[cob][0] != dev:
                raise ParameterError(f"--eds-default: COB-ID 0x{cob:03X} is the {P.DEVICES[taken[cob][0]].noun}'s "
                                     f"{taken[cob][1]} and the {P.DEVICES[dev].noun}'s {what}")
            taken[cob] = (dev, what)


def node_of(settings: tuple, args, model, bus) -> CanopenPlant:
    """``pneumohil plant --profile canopen``: the model on ``bus`` as the devices (the bus shut
    down if they cannot be made)."""
    ids, defaults = settings
    try:
        return CanopenPlant(bus, model, args.clock, args.period * 1e-3, ids, defaults)
    except BaseException:
        bus.shutdown()
        raise
