"""The ``pneumohil`` command line: one module per subcommand (``tools/commands``)."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

__all__ = ["main", "COMMANDS"]

#: subcommand name -> module under tools.commands (imported lazily, so --help stays fast)
COMMANDS = {
    "simulate": "tools.commands.simulate",
    "optimize": "tools.commands.optimize",
    "table": "tools.commands.table",
    "flash": "tools.commands.flash",
    "bench": "tools.commands.bench",
    "compare": "tools.commands.compare",
    "nodes": "tools.commands.nodes",      # plant, firmware
}


class CliError(Exception):
    """An error to print as ``error: ...`` with exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pneumohil",
        description="Position-switched braking of pneumatic cylinders: simulate, optimise, bench.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, mod in COMMANDS.items():
        importlib.import_module(mod).add_subparser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, OSError) as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
