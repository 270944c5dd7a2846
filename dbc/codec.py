"""A compiled view of the DBC for the frames sent every scan.

cantools stays the only reader of the wire definition; this module takes the start bit, length,
sign and conversion of each signal from cantools' parsed :class:`cantools.database.can.Message`
and packs them into one integer with shifts.  That costs about a fifth of cantools' general
path (bitstruct, choices, multiplexers), which matters at a lockstep scan of ~100 us, and gives
bit-identical frames and values (``tests/test_dbc.py`` checks both against cantools on every
message).  Messages it cannot express (big-endian or float signals, multiplexing, containers)
get no fast codec and go through cantools.
"""
from __future__ import annotations

__all__ = ["FastCodec", "fast_codec"]


class FastCodec:
    """Strict encode/decode of one little-endian, integer-signal, non-multiplexed message.

    Same rules as cantools' ``encode(..., scaling=True, strict=True)``: every signal must be
    given, no unknown names, each value within [minimum, maximum] up to 1e-6 of its scale;
    raises ``KeyError`` (missing or unknown) or ``ValueError`` (range) with the signal's name.
    """

    def __init__(self, msg):
        self.name = msg.name
        self.length = msg.length
        self._names = frozenset(s.name for s in msg.signals)
        sigs = []
        for s in msg.signals:
            conv = s.conversion
            tol = abs(conv.scale) * 1e-6
            lo = None if s.minimum is None else s.minimum - tol
            hi = None if s.maximum is None else s.maximum + tol
            sigs.append((s.name, s.start, (1 << s.length) - 1, s.length, s.is_signed,
                         conv.numeric_scaled_to_raw, conv.raw_to_scaled, lo, hi, s.minimum, s.maximum,
                         frozenset(conv.choices or ())))
        self._sigs = tuple(sigs)
        self._msg = msg

    @staticmethod
    def supports(msg) -> bool:
        if msg.is_container or msg.is_multiplexed():
            return False
        return all(s.byte_order == "little_endian" and not s.is_float and not s.conversion.is_float
                   for s in msg.signals)

    def encode(self, values: dict) -> bytes:
        if len(values) != len(self._sigs) or values.keys() != self._names:
            missing = sorted(self._names - values.keys())
            extra = sorted(values.keys() - self._names)
            if missing:
                raise KeyError(f"missing signal(s) {', '.join(missing)}")
            raise KeyError(f"unknown signal(s) {', '.join(map(str, extra))}")
        acc = 0
        for name, start, mask, nbits, signed, to_raw, _, lo, hi, mn, mx, choices in self._sigs:
            v = values[name]
            if not isinstance(v, (int, float)):
                # a choice given by its name: cantools' general path knows the value tables
                return bytes(self._msg.encode(values, scaling=True, strict=True))
            raw = to_raw(v)
            if raw not in choices:   # a raw value in the value table skips the range check
                if lo is not None and v < lo:
                    raise ValueError(f'Expected signal "{name}" value greater than or equal to {mn} '
                                     f'in message "{self.name}", but got {v}.')
                if hi is not None and v > hi:
                    raise ValueError(f'Expected signal "{name}" value smaller than or equal to {mx} '
                                     f'in message "{self.name}", but got {v}.')
            if signed:
                if not -(1 << (nbits - 1)) <= raw < (1 << (nbits - 1)):
                    raise ValueError(f'signal "{name}": raw {raw} does not fit {nbits} signed bits')
                raw &= mask
            elif not 0 <= raw <= mask:
                raise ValueError(f'signal "{name}": raw {raw} does not fit {nbits} bits')
            acc |= raw << start
        return acc.to_bytes(self.length, "little")

    def decode(self, data: bytes) -> dict:
        """Values of a payload of the right length (the caller checks the length); a value
        outside [minimum, maximum] raises ``ValueError`` naming the signal."""
        acc = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, nbits, signed, _, to_scaled, _lo, _hi, mn, mx, _c in self._sigs:
            raw = (acc >> start) & mask
            if signed and raw >> (nbits - 1):
                raw -= 1 << nbits
            v = out[name] = to_scaled(raw, False)
            if (mn is not None and v < mn - 1e-9) or (mx is not None and v > mx + 1e-9):
                raise ValueError(f"{name}={v} outside [{mn}, {mx}]")
        return out


def fast_codec(msg) -> FastCodec | None:
    """A :class:`FastCodec` for ``msg``, or None where only cantools can do it."""
    return FastCodec(msg) if FastCodec.supports(msg) else None
