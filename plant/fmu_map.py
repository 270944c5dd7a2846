"""The FMU plant's map and checks (:mod:`plant.fmu` runs it): which FMU variable carries which
signal of the CAN contract, and everything about an FMU that is checked before it runs.

The **map** (a TOML file, docs/fmi.md)::

    [inputs]                  # the ValveCommand solenoids -> FMU inputs (Boolean, Integer or Real)
    ValveY = "u_retract"
    [outputs]                 # contract signal <- FMU variable, in SI (or with a scale into SI)
    Position = "pos"                               # m
    Velocity = { var = "vel_mm_s", scale = 1e-3 }  # m/s
    [start]                   # FMU variable = value, set before its initialisation
    k_spring = 2000.0
    [fmu]
    kind = "model-exchange"   # or "co-simulation" (default: co-simulation where it offers it)
    max_step = 1e-3           # model exchange: the solver's largest step [s]

Without a map the FMU's names are those of ``pneumohil fmu export`` (:data:`DEFAULT_MAP`).
Required: the solenoid inputs of the cylinder's valve (:func:`inputs_of`), ``Position`` and
``Velocity``; the rest is optional.  :func:`load_fmu` refuses, naming it, a file that is not a
zip, a missing or malformed ``modelDescription.xml``, the wrong FMI version or kind, no binary
for this machine, a required signal unmapped or a mapped variable the FMU does not have.
"""
from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass, field

from dbc.errors import ParameterError
from dbc.valves import PORT_SIGNALS, PORTS, VALVE_NAMES

from .layout import MSI, MVE, P1, P2, T1, T2, V, X
from .params import CylinderParams

__all__ = ["FmuMap", "DEFAULT_MAP", "OUTPUT_SIGNALS", "KINDS", "inputs_of", "load_map", "read_description",
           "load_fmu", "check_fmu"]


#: the contract's output signals an FMU can give: signal -> (state row or None, what it is, unit)
OUTPUT_SIGNALS = {
    "Position": (X, "piston position", "m"),
    "Velocity": (V, "piston velocity", "m/s"),
    "P1": (P1, "pressure in chamber 1", "Pa"),
    "P2": (P2, "pressure in chamber 2", "Pa"),
    "T1": (T1, "temperature in chamber 1", "K"),
    "T2": (T2, "temperature in chamber 2", "K"),
    "Psupply": (None, "supply pressure", "Pa"),
    "SupplyAir": (MSI, "air taken from the supply since the start", "kg"),
    "VentedAir": (MVE, "air vented since the start", "kg"),
    "EndRetracted": (None, "end switch at the retracted stop", "-"),
    "EndExtended": (None, "end switch at the extended stop", "-"),
    "ImpactCount": (None, "impacts since the start", "-"),
    "ImpactVelocity": (None, "speed of the last impact", "m/s"),
    "ImpactStop": (None, "stop of the last impact (1 retracted, 2 extended)", "-"),
    "ImpactTime": (None, "time of the last impact", "s"),
}
_REQUIRED_OUTPUTS = ("Position", "Velocity")

#: the names of ``pneumohil fmu export`` (tools.fmu): the map without --map
DEFAULT_MAP = {
    "inputs": {s: s for s in ("ValveY", "ValveY2", *PORT_SIGNALS)},
    "outputs": {"Position": "x", "Velocity": "v", "P1": "p1", "P2": "p2", "T1": "T1", "T2": "T2",
                "Psupply": "p_supply", "SupplyAir": "air_supply", "VentedAir": "air_vented",
                "EndRetracted": "end_retracted", "EndExtended": "end_extended", "ImpactCount": "impact_count",
                "ImpactVelocity": "impact_velocity", "ImpactStop": "impact_stop", "ImpactTime": "impact_time"},
}

KINDS = {"co-simulation": "CoSimulation", "model-exchange": "ModelExchange"}


