"""Developer tools for vfo-rt, run from a checkout: `python -m tools.bench` (benchmarks) and
the other scripts in this package."""
