"""Options shared by subcommands: cylinder parameters in user units, integration settings."""
from __future__ import annotations

import json
import math
import sys
from contextlib import contextmanager

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from dbc.options import arg_number, check_input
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


def add_param_options(p) -> None:
    g = p.add_argument_group("cylinder (user units; default: the paper's)")
    g.add_argument("--preset", metavar="NAME",
                   help="a named cylinder to start from (plant.presets: " + ", ".join(_preset_names()) + ")")
    g.add_argument("--config", metavar="FILE.toml",
                   help="TOML file with a [params] table in user units (mm, MPa, kg, N)")
    g.add_argument("--stroke", type=float, metavar="MM", help="stroke L [mm]")
    g.add_argument("--mass", type=float, metavar="KG", help="moving mass m [kg]")
    g.add_argument("--pressure", type=float, metavar="MPA", help="supply pressure pm, absolute [MPa]")
    g.add_argument("--load", type=float, metavar="N", help="load P opposing extension [N]")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="any parameter in user units: " + ", ".join(
                       f"{k} [{u}]" for k, (u, _) in USER_UNITS.items()))
    n = p.add_argument_group("integration")
    n.add_argument("--step", type=arg_number(1e-6, 1e-2, "s"), default=1e-4, metavar="S",
                   help="RK4 step [s], 1e-6..1e-2 (default 1e-4)")
    n.add_argument("--t-max", type=arg_number(0.0, 60.0, "s", lo_open=True), default=5.0, metavar="S",
                   help="time limit per stroke [s], up to 60 (default 5)")
    n.add_argument("--integrator", default="rk4", help="Runge-Kutta tableau (rk4, rk38, heun)")


def load_toml(path: str) -> dict:
    check_input(path, "file")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ParameterError(f"{path}: not valid TOML: {e}") from None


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
        table = doc.get("params", {})
        if not isinstance(table, dict):
            raise ParameterError(f"{args.config}: [params] must be a table")
        values.update(table)
    for flag, name in (("stroke", "L"), ("mass", "m"), ("pressure", "pm"), ("load", "P")):
        v = getattr(args, flag)
        if v is not None:
            values[name] = v
    values.update(param_items(args.param))
    return from_user_units(values, base=preset_base(getattr(args, "preset", None)))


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
    """The cylinder of ``--preset NAME`` (None: the paper's)."""
    if not name:
        return None
    from plant.presets import preset
    return preset(name)


def _preset_names() -> list:
    from plant.presets import preset_names
    return preset_names()


def parse_range(text: str, name: str):
    """'START:STOP:COUNT' in mm -> list of metres (COUNT points, both ends included)."""
    parts = text.split(":")
    try:
        if len(parts) == 3:
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
        else:
            raise ValueError
    except ValueError:
        raise ParameterError(f"{name} must be START:STOP:COUNT in mm, got {text!r}") from None
    if not 1 <= n <= MAX_RANGE_POINTS or not (math.isfinite(a) and math.isfinite(b)):
        raise ParameterError(f"{name}: COUNT must be within 1..{MAX_RANGE_POINTS} and the ends finite, "
                             f"got {text!r}")
    if not (0.0 <= a <= 2000.0 and 0.0 <= b <= 2000.0):
        raise ParameterError(f"{name}: the ends must be coordinates within 0..2000 mm, got {text!r}")
    import numpy as np
    return np.linspace(a, b, n) * 1e-3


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


def print_json(obj) -> None:
    """Strict JSON on stdout: nan and inf become null."""
    json.dump(_clean(obj), sys.stdout, indent=2, allow_nan=False, default=_default)
    sys.stdout.write("\n")


def _clean(o):
    import numpy as np
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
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
