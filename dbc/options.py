"""Numbers and paths checked where they are parsed: finite, in range, the right type.

Two faces of the same rules: :func:`number` / :func:`whole` check a value from a file (TOML,
JSON) and raise :class:`~dbc.errors.ParameterError` naming the field; :func:`arg_number` /
:func:`arg_whole` make argparse ``type=`` callables, so that a bad option is refused by the parser
(exit status 2, ``error: argument --x: ...``) before any work starts.  A bool is never a number
here (TOML's ``true`` is not 1 kg), and NaN or infinity is never in range.

:func:`check_output` and :func:`check_input` look at a path before the work: an output's
directory must exist and take a new file, an input must be a readable file.

The file rules, one place for every file the project reads or writes (docs/errors.md, "The file rules"):

* every input (:func:`check_input`, :func:`read_input`, :func:`read_text`, :func:`load_toml`) is
  a *regular* file (a FIFO, a device such as ``/dev/zero``, a socket or a directory is refused
  by name, before anything is opened that could block) of a bounded size (:data:`MAX_INPUT_BYTES`
  unless the reader says less), read with ``O_NONBLOCK`` and at most the limit + 1 bytes, so that
  nothing blocks or fills memory; text that is not UTF-8 is refused naming the file;
* a file the project writes as a record or a flash bank is opened with :func:`open_nofollow`:
  never through a symbolic link (a link there is refused, its target untouched);
* a directory the project will write into (:func:`check_directory`) exists or can be made, is
  not a file, and takes a new file, checked before the run.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import stat
import tempfile

from .errors import OutputError, ParameterError

__all__ = ["number", "whole", "arg_number", "arg_whole", "check_output", "check_input", "fmt_range", "read_input",
           "read_text", "load_toml", "open_nofollow", "write_files", "check_directory", "nonempty", "MAX_INPUT_BYTES",
           "MAX_TEXT_BYTES"]

#: the largest file any reader takes (a table image is at most 16 MiB, firmware_sim.table.MAX_IMAGE)
MAX_INPUT_BYTES = 16 * 1024 * 1024
#: the largest configuration text (a scenario, a bus configuration, an uncertainty set, coordinates)
MAX_TEXT_BYTES = 1024 * 1024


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
    if len(os.fsencode(os.path.basename(path))) > 255:
        raise ParameterError(f"{option} {path}: the file name is longer than 255 bytes")
    if os.path.exists(path) and not stat.S_ISREG(os.stat(path).st_mode):
        if stat.S_ISFIFO(os.stat(path).st_mode):
            raise ParameterError(f"{option} {path}: is a FIFO, not a file")
        try:                      # a device (/dev/null) is written in place
            with open(path, "r+b"):
                pass
        except OSError as e:
            raise ParameterError(f"{option} {path}: cannot be written ({e.strerror or e})") from None
        return path
    # a new file, or a regular one replaced through a new file beside it: the directory must take one
    try:
        fd, probe = tempfile.mkstemp(prefix=".pneumohil-probe-", dir=d)
    except OSError as e:
        raise ParameterError(f"{option} {path}: directory {d} does not take a new file ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)
    return path


def nonempty(text, option: str):
    """``text`` itself, or ParameterError if it is an empty (or blank) string: an empty value is
    never taken as "the default" (``--channel ''`` is a mistake, not the default group)."""
    if isinstance(text, str) and not text.strip():
        raise ParameterError(f"{option}: empty value (leave the option out for the default)")
    return text


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "not a regular file"


def _check_stat(st, path: str, option: str, limit: int) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = _kind(st.st_mode)
        if kind == "a directory":
            raise ParameterError(f"{option} {path}: cannot be read: is a directory")
        raise ParameterError(f"{option} {path}: cannot be read: is {kind}, not a regular file")
    if st.st_size > limit:
        raise ParameterError(f"{option} {path}: is {st.st_size} bytes, more than the {limit} allowed")


def _open_input(path: str, option: str, limit: int, follow: bool = True) -> int:
    """A descriptor on ``path`` after the file rules (regular, bounded); never blocks on a FIFO."""
    if not isinstance(path, str) or not path:
        raise ParameterError(f"{option}: empty path")
    try:
        st = os.stat(path, follow_symlinks=follow)
    except FileNotFoundError:
        raise ParameterError(f"{option} {path}: cannot be read: no such file") from None
    except OSError as e:
        raise ParameterError(f"{option} {path}: cannot be read ({e.strerror or e})") from None
    _check_stat(st, path, option, limit)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    if not follow:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        raise ParameterError(f"{option} {path}: cannot be read ({e.strerror or e})") from None
    try:
        _check_stat(os.fstat(fd), path, option, limit)    # the file opened is the file checked
    except BaseException:
        os.close(fd)
        raise
    return fd


def check_input(path: str, option: str, limit: int = MAX_INPUT_BYTES) -> str:
    """Refuse, before any work, an input that is missing, empty-named, not a regular file (a
    directory, a FIFO, a device), larger than ``limit`` bytes or unreadable."""
    os.close(_open_input(path, option, limit))
    return path


def read_input(path: str, option: str, limit: int = MAX_INPUT_BYTES, *, follow: bool = True) -> bytes:
    """The bytes of ``path`` under the file rules: a regular file of at most ``limit`` bytes
    (read at most limit + 1, so a file that grows while read is refused too); ``follow=False``
    refuses a symbolic link.  ParameterError naming ``option`` and the file otherwise."""
    fd = _open_input(path, option, limit, follow)
    try:
        chunks, n = [], 0
        while n <= limit:
            try:
                b = os.read(fd, min(1 << 20, limit + 1 - n))
            except BlockingIOError:    # pragma: no cover - regular files never block
                continue
            except OSError as e:
                raise ParameterError(f"{option} {path}: cannot be read ({e.strerror or e})") from None
            if not b:
                break
            chunks.append(b)
            n += len(b)
    finally:
        os.close(fd)
    if n > limit:
        raise ParameterError(f"{option} {path}: is more than the {limit} bytes allowed")
    return b"".join(chunks)


def read_text(path: str, option: str, limit: int = MAX_TEXT_BYTES, encoding: str = "utf-8", *,
              what: str = "") -> str:
    """:func:`read_input` decoded; text that is not ``encoding`` is refused naming the file
    (and ``what`` it should have been: "not valid TOML: ...")."""
    data = read_input(path, option, limit)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        raise ParameterError(f"{option} {path}: {what + ': ' if what else ''}not {encoding} text (byte {e.start}: "
                             f"{data[e.start:e.start + 1]!r})") from None


def load_toml(path: str, option: str, limit: int = MAX_TEXT_BYTES) -> dict:
    """A TOML file under the file rules; not TOML is refused naming the file."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    text = read_text(path, option, limit, what="not valid TOML")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"{option} {path}: not valid TOML: {e}") from None


