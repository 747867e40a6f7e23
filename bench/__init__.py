"""Benchmarks: speed lives here, never in timed tests. Results go to bench/results/."""
