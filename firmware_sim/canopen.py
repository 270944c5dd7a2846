"""The controller as a CANopen master (``pneumohil firmware --profile canopen``, docs/canopen.md).

The scan engine and the program are the DBC profile's; only the process image's I/O differs
(:class:`CanopenIO`, a :class:`firmware_sim.node.ControllerIO` whose inputs and outputs are
CANopen devices; commands from the tool and the controller's status stay on our contract).
The devices are the ``canopen`` library's ``RemoteNode``s, each built from its EDS file (ours
in dbc/canopen/eds by default, a real device's with ``--eds DEVICE=FILE``), on
:class:`MasterNetwork`: canopen's ``Network`` riding on our :class:`dbc.Network` (its frames
come in as raw frames of their ids, in the scan thread in lockstep, and go out through
``send_raw``), so that python-can is still touched in one place.

Before the first scan the master boots the devices (NMT reset communication, each boot-up
awaited), checks their device types (CiA 406, CiA 401), configures over SDO: the encoder's
TPDO1 maps position 0x6004, speed 0x6030:01 and the area state 0x6400:01 on every SYNC; the
valve terminal's RPDO1 maps 0x6200:01 (and :02 for a topology with more than 8 outputs),
asynchronous (the outputs switch when it arrives); the pressure inputs' TPDO1 every 10th SYNC;
each heartbeat producer at :data:`HEARTBEAT_MS`; in realtime the SYNC consumer's 0x1006.  Then
NMT start.  Every scan writes RPDO1 and then the SYNC; the encoder's answer to the SYNC is the
next scan's input.  Lockstep: the SYNC carries a counter; the first one (counter 1, before the
first scan) asks for the instant the plant stands at, a resend repeats the counter.  A device
whose heartbeat is older than :data:`HEARTBEAT_TIMEOUT` or that reports any state but
OPERATIONAL puts the controller into FAULT ``DEVICE_LOST``.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import Counter

import canopen

from dbc.canopen import DEFAULT_NODE_IDS, eds_path, outputs_of_signals
from dbc.canopen.device import EMCY_KEPT
from dbc.canopen import profile as P
from dbc.errors import BusError, ParameterError
from dbc.face import wrap

from .node import ControllerIO, valve_signals
from .program import InputImage
from .states import Event, FaultCode, State

__all__ = ["MasterNetwork", "MasterSettings", "CanopenIO", "HEARTBEAT_MS", "HEARTBEAT_TIMEOUT", "settings_from_args"]

log = logging.getLogger(__name__)

#: the heartbeat the master asks of each device [ms], and how old one may be before the device
#: counts as lost [s] (five periods: a loaded host delays a heartbeat by tens of ms)
HEARTBEAT_MS = 100
HEARTBEAT_TIMEOUT = 0.5
#: heartbeats within this long of the NMT start may still tell the state before it [s]
START_GRACE = 2 * HEARTBEAT_MS * 1e-3
#: how long the devices have to send their boot-up messages [s], the NMT reset repeated every BOOT_RETRY
BOOT_TIMEOUT = 10.0
BOOT_RETRY = 0.5
#: the pressure inputs' TPDO1 on every n-th SYNC (the DBC profile's pressures: 10 ms at a 1 ms scan)
PRESSURE_EVERY = 10
#: CiA 301: a SYNC counter runs 1..240
SYNC_COUNTER_MAX = 240
_PROFILES = {P.ENCODER: 0x196, P.VALVES: 0x191, P.PRESSURE: 0x191}


class MasterNetwork(canopen.Network):
    """canopen's Network riding on a :class:`dbc.Network` (which owns the bus)."""

    def __init__(self, net):
        super().__init__(None)
        self.dbc = net
        self._routed: set = set()
        self.errors = Counter()

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.dbc.send_raw(can_id, bytes(data))

    def send_periodic(self, *args, **kwargs):
        raise RuntimeError("the master sends its cyclic frames from the scan")

    def route(self) -> None:
        """Hand every id canopen listens to over to it (call after subscriptions change)."""
        for cob in list(self.subscribers):
            if cob not in self._routed:
                self.dbc.subscribe_raw(cob, self._feed)
                self._routed.add(cob)

    def _feed(self, frame) -> None:
        try:
            self.notify(frame.arbitration_id, bytes(frame.data), time.monotonic())
        except Exception as e:   # a frame the library chokes on is counted, never the end of the scan
            self.errors[f"0x{frame.arbitration_id:03X}: {type(e).__name__}"[:64]] += 1