def inputs_of(valve: int, crossover: bool = False) -> tuple[str, ...]:
    """The solenoid outputs a valve topology's controller drives (ValveCommand signals): the
    4/2's ``ValveY``, a 5/2's or 5/3's ``ValveY ValveY2``, the 2/2 ports' ``ValveS1 ValveE1
    ValveS2 ValveE2`` and ``ValveX`` with a cross-over."""
    if valve == PORTS:
        return tuple(s for s in PORT_SIGNALS if crossover or s != "ValveX")
    return ("ValveY",) if valve == 0 else ("ValveY", "ValveY2")


@dataclass(frozen=True)
class _Var:
    name: str                 #: the FMU's variable
    scale: float = 1.0        #: SI = value * scale + offset
    offset: float = 0.0


@dataclass(frozen=True)
class FmuMap:
    """A map as read (:func:`load_map`): signal -> FMU variable, start values, the kind."""

    inputs: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    start: dict = field(default_factory=dict)
    kind: str | None = None
    max_step: float = 1e-3
    #: the map is the default one (optional names the FMU does not have are skipped)
    default: bool = False
    source: str = "the default map (the names of pneumohil fmu export)"


def _var(entry, where: str) -> _Var:
    if isinstance(entry, str) and entry:
        return _Var(entry)
    if isinstance(entry, dict):
        unknown = set(entry) - {"var", "scale", "offset"}
        if unknown or not isinstance(entry.get("var"), str) or not entry.get("var"):
            raise ParameterError(f"{where} must be a variable name or {{ var = NAME, scale = .., offset = .. }}, "
                                 f"got {entry!r}")
        out = {}
        for k in ("scale", "offset"):
            v = entry.get(k, 1.0 if k == "scale" else 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"{where} {k} must be a finite number, got {v!r}")
            out[k] = float(v)
        if out["scale"] == 0.0:
            raise ParameterError(f"{where} scale must not be 0")
        return _Var(entry["var"], **out)
    raise ParameterError(f"{where} must be a variable name or {{ var = NAME, scale = .. }}, got {entry!r}")


def load_map(path: str | None) -> FmuMap:
    """The map of ``--map FILE.toml`` (None: :data:`DEFAULT_MAP`), every key checked by name."""
    if path is None:
        return FmuMap(inputs={k: _Var(v) for k, v in DEFAULT_MAP["inputs"].items()},
                      outputs={k: _Var(v) for k, v in DEFAULT_MAP["outputs"].items()}, default=True)
    from dbc.options import load_toml
    doc = load_toml(path, "--map")
    unknown = set(doc) - {"inputs", "outputs", "start", "fmu"}
    if unknown:
        raise ParameterError(f"--map {path}: unknown table(s) {', '.join(sorted(map(str, unknown)))} "
                             "(known: [inputs], [outputs], [start], [fmu])")
    for t in ("inputs", "outputs", "start", "fmu"):
        if t in doc and not isinstance(doc[t], dict):
            raise ParameterError(f"--map {path}: [{t}] must be a table")
    ins = doc.get("inputs", {})
    bad = set(ins) - set(DEFAULT_MAP["inputs"])
    if bad:
        raise ParameterError(f"--map {path}: [inputs] {', '.join(sorted(bad))} is not a solenoid of the ValveCommand "
                             f"frame (known: {', '.join(DEFAULT_MAP['inputs'])})")
    outs = doc.get("outputs", {})
    bad = set(outs) - set(OUTPUT_SIGNALS)
    if bad:
        raise ParameterError(f"--map {path}: [outputs] {', '.join(sorted(bad))} is not a plant signal (known: "
                             f"{', '.join(OUTPUT_SIGNALS)})")
    start = {}
    for k, v in doc.get("start", {}).items():
        if isinstance(v, bool) or isinstance(v, (int, float)) and math.isfinite(v):
            start[k] = v
        else:
            raise ParameterError(f"--map {path}: [start] {k} must be a finite number or true/false, got {v!r}")
    f = doc.get("fmu", {})
    bad = set(f) - {"kind", "max_step"}
    if bad:
        raise ParameterError(f"--map {path}: unknown [fmu] key(s) {', '.join(sorted(bad))} (known: kind, max_step)")
    kind = f.get("kind")
    if kind is not None and kind not in KINDS:
        raise ParameterError(f"--map {path}: [fmu] kind must be one of {', '.join(KINDS)}, got {kind!r}")
    max_step = f.get("max_step", 1e-3)
    if isinstance(max_step, bool) or not isinstance(max_step, (int, float)) or not 1e-7 <= max_step <= 1.0:
        raise ParameterError(f"--map {path}: [fmu] max_step must be within 1e-7..1 s, got {max_step!r}")
    return FmuMap(inputs={k: _var(v, f"--map {path}: [inputs] {k}") for k, v in ins.items()},
                  outputs={k: _var(v, f"--map {path}: [outputs] {k}") for k, v in outs.items()},
                  start=start, kind=kind, max_step=float(max_step), source=f"--map {path}")


