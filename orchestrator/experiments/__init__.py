"""Batch jobs over many runs: the paper's experiments, sweeps, comparisons, benchmarks, PF tuning."""
