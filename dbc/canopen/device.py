"""A CANopen slave device: canopen's ``LocalNode`` and what it leaves out, in one place.

canopen 2.4 gives a ``LocalNode`` an object dictionary from an EDS, an SDO server and PDO maps,
but (its issues #561, #328; PR #524 unmerged; #558) it neither starts TPDOs on OPERATIONAL nor
gates PDOs by the NMT state, its TPDO data is not linked to the object dictionary, a reset
command leaves it in INITIALISING without a boot-up message, its RPDOs are not written into the
dictionary, and its SDO server writes any value of the right length.  :class:`Device` adds
exactly that and no second stack:

* the NMT slave states as a transition table (``TRANSITIONS``): boot-up message and
  PRE-OPERATIONAL after power-up and either reset, PDOs only in OPERATIONAL, SDO not in STOPPED,
  a command to another node (or of the wrong length) ignored and counted;
* the heartbeat producer (0x1017), sent from :meth:`Device.tick`, no python-can thread;
* TPDOs built from the dictionary at the instant they go out: on SYNC (transmission type
  1..240, every n-th SYNC) or by their event timer (254, 255);
* RPDOs of the right length written into the dictionary through the same checks an SDO write
  gets; synchronous ones (0..240) at the next SYNC, the others at once; a PDO of the wrong length
  counted, ignored and answered with EMCY 0x8210;
* SDO writes checked against the EDS's limits (abort 0x06090030), PDO mappings against the
  dictionary (0x06020000 absent, 0x06040041 not mappable, 0x06040042 longer than 8 bytes),
  reserved transmission types refused (0x06090030); read-only objects and absent ones get the
  library's own aborts (0x06010002, 0x06020000);
* SYNC supervision by 0x1006 (EMCY 0x8100 when a SYNC is 1.5 periods late) and EMCY with the
  error register 0x1001 kept.

:class:`DeviceNetwork` is the canopen ``Network`` these devices sit on: frames come in through
:meth:`DeviceNetwork.feed` from our own receive path (``dbc.bus.recv_frame``: a malformed
datagram is counted and dropped), and nothing a frame carries raises out of it.
"""
from __future__ import annotations

import logging
import math
import struct
from collections import Counter
from enum import IntEnum

import can
import canopen
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from ..bus import frame_fault
from ..errors import ParameterError
from .profile import EMCY, ERROR_REGISTER

__all__ = ["NmtState", "NmtCommand", "TRANSITIONS", "Device", "DeviceNetwork", "SdoAbortedError"]

log = logging.getLogger(__name__)


class NmtState(IntEnum):
    """CiA 301 NMT states, by the code a heartbeat carries."""
    INITIALISING = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


_S, _C = NmtState, NmtCommand
#: (state, command) -> the state it leads to; a reset passes through INITIALISING (boot-up) to
#: PRE-OPERATIONAL by itself
TRANSITIONS = {
    **{(s, _C.START): _S.OPERATIONAL for s in (_S.PRE_OPERATIONAL, _S.STOPPED, _S.OPERATIONAL)},
    **{(s, _C.STOP): _S.STOPPED for s in (_S.PRE_OPERATIONAL, _S.STOPPED, _S.OPERATIONAL)},
    **{(s, _C.ENTER_PRE_OPERATIONAL): _S.PRE_OPERATIONAL for s in (_S.PRE_OPERATIONAL, _S.STOPPED, _S.OPERATIONAL)},
    **{(s, _C.RESET_NODE): _S.INITIALISING for s in (_S.PRE_OPERATIONAL, _S.STOPPED, _S.OPERATIONAL)},
    **{(s, _C.RESET_COMMUNICATION): _S.INITIALISING for s in (_S.PRE_OPERATIONAL, _S.STOPPED, _S.OPERATIONAL)},
}

ABORT_RANGE = 0x06090030
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_ABSENT = 0x06020000
#: the communication and mapping parameters of the PDOs
_PDO_PARAMS = range(0x1400, 0x1C00)


