"""Switching programs between the simulator and the controller: a template's name
(:data:`plant.program.TEMPLATES`) or a program's text (``[NAME=]P1,...,Pk/HOLD``,
:func:`firmware_sim.program.parse_program`) as the plant's :class:`plant.program.Program` and as
the controller's ``--program`` option.

The controller never imports the plant (DESIGN.md), so it takes a program as data, its phases
written out; the templates' names are resolved here, on the tools' side, once.
"""
from __future__ import annotations

from dbc.errors import ParameterError
from dbc.valves import PORTS

__all__ = ["plant_program", "program_text", "programs_text", "is_four_two"]


def is_four_two(value: str | None, valve: int) -> bool:
    """The paper's 4/2 control map: no program, or ``4/2`` on a directional valve."""
    return value is None or (str(value).strip() == "4/2" and valve != PORTS)


def plant_program(value: str, valve: int, direction: str = "extend"):
    """The :class:`plant.program.Program` of a template's name or a program's text, for
    ``direction`` (the retract stroke runs the mirror); ``4/2`` on a directional valve is
    :func:`plant.program.four_two`.  ParameterError naming what is wrong."""
    from plant.program import TEMPLATES, four_two, ports_program, template
    if not isinstance(value, str) or not value.strip():
        raise ParameterError(f"program must be a template's name ({', '.join(TEMPLATES)}) or phases "
                             f"([NAME=]P1,...,Pk/HOLD), got {value!r}")
    v = value.strip()
    if is_four_two(v, valve):
        return four_two(direction)
    if v in TEMPLATES:
        return template(v, direction)
    if "/" not in v:
        raise ParameterError(f"unknown program template {v!r} (known: {', '.join(TEMPLATES)}; or give the phases, "
                             "[NAME=]P1,...,Pk/HOLD, e.g. cutoff=SE,CE,*CC/CE)")
    from firmware_sim.program import parse_program
    spec = parse_program(v, "program")
    p = ports_program("extend", spec.states, spec.hold, brake=spec.brake, name=spec.name, rules=spec.rules)
    if direction == "extend":
        return p
    if spec.retract is None:
        return p.mirror()
    r = spec.retract
    return ports_program("retract", r.states, r.hold, brake=r.brake, name=spec.name, rules=r.rules)


def program_text(value: str, valve: int) -> str:
    """The controller's ``--program`` text of a template's name or a program's text (``4/2`` on
    a directional valve stays the name of the paper's map)."""
    if is_four_two(value, valve):
        return "4/2"
    p = plant_program(value, valve, "extend")
    if not p.ports:
        raise ParameterError(f"program {value!r} is made of spool positions: the controller runs the 4/2 map "
                             "or independent-port programs")
    return programs_text(p, plant_program(value, valve, "retract"))


def programs_text(extend, retract) -> str:
    """The controller's ``--program`` text of an extend and a retract
    :class:`plant.program.Program` on the independent ports: the extend's phases, and the
    retract's own after a ``|`` where it is not the extend's mirror (the numbers of the speed
    rules written back exactly).  The name is the extend's, less the optimiser's ``/hold XY``."""
    from dataclasses import replace
    from firmware_sim.program import ProgramSpec
    if not (extend.ports and retract.ports) or extend.direction != "extend" or retract.direction != "retract":
        raise ParameterError("programs_text takes an extend and a retract program on the independent ports")

    def spec(p, name):
        return ProgramSpec(name, tuple(int(s) for s in p.states), int(p.hold), p.brake, p.rules)
    own = None if extend.mirror() == replace(retract, name=extend.name) else spec(retract, "")
    return replace(spec(extend, extend.name.split("/hold ")[0]), retract=own).text()
