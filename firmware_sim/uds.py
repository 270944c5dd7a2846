"""The controller's UDS server (ISO 14229) for flashing the table, and its ISO-TP link.

Services: DiagnosticSessionControl (0x10), ECUReset (0x11), SecurityAccess (0x27),
RoutineControl (0x31, routine 0xFF01: check the downloaded image and activate it),
RequestDownload (0x34), TransferData (0x36), RequestTransferExit (0x37), TesterPresent (0x3E),
and for the learned braking corrections ReadDataByIdentifier (0x22) / WriteDataByIdentifier
(0x2E: 0x00 = reset, or a whole learned record, validated as a stored one; a non-default session,
security access, the piston at rest; checked in ISO 14229-1's order, see ``_write_did``) on DID
0xF1A0.
Refusals are negative responses with the standard codes (:class:`Nrc`); the old table stays
active whatever a download does.  :class:`UdsServer` is pure protocol logic on byte strings;
:class:`IsoTpLink` carries it over ISO-TP (can-isotp) on the node's :class:`dbc.Network`.

Conditions, in the order they are checked (the NRC of the first that fails is the answer):

* RequestDownload, TransferData, RequestTransferExit, RoutineControl 0xFF01 and ECUReset need
  the programming session (else 0x7F) and security access (else 0x33), and a piston that is not
  moving (else 0x22); ECUReset also no download open (0x22): it boots again from the newest valid
  bank, which is a programming act, not something a stroke may be interrupted for.
* TransferData's block counter starts at 1 and counts up (wrapping 0xFF -> 0x00); the block
  before is answered again without writing (a tester's retry) only if one was written and the
  data are the same; anything else is 0x73.
* The flash's own I/O errors (a read-only directory, a full disk) are answered, never raised:
  0x70 uploadDownloadNotAccepted on RequestDownload, 0x72 generalProgrammingFailure after it.
  An error nobody foresaw is 0x10 generalReject and is logged with its traceback; the server
  keeps serving.
"""
from __future__ import annotations

import hashlib
import logging
import os
import struct
import time
from collections import deque
from enum import IntEnum

from dbc.errors import FlashError, PneumohilError

from .security import DEFAULT_SECRET, KEY_BYTES, SEED_BYTES, key_from_seed, keys_match
from .table import FLASH_ADDRESS, TableError

__all__ = ["Nrc", "UdsError", "UdsServer", "IsoTpLink", "REQUEST_ID", "RESPONSE_ID", "CHECK_ROUTINE",
           "key_from_seed", "DEFAULT_SECRET"]

log = logging.getLogger(__name__)

#: the largest ISO-TP message either side takes [bytes]: a whole learned record (up to 256
#: entries, 16 144 bytes) must cross in one WriteDataByIdentifier / ReadDataByIdentifier
ISOTP_MAX_FRAME = 32768
REQUEST_ID = 0x7E0
RESPONSE_ID = 0x7E8
CHECK_ROUTINE = 0xFF01
#: ReadDataByIdentifier / WriteDataByIdentifier: the learned braking corrections (firmware_sim.learning)
LEARNED_DID = 0xF1A0
MAX_BLOCK = 1024           # data bytes per TransferData


class Nrc(IntEnum):
    GENERAL_REJECT = 0x10
    SERVICE_NOT_SUPPORTED = 0x11
    SUBFUNCTION_NOT_SUPPORTED = 0x12
    INCORRECT_MESSAGE_LENGTH = 0x13
    CONDITIONS_NOT_CORRECT = 0x22
    REQUEST_SEQUENCE_ERROR = 0x24
    REQUEST_OUT_OF_RANGE = 0x31
    SECURITY_ACCESS_DENIED = 0x33
    INVALID_KEY = 0x35
    EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
    REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37
    UPLOAD_DOWNLOAD_NOT_ACCEPTED = 0x70
    TRANSFER_DATA_SUSPENDED = 0x71
    GENERAL_PROGRAMMING_FAILURE = 0x72
    WRONG_BLOCK_SEQUENCE_COUNTER = 0x73
    SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7F