class DeviceNetwork(canopen.Network):
    """canopen's Network for devices fed by our receive path: :meth:`feed` takes a frame, and
    no callback's exception leaves it (counted in :attr:`counts`, reason in :attr:`reasons`)."""

    MAX_REASONS = 32

    def __init__(self, bus: can.BusABC | None):
        super().__init__(bus)
        self.counts = Counter()
        self.reasons = Counter()
        self.sent = Counter()

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.sent[can_id] += 1
        if self.bus is None:
            return
        msg = can.Message(is_extended_id=False, arbitration_id=can_id, data=bytes(data), is_remote_frame=remote)
        with self.send_lock:
            self.bus.send(msg)

    def send_periodic(self, *args, **kwargs):
        raise RuntimeError("a Device sends its periodic frames from tick(), not from a python-can thread")

    def count(self, what: str, why: str | None = None) -> None:
        self.counts[what] += 1
        if why is not None:
            r = self.reasons
            r[why if why in r or len(r) < self.MAX_REASONS else "other"] += 1

    def feed(self, frame: can.Message, now: float) -> None:
        """One received frame to the devices' callbacks."""
        why = frame_fault(frame)
        if why is not None:
            self.count("malformed", why)
            return
        if frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id:
            self.count("ignored")
            return
        fid = frame.arbitration_id
        if fid not in self.subscribers:
            self.count("unknown")
            return
        self.counts["received"] += 1
        try:
            self.notify(fid, bytes(frame.data), now)
        except Exception as e:  # a device's bug must not end the receive loop: counted, logged
            self.count("refused", f"0x{fid:03X}: {type(e).__name__}: {e}"[:96])
            log.exception("frame 0x%03X", fid)