# -- the file -------------------------------------------------------------------------------------
def _fmpy():
    try:
        import fmpy
    except ImportError as e:   # pragma: no cover
        raise ParameterError(f"--fmu needs FMPy (pip install -e \".[fmi]\"): {e}") from None
    return fmpy


def read_description(path: str):
    """(the FMU's model description (FMPy's), the archive's file names), every fault of the file
    refused naming it."""
    _fmpy()
    from fmpy import read_model_description
    if not os.path.isfile(path):
        raise ParameterError(f"--fmu {path}: no such file")
    if not zipfile.is_zipfile(path):
        raise ParameterError(f"--fmu {path}: not an FMU (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError) as e:
        raise ParameterError(f"--fmu {path}: not an FMU (a broken zip archive: {e})") from None
    if "modelDescription.xml" not in names:
        raise ParameterError(f"--fmu {path}: not an FMU (no modelDescription.xml in the archive)")
    try:
        md = read_model_description(path, validate=False)
    except Exception as e:   # lxml's syntax errors, FMPy's own
        raise ParameterError(f"--fmu {path}: modelDescription.xml is malformed: {e}") from None
    if md.fmiVersion != "2.0":
        raise ParameterError(f"--fmu {path}: FMI {md.fmiVersion}; the plant node runs FMI 2.0 FMUs")
    return md, names


def _kind(path: str, md, wanted: str | None) -> str:
    offered = [k for k, attr in KINDS.items() if getattr(md, "coSimulation" if attr == "CoSimulation"
                                                           else "modelExchange") is not None]
    if not offered:
        raise ParameterError(f"--fmu {path}: offers neither co-simulation nor model exchange")
    kind = wanted or offered[0]
    if kind not in offered:
        raise ParameterError(f"--fmu {path}: has no {kind} interface (it offers {', '.join(offered)})")
    return kind


def _binary(path: str, md, names: set, kind: str) -> str:
    from fmpy import platform, sharedLibraryExtension
    ident = (md.coSimulation if kind == "co-simulation" else md.modelExchange).modelIdentifier
    want = f"binaries/{platform}/{ident}{sharedLibraryExtension}"
    if want not in names:
        have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2
                       and n.split("/")[1]})
        raise ParameterError(f"--fmu {path}: no binary for this machine ({want}; it has "
                             f"{', '.join(have) if have else 'no binaries'})")
    with zipfile.ZipFile(path) as z:
        head = z.open(want).read(4)
        if sharedLibraryExtension == ".so" and head != b"\x7fELF":
            raise ParameterError(f"--fmu {path}: its binary {want} is no shared library "
                                 f"({'empty' if not head else 'not ELF'})")
        if str(md.generationTool or "").startswith("PythonFMU"):
            # pythonfmu's wrapper loads the script resources/slavemodule.txt names; without it the
            # wrapper dereferences nothing and the process dies (a review saw a segfault)
            script = z.read("resources/slavemodule.txt").decode(errors="replace").strip() \
                if "resources/slavemodule.txt" in names else None
            if not script or f"resources/{script}.py" not in names:
                raise ParameterError(f"--fmu {path}: a pythonfmu FMU without its script (resources/"
                                     f"{'slavemodule.txt' if not script else script + '.py'} is missing)")
    return want


