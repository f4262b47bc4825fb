"""The plant's scalar step (dynamics.step_floats) is bit-identical to dynamics.step."""

from __future__ import annotations

import numpy as np
import pytest

from overtake import dynamics
from overtake.config import VehicleParams
from overtake.plant import KINEMATIC_SUBSTEPS


@pytest.mark.slow
def test_plant_step_matches_dynamics_step_bit_for_bit() -> None:
    p = VehicleParams()
    rng = np.random.default_rng(11)
    cases = []
    for _ in range(4000):
        state = np.array([rng.uniform(-100.0, 3000.0), rng.uniform(-4.0, 4.0),
                          rng.uniform(-3.5, 3.5),
                          rng.choice([p.v_min_mps, p.v_max_mps, rng.uniform(0.0, p.v_max_mps),
                                      rng.uniform(0.0, 0.5)])])
        a = float(rng.choice([p.a_min_mps2, p.a_max_mps2, 0.0, -0.0,
                              rng.uniform(p.a_min_mps2, p.a_max_mps2)]))
        delta = float(rng.choice([p.delta_max_rad, -p.delta_max_rad, 0.0, -0.0,
                                  rng.uniform(-p.delta_max_rad, p.delta_max_rad)]))
        cases.append((state, (a, delta)))
    for state, control in cases:
        for dt, substeps in ((0.1, KINEMATIC_SUBSTEPS), (0.1, 1), (0.05, 3)):
            want = dynamics.step(state, np.array(control, dtype=float), p, dt, substeps)
            got = dynamics.step_floats(state, control, p, dt, substeps)
            assert got.tobytes() == want.tobytes(), (state, control, dt, substeps)
