"""What both node commands share: stop on SIGTERM/SIGINT, logging, ``error: ...`` and exit 2."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

__all__ = ["stop_on_signals", "node_main"]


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
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