@dataclasses.dataclass(frozen=True)
class MasterSettings:
    node_ids: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_NODE_IDS))
    eds: dict = dataclasses.field(default_factory=dict)     #: device -> EDS file (default ours)
    image_frame: bool = False                               #: see CanopenIO.image_frame
    #: the SYNC's COB-ID, written into every device's 0x1005 (CiA 301's 0x080 is also our
    #: contract's ControllerCommand: with pneumohil's tool on the bus choose another, e.g. 0x200, the bench's)
    sync_cob_id: int = P.SYNC_COB_ID

    def eds_of(self, name: str) -> str:
        return self.eds.get(name) or eds_path(name)


class CanopenIO(ControllerIO):
    """The process image from and to CANopen devices (the engine's I/O object)."""

    PROFILE = "canopen"

    def __init__(self, network, lockstep: bool, status_period: float = 0.1, polling: bool = False,
                 master: MasterSettings | None = None):
        super().__init__(network, lockstep, status_period, polling)
        self.settings = master or MasterSettings()
        #: also send the DBC profile's ValveCommand each scan, the output image with its direction,
        #: phase, state and scan counter, for a recorder (the bench's report); nobody acts on it
        self.image_frame = self.settings.image_frame
        self.co = MasterNetwork(network)
        self.nodes = {name: self.co.add_node(self.settings.node_ids[name], self.settings.eds_of(name))
                      for name in P.DEVICES}
        self.co.route()
        self.co.sync.cob_id = self.settings.sync_cob_id
        self.ready = False
        self.lost: Counter = Counter()         #: device -> times it was found lost
        self.emcy_dropped: Counter = Counter()  #: device -> EMCYs received and no longer in its log
        self.boot_report: dict = {}
        self._answers = 0
        self._cond = threading.Condition()
        self._sent_n = 0
        self._last = None                      #: (RPDO data, SYNC data) of the last scan
        self._enc_vars = None
        self._steps = (1e-8, 1e-4)             #: position step [m], speed step [m/s]
        self._rpdo_cob = None
        self._rpdo_len = 1
        self._heard: dict = {}                 #: device -> (when [s], NMT state) of its last heartbeat
        self._echo = None                      #: lockstep: the PDO variable of the encoder's SYNC echo
        self._echoed = None                    #: ... its value in the last answer
        self._want = None                      #: ... the counter of the SYNC last sent
        self._started_at = 0.0
        self._timer = None                     #: realtime, compensating: the RPDO waiting for its edge
        #: realtime: the SYNC last sent, in scan periods since the first (its send time, rounded,
        #: never the same twice), and that of the SYNC the encoder's last answer answers
        self._sync_tick = -1
        self._sync_t0 = None
        self._answer_tick = -1

    # -- boot and configuration --------------------------------------------------------------
    def prepare(self) -> None:
        """Boot and configure before the first scan (run_from_args), not within its input timeout."""
        if not self.ready:
            self.configure()

    def configure(self) -> None:
        """NMT boot, device check, PDO configuration over SDO, NMT start (before the first scan)."""
        helper = None
        if not self.net._threaded:            # poll mode: someone must read the SDO answers meanwhile
            done = threading.Event()

            def pump():
                while not done.is_set():
                    self.net.poll(0.005)
            helper = threading.Thread(target=pump, name="canopen-config", daemon=True)
            helper.start()
        try:
            self._configure()
        finally:
            if helper is not None:
                done.set()
                helper.join(2.0)
        self.ready = True

    def _configure(self) -> None:
        booted = {name: threading.Event() for name in self.nodes}
        for name, node in self.nodes.items():
            node.nmt.add_heartbeat_callback(lambda state, e=booted[name]: state == 0 and e.set())
        t0 = time.monotonic()
        while True:   # reset communication, every node, again until each has booted (one that came up late)
            self.co.nmt.send_command(0x82)
            for e in booted.values():
                e.wait(max(0.0, min(BOOT_RETRY, BOOT_TIMEOUT - (time.monotonic() - t0))))
            missing = [name for name, e in booted.items() if not e.is_set()]
            if not missing:
                break
            if time.monotonic() - t0 >= BOOT_TIMEOUT:
                raise BusError("CANopen: " + ", ".join(f"the {P.DEVICES[n].noun} (node {self.nodes[n].id})"
                                                       for n in missing)
                               + f" sent no boot-up message within {BOOT_TIMEOUT:g} s of the NMT resets (on the bus, "
                                 "with that node id and bit rate?)")
        try:
            self._setup()
        except canopen.SdoAbortedError as e:
            raise BusError(f"CANopen configuration refused: {e}") from None
        except canopen.SdoCommunicationError as e:
            raise BusError(f"CANopen configuration: no SDO answer: {e}") from None
        self.co.route()
        now = time.monotonic()
        self._started_at = now
        for name, node in self.nodes.items():
            node.nmt.send_command(0x01)       # start (the library then expects OPERATIONAL)
            self._heard[name] = (now, 5)      # supervision from the start on
            node.nmt.add_heartbeat_callback(
                lambda state, n=name: self._heard.__setitem__(n, (time.monotonic(), state)))

    def _setup(self) -> None:
        for name, node in self.nodes.items():
            dt = node.sdo[0x1000].raw
            if P.device_profile(dt) != _PROFILES[name]:
                raise BusError(f"CANopen: the {P.DEVICES[name].noun} (node {node.id}) has device type 0x{dt:08X}, not a CiA "
                               f"{_PROFILES[name]:d} device")
            self.boot_report[name] = {"node_id": node.id, "device_type": f"0x{dt:08X}"}
            node.sdo[0x1017].raw = HEARTBEAT_MS
            if node.sdo[0x1005].raw & 0x7FF != self.settings.sync_cob_id:
                node.sdo[0x1005].raw = self.settings.sync_cob_id
            if 0x1006 in node.object_dictionary:
                node.sdo[0x1006].raw = 0 if self.lockstep else int(round(self.period * 1e6))
        enc = self.nodes[P.ENCODER]
        enc.tpdo.read()
        m = enc.tpdo[1]
        m.clear()
        for obj in (P.POSITION, P.SPEED, P.AREA_STATE):
            if m.add_variable(obj.index, obj.sub) is None:
                raise BusError(f"CANopen: the encoder's EDS has no 0x{obj.index:04X}:{obj.sub}")
        self._enc_vars = list(m.map)
        if self.lockstep and P.SYNC_ECHO.index in enc.object_dictionary:
            # the counter of the SYNC answered: an answer that comes after a resend is not the next one's
            self._echo = m.add_variable(P.SYNC_ECHO.index)
        m.trans_type, m.enabled = 1, True
        enc.tpdo.save()
        self._steps = (enc.sdo[P.STEPS.index][P.STEPS.sub].raw * 1e-9, enc.sdo[0x6005][2].raw * 1e-6)
        m.add_callback(self._answer)
        vt = self.nodes[P.VALVES]
        if P.TOPOLOGY.index in vt.object_dictionary:
            topo = vt.sdo[P.TOPOLOGY.index].raw
            if topo != self.valve_type:
                raise BusError(f"CANopen: the valve terminal drives valve type {topo}, this controller {self.valve_type}"
                               " (--valve)")
        vt.rpdo.read()
        r = vt.rpdo[1]
        r.clear()
        subs = (1, 2) if P.fitted_outputs(self.valve_type) > 0xFF else (1,)
        for sub in subs:
            r.add_variable(P.OUTPUTS.index, sub)
        r.trans_type, r.enabled = 255, True
        vt.rpdo.save()
        self._rpdo_cob, self._rpdo_len = r.cob_id, len(subs)
        pr = self.nodes[P.PRESSURE]
        pr.tpdo.read()
        pr.tpdo[1].trans_type = PRESSURE_EVERY
        pr.tpdo.save()

    def seq_interval(self, period: float) -> float | None:
        """The encoder answers every SYNC, one a scan: in realtime the alive counter counts scan
        periods by the SYNCs' send times (:meth:`_sync_sent`: a scan late by two periods is three
        counts, so the acceleration over it is not taken as if it were one); lockstep, as on
        the DBC profile, one scan between two answers (None)."""
        return None if self.lockstep else period

    def _sync_sent(self, now: float) -> None:
        """Realtime: the tick of a SYNC sent at ``now``, in periods since the first, rounded and
        at least one more than the last."""
        if self._sync_t0 is None:
            self._sync_t0 = now
        self._sync_tick = max(self._sync_tick + 1, int(round((now - self._sync_t0) / self.period)))

    def _answer(self, m) -> None:
        with self._cond:
            self._answer_tick = self._sync_tick
            self._answers += 1
            self._echoed = self._echo.raw if self._echo is not None else None
            self._cond.notify_all()

    def _answered(self) -> bool:
        """An answer to the SYNC last sent has come (with the echo: the one that carries its counter)."""
        if self._answers <= self._sent_n:
            return False
        return self._echo is None or self._echoed == self._want

    # -- the process image -------------------------------------------------------------------
    def read_inputs(self) -> InputImage:
        if not self.ready:
            self.configure()
        if self.polling:
            self.net.drain()
        m = self.nodes[P.ENCODER].tpdo[1]
        if m.timestamp is None or self._enc_vars is None:
            return InputImage()
        pos, speed, area = (v.raw for v in self._enc_vars)
        return InputImage(position=pos * self._steps[0], velocity=speed * self._steps[1],
                          end_retracted=bool(area & P.AREA_RETRACTED), end_extended=bool(area & P.AREA_EXTENDED),
                          kinematics_age=time.monotonic() - m.timestamp,
                          seq=wrap("PlantKinematics", "Seq", self._answers if self.lockstep else self._answer_tick),
                          valid=True)

    def write_outputs(self, out, state, counter: int) -> None:
        if not self.ready:
            return
        if self.image_frame:
            super().write_outputs(out, state, counter)
        word = outputs_of_signals(valve_signals(out, self.valve_type), self.valve_type)
        data = bytes(P.output_bytes(word)[:self._rpdo_len])
        sync = bytes([(counter + 1) % SYNC_COUNTER_MAX + 1]) if self.lockstep else b""
        self._last = (data, sync)
        self._send(out.edge if not self.lockstep else 0.0)

    def _send(self, edge: float = 0.0) -> None:
        """The scan's RPDO1, then its SYNC.  With an edge (realtime, compensating) the SYNC goes at
        once and the RPDO ``edge`` seconds later: a CiA 401 terminal switches when its RPDO
        arrives, so the edge's instant is when the RPDO is sent (a later scan's output takes its
        place if it is still waiting)."""
        data, sync = self._last
        t = self._timer
        if t is not None:
            t.cancel()
            self._timer = None
        if edge > 0.0:
            self._timer = threading.Timer(edge, self.co.send_message, (self._rpdo_cob, data))
            self._timer.daemon = True
            self._timer.start()
        else:
            self.co.send_message(self._rpdo_cob, data)
        with self._cond:
            self._sent_n = self._answers
            self._want = sync[0] if sync else None
        self._sent_at = time.monotonic()
        if not self.lockstep:
            self._sync_sent(self._sent_at)
        self.co.send_message(self.co.sync.cob_id, sync)

    def resend(self) -> None:
        if self._last is not None and self._last[0] is not None:
            if self.image_frame:
                super().resend()
            self._send()
        elif self._last is not None:
            with self._cond:
                self._sent_n = self._answers
            self.co.send_message(self.co.sync.cob_id, self._last[1])   # the first SYNC again

    def wait_inputs(self, k: int, timeout: float) -> bool:
        if not self.ready:
            self.configure()
        if self._last is None:                # before the first scan: the instant the plant stands at
            with self._cond:
                self._sent_n = self._answers
                self._want = 1
            self._last = (None, b"\x01")
            self.co.send_message(self.co.sync.cob_id, b"\x01")
        end = time.monotonic() + timeout
        while True:
            with self._cond:
                if self._answered():
                    return True
                left = end - time.monotonic()
                if left <= 0:
                    return False
                if self.net._threaded:
                    self._cond.wait(left)
                    continue
            self.net.poll(left)

    def housekeeping(self, engine) -> None:
        super().housekeeping(engine)
        if not self.ready:
            return
        now = time.monotonic()
        for name, node in self.nodes.items():
            log_ = node.emcy.log                   # the library keeps every EMCY: the last EMCY_KEPT, counted
            if len(log_) > 2 * EMCY_KEPT:
                self.emcy_dropped[name] += len(log_) - EMCY_KEPT
                del log_[:-EMCY_KEPT]
            ts, state = self._heard[name]
            late = now - ts > HEARTBEAT_TIMEOUT
            # a heartbeat sent before the device took the start command may come after it
            left = state != 5 and ts - self._started_at > START_GRACE
            if late or left:
                self.lost[name] += 1
                if engine.state != State.FAULT:
                    log.warning("CANopen: the %s (node %d) is lost (%s)", P.DEVICES[name].noun, node.id,
                                "no heartbeat" if late else f"NMT state {state}")
                    engine.event(Event.FAULT, FaultCode.DEVICE_LOST)

    def report(self) -> dict:
        return {"profile": "canopen", "devices": self.boot_report, "lost": dict(self.lost),
                "emcy": {name: [f"0x{e.code:04X}" for e in node.emcy.log[-EMCY_KEPT:]]
                         for name, node in self.nodes.items()},
                "emcy_count": {name: self.emcy_dropped[name] + len(node.emcy.log) for name, node in self.nodes.items()},
                "errors": dict(self.co.errors)}


