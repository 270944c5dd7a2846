"""Options shared by subcommands: cylinder parameters in user units, integration settings."""
from __future__ import annotations

import json
import math
import sys
from contextlib import contextmanager

from dbc.options import arg_number
from plant import CylinderParams, ParameterError, from_user_units
from plant.params import USER_UNITS

__all__ = ["add_param_options", "params_from_args", "param_items", "preset_base", "progress_bar", "print_json", "parse_range",
           "load_toml", "check_work", "announce", "PLOT_SUFFIXES", "MAX_STEPS", "MAX_RECORDED_STEPS",
           "MAX_RANGE_POINTS"]

#: what matplotlib writes (without importing it to ask)
PLOT_SUFFIXES = frozenset({"png", "pdf", "svg", "svgz", "jpg", "jpeg", "eps", "ps", "tif", "tiff", "webp"})
#: the most integration steps one command may take (about 0.3 us each: seconds, not minutes)...
MAX_STEPS = 20_000_000
#: ... and the most it may record for a plot (each recorded step keeps a row of the state)
MAX_RECORDED_STEPS = 2_000_000
#: the most points of one START:STOP:COUNT range
MAX_RANGE_POINTS = 2000


def add_param_options(p, integration: tuple = ("step", "t_max", "integrator")) -> None:
    """The cylinder's options, and those of ``integration`` that the command uses (an option a
    command would ignore is not offered: argparse refuses it by name)."""
    g = p.add_argument_group("cylinder (user units; default: the paper's)")
    g.add_argument("--preset", metavar="NAME",
                   help="a named cylinder to start from (plant.presets: " + ", ".join(_preset_names()) + ")")
    g.add_argument("--config", metavar="FILE.toml",
                   help="TOML file with a [params] table in user units (mm, MPa, kg, N)")
    g.add_argument("--stroke", type=arg_number(0.0, 10_000.0, "mm", lo_open=True), metavar="MM", help="stroke L [mm]")
    g.add_argument("--mass", type=arg_number(0.0, 100_000.0, "kg", lo_open=True), metavar="KG",
                   help="moving mass m [kg]")
    g.add_argument("--pressure", type=arg_number(0.0, 10.0, "MPa", lo_open=True), metavar="MPA",
                   help="supply pressure pm, absolute [MPa]")
    g.add_argument("--load", type=arg_number(-1e7, 1e7, "N"), metavar="N", help="load P opposing extension [N]")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="any parameter in user units: " + ", ".join(
                       f"{k} [{u}]" for k, (u, _) in USER_UNITS.items()))
    if not integration:
        return
    n = p.add_argument_group("integration")
    if "step" in integration:
        n.add_argument("--step", type=arg_number(0.001, 10.0, "ms"), default=0.1, metavar="MS",
                       help="integration step [ms], 0.001..10 (default 0.1), as the plant node takes it")
    if "t_max" in integration:
        n.add_argument("--t-max", type=arg_number(0.0, 60.0, "s", lo_open=True), default=5.0, metavar="S",
                       help="time limit per stroke [s], up to 60 (default 5)")
    if "integrator" in integration:
        n.add_argument("--integrator", default="rk4", choices=("rk4", "rk38", "heun", "dopri5"),
                       help="rk4 (default), rk38, heun: a fixed step (--step); dopri5: adaptive steps to a "
                            "relative tolerance of 1e-6, the event mode only (no --scan-period, no --plot)")


def load_toml(path: str, option: str = "--config") -> dict:
    """A TOML input under the project's file rules (:func:`dbc.options.load_toml`)."""
    from dbc.options import load_toml as _load
    return _load(path, option)


def check_work(steps: float, what: str, record: bool = False) -> int:
    """Refuse, before it starts, a run of more than MAX_STEPS integration steps (MAX_RECORDED_STEPS
    when every step is kept for a plot); return the count."""
    limit = MAX_RECORDED_STEPS if record else MAX_STEPS
    if not steps <= limit:
        raise ParameterError(f"{what} would take up to {steps:.3g} integration steps, more than the "
                             f"{limit:.3g} allowed{' with --plot' if record else ''}: use a larger --step, "
                             "a shorter --t-max or fewer strokes")
    return int(steps)


def announce(text: str) -> None:
    """Say on stderr how much work is about to start (stdout stays the result)."""
    print(text, file=sys.stderr, flush=True)


def params_from_args(args) -> CylinderParams:
    values = {}
    if args.config:
        doc = load_toml(args.config)
        unknown = set(doc) - {"params"}
        if unknown:
            raise ParameterError(f"{args.config}: unknown table(s) or key(s) {', '.join(sorted(map(str, unknown)))} "
                                 "(a cylinder file has one table, [params], in user units)")
        table = doc.get("params", {})
        if not isinstance(table, dict):
            raise ParameterError(f"{args.config}: [params] must be a table")
        _numbers_from_file(table, f"{args.config}: [params]")
        values.update(table)
    for flag, name in (("stroke", "L"), ("mass", "m"), ("pressure", "pm"), ("load", "P")):
        v = getattr(args, flag)
        if v is not None:
            values[name] = v
    values.update(param_items(args.param))
    return from_user_units(values, base=preset_base(getattr(args, "preset", None)))


