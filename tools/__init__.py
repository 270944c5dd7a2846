"""The ``pneumohil`` tools, above ``plant`` and ``firmware_sim``: the command line and what it
runs (the optimiser, table generation and its guarantee, the flashing client, the bench and its
report, the relay, the robust sweeps).  Import a module by name (``from tools import table``);
the package itself imports nothing, so a node process that needs one tool loads only that one."""
__all__ = ["air", "bench", "canopen_bench", "cli", "cliff", "closedloop", "commands", "compare", "distribute", "falsify", "flash", "fmu", "guarantee",
           "optimize", "plotting", "processes", "programs", "recording", "relay", "report", "robust", "table"]