class Device:
    """One CANopen slave on a :class:`DeviceNetwork`, built only from its EDS file.

    ``defaults`` {(index, sub): value} replaces the EDS's default values (checked against the
    dictionary: the object exists, the value is within its limits).  The owner reads and
    writes process values with :meth:`get` and :meth:`set` (the dictionary that the SDO server
    and the PDOs use), hooks ``on_write(index, sub, value)`` to refuse a write (raise
    SdoAbortedError or ParameterError) and ``on_rpdo(now)`` to act on outputs received, and calls
    :meth:`tick` often (heartbeat, event-timer TPDOs, SYNC supervision) and :meth:`sync` for each
    SYNC (or lets the device subscribe to SYNC itself, ``own_sync=True``).
    """

    def __init__(self, network: DeviceNetwork, node_id: int, eds: str, defaults: dict | None = None,
                 name: str = "", own_sync: bool = True):
        if not 1 <= int(node_id) <= 127:
            raise ParameterError(f"node id of {name or eds} must be 1..127, got {node_id!r}")
        self.name = name or eds
        od = canopen.import_od(eds, int(node_id))
        for (index, sub), value in (defaults or {}).items():
            var = _find(od, index, sub)
            if var is None:
                raise ParameterError(f"{self.name}: object 0x{index:04X}:{sub} is not in its EDS ({eds})")
            _check_range(var, value, f"{self.name}: 0x{index:04X}:{sub}")
            var.default = value
        self.od = od
        self.id = int(node_id)
        self.network = network
        self.node = canopen.LocalNode(self.id, od)
        # the heartbeat is ours (tick): the library would start a python-can thread on a write of 0x1017
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._check_write)
        self.on_write: list = []          #: fn(index, sub, value) -> None; raise to refuse
        self.on_rpdo: list = []           #: fn(now) after an RPDO was written into the dictionary
        self.on_state: list = []          #: fn(new NmtState)
        network.add_node(self.node)
        network.unsubscribe(0, self.node.nmt.on_command)
        network.subscribe(0, self._on_nmt)
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        self._own_sync = own_sync
        self._sync_cob = None
        self.stats = Counter()
        self.state = NmtState.INITIALISING
        self._pdo_dirty = True
        self._tpdos: list = []            #: [PdoMap] enabled
        self._rpdo_subs: dict = {}        #: cob id -> (map, handler)
        self._pending: dict = {}          #: cob id -> data of a synchronous RPDO, for the next SYNC
        self._sync_count = 0
        self._last_sync = None
        self._next_hb = 0.0
        self._next_event: dict = {}
        self._faults: set = set()         #: EMCY codes active now (sent once at their onset)
        self._cache: dict = {}            #: (index, sub) -> value, of what the scan reads every period
        self._setters: dict = {}          #: (index, sub) -> (index, sub, struct) of set()
        self.emcy_sent: list = []         #: (code, register) in order

    # -- dictionary access -------------------------------------------------------------------
    def var(self, index: int, sub: int = 0):
        v = _find(self.od, index, sub)
        if v is None:
            raise KeyError(f"{self.name}: 0x{index:04X}:{sub} is not in the dictionary")
        return v

    def get(self, index: int, sub: int = 0):
        """A value of the dictionary, as the SDO server would upload it."""
        var = self.var(index, sub)
        return var.decode_raw(self.node.get_data(index, sub))

    def cached(self, index: int, sub: int = 0):
        """:meth:`get`, kept until the object is written or the device boots (what every tick and
        SYNC reads: heartbeat time, SYNC id, communication cycle, measuring steps)."""
        key = (index, sub)
        try:
            return self._cache[key]
        except KeyError:
            v = self._cache[key] = self.get(index, sub)
            return v

    def set(self, index: int, sub: int, value) -> None:
        """The device's own value (a measurement): stored without the checks of a write."""
        key = (index, sub)
        st = self._setters.get(key)
        if st is None:
            var = self.var(index, sub)
            if var.data_type not in cod.NUMBER_TYPES or var.data_type in cod.FLOAT_TYPES:
                self.node.data_store.setdefault(index, {})[sub] = var.encode_raw(value)
                return
            st = self._setters[key] = var.STRUCT_TYPES[var.data_type]
        self.node.data_store.setdefault(index, {})[sub] = st.pack(value)

    def store(self, index: int, sub: int, value) -> None:
        """:meth:`set` for a parameter (one the device derives from another write): the caches
        and, for a PDO parameter, the PDO maps follow it."""
        self.set(index, sub, value)
        self._cache.pop((index, sub), None)
        if index in _PDO_PARAMS:
            self._pdo_dirty = True

    # -- NMT ---------------------------------------------------------------------------------
    def boot(self, now: float = 0.0) -> None:
        """Power-up (or a reset): the dictionary's communication part to its defaults, boot-up
        message, PRE-OPERATIONAL."""
        self._enter(NmtState.INITIALISING)
        for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[index]
        self._pdo_dirty = True
        self._pending.clear()
        self._faults.clear()
        self._cache.clear()
        self.set(0x1001, 0, 0)
        self._subscribe_sync()
        self.network.send_message(0x700 + self.id, b"\x00")
        self._enter(NmtState.PRE_OPERATIONAL)
        self._next_hb = now

    def _enter(self, state: NmtState) -> None:
        old, self.state = self.state, state
        self.node.nmt._state = int(state)          # the library's own view of the state
        if state == NmtState.OPERATIONAL and old != state:
            self._load_pdos()
            self._sync_count = 0
            self._last_sync = None
            self._next_event = {}
        if old != NmtState.OPERATIONAL or state != NmtState.OPERATIONAL:
            self._pending.clear()
        if old != state:
            for fn in self.on_state:
                fn(state)

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) != 2:
            self.stats["nmt_malformed"] += 1
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            self.stats["nmt_other_node"] += 1
            return
        try:
            new = TRANSITIONS[self.state, NmtCommand(cmd)]
        except (KeyError, ValueError):
            self.stats["nmt_unknown"] += 1
            return
        self.stats["nmt_commands"] += 1
        if cmd == NmtCommand.RESET_NODE:
            self.node.data_store.clear()               # the application part too
            self.boot(timestamp)
        elif cmd == NmtCommand.RESET_COMMUNICATION:
            self.boot(timestamp)
        else:
            self._enter(new)

    # -- SDO ---------------------------------------------------------------------------------
    def _on_sdo(self, can_id, data, timestamp) -> None:
        if len(data) != 8:
            self.stats["sdo_malformed"] += 1     # CiA 301: an SDO request has 8 bytes
            return
        if self.state in (NmtState.STOPPED, NmtState.INITIALISING):
            self.stats["sdo_not_allowed"] += 1
            return
        self.stats["sdo_requests"] += 1
        sdo = self.node.sdo
        if sdo._index is None:
            sdo._index, sdo._subindex = 0, 0         # the library's abort packs them
        sdo.on_request(can_id, data, timestamp)

    def _check_write(self, index, subindex, od, data, **_) -> None:
        """Every write (SDO download, RPDO): limits, PDO rules, then the owner's hooks."""
        if od.data_type in cod.NUMBER_TYPES:
            value = od.decode_raw(data)
            _check_range(od, value, None)
        else:
            value = bytes(data)
        if index in _PDO_PARAMS:
            self._check_pdo_param(index, subindex, value)
            self._pdo_dirty = True
        if index == 0x1005:
            self._sync_cob = None
        for fn in self.on_write:
            fn(index, subindex, value)
        self._cache.pop((index, subindex), None)   # (stored next by the library)

    def _check_pdo_param(self, index: int, sub: int, value) -> None:
        mapping = (0x1600 <= index < 0x1800) or (0x1A00 <= index < 0x1C00)
        if not mapping:
            if sub == 2 and 241 <= value <= 251:
                raise SdoAbortedError(ABORT_RANGE)     # reserved transmission types
            return
        if sub == 0:
            total = 0
            for k in range(1, value + 1):
                total += self._mapped_length(self._mapping_entry(index, k))
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        self._mapped_length(value)

    def _mapping_entry(self, index: int, sub: int) -> int:
        try:
            return int(self.get(index, sub))
        except (KeyError, SdoAbortedError):
            raise SdoAbortedError(ABORT_PDO_LENGTH) from None

    def _mapped_length(self, entry: int) -> int:
        """The length [bit] of a mapping entry (0 for an empty one); aborts for an absent or a
        not mappable object, or a length other than the object's."""
        if entry == 0:
            return 0
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = _find(self.od, index, sub)
        if var is None:
            raise SdoAbortedError(ABORT_ABSENT)
        if not var.pdo_mappable:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if bits != len(var):
            raise SdoAbortedError(ABORT_PDO_LENGTH)
        return bits

    # -- PDOs --------------------------------------------------------------------------------
    def _load_pdos(self) -> None:
        """The PDO maps as the dictionary holds them now (canopen reads them through our SDO
        server), subscribed with our handlers instead of the library's."""
        net = self.network
        for cob, (m, fn) in self._rpdo_subs.items():
            net.unsubscribe(cob, fn)
        self._rpdo_subs = {}
        for maps, tx in ((self.node.tpdo, True), (self.node.rpdo, False)):
            for m in maps.map.values():
                m.read()
                if m.enabled and m.cob_id in net.subscribers and m.on_message in net.subscribers[m.cob_id]:
                    net.unsubscribe(m.cob_id, m.on_message)
        self._tpdos = [m for m in self.node.tpdo.map.values() if m.enabled and m.map]
        for m in self.node.rpdo.map.values():
            if m.enabled and m.map:
                fn = (lambda mm: lambda can_id, data, ts: self._on_rpdo(mm, data, ts))(m)
                self._rpdo_subs[m.cob_id] = (m, fn)
                net.subscribe(m.cob_id, fn)
        self._pdo_dirty = False

    def _on_rpdo(self, m, data, timestamp) -> None:
        if self.state != NmtState.OPERATIONAL:
            self.stats["pdo_not_operational"] += 1
            return
        want = int(math.ceil(m.length / 8))
        if len(data) != want:
            self.stats["pdo_wrong_length"] += 1
            self.emcy("pdo_length" if len(data) < want else "pdo_too_long", "communication", once=False)
            return
        if m.trans_type is not None and m.trans_type <= 240:
            self._pending[m.cob_id] = bytes(data)       # acts at the next SYNC
            return
        self._write_rpdo(m, data, timestamp)

    def _write_rpdo(self, m, data, now) -> None:
        m.data = bytearray(data)
        try:
            for var in m.map:
                self.node.set_data(var.index, var.subindex, var.get_data())
        except (SdoAbortedError, ParameterError) as e:
            self.stats["pdo_refused"] += 1
            log.info("%s: RPDO 0x%03X refused: %s", self.name, m.cob_id, e)
            return
        self.stats["rpdo"] += 1
        for fn in self.on_rpdo:
            fn(now)

    def transmit(self, m) -> None:
        """A TPDO now, from the dictionary (the link the library does not make, #558)."""
        get = self.node.get_data
        if all(v.offset % 8 == 0 and v.length == len(v.od) for v in m.map):   # whole bytes: as they are
            data = b"".join(get(v.index, v.subindex) for v in m.map)
        else:
            for var in m.map:
                var.set_data(get(var.index, var.subindex))
            data = bytes(m.data)
        self.network.send_message(m.cob_id, data)
        self.stats["tpdo"] += 1

    # -- SYNC --------------------------------------------------------------------------------
    def sync_cob(self) -> int:
        return int(self.cached(0x1005)) & 0x7FF

    def _subscribe_sync(self) -> None:
        if not self._own_sync:
            return
        cob = self.sync_cob()
        if self._sync_cob is not None:
            self.network.unsubscribe(self._sync_cob, self._on_sync_frame)
        self.network.subscribe(cob, self._on_sync_frame)
        self._sync_cob = cob

    def _on_sync_frame(self, can_id, data, timestamp) -> None:
        if self.sync_in(data, timestamp):
            self.sync_out()

    def sync_in(self, data: bytes, now: float) -> bool:
        """A SYNC arrived: synchronous RPDOs act; True where its TPDOs are due (OPERATIONAL)."""
        if len(data) > 1:
            self.stats["sync_malformed"] += 1
            self.emcy("sync_length", "communication", once=False)
            return False
        if self.state != NmtState.OPERATIONAL:
            return False
        if self._pdo_dirty:
            self._load_pdos()
        self._sync_count += 1
        self._last_sync = now
        self.clear_fault("sync_lost")
        pending, self._pending = self._pending, {}
        for cob, d in pending.items():
            entry = self._rpdo_subs.get(cob)
            if entry is not None:
                self._write_rpdo(entry[0], d, now)
        return True

    def sync_out(self) -> None:
        """The TPDOs due at this SYNC (transmission type n: every n-th)."""
        for m in self._tpdos:
            tt = m.trans_type
            if tt is not None and 1 <= tt <= 240 and self._sync_count % tt == 0:
                self.transmit(m)

    # -- time --------------------------------------------------------------------------------
    def tick(self, now: float, pdo_time: float | None = None) -> None:
        """Heartbeat and SYNC supervision at wall-clock ``now`` [s]; event-timer TPDOs at
        ``pdo_time`` (default ``now``; lockstep gives the simulated time)."""
        if self.state == NmtState.INITIALISING:
            return
        hb = int(self.cached(0x1017))
        if hb and now >= self._next_hb:
            self.network.send_message(0x700 + self.id, bytes([int(self.state)]))
            nxt = self._next_hb + hb * 1e-3
            self._next_hb = nxt if nxt > now else now + hb * 1e-3     # behind (a stall): from now on
            self.stats["heartbeats"] += 1
        if self.state != NmtState.OPERATIONAL:
            return
        if self._pdo_dirty:
            self._load_pdos()
        cycle = int(self.cached(0x1006)) * 1e-6
        if cycle and self._last_sync is not None and now - self._last_sync > 1.5 * cycle:
            self.emcy("sync_lost", "communication")
        t = now if pdo_time is None else pdo_time
        for m in self._tpdos:
            if m.trans_type not in (254, 255) or not m.event_timer:
                continue
            due = self._next_event.get(m.cob_id)
            if due is None or t + 1e-9 >= due:
                self.transmit(m)
                step = m.event_timer * 1e-3
                self._next_event[m.cob_id] = t + step if due is None or due + step <= t else due + step

    # -- EMCY --------------------------------------------------------------------------------
    def emcy(self, what: str, register: str = "manufacturer", data: bytes = b"", once: bool = True) -> None:
        """An EMCY (profile.EMCY[what]), once at its onset (``once``) or every time."""
        code = EMCY[what]
        if once and code in self._faults:
            return
        self._faults.add(code)
        reg = int(self.get(0x1001)) | ERROR_REGISTER["generic"] | ERROR_REGISTER[register]
        self.set(0x1001, 0, reg)
        cob = int(self.get(0x1014))
        if not cob & 0x80000000 and self.state != NmtState.STOPPED:
            self.network.send_message(cob & 0x7FF, struct.pack("<HB5s", code, reg, bytes(data)[:5]))
        self.emcy_sent.append((code, reg))
        self.stats["emcy"] += 1

    def clear_fault(self, what: str) -> None:
        code = EMCY[what]
        if code not in self._faults:
            return
        self._faults.discard(code)
        if not self._faults:
            self.set(0x1001, 0, 0)
            cob = int(self.get(0x1014))
            if not cob & 0x80000000:
                self.network.send_message(cob & 0x7FF, struct.pack("<HB5s", 0, 0, b""))
            self.emcy_sent.append((0, 0))


def _find(od, index: int, sub: int):
    """The variable at (index, sub) of a dictionary, or None."""
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, cod.ODVariable):
        return obj if sub == 0 else None
    return obj[sub] if sub in obj else None


def _check_range(var, value, where: str | None) -> None:
    """``value`` within the variable's limits (its type's range, the EDS's LowLimit/HighLimit):
    SdoAbortedError 0x06090030 for a write (``where`` None), ParameterError naming ``where``."""
    if var.data_type not in cod.NUMBER_TYPES:
        return
    bits = len(var)
    signed = var.data_type in cod.SIGNED_TYPES
    lo_t, hi_t = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    lo = var.min if var.min is not None else lo_t
    hi = var.max if var.max is not None else hi_t
    if var.data_type in cod.FLOAT_TYPES:
        lo, hi = (var.min if var.min is not None else -math.inf), (var.max if var.max is not None else math.inf)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and lo <= value <= hi
    if ok:
        return
    if where is None:
        raise SdoAbortedError(ABORT_RANGE)
    raise ParameterError(f"{where} must be within {lo}..{hi}, got {value!r}")