def open_nofollow(path: str, flags: int = os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode: int = 0o644) -> int:
    """``os.open`` for a file the project writes as a record or a flash bank: never through a
    symbolic link (OSError ELOOP, the link's target untouched) and never onto anything but a
    regular file (a FIFO there would block the writer: OSError)."""
    try:
        fd = os.open(path, flags | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
                     | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as e:
        if e.errno == errno.ELOOP or (e.errno == errno.ENXIO and os.path.islink(path)):
            raise OSError(errno.ELOOP, "is a symbolic link (never written through)", path) from None
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file", path)
    except BaseException:
        os.close(fd)
        raise
    return fd


def write_files(files: dict, option: str) -> list:
    """Write every ``{path: text or bytes}`` whole or not at all, as one set: each new or regular
    file through a temporary file in its own directory, renamed over it only when every file of
    the set is complete (a symbolic link there is replaced, never written through; the old file
    stays whole until then); a special file that already exists (``/dev/null``) written in place.
    Every target is checked first (not a directory, a name its directory takes); an error while
    writing removes the temporary files and renames nothing; a rename that still fails after
    that (a disk error mid-way) leaves the set's earlier files renamed.  :class:`OutputError`
    names the option and the file.  Returns the paths."""
    temps, done = {}, []
    for path in files:       # what a rename would trip on, before anything is written
        name = os.path.basename(path)
        d = os.path.dirname(os.path.abspath(path))
        try:
            name_max = os.pathconf(d, "PC_NAME_MAX")
        except (OSError, ValueError):
            name_max = 255
        if not name or os.path.isdir(path) and not os.path.islink(path):
            raise OutputError(f"{option} {path}: is a directory, not a file; nothing of this output was written")
        if len(os.fsencode(name)) > name_max:
            raise OutputError(f"{option} {path}: the file name is longer than the {name_max} bytes its directory "
                              f"takes; nothing of this output was written")
    try:
        for path, data in files.items():
            raw = data.encode() if isinstance(data, str) else bytes(data)
            try:
                st = os.stat(path) if os.path.lexists(path) and not os.path.islink(path) else None
                if st is not None and not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):
                    if stat.S_ISFIFO(st.st_mode):
                        raise OSError(errno.EINVAL, "is a FIFO (an output is a file)")
                    with open(path, "wb") as f:      # /dev/null, /dev/full: in place
                        f.write(raw)
                    done.append(path)
                    continue
                fd, tmp = tempfile.mkstemp(prefix=".pneumohil-", suffix=".part",
                                           dir=os.path.dirname(os.path.abspath(path)))
                temps[path] = tmp
                with os.fdopen(fd, "wb") as f:
                    f.write(raw)
                    f.flush()
                    os.fsync(f.fileno())
                os.chmod(tmp, stat.S_IMODE(st.st_mode) if st is not None else 0o644)
            except OSError as e:
                raise OutputError(f"{option} {path}: cannot be written ({e.strerror or e}); "
                                  f"nothing of this output was written") from None
        for path, tmp in temps.items():
            try:
                os.replace(tmp, path)
            except OSError as e:
                raise OutputError(f"{option} {path}: cannot be written ({e.strerror or e})") from None
            done.append(path)
    finally:
        for tmp in temps.values():
            if os.path.lexists(tmp):
                os.unlink(tmp)
    return done


def check_directory(path: str, option: str) -> str:
    """Refuse, before the run, a directory the project will write records into that could not
    take them: empty name, a file (or a path under one), not creatable, not writable.  Made if
    missing; a probe file is written and removed at once."""
    if not isinstance(path, str) or not path.strip():
        raise ParameterError(f"{option}: empty path")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ParameterError(f"{option} {path}: is a file, not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ParameterError(f"{option} {path}: cannot be created ({e.strerror or e})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".pneumohil-probe-", dir=path)
    except OSError as e:
        raise ParameterError(f"{option} {path}: does not take a new file ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)
    return path