def settings_from_args(args) -> MasterSettings:
    """--node-id and --eds, checked before anything opens (--compensate in realtime only: the
    edge is when the RPDO is sent; in lockstep the plant applies it at its SYNC)."""
    import os
    from dbc.canopen import parse_node_ids
    if args.compensate and args.clock == "lockstep":
        raise ParameterError("--compensate with --profile canopen runs on the realtime clock: a CiA 401 valve terminal "
                             "switches when its RPDO arrives, so the controller sends it at the edge's instant; in "
                             "lockstep the plant applies every RPDO at its SYNC (docs/canopen.md)")
    eds = {}
    for item in args.eds or ():
        name, sep, path = str(item).partition("=")
        name = name.strip().lower()
        if not sep or name not in P.DEVICES:
            raise ParameterError(f"--eds expects DEVICE=FILE with DEVICE one of {', '.join(P.DEVICES)}, got {item!r}")
        if not os.path.isfile(path):
            raise ParameterError(f"--eds {name}: no such file {path!r}")
        try:
            canopen.import_od(path)
        except Exception as e:
            raise ParameterError(f"--eds {name}: {path} is no EDS canopen can read: {e}") from None
        eds[name] = path
    try:
        sync = P.SYNC_COB_ID if args.sync_cob_id is None else int(str(args.sync_cob_id), 0)
    except ValueError:
        sync = -1
    if not 1 <= sync <= 0x7FF:
        raise ParameterError(f"--sync-cob-id must be a CAN id 0x001..0x7FF, got {args.sync_cob_id!r}")
    settings = MasterSettings(parse_node_ids(args.node_id), eds, image_frame=args.image_frame, sync_cob_id=sync)
    check_sync_cob_id(settings, f"--sync-cob-id 0x{sync:03X}")
    return settings


