"""Jobs of the `hgcr` command line that are not long-running services (benchmarks, log tools)."""
