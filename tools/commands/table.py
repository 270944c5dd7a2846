"""``pneumohil table``: generate / show / verify / install the switching-coordinate table."""
from __future__ import annotations

import numpy as np

from .common import print_json, progress_bar

__all__ = ["add_subparser"]


def _axis(text: str, name: str, scale: float):
    """'A:B:STEP' or 'A,B,C' or 'A' in user units -> tuple in SI."""
    try:
        if ":" in text:
            a, b, st = (float(v) for v in text.split(":"))
            if st <= 0:
                raise ValueError
            vals = np.arange(a, b + st / 2, st)
        else:
            vals = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ValueError(f"{name} must be START:STOP:STEP or a comma list, got {text!r}") from None
    return tuple(float(v) for v in np.round(vals * scale, 9))


def add_subparser(sub) -> None:
    p = sub.add_parser("table", help="switching-coordinate table: generate, show, verify, install",
                       description="Generate the switching-coordinate table from the generalised "
                                   "stroke/mass/pressure relation, and inspect or install images.")
    s = p.add_subparsers(dest="table_cmd", metavar="ACTION")
    s.required = True
    g = s.add_parser("generate", help="optimise every grid point and write the image and its companions")
    g.add_argument("--stroke", default="200:500:50", metavar="MM", help="grid of strokes (default 200:500:50)")
    g.add_argument("--mass", default="100:350:50", metavar="KG", help="grid of masses (default 100:350:50)")
    g.add_argument("--pressure", default="0.4:0.7:0.1", metavar="MPA", help="grid of supply pressures")
    g.add_argument("--load", type=float, default=700.0, metavar="N")
    g.add_argument("--target-velocity", type=float, default=0.03, metavar="M/S")
    g.add_argument("--scan-period", type=float, default=1.0, metavar="MS", help="of the controller")
    g.add_argument("--latency", type=float, default=0.2, metavar="MS", help="scan start to valve")
    g.add_argument("--sequence", type=int, default=1, help="sequence number (the newer bank wins)")
    g.add_argument("--out", default="table", metavar="STEM", help="writes STEM.bin/.hex/.csv/.json")
    g.add_argument("--plot-dir", metavar="DIR", help="figures like the paper's Figs. 11-13")
    g.add_argument("--no-progress", action="store_true")
    g.set_defaults(func=_do_generate)
    for name, helptext in (("show", "print a table image (.bin or .hex)"), ("verify", "check an image")):
        q = s.add_parser(name, help=helptext)
        q.add_argument("file")
        q.add_argument("--json", action="store_true")
        q.set_defaults(func=_do_show if name == "show" else _do_verify)
    i = s.add_parser("install", help="write an image into a controller's emulated flash offline")
    i.add_argument("file")
    i.add_argument("--flash", required=True, metavar="DIR")
    i.set_defaults(func=_do_install)


def _do_generate(args) -> int:
    from tools.table import GridSpec, generate_table, write_outputs
    spec = GridSpec(_axis(args.stroke, "--stroke", 1e-3), _axis(args.mass, "--mass", 1.0),
                    _axis(args.pressure, "--pressure", 1e6), load=args.load,
                    target_velocity=args.target_velocity, scan_period=args.scan_period * 1e-3,
                    latency=args.latency * 1e-3).validate()
    n = int(np.prod(spec.shape))
    with progress_bar(None, f"table ({n} cylinders)", not args.no_progress) as up:
        res = generate_table(spec, sequence=args.sequence, progress=up)
    paths = write_outputs(res, args.out)
    fit = res.fit
    print(f"table: {n} grid points, {res.strokes} strokes in {res.seconds:.1f} s, sequence {args.sequence}")
    print(f"  extend x1/L from {np.min(res.table.entries[..., 0] / res.table.stroke[:, None, None]):.4f} "
          f"to {np.max(res.table.entries[..., 0] / res.table.stroke[:, None, None]):.4f}")
    print(f"  final velocity switching on time: max {np.nanmax(res.v_on_time):.4f} m/s; one scan + latency late: "
          f"max {np.nanmax(res.v_worst):.4f} m/s (target {spec.target_velocity} m/s)")
    print(f"  generalised relation {fit['target']} = " + " + ".join(
        f"{c:+.4g}*{t}" for c, t in zip(fit["coefficients"], fit["terms"])) + f"  ({fit['units']})")
    print(f"  fit error: rms {fit['rms_error']:.2e}, max {fit['max_error']:.2e} over {fit['points']} points")
    for k, v in paths.items():
        print(f"  wrote {v}")
    if args.plot_dir:
        from tools.plotting import plot_table
        for path in plot_table(res, args.plot_dir):
            print(f"  plot {path}")
    return 0


def _load(path):
    from firmware_sim.table import unpack
    from tools.table import read_image
    return unpack(read_image(path))


def _do_show(args) -> int:
    from tools.table import table_rows
    t = _load(args.file)
    if args.json:
        print_json({"sequence": t.sequence, "control_map": list(t.control_map), "metadata": t.metadata,
                    "entries": table_rows(t)})
        return 0
    print(f"table sequence {t.sequence}: {len(t.stroke)} strokes x {len(t.mass)} masses x {len(t.pressure)} "
          f"pressures; control map {t.control_map}; generator {t.metadata.get('generator', '?')}")
    print(f"{'L mm':>7} {'m kg':>7} {'pm MPa':>7} {'ext x1':>9} {'ext x2':>9} {'ret x1':>9} {'ret x2':>9}")
    for r in table_rows(t):
        print(f"{r['stroke_mm']:7.1f} {r['mass_kg']:7.1f} {r['pressure_mpa']:7.3f} {r['extend_x1_mm']:9.3f} "
              f"{r['extend_x2_mm']:9.3f} {r['retract_x1_mm']:9.3f} {r['retract_x2_mm']:9.3f}")
    return 0


def _do_verify(args) -> int:
    t = _load(args.file)   # raises with the fault named
    print(f"ok: {args.file}: table sequence {t.sequence}, {t.entries.size // 4} grid points, CRC valid")
    return 0


def _do_install(args) -> int:
    from firmware_sim.flash import FlashBanks
    from tools.table import read_image
    banks = FlashBanks(args.flash)
    old = banks.table.sequence if banks.table else None
    t = banks.install(read_image(args.file))
    print(f"installed table sequence {t.sequence} into bank {banks.active} of {args.flash} (was {old})")
    return 0