class UdsError(PneumohilError):
    """A negative response: carries the service id and the NRC (and prints its meaning)."""

    def __init__(self, sid: int, nrc: Nrc, detail: str = ""):
        self.sid, self.nrc, self.detail = sid, Nrc(nrc), detail
        super().__init__(f"service 0x{sid:02X}: NRC 0x{int(nrc):02X} {Nrc(nrc).name.lower()}"
                         + (f" ({detail})" if detail else ""))


class _Download:
    """An open download: announced size, the next block counter, the last block written."""

    def __init__(self, size: int):
        self.size = size
        self.next = 1
        self.blocks = 0
        self.last_digest = None


class UdsServer:
    """Sessions, security access and the download state machine over :class:`FlashBanks`.

    ``busy()`` tells whether the piston may be moving (no flashing then); ``on_activate(table)``
    is called when a new table becomes active; ``on_reset()`` on ECUReset.  ``secret`` is the
    device's security secret (bytes, :mod:`firmware_sim.security`); None: the device has none,
    and security access is refused (conditionsNotCorrect), so nothing can be written into it.
    """

    def __init__(self, banks, busy=lambda: False, on_activate=None, on_reset=None,
                 secret: bytes = DEFAULT_SECRET, max_attempts: int = 3, lockout: float = 1.0):
        if secret is not None and (not isinstance(secret, (bytes, bytearray)) or len(secret) < 16):
            raise ValueError("the security secret must be at least 16 bytes")
        self.banks = banks
        self.busy = busy
        self.on_activate = on_activate
        self.on_reset = on_reset
        self.secret = None if secret is None else bytes(secret)
        self.max_attempts = max_attempts
        self.lockout = lockout
        self.session = 1
        self.unlocked = False
        self._seed = None
        self._attempts = 0
        self._locked_until = 0.0
        self._dl: _Download | None = None
        self._verified = None     # a table downloaded and verified, waiting for activation
        self.last_error = ""
        self.refusals = 0
        #: the learned record: ``read() -> bytes`` and ``reset()`` (None: no learning)
        self.learned = None

    @property
    def download_open(self) -> bool:
        """A RequestDownload was accepted and its RequestTransferExit has not come yet."""
        return self._dl is not None

    def handle(self, req: bytes) -> bytes:
        if not req:
            return bytes([0x7F, 0x00, Nrc.INCORRECT_MESSAGE_LENGTH])
        sid = req[0]
        fn = self._SERVICES.get(sid)
        if fn is None:
            return bytes([0x7F, sid, Nrc.SERVICE_NOT_SUPPORTED])
        try:
            return fn(self, req)
        except UdsError as e:
            self.last_error = str(e)
            self.refusals += 1
            log.info("UDS %s", e)
            return bytes([0x7F, sid, e.nrc])
        except Exception as e:   # never let a request end the controller
            self.last_error = f"service 0x{sid:02X}: NRC 0x10 general_reject ({type(e).__name__}: {e})"
            self.refusals += 1
            log.exception("UDS service 0x%02X failed unexpectedly", sid)
            self._abort_download()
            return bytes([0x7F, sid, Nrc.GENERAL_REJECT])

    # -- services --------------------------------------------------------------------------
    def _session(self, req):
        if len(req) != 2:
            raise UdsError(0x10, Nrc.INCORRECT_MESSAGE_LENGTH)
        sub = req[1] & 0x7F
        if sub not in (1, 2, 3):
            raise UdsError(0x10, Nrc.SUBFUNCTION_NOT_SUPPORTED)
        if sub == 2 and self.busy():
            raise UdsError(0x10, Nrc.CONDITIONS_NOT_CORRECT, "the piston may be moving")
        if sub != self.session:
            self.unlocked = False
            self._abort_download()
        self.session = sub
        return bytes([0x50, sub]) + struct.pack(">HH", 50, 500)   # P2 50 ms, P2* 5 s (10 ms units)

    def _reset(self, req):
        if len(req) != 2:
            raise UdsError(0x11, Nrc.INCORRECT_MESSAGE_LENGTH)
        if req[1] & 0x7F not in (1, 3):
            raise UdsError(0x11, Nrc.SUBFUNCTION_NOT_SUPPORTED)
        self._need_programming(0x11)
        if self._dl is not None:
            raise UdsError(0x11, Nrc.CONDITIONS_NOT_CORRECT, "a download is open")
        self.session, self.unlocked, self._verified = 1, False, None
        if self.on_reset:
            self.on_reset()
        return bytes([0x51, req[1] & 0x7F])

    def _security(self, req):
        if len(req) < 2:
            raise UdsError(0x27, Nrc.INCORRECT_MESSAGE_LENGTH)
        if self.session == 1:
            raise UdsError(0x27, Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
        sub = req[1] & 0x7F
        now = time.monotonic()
        if self.secret is None and sub in (1, 2):
            raise UdsError(0x27, Nrc.CONDITIONS_NOT_CORRECT, "the controller has no security secret "
                                                             "(--secret-file, $PNEUMOHIL_SECRET or --dev-secret)")
        if sub == 1:
            if now < self._locked_until:
                raise UdsError(0x27, Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            if self.unlocked:
                return bytes([0x67, 1]) + bytes(SEED_BYTES)
            self._seed = os.urandom(SEED_BYTES)
            return bytes([0x67, 1]) + self._seed
        if sub == 2:
            if self._seed is None:
                raise UdsError(0x27, Nrc.REQUEST_SEQUENCE_ERROR)
            if now < self._locked_until:
                raise UdsError(0x27, Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            key = req[2:]
            seed, self._seed = self._seed, None     # one key per seed, right or wrong
            if len(key) != KEY_BYTES or not keys_match(seed, key, self.secret):
                self._attempts += 1
                if self._attempts >= self.max_attempts:
                    self._attempts = 0
                    self._locked_until = now + self.lockout
                    raise UdsError(0x27, Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS)
                raise UdsError(0x27, Nrc.INVALID_KEY)
            self._attempts = 0
            self.unlocked = True
            return bytes([0x67, 2])
        raise UdsError(0x27, Nrc.SUBFUNCTION_NOT_SUPPORTED)

    def _need_programming(self, sid):
        if self.session != 2:
            raise UdsError(sid, Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
        if not self.unlocked:
            raise UdsError(sid, Nrc.SECURITY_ACCESS_DENIED)
        if self.busy():
            raise UdsError(sid, Nrc.CONDITIONS_NOT_CORRECT, "the piston may be moving")

    def _request_download(self, req):
        self._need_programming(0x34)
        if len(req) < 3:
            raise UdsError(0x34, Nrc.INCORRECT_MESSAGE_LENGTH)
        alfid = req[2]
        na, nl = alfid & 0x0F, alfid >> 4
        if not (1 <= na <= 4 and 1 <= nl <= 4) or len(req) != 3 + na + nl:
            raise UdsError(0x34, Nrc.INCORRECT_MESSAGE_LENGTH)
        if req[1] != 0x00:
            raise UdsError(0x34, Nrc.REQUEST_OUT_OF_RANGE, "compression/encryption not supported")
        addr = int.from_bytes(req[3:3 + na], "big")
        size = int.from_bytes(req[3 + na:], "big")
        if addr != FLASH_ADDRESS:
            raise UdsError(0x34, Nrc.REQUEST_OUT_OF_RANGE, f"address 0x{addr:08X} is not the table's")
        if not 32 <= size <= self.banks.bank_size:
            raise UdsError(0x34, Nrc.REQUEST_OUT_OF_RANGE, f"size {size}")
        self._verified = None
        try:
            self.banks.begin(size)
        except FlashError as e:
            self._dl = None
            raise UdsError(0x34, Nrc.UPLOAD_DOWNLOAD_NOT_ACCEPTED, str(e)) from None
        self._dl = _Download(size)
        return bytes([0x74, 0x20]) + struct.pack(">H", MAX_BLOCK + 2)

    def _transfer(self, req):
        self._need_programming(0x36)
        dl = self._dl
        if dl is None:
            raise UdsError(0x36, Nrc.REQUEST_SEQUENCE_ERROR)
        if len(req) < 3 or len(req) > MAX_BLOCK + 2:
            raise UdsError(0x36, Nrc.INCORRECT_MESSAGE_LENGTH)
        counter, data = req[1], req[2:]
        if counter != dl.next:
            if dl.blocks and counter == (dl.next - 1) & 0xFF:      # the block before, again
                if hashlib.sha256(data).digest() == dl.last_digest:
                    return bytes([0x76, counter])                   # already written
                raise UdsError(0x36, Nrc.WRONG_BLOCK_SEQUENCE_COUNTER,
                               f"block {counter} repeated with other data")
            raise UdsError(0x36, Nrc.WRONG_BLOCK_SEQUENCE_COUNTER,
                           f"block {counter}, expected {dl.next}" + ("" if dl.blocks else " (counting starts at 1)"))
        if self.banks.written + len(data) > dl.size:
            self._abort_download()
            raise UdsError(0x36, Nrc.TRANSFER_DATA_SUSPENDED, "more data than announced")
        try:
            self.banks.write(data)
        except FlashError as e:
            self._abort_download()
            raise UdsError(0x36, Nrc.GENERAL_PROGRAMMING_FAILURE, str(e)) from None
        dl.next = (dl.next + 1) & 0xFF
        dl.blocks += 1
        dl.last_digest = hashlib.sha256(data).digest()
        return bytes([0x76, counter])

    def _exit(self, req):
        self._need_programming(0x37)
        if self._dl is None:
            raise UdsError(0x37, Nrc.REQUEST_SEQUENCE_ERROR)
        self._dl = None
        try:
            self._verified = self.banks.finish()
        except TableError as e:
            raise UdsError(0x37, Nrc.GENERAL_PROGRAMMING_FAILURE, f"image refused: {e}") from None
        except FlashError as e:
            raise UdsError(0x37, Nrc.GENERAL_PROGRAMMING_FAILURE, str(e)) from None
        return bytes([0x77])

    def _routine(self, req):
        if len(req) < 4:
            raise UdsError(0x31, Nrc.INCORRECT_MESSAGE_LENGTH)
        sub, rid = req[1] & 0x7F, int.from_bytes(req[2:4], "big")
        if rid != CHECK_ROUTINE:
            raise UdsError(0x31, Nrc.REQUEST_OUT_OF_RANGE, f"routine 0x{rid:04X}")
        if sub != 1:
            raise UdsError(0x31, Nrc.SUBFUNCTION_NOT_SUPPORTED)
        self._need_programming(0x31)
        if self._verified is None:
            raise UdsError(0x31, Nrc.REQUEST_SEQUENCE_ERROR, "nothing downloaded")
        expect = self._verified
        try:
            t = self.banks.activate()
        except FlashError as e:
            raise UdsError(0x31, Nrc.GENERAL_PROGRAMMING_FAILURE, str(e)) from None
        self._verified = None
        ok = t.sequence == expect.sequence
        if ok and self.on_activate:
            self.on_activate(t)
        return bytes([0x71, 1]) + CHECK_ROUTINE.to_bytes(2, "big") + bytes([0x00 if ok else 0x01])

    def _read_did(self, req):
        """ReadDataByIdentifier: LEARNED_DID gives the learned record in its flash layout
        (firmware_sim.learning.encode_record), as the controller holds it now (the copy in flash
        may be one write behind)."""
        if len(req) != 3:
            raise UdsError(0x22, Nrc.INCORRECT_MESSAGE_LENGTH)
        did = int.from_bytes(req[1:3], "big")
        if did != LEARNED_DID or self.learned is None:
            raise UdsError(0x22, Nrc.REQUEST_OUT_OF_RANGE, f"data identifier 0x{did:04X}")
        return bytes([0x62]) + req[1:3] + self.learned.read()

    def _write_did(self, req):
        """WriteDataByIdentifier LEARNED_DID: the one byte 0x00 forgets what was learned (both
        directions, every payload mass); a whole learned record (the layout ReadDataByIdentifier
        gives, :func:`firmware_sim.learning.encode_record`) replaces it, validated as a stored
        record is, so that commissioning can be copied from one controller to another.

        The checks in ISO 14229-1's order (the NRC of the first that fails is the answer): the
        service in the active session (extended or programming, else 0x7F); the minimum length,
        SID + DID + one data byte (0x13); the DID supported (0x31); security access (0x33); the
        total length, one byte or a record's length (0x13); the piston at rest (0x22); the data
        in range, 0x00 or a valid record (0x31); the write itself (0x72)."""
        if self.session == 1:
            raise UdsError(0x2E, Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION, "default session")
        if len(req) < 4:
            raise UdsError(0x2E, Nrc.INCORRECT_MESSAGE_LENGTH, "no data record")
        did = int.from_bytes(req[1:3], "big")
        if did != LEARNED_DID or self.learned is None:
            raise UdsError(0x2E, Nrc.REQUEST_OUT_OF_RANGE, f"data identifier 0x{did:04X}")
        if not self.unlocked:
            raise UdsError(0x2E, Nrc.SECURITY_ACCESS_DENIED)
        data = bytes(req[3:])
        from .learning import RecordError, decode_record, record_length_ok
        if len(data) != 1 and not record_length_ok(len(data)):
            raise UdsError(0x2E, Nrc.INCORRECT_MESSAGE_LENGTH,
                           f"{len(data)} bytes are neither the reset byte nor a learned record")
        if self.busy():
            raise UdsError(0x2E, Nrc.CONDITIONS_NOT_CORRECT, "the piston may be moving")
        if len(data) == 1:
            if data != b"\x00":
                raise UdsError(0x2E, Nrc.REQUEST_OUT_OF_RANGE, "only 0x00 (reset) or a whole record can be written")
            action, arg = self.learned.reset, ()
        else:
            try:
                _, states = decode_record(data, getattr(self.learned, "config", None))
            except RecordError as e:
                raise UdsError(0x2E, Nrc.REQUEST_OUT_OF_RANGE, f"learned record refused: {e}") from None
            action, arg = self.learned.write, (states,)
        try:
            action(*arg)
        except FlashError as e:
            raise UdsError(0x2E, Nrc.GENERAL_PROGRAMMING_FAILURE, str(e)) from None
        return bytes([0x6E]) + req[1:3]

    def _tester_present(self, req):
        if len(req) != 2 or req[1] & 0x7F:
            raise UdsError(0x3E, Nrc.SUBFUNCTION_NOT_SUPPORTED)
        return b"" if req[1] & 0x80 else bytes([0x7E, 0x00])

    def _abort_download(self):
        if self._dl is not None:
            self._dl = None
            self.banks.abort()

    _SERVICES = {0x10: _session, 0x11: _reset, 0x22: _read_did, 0x27: _security, 0x2E: _write_did,
                 0x31: _routine, 0x34: _request_download,
                 0x36: _transfer, 0x37: _exit, 0x3E: _tester_present}


class IsoTpLink:
    """ISO-TP (can-isotp, non-threaded logic) between the node's Network and a UDS server.

    Call :meth:`process` often (every scan); it moves frames both ways and answers requests.
    """

    def __init__(self, network, server: UdsServer, rxid: int = REQUEST_ID, txid: int = RESPONSE_ID):
        import isotp
        self._isotp = isotp
        self.net = network
        self.server = server
        self._rx: deque = deque(maxlen=4096)
        network.subscribe_raw(rxid, self._rx.append)
        network.ignore_raw(txid)
        addr = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid)
        self.stack = isotp.TransportLayerLogic(self._rxfn, self._txfn, addr,
                                               params={"stmin": 0, "blocksize": 0, "tx_padding": 0x00,
                                                       "max_frame_size": ISOTP_MAX_FRAME})
        self._txid = txid
        self.errors = 0

    def _rxfn(self, timeout):
        if not self._rx:
            return None
        f = self._rx.popleft()
        return self._isotp.CanMessage(arbitration_id=f.arbitration_id, data=bytes(f.data), dlc=len(f.data),
                                      extended_id=f.is_extended_id)

    def _txfn(self, msg):
        self.net.send_raw(msg.arbitration_id, bytes(msg.data))

    def process(self) -> None:
        """Move frames and answer requests; a transport error (a garbled ISO-TP frame sequence,
        a full transmit queue) is counted in :attr:`errors` and never ends the scan."""
        try:
            self.stack.process()
            while self.stack.available():
                req = self.stack.recv()
                if req is None:
                    break
                resp = self.server.handle(bytes(req))
                if resp:
                    self.stack.send(resp)
                self.stack.process()
        except Exception as e:
            self.errors += 1
            log.warning("ISO-TP link: %s: %s", type(e).__name__, e)