def _resolve(path: str, md, fmap: FmuMap, params: CylinderParams) -> tuple[dict, dict]:
    """(signal -> (_Var, the FMU's variable)) of the inputs and the outputs, refusing by name."""
    by_name = {v.name: v for v in md.modelVariables}
    valve = VALVE_NAMES[params.valve]
    ins = {}
    for sig in inputs_of(params.valve, params.crossover):
        entry = fmap.inputs.get(sig)
        if entry is None:
            raise ParameterError(f"--fmu {path}: the solenoid {sig} of the cylinder's valve ({valve}) is not mapped: "
                                 f"name its FMU input in [inputs] of {fmap.source}")
        var = by_name.get(entry.name)
        if var is None or var.causality != "input":
            what = "has no variable" if var is None else f"has {entry.name!r} as {var.causality}, not an input:"
            raise ParameterError(f"--fmu {path}: {what} {entry.name!r} for the solenoid {sig} ({valve}; "
                                 f"{fmap.source})")
        _check_type(path, var, f"the solenoid {sig}", fmap)
        ins[sig] = (entry, var)
    extra = set(fmap.inputs) - set(inputs_of(params.valve, params.crossover))
    if extra and not fmap.default:
        raise ParameterError(f"--fmu {path}: [inputs] {', '.join(sorted(extra))} of {fmap.source}: not a solenoid of "
                             f"the cylinder's valve ({valve}: {', '.join(inputs_of(params.valve, params.crossover))})")
    outs = {}
    for sig in OUTPUT_SIGNALS:
        entry = fmap.outputs.get(sig)
        if entry is None:
            if sig in _REQUIRED_OUTPUTS:
                raise ParameterError(f"--fmu {path}: {sig} is required and not mapped: name its FMU output in "
                                     f"[outputs] of {fmap.source}")
            continue
        var = by_name.get(entry.name)
        if var is None or var.causality not in ("output", "local"):
            if fmap.default and sig not in _REQUIRED_OUTPUTS and var is None:
                continue       # the default map: an optional signal this FMU does not give
            what = "has no variable" if var is None else f"has {entry.name!r} as {var.causality}, not an output:"
            raise ParameterError(f"--fmu {path}: {what} {entry.name!r} for {sig} ({fmap.source})")
        _check_type(path, var, sig, fmap)
        outs[sig] = (entry, var)
    if ("ImpactCount" in outs) != ("ImpactVelocity" in outs):
        raise ParameterError(f"--fmu {path}: ImpactCount and ImpactVelocity go together ({fmap.source}): map both, or "
                             "neither and the node finds the impacts in the kinematics")
    if ("EndRetracted" in outs) != ("EndExtended" in outs):
        raise ParameterError(f"--fmu {path}: EndRetracted and EndExtended go together ({fmap.source})")
    for name in fmap.start:
        var = by_name.get(name)
        if var is None:
            raise ParameterError(f"--fmu {path}: has no variable {name!r} ([start] of {fmap.source})")
        if var.causality not in ("parameter", "input") and var.variability != "tunable":
            if var.initial not in ("exact", "approx"):
                raise ParameterError(f"--fmu {path}: {name!r} is {var.causality} without a start value: it cannot "
                                     f"be set ([start] of {fmap.source})")
    return ins, outs


#: the FMI 2.0 variable types a signal can be carried by (a String cannot)
_SIGNAL_TYPES = ("Real", "Integer", "Boolean", "Enumeration")


