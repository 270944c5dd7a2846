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
* PDO rules of CiA 301: a mapping written only while its PDO is not valid (abort 0x08000022)
  and its entries only while sub-index 0 is 0 (0x06040043), no empty entry within the count; a
  PDO's or the EMCY's COB-ID not changed while valid (0x06090030); no COB-ID (PDO, EMCY, SYNC) in
  a range CiA 301 7.3.5 restricts or taken by another of the device's frames (0x06090030); the
  EDS defaults a user gives (:func:`check_defaults`) checked by the same rules;
* SYNC supervision by 0x1006 (EMCY 0x8100 when no SYNC came for SYNC_LOSS_PERIODS cycles, at
  least SYNC_LOSS_MIN) and EMCY with the error register 0x1001 kept (the last EMCY_KEPT);
* the EMCY inhibit time 0x1015 (CiA 301: UNSIGNED16 in multiples of 100 us, 0 no inhibit, the
  EDS's default): no EMCY frame goes out sooner than that after the one before it.  CiA 301
  defines the minimum interval and leaves open what becomes of an EMCY raised within it; here
  it waits in a queue of EMCY_QUEUE (in order: an error and its reset are never swapped), as
  CANopenNode's and Lely's EMCY producers queue them, and goes out when the time has passed
  (:meth:`Device.tick`); one that finds the queue full is never sent and counted in
  ``stats["emcy_suppressed"]``, as are those queued when the device stops, resets or its EMCY
  is made not valid; none is raised in STOPPED (an error's reset neither, which was sent).  A
  write of 0x1015 is taken in PRE-OPERATIONAL and OPERATIONAL whether the EMCY is valid or not
  (the device manuals that quote CiA 301's "not while valid" for 0x1014 state no such condition
  for 0x1015, and CANopenNode and Lely take it at any time); it counts from the last EMCY sent.

:class:`DeviceNetwork` is the canopen ``Network`` these devices sit on: frames come in through
:meth:`DeviceNetwork.feed` from our own receive path (``dbc.bus.recv_frame``: a malformed
datagram is counted and dropped), and nothing a frame carries raises out of it.
"""
from __future__ import annotations

import logging
import math
import struct
from collections import Counter, deque
from enum import IntEnum

import can
import canopen
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from ..bus import frame_fault
from ..errors import ParameterError
from . import profile as P
from .profile import EMCY, ERROR_REGISTER

__all__ = ["NmtState", "NmtCommand", "TRANSITIONS", "Device", "DeviceNetwork", "SdoAbortedError", "check_defaults",
           "SYNC_LOSS_PERIODS", "SYNC_LOSS_MIN", "EMCY_KEPT", "EMCY_QUEUE"]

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
ABORT_NO_SUB = 0x06090011                #: sub-index does not exist
ABORT_INCOMPATIBLE = 0x06040043          #: general parameter incompatibility
ABORT_STATE = 0x08000022                 #: not now: the present device state
#: the communication and mapping parameters of the PDOs
_PDO_PARAMS = range(0x1400, 0x1C00)
_VALID_OFF = 0x80000000                  #: bit 31 of a PDO's or the EMCY's COB-ID: not valid
_COB_BITS = 0x3FFFFFFF                   #: bits 0..29, which CiA 301 keeps while the object is valid

#: SYNC supervision (0x1006): lost after this many communication cycles without a SYNC and at
#: least SYNC_LOSS_MIN [s] (CiA 301 leaves the criterion to the device; 1.5 cycles fired on
#: the ordinary jitter of a loaded host: hundreds of EMCY pairs a bench)
SYNC_LOSS_PERIODS = 5
SYNC_LOSS_MIN = 0.05
#: the EMCYs a device keeps (the last ones; ``stats["emcy"]`` counts them all)
EMCY_KEPT = 32
#: the EMCYs that may wait for the inhibit time (0x1015) to pass; more are suppressed (counted)
EMCY_QUEUE = 16


def _is_comm(index: int) -> bool:
    return 0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00


def _is_mapping(index: int) -> bool:
    return 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00


ABORT_COMMAND = 0x05040001               #: command specifier not valid (a segment of no transfer)
#: an SDO segment's command specifier -> the transfer it continues
_SEGMENT_OF = {0x00: "download", 0x60: "upload"}

_TYPE_NAMES = {getattr(cod, n): n for n in ("VISIBLE_STRING", "OCTET_STRING", "UNICODE_STRING", "DOMAIN", "BOOLEAN")
               if hasattr(cod, n)}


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
        check_defaults(od, int(node_id), defaults or {}, self.name, eds)
        for (index, sub), value in (defaults or {}).items():
            _find(od, index, sub).default = value
        self.od = od
        self.id = int(node_id)
        self.network = network
        self.node = canopen.LocalNode(self.id, od)
        # the heartbeat is ours (tick): the library would start a python-can thread on a write of 0x1017
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._check_write)
        # the library finds a VAR for any sub-index (0x1017:03 was read as the VAR and a write of
        # it stored beside it): a VAR has sub-index 0 only, the rest is 0x06090011 (CiA 301)
        lib_find = self.node._find_object

        def find(index, subindex):
            obj = lib_find(index, subindex)
            if obj.subindex != subindex:
                raise SdoAbortedError(ABORT_NO_SUB)
            return obj
        self.node._find_object = find
        self._lib_abort = self.node.sdo.abort
        self._sdo_transfer = None         #: "download", "upload": the segmented transfer open
        self._aborted = False
        self.node.sdo.abort = self._sdo_abort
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
        #: the last EMCY_KEPT EMCYs raised, (code, register) in order (all of them counted in
        #: stats["emcy"] and stats["emcy_reset"]; those never sent in stats["emcy_suppressed"])
        self.emcy_sent: deque = deque(maxlen=EMCY_KEPT)
        self._emcy_queue: deque = deque()  #: EMCY frames waiting for the inhibit time (0x1015)
        self._emcy_at = -math.inf         #: when the last EMCY frame was sent [s]
        self._now = -math.inf             #: the latest time a frame or a tick brought [s]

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
        self._clock(now)
        self._drop_emcy_queue()
        self._emcy_at = -math.inf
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

    def _clock(self, now) -> None:
        """The device's idea of now: the latest time a frame or a tick brought (never backwards)."""
        if now is not None and now > self._now:
            self._now = now

    def _on_nmt(self, can_id, data, timestamp) -> None:
        self._clock(timestamp)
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
            if new == NmtState.STOPPED:
                self._drop_emcy_queue()                 # no EMCY in STOPPED (CiA 301)

    # -- SDO ---------------------------------------------------------------------------------
    def _on_sdo(self, can_id, data, timestamp) -> None:
        self._clock(timestamp)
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
        cmd = data[0]
        ccs = cmd & 0xE0
        # a segment belongs to the transfer its initiate opened: the library's server assumes one
        # (a segment of none raised AttributeError, answered 0x08000000): abort 0x05040001 else
        want = _SEGMENT_OF.get(ccs)
        if want is not None and self._sdo_transfer != want:
            self.stats["sdo_out_of_sequence"] += 1
            self._sdo_transfer = None
            self._lib_abort(ABORT_COMMAND)
            return
        if want is None:
            self._sdo_transfer = None                # a new request ends any transfer
            sdo._buffer = None
        sdo.on_request(can_id, data, timestamp)
        if self._aborted:
            self._aborted = False
            self._sdo_transfer = None
        elif ccs == 0x20 and not cmd & 0x02:         # initiate download, not expedited: segments follow
            self._sdo_transfer = "download"
        elif ccs in (0x40, 0xA0) and sdo._buffer:    # initiate upload of more than 4 bytes
            self._sdo_transfer = "upload"
        elif (ccs == 0x00 and cmd & 0x01) or (ccs == 0x60 and not sdo._buffer):
            self._sdo_transfer = None                # the last segment

    def _sdo_abort(self, abort_code=0x08000000):
        """The library's SDO abort, with the general error (0x08000000: what its server answers for
        an exception it caught, i.e. a bug of ours or its) counted in stats["sdo_general_error"]."""
        self._aborted = True
        if abort_code == 0x08000000:
            self.stats["sdo_general_error"] += 1
            self.network.count("sdo_general_error", f"{self.name} 0x{self.node.sdo._index or 0:04X}")
        self._lib_abort(abort_code)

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
        if index == 0x1014 and subindex == 0:
            self._check_cob_write(index, 0, value)
        if index == 0x1005:
            self._check_cob_id(int(value) & 0x7FF, (index, 0))
            self._sync_cob = None
        for fn in self.on_write:
            fn(index, subindex, value)
        self._cache.pop((index, subindex), None)   # (stored next by the library)

    def _value(self, index: int, sub: int):
        """An object's value now, None where it is absent or no number."""
        var = _find(self.od, index, sub)
        if var is None or var.data_type not in cod.NUMBER_TYPES:
            return None
        try:
            return int(self.get(index, sub))
        except (KeyError, SdoAbortedError, TypeError, ValueError):
            return None

    def _check_cob_id(self, cob: int, written: tuple) -> None:
        """A COB-ID (11 bits) about to be taken by the object ``written``: not restricted by CiA
        301 7.3.5 and none of this device's other frames (abort 0x06090030)."""
        if P.restricted_cob_id(cob):
            raise SdoAbortedError(ABORT_RANGE)
        used = P.device_cob_ids(self.od, self.id, lambda i, s: None if (i, s) == written else self._value(i, s))
        sync = self._value(0x1005, 0)
        if written != (0x1005, 0) and sync is not None:
            used[sync & 0x7FF] = "SYNC"
        if cob in used:
            raise SdoAbortedError(ABORT_RANGE)

    def _check_cob_write(self, index: int, sub: int, value: int) -> None:
        """A PDO's or the EMCY's COB-ID: bits 0..29 not changed while it stays valid (bit 31 clear;
        a write that makes it not valid may change them, as CANopenNode and canopen's PdoMap.save do),
        a valid one neither restricted nor taken (abort 0x06090030, CiA 301 7.5.2.35/36)."""
        value = int(value)
        cur = self._value(index, sub)
        if cur is not None and not cur & _VALID_OFF and not value & _VALID_OFF and \
                (value & _COB_BITS) != (cur & _COB_BITS):
            raise SdoAbortedError(ABORT_RANGE)
        if not value & _VALID_OFF:
            self._check_cob_id(value & 0x7FF, (index, sub))

    def _check_pdo_param(self, index: int, sub: int, value) -> None:
        if not _is_mapping(index):
            if sub == 1:
                self._check_cob_write(index, 1, value)
            if sub == 2 and 241 <= value <= 251:
                raise SdoAbortedError(ABORT_RANGE)     # reserved transmission types
            return
        # CiA 301 7.5.2.36/38: a mapping changes only while its PDO is not valid, its entries
        # only while sub-index 0 is 0
        cob = self._value(index - 0x200, 1)
        if cob is not None and not cob & _VALID_OFF:
            raise SdoAbortedError(ABORT_STATE)
        if sub == 0:
            total = 0
            for k in range(1, value + 1):
                entry = self._mapping_entry(index, k)
                if entry == 0:
                    raise SdoAbortedError(ABORT_INCOMPATIBLE)   # an empty entry within the count
                total += self._mapped_length(entry)
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        if self._value(index, 0):
            raise SdoAbortedError(ABORT_INCOMPATIBLE)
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
        self._clock(timestamp)
        if self.state != NmtState.OPERATIONAL:
            self.stats["pdo_not_operational"] += 1
            return
        want = int(math.ceil(m.length / 8))
        if len(data) != want:
            self.stats["pdo_wrong_length"] += 1
            self.emcy("pdo_length" if len(data) < want else "pdo_too_long", "communication", once=False)
            return
        # a PDO of the right length again: the length error is over (CANopenNode resets it so)
        self.clear_fault("pdo_length")
        self.clear_fault("pdo_too_long")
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
        self._clock(now)
        if len(data) > 1:
            self.stats["sync_malformed"] += 1
            self.emcy("sync_length", "communication", once=False)
            return False
        self.clear_fault("sync_length")          # a SYNC of the right length again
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
        self._clock(now)
        if self._emcy_queue:
            self._flush_emcy()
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
        if cycle and self._last_sync is not None and \
                now - self._last_sync > max(SYNC_LOSS_PERIODS * cycle, SYNC_LOSS_MIN):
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
        """An EMCY (profile.EMCY[what]), once at its onset (``once``) or every time; on the wire
        no sooner than the inhibit time 0x1015 after the EMCY before it (:meth:`_emit`)."""
        code = EMCY[what]
        if once and code in self._faults:
            return
        self._faults.add(code)
        reg = int(self.get(0x1001)) | ERROR_REGISTER["generic"] | ERROR_REGISTER[register]
        self.set(0x1001, 0, reg)
        if self.state != NmtState.STOPPED:
            self._emit(struct.pack("<HB5s", code, reg, bytes(data)[:5]))
        self.emcy_sent.append((code, reg))
        self.stats["emcy"] += 1

    def clear_fault(self, what: str) -> None:
        """The condition of EMCY ``what`` is over; with none left active the error register is
        cleared and the error reset (EMCY 0x0000) sent.  A repeated event (a PDO or SYNC of the
        wrong length, an output refused) is over at the next good one."""
        code = EMCY[what]
        if code not in self._faults:
            return
        self._faults.discard(code)
        if not self._faults:
            self.set(0x1001, 0, 0)
            if self.state != NmtState.STOPPED:
                self._emit(struct.pack("<HB5s", 0, 0, b""))
            self.emcy_sent.append((0, 0))
            self.stats["emcy_reset"] += 1

    def _emcy_cob(self) -> int | None:
        """The EMCY's COB-ID (0x1014) while it is valid, else None."""
        cob = int(self.get(0x1014))
        return None if cob & _VALID_OFF else cob & 0x7FF

    def emcy_inhibit(self) -> float:
        """The EMCY inhibit time 0x1015 [s] (0 where the dictionary has none)."""
        v = self._value(P.EMCY_INHIBIT.index, P.EMCY_INHIBIT.sub)
        return (v or 0) * 100e-6

    def _emit(self, frame: bytes) -> None:
        """An EMCY frame out now, or queued behind the inhibit time (suppressed when the queue is
        full); none while the EMCY is not valid."""
        if self._emcy_cob() is None:
            return
        if len(self._emcy_queue) >= EMCY_QUEUE:
            self.stats["emcy_suppressed"] += 1
            return
        self._emcy_queue.append(frame)
        self._flush_emcy()

    def _flush_emcy(self) -> None:
        """The queued EMCY frames whose inhibit time has passed, in order."""
        inhibit = self.emcy_inhibit()
        while self._emcy_queue and (inhibit <= 0.0 or self._now - self._emcy_at >= inhibit - 1e-9):
            cob = self._emcy_cob()
            if cob is None:                  # made not valid meanwhile: what waited is not sent
                self._drop_emcy_queue()
                return
            self.network.send_message(cob, self._emcy_queue.popleft())
            self._emcy_at = self._now
            self.stats["emcy_frames"] += 1

    def _drop_emcy_queue(self) -> None:
        if self._emcy_queue:
            self.stats["emcy_suppressed"] += len(self._emcy_queue)
            self._emcy_queue.clear()


def check_defaults(od, node_id: int, defaults: dict, device: str, eds: str = "") -> None:
    """EDS defaults {(index, sub): value} given by a user, by the rules an SDO write gets: the
    object exists and holds a number, the value within its limits, no reserved transmission type,
    every mapping entry within sub-index 0's count an object that exists, is mappable and has that
    length (at most 8 bytes a PDO), no COB-ID restricted by CiA 301 7.3.5 and no two of the
    device's frames on one; ParameterError naming the object ("--eds-default DEVICE:INDEX:SUB")."""
    def name(index, sub):
        return f"--eds-default {device}:0x{index:04X}:{sub}"

    for (index, sub), value in defaults.items():
        var = _find(od, index, sub)
        if var is None:
            raise ParameterError(f"{name(index, sub)}: no such object in {eds or 'its EDS'}")
        if var.data_type not in cod.NUMBER_TYPES:
            raise ParameterError(f"{name(index, sub)}: {var.name!r} is a "
                                 f"{_TYPE_NAMES.get(var.data_type, f'type 0x{var.data_type:04X}')}, not a number")
        _check_range(var, value, name(index, sub))

    def value(index, sub):
        if (index, sub) in defaults:
            return int(defaults[index, sub])
        var = _find(od, index, sub)
        if var is None or var.data_type not in cod.NUMBER_TYPES:
            return None
        try:
            return int(var.default)
        except (TypeError, ValueError):
            return None

    def given(index, sub=None):   # the object a fault is named by: the default given, else the index
        keys = [k for k in defaults if k[0] == index and (sub is None or k[1] == sub)]
        return name(*keys[0]) if keys else f"{device} 0x{index:04X}" + ("" if sub is None else f":{sub}")

    for index in sorted(i for i in od.indices if _is_comm(i)):
        tt = value(index, 2)
        if tt is not None and 241 <= tt <= 251:
            raise ParameterError(f"{given(index, 2)}: transmission type {tt} is reserved (CiA 301: 241..251)")
    for index in sorted(i for i in od.indices if _is_mapping(i)):
        n = value(index, 0) or 0
        total = 0
        for k in range(1, n + 1):
            entry = value(index, k)
            if not entry:
                raise ParameterError(f"{given(index)}: sub-index 0 maps {n} objects but entry {k} is empty")
            i, s, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            var = _find(od, i, s)
            what = f"{given(index)}: entry {k} (0x{entry:08X}) maps 0x{i:04X}:{s}"
            if var is None:
                raise ParameterError(f"{what}, which is not in the dictionary")
            if not var.pdo_mappable:
                raise ParameterError(f"{what}, which is not mappable")
            if bits != len(var):
                raise ParameterError(f"{what} with {bits} bits; it has {len(var)}")
            total += bits
        if total > 64:
            raise ParameterError(f"{given(index)}: maps {total} bits, a PDO has at most 64")
    nid = int(node_id)
    frames = [(0x600 + nid, "SDO request", None), (0x580 + nid, "SDO response", None), (0x700 + nid, "heartbeat", None)]
    sync = value(0x1005, 0)
    if sync is not None:
        frames.append((sync & 0x7FF, "SYNC", (0x1005, 0)))
    emcy = value(0x1014, 0)
    if emcy is not None and not emcy & _VALID_OFF:
        frames.append((emcy & 0x7FF, "EMCY", (0x1014, 0)))
    for index in sorted(i for i in od.indices if _is_comm(i)):
        cob = value(index, 1)
        if cob is not None:
            kind = "RPDO" if index < 0x1800 else "TPDO"
            frames.append((cob & 0x7FF, f"{kind}{index - (0x1400 if index < 0x1800 else 0x1800) + 1}", (index, 1)))
            if not cob & _VALID_OFF and P.restricted_cob_id(cob & 0x7FF):
                raise ParameterError(f"{given(index, 1)}: COB-ID 0x{cob & 0x7FF:03X} is in a range CiA 301 7.3.5 "
                                     "restricts")
    for cob, what, key in frames:
        if key in ((0x1005, 0), (0x1014, 0)) and P.restricted_cob_id(cob):
            raise ParameterError(f"{given(*key)}: COB-ID 0x{cob:03X} ({what}) is in a range CiA 301 7.3.5 restricts")
    for i, (cob, what, key) in enumerate(frames):
        for cob2, what2, key2 in frames[i + 1:]:
            if cob == cob2:
                mine = key2 if key2 in defaults or key is None else key
                other = what if mine == key2 else what2
                raise ParameterError(f"{given(*mine)}: COB-ID 0x{cob:03X} ({what2 if mine == key2 else what}) is also "
                                     f"the {device}'s {other}")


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
