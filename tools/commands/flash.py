"""``pneumohil flash FILE``: download a table image into a running controller over UDS."""
from __future__ import annotations

import dbc

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("flash", help="download a table image into a running controller (UDS on ISO-TP)",
                       description="Download a table image (.bin or .hex) into a running controller over "
                                   "UDS (ISO 14229) on ISO-TP (ISO 15765).")
    p.add_argument("file")
    p.add_argument("--secret", type=lambda v: int(v, 0), default=None, help="security access secret")
    p.add_argument("--no-reset", action="store_true", help="do not reset the controller afterwards")
    p.add_argument("--no-progress", action="store_true")
    dbc.add_bus_options(p)
    p.set_defaults(func=_do_flash)


def _do_flash(args) -> int:
    from firmware_sim.uds import DEFAULT_SECRET
    from tools.flash import FlashFailed, flash_image
    from tools.table import read_image
    from .common import progress_bar
    image = read_image(args.file)
    with progress_bar(len(image), "flash", not args.no_progress) as up:
        try:
            done = flash_image(image, dbc.bus_config_from_args(args),
                               secret=DEFAULT_SECRET if args.secret is None else args.secret,
                               progress=up, reset=not args.no_reset)
        except FlashFailed as e:
            raise ValueError(str(e)) from None
    print(f"flashed {done['bytes']} bytes in {done['blocks']} blocks; check routine status {done.get('check_status')}")
    return 0