def _check_type(path: str, var, what: str, fmap: FmuMap) -> None:
    if var.type not in _SIGNAL_TYPES:
        raise ParameterError(f"--fmu {path}: {var.name!r} for {what} is a {var.type} variable: a signal must be "
                             f"{', '.join(_SIGNAL_TYPES)} ({fmap.source})")


def _check_cylinder(path: str, md, fmap: FmuMap, params: CylinderParams) -> None:
    """An FMU that ``pneumohil fmu export`` wrote declares its cylinder (every parameter's start
    value): it must be the cylinder the node and the controller are told of (the map's [start]
    counts as the FMU's), or the controller drives a valve or a stroke the FMU does not have."""
    from .params import PARAM_FIELDS
    if not str(md.description or "").startswith("pneumohil:"):
        return                      # a foreign FMU: its parameters are its own business
    by_name = {v.name: v for v in md.modelVariables}
    diff = []
    for name in PARAM_FIELDS:
        v = by_name.get(name)
        if v is None or v.causality != "parameter" or v.start is None:
            continue
        have = float(fmap.start.get(name, v.start))
        want = float(getattr(params, name))
        if not math.isclose(have, want, rel_tol=1e-9, abs_tol=1e-15):
            diff.append(f"{name} {have:g} (the cylinder's {want:g})")
    if diff:
        raise ParameterError(f"--fmu {path}: exported for another cylinder: {', '.join(diff[:6])}"
                             f"{', ...' if len(diff) > 6 else ''}: give the cylinder it was exported for (the same "
                             f"--preset and --param), or set those parameters to the cylinder's in [start] of the "
                             f"map")


@dataclass
class _Loaded:
    path: str
    md: object
    kind: str
    binary: str
    inputs: dict
    outputs: dict
    fmap: FmuMap


def load_fmu(path: str, params: CylinderParams, map_path: str | None = None) -> _Loaded:
    """Everything about an FMU that can be checked before it runs (nothing is instantiated)."""
    params.validate()
    fmap = load_map(map_path)
    md, names = read_description(path)
    kind = _kind(path, md, fmap.kind)
    binary = _binary(path, md, names, kind)
    ins, outs = _resolve(path, md, fmap, params)
    _check_cylinder(path, md, fmap, params)
    return _Loaded(path, md, kind, binary, ins, outs, fmap)


def check_fmu(path: str, params: CylinderParams, map_path: str | None = None) -> list[str]:
    """What ``pneumohil fmu check`` prints: the FMU, FMPy's validation, the map resolved."""
    from fmpy.validation import validate_fmu
    ld = load_fmu(path, params, map_path)
    md = ld.md
    lines = [f"{path}: FMI {md.fmiVersion} {ld.kind}, model {md.modelName!r} ({md.generationTool or 'unknown tool'}), "
             f"binary {ld.binary}"]
    problems = validate_fmu(path)
    lines.append("validation (FMPy): " + ("passed" if not problems else f"{len(problems)} problem(s)"))
    lines += [f"  {p}" for p in problems]
    lines.append(f"map: {ld.fmap.source}; the cylinder's valve {VALVE_NAMES[params.valve]}")
    for sig, (e, v) in ld.inputs.items():
        lines.append(f"  in   {sig:<15} -> {e.name} ({v.type})")
    for sig, (e, v) in ld.outputs.items():
        sc = f" * {e.scale:g}" if e.scale != 1.0 else ""
        sc += f" + {e.offset:g}" if e.offset else ""
        lines.append(f"  out  {sig:<15} <- {e.name}{sc} ({v.type}{', ' + v.unit if v.unit else ''})")
    if "ImpactCount" not in ld.outputs:
        lines.append("  impacts: found by the node in the kinematics (the FMU reports none)")
    if "EndRetracted" not in ld.outputs:
        lines.append("  end switches: closed by the node from the position")
    for k, v in ld.fmap.start.items():
        lines.append(f"  start {k} = {v!r}")
    return lines
