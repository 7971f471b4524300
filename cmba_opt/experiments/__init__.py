"""Sweeps, the results store, and solver comparisons."""
