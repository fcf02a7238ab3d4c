"""Tools: the launcher, replay, analysis, figures, benchmarks and the ``platoon`` command line."""
