"""The co-simulation with SUMO: world, scenario, runner, safety bookkeeping (imports overtake)."""
