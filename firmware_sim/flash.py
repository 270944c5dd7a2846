"""Emulated flash with two banks, so that an interrupted download never leaves a broken table.

Each bank is a file.  A download goes to the inactive bank (erased first), is verified as a
whole (:func:`firmware_sim.table.unpack`: magic, version, lengths, CRC, contents, plausibility,
and the controller's own ``accept`` check: does the table fit this cylinder?) and only then
counts; a bank that fails that verification is erased at once, so that it can never stand in
the way of the valid one.  At boot the valid bank with the newest sequence number wins; a bank that was being written when the power went (or the process was killed) fails its
CRC and is ignored, and so is a bank that cannot be read at all.  Boot never raises.

Every I/O error of the flash (a read-only directory, a full disk) is a :class:`FlashError`
naming the bank and the file, for the UDS server to answer with a negative response; none
escapes as an ``OSError``.
"""
from __future__ import annotations

import logging
import os

from dbc.errors import FlashError, ParameterError
from dbc.options import open_nofollow, read_input

from .table import CoordinateTable, TableError, unpack

__all__ = ["FlashBanks", "FlashError", "BANKS"]

log = logging.getLogger(__name__)
BANKS = ("a", "b")


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def _open_bank(path: str) -> int:
    """The bank's file, emptied, for writing (blocking writes); a symbolic link is refused."""
    fd = open_nofollow(path)
    os.set_blocking(fd, True)
    return fd


class FlashBanks:
    """Two banks in ``directory``.  ``accept(table)`` (optional) raises :class:`TableError` for a
    valid image that this controller must not use (a table for another cylinder); it is asked
    at the end of a download, so that such a table never replaces one that fits.  Boot does not
    ask it: the newest valid table is the active one, and the controller names why it will not
    use it (an offline install for another cylinder) rather than falling back to an older one."""

    def __init__(self, directory: str, bank_size: int = 1 << 20, accept=None):
        self.dir = directory
        self.bank_size = bank_size
        self.accept = accept
        try:
            os.makedirs(directory, exist_ok=True)
        except OSError as e:
            raise FlashError(f"flash directory {directory} cannot be created: {_why(e)}") from None
        self.active: str | None = None
        self.table: CoordinateTable | None = None
        self.boot_errors: dict[str, str] = {}
        self._writing = None
        self._expected = 0
        self._written = 0
        self.boot()

    def path(self, bank: str) -> str:
        return os.path.join(self.dir, f"bank_{bank}.img")

    def _read(self, bank: str, accept: bool = False) -> CoordinateTable:
        """The bank's table; any reason it has none is a :class:`TableError`."""
        if not os.path.lexists(self.path(bank)):
            raise TableError("empty (erased)")
        try:   # a regular file of at most a bank, never through a symbolic link
            data = read_input(self.path(bank), "file", self.bank_size, follow=False)   # "bank a: file ...: why"
        except ParameterError as e:
            raise TableError(str(e)) from None
        if not data:
            raise TableError("empty (erased)")
        if len(data) > self.bank_size:
            raise TableError(f"larger than the bank ({self.bank_size} bytes)")
        t = unpack(data)
        if accept and self.accept is not None:
            self.accept(t)
        return t

    def boot(self) -> CoordinateTable | None:
        """Choose the valid bank with the newest sequence number (None if neither is valid)."""
        best = None
        self.boot_errors = {}
        for bank in BANKS:
            try:
                t = self._read(bank)
            except TableError as e:
                self.boot_errors[bank] = str(e)
                continue
            except Exception as e:  # pragma: no cover - unpack and accept raise only TableError
                self.boot_errors[bank] = f"refused ({type(e).__name__}: {e})"
                continue
            if best is None or t.sequence > best[1].sequence:
                best = (bank, t)
        self.active, self.table = (best if best else (None, None))
        if best:
            log.info("booted table sequence %d from bank %s", best[1].sequence, best[0])
        return self.table

    @property
    def inactive(self) -> str:
        return "b" if self.active == "a" else "a"

    @property
    def downloading(self) -> bool:
        return self._writing is not None

    # -- download ------------------------------------------------------------------------------
    def begin(self, size: int) -> None:
        if not 0 < size <= self.bank_size:
            raise FlashError(f"image of {size} bytes does not fit a bank of {self.bank_size} bytes")
        self.abort()
        bank = self.inactive
        try:
            # erase: the bank is empty from here on; never through a symbolic link
            self._writing = os.fdopen(_open_bank(self.path(bank)), "wb")
        except OSError as e:
            raise FlashError(f"bank {bank} ({self.path(bank)}) cannot be erased for writing: {_why(e)}") from None
        self._expected = size
        self._written = 0

    def write(self, data: bytes) -> None:
        if self._writing is None:
            raise FlashError("no download in progress")
        if self._written + len(data) > self._expected:
            raise FlashError(f"more data than announced ({self._written + len(data)} > {self._expected} bytes)")
        try:
            self._writing.write(data)
            self._writing.flush()
        except OSError as e:
            bank = self.inactive
            self.abort()
            raise FlashError(f"bank {bank} ({self.path(bank)}) cannot be written: {_why(e)}") from None
        self._written += len(data)

    @property
    def written(self) -> int:
        return self._written

    def finish(self) -> CoordinateTable:
        """Close the download and verify the inactive bank; a bad image is erased and refused,
        and the active table stays as it was."""
        if self._writing is None:
            raise FlashError("no download in progress")
        f, self._writing = self._writing, None
        bank = self.inactive
        try:
            os.fsync(f.fileno())
            f.close()
        except OSError as e:
            self._erase_quietly(bank)
            raise FlashError(f"bank {bank} ({self.path(bank)}) cannot be written: {_why(e)}") from None
        if self._written != self._expected:
            self._erase_quietly(bank)
            raise TableError(f"download incomplete: {self._written} of {self._expected} bytes")
        try:
            t = self._read(bank, accept=True)
            if self.table is not None and t.sequence <= self.table.sequence:
                raise TableError(f"sequence {t.sequence} is not newer than the active table's {self.table.sequence}")
        except Exception as e:
            self._erase_quietly(bank)    # a refused image never stays where boot would look
            if isinstance(e, TableError):
                raise
            raise TableError(f"refused ({type(e).__name__}: {e})") from None
        return t

    def activate(self) -> CoordinateTable:
        """Make the verified new bank the active one (boot selection does exactly that)."""
        t = self.boot()
        if t is None:
            raise FlashError("no valid table to activate")
        return t

    def install(self, image: bytes) -> CoordinateTable:
        """begin + write + finish + activate in one (an offline download)."""
        self.begin(len(image))
        self.write(image)
        self.finish()
        return self.activate()

    def abort(self) -> None:
        if self._writing is not None:
            f, self._writing = self._writing, None
            try:
                f.close()
            except OSError:
                pass
            self._erase_quietly(self.inactive)

    def _erase(self, bank: str) -> None:
        try:
            os.close(_open_bank(self.path(bank)))
        except OSError as e:
            raise FlashError(f"bank {bank} ({self.path(bank)}) cannot be erased: {_why(e)}") from None

    def _erase_quietly(self, bank: str) -> None:
        """Erase what a refused or broken download left; if even that fails, the bank's bad
        content still fails verification at every boot, so log it and go on."""
        try:
            self._erase(bank)
        except FlashError as e:
            log.warning("%s", e)
