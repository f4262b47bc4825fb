"""A fake run function for the compare tests (no SUMO): importable by the sweep's workers.

No tests here. The summary depends on the variant's overrides, so the table can be checked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cosim.sim.scenario import Scenario


def fake_variant_run(scenario: Scenario, seed: int | None = None,
                     out_dir: Path | None = None) -> dict[str, Any]:
    seed = 0 if seed is None else seed
    flow = scenario.oncoming.flow_veh_per_hour
    sumo = scenario.ego.driver == "sumo"
    no_abort = not scenario.planner.abort
    aborted = flow > 0 and not no_abort and not sumo
    collided = no_abort and flow > 0 and seed == 0
    full = any(name == "full_lane_change" and value for _, name, value in
               scenario.planner.fields)
    dynamic = scenario.ego.plant == "dynamic"
    return {
        "scenario": scenario.scenario.name, "seed": seed, "driver": scenario.ego.driver,
        "sim_time_s": 10.0, "wall_time_s": 0.01, "realtime_factor": 1000.0,
        "end_reason": "duration", "collisions": 1 if collided else 0,
        "sumo_collisions": {"ego": 0, "total": 0},
        "overtakes_started": 2 if aborted else 1, "overtakes_completed": 1,
        "aborts": 1 if aborted else 0,
        "lane_passes": {"started": 1, "completed": 1, "aborted": 0},
        "maneuvers": [] if sumo else [{"state": "L", "t_start": 0.0, "t_end": 10.0}],
        "min_distance_m": 1.0, "min_ttc_oncoming_s": None if flow == 0 else 2.0 + seed,
        "time_in_opposite_lane_s": 5.0 if (sumo or full) else 3.0,
        "max_intrusion_m": 2.7 if (sumo or full) else 2.0 + 0.1 * seed,
        "intrusion_integral_m_s": 10.0, "max_abs_accel_mps2": 2.0, "max_abs_steer_rad": 0.1,
        "max_abs_jerk_mps3": 20.0 + seed, "max_lat_accel_mps2": 2.0 if sumo else 9.0,
        "max_steer_rate_radps": 0.2 if sumo else 1.0 + 0.5 * seed,
        "plant": None if sumo else scenario.ego.plant,
        "max_side_slip_rad": 0.05 + 0.01 * seed if dynamic else None,
        "peak_tyre_utilisation": 0.8 + 0.1 * seed if dynamic else None,
        "nmpc": {"backend": None if sumo else "fake", "solves": 0, "failures": 0,
                 "median_ms": None, "p95_ms": None, "max_ms": None},
        "step_ms": {"median": 1.0, "p95": 2.0, "stages": {}},
        "faults": {"nmpc_discarded": 0, "noisy_observations": 0, "dropouts": 0,
                   "actuation_delay_steps": 0},
    }
