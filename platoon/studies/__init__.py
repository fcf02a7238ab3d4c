"""Studies: parameter sweeps, the paper's claims across seeds, the benchmarks and their seeded cases."""