def _numbers_from_file(table: dict, where: str) -> None:
    """In a file a number is a number: "200" (a string) is refused, as true is (only --param
    takes text, which it converts)."""
    for k, v in table.items():
        if k == "valve":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ParameterError(f"{where} {k} must be a number, got {v!r}")


def param_items(items) -> dict:
    """``--param NAME=VALUE`` options -> {name: value text} (converted, and checked naming the
    field, by :func:`plant.from_user_units`)."""
    values = {}
    for item in items:
        if "=" not in item:
            raise ParameterError(f"--param expects NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        values[k.strip()] = v.strip()
    return values


def preset_base(name):
    """The cylinder of ``--preset NAME`` (None: the paper's; an empty name is refused)."""
    if name is None:
        return None
    from dbc.options import nonempty
    nonempty(name, "--preset")
    from plant.presets import preset
    return preset(name)


def _preset_names() -> list:
    from plant.presets import preset_names
    return preset_names()


def parse_range(text: str, name: str, unit: str = "mm", scale: float = 1e-3, lo: float = 0.0, hi: float = 2000.0,
                max_points: int | None = None):
    """The one range syntax of the command line: 'START:STOP:STEP' (STOP included when the steps
    reach it, never passed) or a comma list 'A,B,C', in user units -> numpy array in SI; finite,
    increasing, within [lo, hi] (user units), at most ``max_points`` values (counted before any
    array is made)."""
    import numpy as np
    max_points = MAX_RANGE_POINTS if max_points is None else max_points
    form = f"{name} must be START:STOP:STEP in {unit} (STEP > 0, STOP >= START) or a comma list"
    try:
        if ":" in text:
            a, b, st = (float(v) for v in text.split(":"))
            if not all(math.isfinite(v) for v in (a, b, st)) or st <= 0 or b < a:
                raise ValueError
            count = math.floor((b - a) / st * (1 + 1e-12) + 1e-9) + 1
            parts = None
        else:
            parts = text.split(",")
            count = len(parts)
    except ValueError:
        raise ParameterError(f"{form}, got {text!r}") from None
    if count > max_points:
        raise ParameterError(f"{name} {text!r} has {count} values, more than {max_points}")
    try:
        vals = a + st * np.arange(count) if parts is None else np.array([float(v) for v in parts])
    except ValueError:
        raise ParameterError(f"{form}, got {text!r}") from None
    if not np.all(np.isfinite(vals)) or np.any(np.diff(vals) <= 0):
        raise ParameterError(f"{name} values must be finite and strictly increasing, got {text!r}")
    if np.any(vals < lo - 1e-9) or np.any(vals > hi + 1e-9):
        raise ParameterError(f"{name} values must be within {lo:g}..{hi:g} {unit}, got {text!r}")
    return vals * scale


@contextmanager
def progress_bar(total: int, desc: str, enabled: bool = True, unit: str = "stroke"):
    """A tqdm bar on stderr counting ``unit``s; yields an ``update(n)`` callable."""
    if not enabled:
        yield lambda n: None
        return
    from tqdm import tqdm
    bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, mininterval=0.5,
               delay=1.0, leave=False)
    try:
        yield bar.update
    finally:
        bar.close()


#: the version of every --json document's layout (docs/json.md); a document says
#: which one it follows in its first key, ``schema`` = "pneumohil.<command>/<version>"
SCHEMA_VERSION = 3   # 3: table verify's failures in user units; 2: the air bill's air_supply_* keys

#: decimals a value keeps by the unit its key ends with (its resolution); others keep 9
#: significant digits, so that float noise (45.00000000000004) never reaches the output
RESOLUTION = {"_mm": 4, "_m_s": 5, "_ms": 4, "_us": 1, "_s": 6, "_kg": 7, "_nl": 4, "_mpa": 5, "_percent": 2,
              "_m": 7, "_n": 3, "_k": 3}


def schema(kind: str) -> str:
    return f"pneumohil.{kind}/{SCHEMA_VERSION}"


def print_json(obj, kind: str) -> None:
    """Strict JSON on stdout: the schema first, nan and inf as null, every value rounded to the
    resolution of its key's unit."""
    doc = {"schema": schema(kind), **_clean(obj)}
    json.dump(doc, sys.stdout, indent=2, allow_nan=False, default=_default)
    sys.stdout.write("\n")


def _decimals(key) -> int | None:
    k = str(key).lower()
    for suffix in sorted(RESOLUTION, key=len, reverse=True):
        if k.endswith(suffix):
            return RESOLUTION[suffix]
    return None


def _round(v: float, dec: int | None) -> float:
    if dec is not None:
        return round(v, dec) + 0.0
    return float(f"{v:.9g}")


def _clean(o, dec: int | None = None):
    import numpy as np
    if isinstance(o, dict):
        out = {}
        for k, v in o.items():
            d = _decimals(k)
            out[k] = _clean(v, d if d is not None else dec)
        return out
    if isinstance(o, (list, tuple)):
        return [_clean(v, dec) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist(), dec)
    if isinstance(o, (float, np.floating)):
        return _round(float(o), dec) if math.isfinite(o) else None
    if isinstance(o, np.generic):
        return o.item()
    return o


def _default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
