"""The reachable-set rings are computed once per machine and kept in the cache directory."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from overtake import reachability
from overtake.config import VehicleParams

STEPS, DT_S = 10, 0.1


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OVERTAKE_CACHE_DIR", str(tmp_path))
    for fn in (reachability._ring_table, reachability._ego_frame_ring,
               reachability._end_points_cached):
        fn.cache_clear()
    yield tmp_path
    for fn in (reachability._ring_table, reachability._ego_frame_ring,
               reachability._end_points_cached):
        fn.cache_clear()


def _afresh(v_mps: float, p: VehicleParams) -> np.ndarray:
    reachability._ego_frame_ring.cache_clear()
    reachability._end_points_cached.cache_clear()
    return reachability._ego_frame_ring(int(np.floor(v_mps / 0.5)), p, STEPS, DT_S)


def test_the_sets_read_back_from_the_cache_file_equal_those_computed_afresh(fresh_cache):
    p = VehicleParams()
    first = reachability.reachable_set(0.0, 0.0, 0.0, 12.3, p, STEPS, DT_S)
    path = reachability.ring_table_path(p, STEPS, DT_S)
    assert path.parent == fresh_cache and path.exists()
    reachability._ring_table.cache_clear()  # a new process: only the file is left
    for v in (0.0, 0.2, 7.77, 12.3, 29.9, p.v_max_mps):
        loaded = reachability._ring_table(p, STEPS, DT_S)[int(np.floor(v / 0.5))]
        assert np.array_equal(loaded, _afresh(v, p))
    again = reachability.reachable_set(0.0, 0.0, 0.0, 12.3, p, STEPS, DT_S)
    assert again.equals_exact(first, 0.0)


def test_other_motion_limits_get_their_own_cache_file_another_footprint_does_not(
        fresh_cache):
    a = reachability.ring_table_path(VehicleParams(), STEPS, DT_S)
    assert reachability.ring_table_path(VehicleParams(a_max_mps2=2.0), STEPS, DT_S) != a
    assert reachability.ring_table_path(VehicleParams(length_m=5.0, width_m=2.0), STEPS,
                                        DT_S) == a


def test_an_unreadable_cache_file_is_rebuilt_with_a_warning(fresh_cache, caplog):
    p = VehicleParams()
    path = reachability.ring_table_path(p, STEPS, DT_S)
    path.write_bytes(b"not an npz file")
    with caplog.at_level(logging.WARNING, logger="overtake.reachability"):
        ring = reachability._ring_table(p, STEPS, DT_S)[20]
    assert "unreadable" in caplog.text
    assert np.array_equal(ring, _afresh(10.0, p))
    with np.load(path) as f:  # replaced by a good one
        assert f["offsets"][-1] == f["coords"].shape[0]


def test_a_speed_above_the_limit_still_gets_a_set(fresh_cache):
    p = VehicleParams()
    over = reachability.reachable_set(0.0, 0.0, 0.0, p.v_max_mps + 3.0, p, STEPS, DT_S)
    at = reachability.reachable_set(0.0, 0.0, 0.0, p.v_max_mps, p, STEPS, DT_S)
    assert over.equals_exact(at, 1e-12)  # both bins clamp to v_max


def test_a_new_planner_has_its_table_before_the_first_step(fresh_cache, monkeypatch):
    import overtake.planner as planner_module
    from overtake.config import PlannerConfig

    # the solvers are beside the point here; building them would compile into the empty cache
    monkeypatch.setattr(planner_module, "Nmpc", lambda vehicle, params: None)
    config = PlannerConfig()
    planner_module.Planner(config)
    path = reachability.ring_table_path(config.vehicle, config.nmpc.horizon_steps,
                                        config.nmpc.step_s)
    assert path.exists()
    assert reachability._ring_table.cache_info().currsize == 1