def check_sync_cob_id(settings: MasterSettings, what: str) -> None:
    """The SYNC's COB-ID is none that CiA 301 7.3.5 restricts, none of a configured device's
    frames (SDO, heartbeat, EMCY, PDOs: a device would count its own RPDO as a SYNC), and not
    ValveCommand's with --image-frame (the contract's other frames this controller sends,
    ControllerStatus and ControllerLearning, are in 0x101..0x180); ParameterError naming the clash."""
    from dbc.contract import message
    sync = settings.sync_cob_id
    if P.restricted_cob_id(sync):
        lo, hi = next(r for r in P.RESTRICTED_COB_IDS if r[0] <= sync <= r[1])
        raise ParameterError(f"{what} is in a range CiA 301 7.3.5 restricts (0x{lo:03X}..0x{hi:03X}): "
                             "choose another, e.g. 0x080 or 0x200")
    for name in P.DEVICES:
        nid = settings.node_ids[name]
        od = canopen.import_od(settings.eds_of(name), nid)
        used = P.device_cob_ids(od, nid)
        if sync in used:
            raise ParameterError(f"{what} is the {used[sync]} COB-ID of the {P.DEVICES[name].noun} (node {nid}): "
                                 "it would take that frame for a SYNC")
    if settings.image_frame and message("ValveCommand").frame_id == sync:
        raise ParameterError(f"{what} is the id of ValveCommand (dbc/pneumohil.dbc), which --image-frame sends")
