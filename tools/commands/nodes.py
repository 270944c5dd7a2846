"""``pneumohil plant`` and ``pneumohil firmware``: run one node alone on the bus."""
from __future__ import annotations

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    from firmware_sim import node as fw
    from plant import node as pl

    p = sub.add_parser("plant", help="run the plant node (RK4 cylinder model) on the bus",
                       description="Run the plant node against any controller on the bus.")
    pl.add_arguments(p)
    p.set_defaults(func=lambda args: pl.run_from_args(args))
    f = sub.add_parser("firmware", help="run the PLC-style controller node on the bus",
                       description="Run the controller node against any plant on the bus.")
    fw.add_arguments(f)
    f.set_defaults(func=lambda args: fw.run_from_args(_with_program(args)))


def _with_program(args):
    """--program: a template's name (plant.program.TEMPLATES) written out as its phases, which
    the controller node takes (it never imports the plant)."""
    if args.program is not None:
        from dbc.valves import VALVE_TYPES
        from tools.programs import program_text
        args.program = program_text(args.program, VALVE_TYPES[args.valve])
    return args
