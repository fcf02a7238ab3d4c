"""The runtime: starting a run's processes, supervising them, its router and where its files go."""
