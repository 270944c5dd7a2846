"""What the node commands share: stop on SIGTERM/SIGINT, die with the bench, logging, ``error: ...``
and the exit statuses of :mod:`dbc.errors`."""
from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import sys
import threading

from .errors import EXIT_FAILED, EXIT_INTERRUPTED, exit_status

__all__ = ["Parser", "stop_on_signals", "node_main", "add_cpu_option", "pin_to_cpus", "parse_cpu_list", "die_with_parent",
           "PARENT_ENV"]

#: set by :class:`tools.processes.NodeProcess` to the PID of the process that started the node
PARENT_ENV = "PNEUMOHIL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def die_with_parent() -> bool:
    """A node started by the bench dies with it, even when the bench is SIGKILLed (no cleanup
    code runs then): Linux's PR_SET_PDEATHSIG sends this process SIGKILL when its parent ends.
    Set here, in the child, rather than in a ``preexec_fn`` (not safe in a parent with threads);
    the parent may already have died while this interpreter started, so the parent PID the bench
    put in the environment is checked afterwards.  Returns whether it was armed."""
    want = os.environ.pop(PARENT_ENV, None)
    if not want:
        return False
    try:
        want_pid = int(want)
    except ValueError:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        armed = False
    if os.getppid() != want_pid:        # the parent is already gone: we were orphaned
        os._exit(EXIT_FAILED)
    return armed


def add_cpu_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cpu", metavar="LIST",
                   help="run on these CPUs only, e.g. 1 or 0,2-3 (as taskset -c); a scan that "
                        "busy-waits wants a core of its own")


def parse_cpu_list(text: str) -> set[int]:
    """'1' / '0,2-3' -> {0, 2, 3}; ValueError naming the bad part."""
    cpus: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                if a > b or a < 0:
                    raise ValueError
                cpus.update(range(a, b + 1))
            else:
                if int(part) < 0:
                    raise ValueError
                cpus.add(int(part))
        except ValueError:
            raise ValueError(f"--cpu must be a CPU list like 1 or 0,2-3, got {text!r}") from None
    return cpus


def pin_to_cpus(text: str | None) -> set[int] | None:
    """Apply --cpu to this process (all its threads); None when not given."""
    if not text:
        return None
    cpus = parse_cpu_list(text)
    allowed = os.sched_getaffinity(0)
    if not cpus <= allowed:
        raise ValueError(f"--cpu {text}: CPU(s) {', '.join(map(str, sorted(cpus - allowed)))} not available "
                         f"(this process may use {', '.join(map(str, sorted(allowed)))})")
    os.sched_setaffinity(0, cpus)
    return cpus


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop``, so the node leaves its loop and cleans up."""
    for s in (signal.SIGTERM, signal.SIGINT):
        try:
            signal.signal(s, lambda *_: stop.set())
        except ValueError:  # pragma: no cover - not the main thread
            pass


class Parser(argparse.ArgumentParser):
    """argparse for every command line of the project (``pneumohil`` and the nodes): refusals
    printed as ``error: ...``, exit status 2; no abbreviated options; and an empty (or blank)
    value is refused by name for every option and argument (``--channel ''``, ``--preset ''``,
    ``--secret-file ''`` are mistakes, never "the default")."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def _get_value(self, action, arg_string):
        if (isinstance(arg_string, str) and not arg_string.strip()
                and action.nargs not in (argparse.PARSER, argparse.REMAINDER)):   # a subcommand's own
            raise argparse.ArgumentError(action, "empty value (leave the option out for its default)")
        return super()._get_value(action, arg_string)

    def error(self, message):
        self.exit(2, f"error: {message}\n(see {self.prog} --help)\n")


_Parser = Parser


def package_version() -> str:
    """pneumohil's version and the CAN contract's (the DBC's VERSION), as ``--version`` says it."""
    try:
        from importlib.metadata import version
        v = version("pneumohil")
    except Exception:  # pragma: no cover - not installed
        v = "unknown"
    from .contract import database
    return f"pneumohil {v} (CAN contract {database().version})"


def _version(prog: str) -> str:
    return f"{prog}: {package_version()}"


def node_main(argv, prog: str, description: str, tag: str, add_arguments, run_from_args) -> int:
    die_with_parent()
    p = _Parser(prog=prog, description=description)
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument("--version", action="version", version=_version(prog))
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format=f"%(asctime)s {tag} %(levelname)s: %(message)s")
    logging.getLogger("dbc.bus").setLevel(logging.INFO)   # every node says which bus it opened
    try:
        return run_from_args(args)
    except Exception as e:
        status = exit_status(e)
        if status is None:
            raise
        print(f"error: {str(e).strip() or type(e).__name__}", file=sys.stderr)
        return status
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
