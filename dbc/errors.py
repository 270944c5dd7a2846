"""The one error tree of pneumohil: every error we expect, under one root, with the stdlib meaning.

It lives in ``dbc``, the bottom layer, so that every layer can raise it without breaking the
layering (``tools`` -> (``plant``, ``firmware_sim``) -> ``dbc``).  As in python-can
(``CanTimeoutError(CanError, TimeoutError)``) each class also inherits the stdlib exception whose
meaning it has, so ``except ValueError`` still catches a bad parameter.

Every class has an ``exit_status``: what the command line exits with when it ends on that error
(docs/errors.md, "Errors and exit statuses")::

    0    success
    1    pneumohil bench: the run did not go through (FAULT, refused, stopped, a node or the
         recorder ended or never came up, the timeout; see the report)
    2    input refused before any work: a parameter, option, file, scenario or table image
    3    the work failed: a bench stroke above the impact limit, an unsafe table, the bus, the
         flash, a UDS request
    130  interrupted (SIGINT / Ctrl-C)
"""
from __future__ import annotations

__all__ = ["PneumohilError", "ParameterError", "TableError", "PromiseError", "EncodeError", "DecodeError", "BusError",
           "NetworkError", "BenchError", "FlashError", "OutputError", "exit_status", "EXIT_OK", "EXIT_INCOMPLETE",
           "EXIT_INPUT", "EXIT_FAILED", "EXIT_INTERRUPTED"]

EXIT_OK = 0
EXIT_INCOMPLETE = 1
EXIT_INPUT = 2
EXIT_FAILED = 3
EXIT_INTERRUPTED = 130


class PneumohilError(Exception):
    """The root: anything pneumohil raises on purpose."""

    exit_status = EXIT_FAILED


class ParameterError(PneumohilError, ValueError):
    """A parameter or option is not acceptable; the message names the field and the reason."""

    exit_status = EXIT_INPUT


class TableError(PneumohilError, ValueError):
    """A switching-coordinate table (or its image) is refused; the message names the fault."""

    exit_status = EXIT_INPUT


class PromiseError(TableError):
    """A table whose promise (its bound on every impact) is above the limit asked for: not made,
    not installed, not used; the message names the cells."""

    exit_status = EXIT_FAILED


class EncodeError(PneumohilError, ValueError):
    """A value does not fit its signal (out of range, missing); the message names it."""

    exit_status = EXIT_INPUT


class DecodeError(PneumohilError, ValueError):
    """A frame is not a valid instance of its message (unknown id, wrong length)."""

    exit_status = EXIT_INPUT


class BusError(PneumohilError, OSError):
    """A CAN bus could not be opened or failed (interface missing, socket error)."""


class OutputError(PneumohilError, OSError):
    """An output file could not be written (disk full, permission, a vanished directory); the
    message names the option and the file.  What was there before stays whole."""


class NetworkError(PneumohilError, RuntimeError):
    """A node's receive thread died; :meth:`dbc.Network.check` re-raises its exception."""


class BenchError(PneumohilError, RuntimeError):
    """The bench could not run (a node did not come up, the recorder failed); the message says which."""

    exit_status = 1   # the run did not go through, like a run that ends in FAULT

class FlashError(PneumohilError, RuntimeError):
    """A flash operation failed: the emulated flash (out of order, an I/O error) or a download
    by the flashing client (which adds the UDS step and the NRC)."""


def exit_status(exc: BaseException) -> int | None:
    """The documented exit status for an error the command line expects, or None for a bug
    (which is shown as a traceback)."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    if isinstance(exc, PneumohilError):
        return exc.exit_status
    if isinstance(exc, ValueError):
        return EXIT_INPUT
    if isinstance(exc, (OSError, MemoryError)):
        return EXIT_FAILED
    try:
        import can
    except ImportError:  # pragma: no cover
        return None
    if isinstance(exc, can.CanError):
        return EXIT_FAILED
    return None
