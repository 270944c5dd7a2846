"""The ``pneumohil`` command line: one module per subcommand (``tools/commands``)."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from dbc.errors import EXIT_INPUT, EXIT_INTERRUPTED, PneumohilError, exit_status
from dbc.nodecli import Parser as NodeParser

__all__ = ["main", "COMMANDS", "describe_error"]

#: subcommand name -> module under tools.commands (imported lazily, so --help stays fast)
COMMANDS = {
    "simulate": "tools.commands.simulate",
    "optimize": "tools.commands.optimize",
    "table": "tools.commands.table",
    "flash": "tools.commands.flash",
    "bench": "tools.commands.bench",
    "compare": "tools.commands.compare",
    "nodes": "tools.commands.nodes",      # plant, firmware
    "fmu": "tools.commands.fmu",
}


class Parser(NodeParser):
    """argparse, with its refusals printed like every other: ``error: ...`` first, exit status 2;
    no abbreviated options (``--secret`` must not quietly mean ``--secret-file``); an empty
    value refused by name (:class:`dbc.nodecli.Parser`)."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"error: {message}\n(see {self.prog} --help)\n")


def version() -> str:
    """pneumohil's version and the CAN contract's (the DBC's VERSION)."""
    from dbc.nodecli import package_version
    return package_version()


def _common_options(p: argparse.ArgumentParser, top: bool) -> None:
    """-v/--debug before or after the subcommand (after: not defaulted, so before still counts)."""
    d = {} if top else {"default": argparse.SUPPRESS}
    p.add_argument("--debug", action="store_true", help="show tracebacks", **({} if top else d))
    p.add_argument("-v", "--verbose", action="count", help="more log output", **({"default": 0} if top else d))


def _subparsers(p: argparse.ArgumentParser):
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for child in a.choices.values():
                yield child
                yield from _subparsers(child)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="pneumohil",
        description="Position-switched braking of pneumatic cylinders: simulate, optimise, bench.")
    parser.add_argument("--version", action="version", version=version())
    _common_options(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, mod in COMMANDS.items():
        importlib.import_module(mod).add_subparser(sub)
    for child in _subparsers(parser):
        _common_options(child, top=False)
    return parser


#: the status when stdout's reader closed it early (a pipe into head): as SIGPIPE would end it
EXIT_BROKEN_PIPE = 141


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:      # --help (0) or a refused option (2): a status, not an exception
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_INPUT
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("dbc.bus").setLevel(logging.INFO)   # every command says which bus it opened
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:
        # the reader went away (pneumohil table show t.bin | head): say nothing more, as a
        # program that SIGPIPE ends would (status 128 + 13)
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return EXIT_BROKEN_PIPE
    except Exception as e:
        status = exit_status(e)
        if status is None or args.debug:
            raise
        print(f"error: {describe_error(e)}", file=sys.stderr)
        return status
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def describe_error(e: BaseException) -> str:
    """The one line after ``error:``: the message, with what kind of failure it was where the
    message alone does not say."""
    msg = str(e).strip() or type(e).__name__
    if isinstance(e, MemoryError):
        return f"not enough memory: {msg}"
    try:
        import can
        if isinstance(e, can.CanError) and not isinstance(e, PneumohilError):
            return f"CAN bus: {msg}"
    except ImportError:  # pragma: no cover
        pass
    return msg


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
