"""The air bill: position-switched braking against end-position cushions, on the same cylinder
and cycle.

A conventional drive switches its valve only at the ends of the stroke and stops the piston in
cushions that throttle the exhaust; position-switched braking (the paper) reverses the chamber
pressures before the end instead.  Both run here under the same controller (scan period and
latency), the same cycle and dwell: the braking coordinates come from the table generator's rule
for the cylinder (:func:`tools.table.coordinates_for`), the conventional drive brakes nowhere
(x1 = x2 = the end of each stroke) and gets cushions where the cylinder has none.  Supply air is
counted per cycle in kg and in normal litres (ISO 8778: 20 °C, 100 kPa), over whole windows
(each stroke and the dwell after it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plant import CylinderParams, SampledController, simulate_cycle
from plant.simulate import NORMAL_DENSITY_CONDITIONS

__all__ = ["Comparison", "compare", "DEFAULT_CUSHION"]

#: cushions given to a cylinder that has none: length [m], throttle [m²] (plant.presets)
DEFAULT_CUSHION = (0.03, 6e-6)


@dataclass
class Comparison:
    params: CylinderParams
    braking: dict          #: the position-switched drive's figures
    cushioned: dict        #: the conventional drive's
    air_saved: float       #: fraction of the conventional drive's supply air that braking saves
    cycles: object = None  #: (braking CycleResult, cushioned CycleResult), for plots

    programs: dict = None  #: valve topology -> the air-optimal program's figures (tools.air)
    results: dict = field(default_factory=dict)   #: ... and its tools.air.AirResult

    def as_dict(self) -> dict:
        out = {"braking": self.braking | {"air_saved_percent": round(100.0 * self.air_saved, 2)},
               "cushioned": self.cushioned | {"air_saved_percent": 0.0},
               "air_saved_percent": round(100.0 * self.air_saved, 2)}
        if self.programs:
            out["programs"] = self.programs
        return out


def _figures(c, params: CylinderParams, cycles: int, coords) -> dict:
    T, p = NORMAL_DENSITY_CONDITIONS
    rho = p / (params.R * T)
    air = sum(s.air_supply for s in c.strokes)
    n = len(c.strokes)
    ext = [s for s in c.strokes if s.direction == "extend"]
    ret = [s for s in c.strokes if s.direction == "retract"]

    def worst(ss):
        v = [s.max_impact for s in ss if np.isfinite(s.max_impact)]
        return round(float(max(v)), 4) if v else None
    return {"coordinates_mm": {"extend": [round(v * 1e3, 3) for v in coords[0]],
                               "retract": [round(v * 1e3, 3) for v in coords[1]]},
            "all_arrived": all(s.reached for s in c.strokes) and n == 2 * cycles,
            "air_supply_kg_per_cycle": air / cycles, "air_supply_nl_per_cycle": round(air / rho * 1e3 / cycles, 3),
            "cycle_time_s": round(sum(s.window for s in c.strokes) / cycles, 4),
            "stroke_time_s": {"extend": round(float(np.mean([s.stroke_time for s in ext])), 4),
                              "retract": round(float(np.mean([s.stroke_time for s in ret])), 4)},
            "max_impact_m_s": {"extend": worst(ext), "retract": worst(ret)},
            "impacts": int(sum(s.impacts for s in c.strokes))}


def compare(params: CylinderParams, *, cycles: int = 3, dwell: float = 0.3, scan_period: float = 1e-3,
            latency: float = 0.2e-3, cushion: tuple | None = None, record: bool = False) -> Comparison:
    """Both drives over ``cycles`` cycles; the first cycle starts from rest (the figures are
    averages per cycle).  ``cushion`` (length [m], throttle [m²]) for the conventional drive;
    default: the cylinder's own cushions, or :data:`DEFAULT_CUSHION` where it has none."""
    from tools.table import coordinates_for
    params.validate()
    ctrl = SampledController(scan_period, latency, 1e-5)
    e, r, _ = coordinates_for(params, scan_period=scan_period, latency=latency, dwell=dwell)
    a = simulate_cycle(params, e, r, cycles=cycles, dwell=dwell, settle=dwell, controller=ctrl, record=record)
    if cushion is None:
        cushion = (params.lc2, params.fc2) if params.lc2 > 0 else DEFAULT_CUSHION
    lc, fc = cushion
    pc = params.replace(lc1=lc, lc2=lc, fc1=fc, fc2=fc).validate()
    ends = ((pc.x_end, pc.x_end), (pc.x_start, pc.x_start))
    b = simulate_cycle(pc, *ends, cycles=cycles, dwell=dwell, settle=dwell, controller=ctrl, record=record)
    fa, fb = _figures(a, params, cycles, (e, r)), _figures(b, pc, cycles, ends)
    fb["cushion"] = {"length_mm": round(lc * 1e3, 3), "throttle_mm2": round(fc * 1e6, 4)}
    saved = 1.0 - fa["air_supply_kg_per_cycle"] / fb["air_supply_kg_per_cycle"]
    for f in (fa, fb):
        f["air_supply_kg_per_cycle"] = round(f["air_supply_kg_per_cycle"], 8)
    return Comparison(params, fa, fb, saved, (a, b))


#: the valve topologies ``compare --valves`` takes: name -> (what it is, the cross-over area [m²]:
#: None none, 0 the cylinder's own, else the supply line's area ``"f1"``)
TOPOLOGIES = {"2/2": ("four 2/2 valves, one a chamber and reservoir, no cross-over", None),
              "2/2-crossover": ("four 2/2 valves and a cross-over 2/2 valve (the cylinder's, else of the supply "
                                "line's area)", "f1")}


def air_optimal(comp: Comparison, valves, spec=None, *, templates=None, holds=None) -> dict:
    """The air-optimal program (tools.air.optimize_air) for each valve topology of ``valves``
    (:data:`TOPOLOGIES`) on the compared cylinder and cycle; each entry has the drive's figures
    under the sampled controller and its own ``air_saved_percent`` against the cushioned drive
    measured here (or why no program meets the constraints)."""
    from tools.air import optimize_air
    out = {}
    for name in valves:
        if name not in TOPOLOGIES:
            raise ValueError(f"unknown valve topology {name!r} (known: {', '.join(TOPOLOGIES)})")
    for name in valves:
        cross = TOPOLOGIES[name][1]
        if cross == "f1":
            cross = 0.0 if comp.params.crossover else comp.params.f1
        r = optimize_air(comp.params, spec, templates=templates, holds=holds, crossover=cross, comparison=comp)
        comp.results[name] = r
        if r.best is None:
            out[name] = {"feasible": False, "why": r.templates}
            continue
        f = dict(r.figures)
        f["program"] = r.best.describe()
        f["feasible"] = True
        f["air_saved_percent"] = round(100.0 * (1.0 - f["air_supply_kg_per_cycle"]
                                                / comp.cushioned["air_supply_kg_per_cycle"]), 2)
        out[name] = f
    comp.programs = out
    return out
