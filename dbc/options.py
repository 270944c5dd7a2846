"""Numbers and paths checked where they are parsed: finite, in range, the right type.

Two faces of the same rules: :func:`number` / :func:`whole` check a value from a file (TOML,
JSON) and raise :class:`~dbc.errors.ParameterError` naming the field; :func:`arg_number` /
:func:`arg_whole` make argparse ``type=`` callables, so that a bad option is refused by the parser
(exit status 2, ``error: argument --x: ...``) before any work starts.  A bool is never a number
here (TOML's ``true`` is not 1 kg), and NaN or infinity is never in range.

:func:`check_output` and :func:`check_input` look at a path before the work: an output's
directory must exist and take a new file, an input must be a readable file.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile

from .errors import ParameterError

__all__ = ["number", "whole", "arg_number", "arg_whole", "check_output", "check_input", "fmt_range"]


def _fmt(v) -> str:
    """A bound as a user reads it: 1000000, not 1e+06; 0.1, not 0.10000000000000001."""
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e15):
        return str(int(v))
    return f"{v:g}"


def fmt_range(lo, hi, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    if lo is None:
        return f"<= {_fmt(hi)}{u}"
    if hi is None:
        return f">= {_fmt(lo)}{u}"
    return f"within {_fmt(lo)}..{_fmt(hi)}{u}"


def _number(value, lo, hi, unit, lo_open, hi_open) -> tuple[float | None, str | None]:
    """(the value as float, None) or (None, why it is refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            import numpy as np
            ok = isinstance(value, (np.integer, np.floating))
        except ImportError:  # pragma: no cover
            ok = False
        if not ok:
            return None, f"must be a number, got {value!r}"
    v = float(value)
    if not math.isfinite(v):
        return None, f"must be finite, got {value!r}"
    if (lo is not None and (v < lo or (lo_open and v == lo))) or \
            (hi is not None and (v > hi or (hi_open and v == hi))):
        if lo_open and hi is None:
            return None, f"must be > {lo:g}{' ' + unit if unit else ''}, got {value!r}"
        return None, f"must be {fmt_range(lo, hi, unit)}{' (exclusive)' if lo_open or hi_open else ''}, got {value!r}"
    return v, None


def number(name: str, value, lo=None, hi=None, unit: str = "", *, lo_open=False, hi_open=False) -> float:
    """``value`` as a finite float within [lo, hi] (open ends with ``lo_open``/``hi_open``), else
    :class:`ParameterError` naming ``name``."""
    v, why = _number(value, lo, hi, unit, lo_open, hi_open)
    if why:
        raise ParameterError(f"{name} {why}")
    return v


def whole(name: str, value, lo=None, hi=None) -> int:
    """``value`` as an int within [lo, hi]; a bool, a float or a string is refused."""
    try:
        import numpy as np
        is_int = isinstance(value, (int, np.integer))
    except ImportError:  # pragma: no cover
        is_int = isinstance(value, int)
    if isinstance(value, bool) or not is_int:
        raise ParameterError(f"{name} must be a whole number, got {value!r}")
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ParameterError(f"{name} must be a whole number {fmt_range(lo, hi)}, got {v}")
    return v


def arg_number(lo=None, hi=None, unit: str = "", *, lo_open=False, hi_open=False):
    """An argparse ``type=``: a finite float within the bounds (the parser names the option)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        v, why = _number(value, lo, hi, unit, lo_open, hi_open)
        if why:
            # name what was typed, not its float: only the value after the last "got " (the
            # bounds in the message must stay as they are: '0.05' holds a '0' too)
            head, got, _ = why.rpartition("got ")
            raise argparse.ArgumentTypeError(head + got + repr(text) if got else why)
        return v
    parse.__name__ = "number"
    return parse


def arg_whole(lo=None, hi=None):
    """An argparse ``type=``: a whole number within the bounds."""
    def parse(text: str) -> int:
        try:
            v = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be a whole number {fmt_range(lo, hi)}, got {text!r}")
        return v
    parse.__name__ = "whole number"
    return parse


def check_output(path: str, option: str, suffixes=None) -> str:
    """Refuse, before any work, an output that could not be written: its directory missing or
    not taking a new file, the path a directory, or (with ``suffixes``) a type nobody writes.
    Nothing is left behind (a probe file in the directory is removed at once)."""
    if not path:
        raise ParameterError(f"{option}: empty path")
    if suffixes is not None:
        ext = os.path.splitext(path)[1].lower().lstrip(".")
        if ext not in suffixes:
            raise ParameterError(f"{option} {path}: cannot write a {'.' + ext if ext else 'file without a suffix'} "
                                 f"(known: {', '.join('.' + s for s in sorted(suffixes))})")
    if os.path.isdir(path):
        raise ParameterError(f"{option} {path}: is a directory")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise ParameterError(f"{option} {path}: directory {d} does not exist")
    if os.path.exists(path):
        try:
            with open(path, "r+b"):
                pass
        except OSError as e:
            raise ParameterError(f"{option} {path}: cannot be written ({e.strerror or e})") from None
        return path
    try:
        fd, probe = tempfile.mkstemp(prefix=".pneumohil-probe-", dir=d)
    except OSError as e:
        raise ParameterError(f"{option} {path}: directory {d} does not take a new file ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)
    return path


def check_input(path: str, option: str) -> str:
    """Refuse, before any work, an input file that is missing, a directory or unreadable."""
    if not os.path.exists(path):
        raise ParameterError(f"{option} {path}: no such file")
    if os.path.isdir(path):
        raise ParameterError(f"{option} {path}: is a directory")
    try:
        with open(path, "rb"):
            pass
    except OSError as e:
        raise ParameterError(f"{option} {path}: cannot be read ({e.strerror or e})") from None
    return path
