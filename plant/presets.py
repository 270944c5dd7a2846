"""Named cylinders: the paper's, and realistic drives of the same size with the effects of real
hardware (valve timing and ratings, seal friction, heat, cushions).

Every value is in user units (as ``--param`` takes them: mm, mm², MPa, kg, N, ms,
dm³/(s·bar)) and carries where it comes from, or says that it is an assumption.  Defaults stay
the paper's: a preset only changes what it names.
"""
from __future__ import annotations

from .params import CylinderParams, ParameterError, from_user_units

__all__ = ["PRESETS", "preset", "preset_names", "describe", "user_values"]

#: the valve of the realistic presets: a 1/4" solenoid valve with about the paper's line area
_VALVE = {
    "C1": (2.8, "ISO 6358 conductance with the paper's 14 mm² effective area (5.0 mm² per dm³/(s·bar))"),
    "C2": (2.6, "the paper's 13 mm², the same way"),
    "b1": (0.3, "critical pressure ratio of small valves, 0.28-0.37 (catalogue range; assumption within it)"),
    "b2": (0.3, "as b1"),
    "tau_on": (12.0, "solenoid response time, catalogues give 5-30 ms (assumption within the range)"),
    "tau_off": (18.0, "release is slower than pull-in on spring-return valves (assumption)"),
    "t_open": (4.0, "spool travel while the flow area opens (assumption)"),
}
#: seal friction of about 10 % of the cylinder force at 0.6 MPa (F_C ≈ 480 N of ≈ 4.7 kN)
_FRICTION = {
    "F0": (200.0, "seal friction at zero pressure (assumption)"),
    "fc": (400.0, "growth with p1 + p2 [N/MPa]: 10-20 % of the force is typical (assumption at 10 %)"),
    "Fs_ratio": (1.3, "breakaway 30 % above sliding friction (assumption)"),
    "vs": (0.01, "Stribeck velocity [m/s] (assumption)"),
    "cv": (300.0, "viscous friction [N·s/m] (assumption)"),
}
_HEAT = {
    "alpha": (30.0, "wall heat transfer coefficient [W/(m²·K)], literature 10-100 (assumption)"),
    "Tw": (293.0, "the wall at room temperature"),
}
_CUSHIONS = {
    "lc1": (30.0, "cushion length of a 100 mm bore ISO 15552 cylinder, about 30 mm (catalogues; assumption)"),
    "lc2": (30.0, "as lc1"),
    "fc1": (6.0, "cushion throttle [mm²], tuned for the paper's 350 kg (the needle a fitter sets)"),
    "fc2": (6.0, "as fc1"),
}

PRESETS: dict[str, dict] = {
    "paper": {
        "description": "the paper's cylinder: 100 mm bore, 40 mm rod, 400 mm stroke, 350 kg, 700 N, an ideal "
                       "4/2 valve (Strizhak, Rogovyi, Iglin; docs/model.md)",
        "params": {},
    },
    "paper-valve": {
        "description": "the paper's cylinder behind a real 4/2 solenoid valve (ISO 6358 ratings, response times)",
        "params": dict(_VALVE),
    },
    "paper-heat": {
        "description": "the paper's cylinder with wall heat alone (the paper's model has none: air trapped from "
                       "stroke to stroke cools from cycle to cycle; docs/air.md)",
        "params": dict(_HEAT),
    },
    "paper-real": {
        "description": "the paper's cylinder as hardware: real valve, seal friction, wall heat",
        "params": {**_VALVE, **_FRICTION, **_HEAT},
    },
    "paper-cushioned": {
        "description": "the paper's cylinder as hardware with end-position cushions, for switching only at the "
                       "ends (the baseline of the air bill)",
        "params": {**_VALVE, **_FRICTION, **_HEAT, **_CUSHIONS},
    },
    "iso15552-100-real": {
        "description": "an ISO 15552 100/40 cylinder (F1 = 7854 mm², F2 = 6597 mm²) as hardware, 5/2 bistable valve",
        "params": {"F1": (7854.0, "100 mm bore: π·50²"), "F2": (6597.0, "minus a 40 mm rod: π·(50² - 20²)"),
                   **_VALVE, "valve": ("5/2", "a bistable 5/2 valve holds its position without power"),
                   **_FRICTION, **_HEAT},
    },
    "iso15552-100-5/3": {
        "description": "the same cylinder on a 5/3 closed-centre valve (FAULT stops the piston where it is)",
        "params": {"F1": (7854.0, "100 mm bore"), "F2": (6597.0, "40 mm rod"), **_VALVE,
                   "valve": ("5/3-closed", "closed centre: both chambers shut with both solenoids off"),
                   **_FRICTION, **_HEAT},
    },
}


def preset_names() -> list[str]:
    return list(PRESETS)


def preset(name: str, base: CylinderParams | None = None) -> CylinderParams:
    """The preset's parameters (on ``base``, default the paper's)."""
    try:
        entry = PRESETS[name]
    except KeyError:
        raise ParameterError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})") from None
    return from_user_units({k: v for k, (v, _) in entry["params"].items()}, base=base)


def user_values(name: str) -> dict:
    """The preset's values in user units, as ``--param`` and a [params] table take them."""
    if name not in PRESETS:
        raise ParameterError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return {k: v for k, (v, _) in PRESETS[name]["params"].items()}


def describe(name: str) -> list[str]:
    """Lines saying what the preset sets and where each value comes from."""
    entry = PRESETS[name]
    out = [f"{name}: {entry['description']}"]
    out += [f"  {k} = {v}  ({why})" for k, (v, why) in entry["params"].items()]
    return out
