"""Emulated flash with two banks, so that an interrupted download never leaves a broken table.

Each bank is a file.  A download goes to the inactive bank (erased first), is verified as a
whole (:func:`firmware_sim.table.unpack`: magic, version, lengths, CRC, contents) and only then
counts; at boot the valid bank with the newest sequence number wins.  A bank that was being
written when the power went (or the process was killed) fails its CRC and is ignored.
"""
from __future__ import annotations

import logging
import os

from dbc.errors import FlashError

from .table import CoordinateTable, TableError, unpack

__all__ = ["FlashBanks", "FlashError", "BANKS"]

log = logging.getLogger(__name__)
BANKS = ("a", "b")


class FlashBanks:
    def __init__(self, directory: str, bank_size: int = 1 << 20):
        self.dir = directory
        self.bank_size = bank_size
        os.makedirs(directory, exist_ok=True)
        self.active: str | None = None
        self.table: CoordinateTable | None = None
        self.boot_errors: dict[str, str] = {}
        self._writing = None
        self._expected = 0
        self._written = 0
        self.boot()

    def path(self, bank: str) -> str:
        return os.path.join(self.dir, f"bank_{bank}.img")

    def _read(self, bank: str) -> CoordinateTable:
        try:
            with open(self.path(bank), "rb") as f:
                data = f.read(self.bank_size + 1)
        except FileNotFoundError:
            raise TableError("empty (erased)") from None
        if not data:
            raise TableError("empty (erased)")
        if len(data) > self.bank_size:
            raise TableError(f"larger than the bank ({self.bank_size} bytes)")
        return unpack(data)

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
            if best is None or t.sequence > best[1].sequence:
                best = (bank, t)
        self.active, self.table = (best if best else (None, None))
        if best:
            log.info("booted table sequence %d from bank %s", best[1].sequence, best[0])
        return self.table

    @property
    def inactive(self) -> str:
        return "b" if self.active == "a" else "a"

    # -- download ------------------------------------------------------------------------------
    def begin(self, size: int) -> None:
        if not 0 < size <= self.bank_size:
            raise FlashError(f"image of {size} bytes does not fit a bank of {self.bank_size} bytes")
        self.abort()
        bank = self.inactive
        self._writing = open(self.path(bank), "wb")  # erase: the bank is empty from here on
        self._expected = size
        self._written = 0

    def write(self, data: bytes) -> None:
        if self._writing is None:
            raise FlashError("no download in progress")
        if self._written + len(data) > self._expected:
            raise FlashError(f"more data than announced ({self._written + len(data)} > {self._expected} bytes)")
        self._writing.write(data)
        self._writing.flush()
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
        os.fsync(f.fileno())
        f.close()
        bank = self.inactive
        if self._written != self._expected:
            self._erase(bank)
            raise TableError(f"download incomplete: {self._written} of {self._expected} bytes")
        try:
            t = self._read(bank)
        except TableError:
            self._erase(bank)
            raise
        if self.table is not None and t.sequence <= self.table.sequence:
            self._erase(bank)
            raise TableError(f"sequence {t.sequence} is not newer than the active table's {self.table.sequence}")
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
            f.close()
            self._erase(self.inactive)

    def _erase(self, bank: str) -> None:
        with open(self.path(bank), "wb"):
            pass
