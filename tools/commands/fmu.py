"""``pneumohil fmu``: the plant as an FMI 2.0 co-simulation FMU (``export``), and an FMU's
check as the plant node would load it (``check``).  docs/fmi.md."""
from __future__ import annotations

from dbc.options import arg_number, check_output

from .common import add_param_options, params_from_args

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("fmu", help="export the plant as an FMU, check an FMU",
                       description="FMI 2.0: the plant as a co-simulation FMU for other tools, and the check "
                                   "of an FMU before the plant node runs it (docs/fmi.md).")
    s = p.add_subparsers(dest="fmu_command", metavar="ACTION")
    s.required = True
    e = s.add_parser("export", help="write the cylinder as an FMI 2.0 co-simulation FMU (pythonfmu)",
                     description="Write the cylinder (--preset, --param) as an FMI 2.0 co-simulation FMU: "
                                 "inputs the valve's solenoids, outputs the kinematics, pressures, temperatures, "
                                 "end switches and air; every cylinder parameter an FMU parameter in SI. The "
                                 "machine that runs it needs a Python with pneumohil and pythonfmu.")
    e.add_argument("--out", required=True, metavar="FILE.fmu", help="the FMU to write")
    e.add_argument("--start-extended", action="store_true",
                   help="the piston starts at the extended stop (default: the retracted)")
    add_param_options(e, integration=())
    e.add_argument("--step", type=arg_number(0.001, 0.1, "ms"), default=0.1, metavar="MS",
                   help="integration step inside a communication step [ms], 0.001..0.1 (default 0.1), as the "
                        "plant node takes it")
    e.set_defaults(func=_do_export)
    c = s.add_parser("check", help="validate an FMU and say what the plant node would run",
                     description="Validate an FMU's model description (FMPy's checker), find its binary for "
                                 "this machine and resolve the map (--map) against the cylinder's valve.")
    c.add_argument("fmu", metavar="FILE.fmu")
    c.add_argument("--map", metavar="FILE.toml", help="FMU variable names -> the contract's signals (docs/fmi.md)")
    add_param_options(c, integration=())
    c.set_defaults(func=_do_check)


def _do_export(args) -> int:
    from tools.fmu import export_fmu
    check_output(args.out, "--out", {"fmu"})
    params = params_from_args(args)
    out = export_fmu(params, args.out, step=args.step * 1e-3, start_extended=args.start_extended)
    print(f"FMU written to {out}")
    return 0


def _do_check(args) -> int:
    from plant.fmu_map import check_fmu
    params = params_from_args(args)
    for line in check_fmu(args.fmu, params, args.map):
        print(line)
    return 0
