"""One module per ``pneumohil`` subcommand, each with ``add_subparser(subparsers)``."""
__all__ = ["common", "simulate", "optimize", "table", "flash", "bench", "nodes"]
