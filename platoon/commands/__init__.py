"""The command line: the typer app and its commands (run, node, demo; benchmarks; recordings; sweep)."""
