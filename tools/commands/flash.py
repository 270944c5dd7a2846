"""``pneumohil flash FILE``: download a table image into a running controller over UDS."""
from __future__ import annotations

import dbc
from dbc.options import arg_number, check_input

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("flash", help="download a table image into a running controller (UDS on ISO-TP)",
                       description="Download a table image (.bin or .hex) into a running controller over "
                                   "UDS (ISO 14229) on ISO-TP (ISO 15765).  The security key is the HMAC of "
                                   "the controller's seed with the device secret: from --secret-file, else "
                                   "$PNEUMOHIL_SECRET (hex), else (only with --dev-secret) the public development "
                                   "secret; none of them is refused.")
    p.add_argument("file")
    p.add_argument("--secret-file", metavar="FILE",
                   help="the device's security secret, 16..64 bytes as hex (never on the command line)")
    p.add_argument("--dev-secret", action="store_true",
                   help="use the public development secret (anyone can compute its keys; warns on stderr)")
    p.add_argument("--timeout", type=arg_number(0.05, 60.0, "s"), default=2.0, metavar="S",
                   help="wait this long for each answer (default 2)")
    p.add_argument("--no-reset", action="store_true", help="do not reset the controller afterwards")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="what was done as JSON")
    dbc.add_bus_options(p)
    p.set_defaults(func=_do_flash)


def _do_flash(args) -> int:
    from firmware_sim.security import load_secret
    from tools.flash import flash_image
    from tools.table import load_image
    from .common import progress_bar
    check_input(args.file, "flash")             # what the file is, before the secret is looked up
    secret, _ = load_secret(args.secret_file, dev=args.dev_secret)
    image, _ = load_image(args.file, "flash")   # refused here, naming the file, before the bus opens
    bus_cfg = dbc.bus_config_from_args(args)
    with progress_bar(len(image), "flash", not args.no_progress) as up:
        done = flash_image(image, bus_cfg, secret=secret, progress=up, reset=not args.no_reset,
                           timeout=args.timeout)
    if args.json:
        from .common import print_json
        print_json({"file": args.file, "bus": bus_cfg.describe(), "bytes": done["bytes"], "blocks": done["blocks"],
                    "check_status": done.get("check_status"), "reset": not args.no_reset}, "flash")
    else:
        print(f"flashed {done['bytes']} bytes in {done['blocks']} blocks; check routine status "
              f"{done.get('check_status')}")
    return 0
