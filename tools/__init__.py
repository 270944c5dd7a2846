"""The ``pneumohil`` tools: CLI, optimiser, table generation, flashing client, bench orchestration."""
__all__ = ["cli", "optimize", "table", "flash", "bench", "relay", "processes", "plotting"]
