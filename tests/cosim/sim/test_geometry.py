"""Front-bumper/compass (SUMO) <-> centre/psi (planner) conversions."""

from __future__ import annotations

import math

import pytest

from cosim.sim.geometry import (
    centre_from_front,
    compass_deg_from_psi,
    front_from_centre,
    psi_from_compass_deg,
)


@pytest.mark.parametrize(
    ("psi_rad", "angle_deg"),
    [(0.0, 90.0), (math.pi / 2, 0.0), (math.pi, 270.0), (-math.pi / 2, 180.0),
     (math.radians(30.0), 60.0)],
)
def test_psi_compass_known_values(psi_rad: float, angle_deg: float) -> None:
    assert compass_deg_from_psi(psi_rad) == pytest.approx(angle_deg)
    back = psi_from_compass_deg(angle_deg)
    assert math.cos(back - psi_rad) == pytest.approx(1.0)


@pytest.mark.parametrize("psi_rad", [-3.0, -1.2, -0.1, 0.0, 0.05, 1.0, 2.5, math.pi])
def test_round_trip_centre_front(psi_rad: float) -> None:
    fx, fy, angle = front_from_centre(12.0, -1.75, psi_rad, 4.8)
    assert math.hypot(fx - 12.0, fy + 1.75) == pytest.approx(2.4)
    cx, cy, psi = centre_from_front(fx, fy, angle, 4.8)
    assert (cx, cy) == pytest.approx((12.0, -1.75))
    assert math.cos(psi - psi_rad) == pytest.approx(1.0)
    assert -math.pi < psi <= math.pi


def test_front_of_eastbound_and_westbound_cars() -> None:
    assert front_from_centre(100.0, -1.75, 0.0, 4.8) == pytest.approx((102.4, -1.75, 90.0))
    cx, cy, psi = centre_from_front(200.0, 1.75, 270.0, 4.5)  # westbound: front is west
    assert (cx, cy) == pytest.approx((202.25, 1.75))
    assert abs(psi) == pytest.approx(math.pi)
