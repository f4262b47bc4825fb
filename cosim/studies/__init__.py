"""Batch studies on top of the simulation: sweeps, campaigns, comparisons, statistics, bench."""
