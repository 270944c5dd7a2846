"""What both node commands share: stop on SIGTERM/SIGINT, logging, ``error: ...`` and exit 2."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from .errors import EXIT_INTERRUPTED, exit_status

__all__ = ["stop_on_signals", "node_main", "add_cpu_option", "pin_to_cpus", "parse_cpu_list"]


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


def node_main(argv, prog: str, description: str, tag: str, add_arguments, run_from_args) -> int:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("-v", "--verbose", action="store_true")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format=f"%(asctime)s {tag} %(levelname)s: %(message)s")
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
