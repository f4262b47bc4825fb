"""Pose conventions between SUMO and the planner (pure, no SUMO import).

SUMO reports and accepts a vehicle's position as the middle of its FRONT BUMPER and its
heading as a compass angle in degrees (0 = north, clockwise). The planner uses the footprint
CENTRE and psi in radians, counter-clockwise from the world x axis.
"""

from __future__ import annotations

import math


def compass_deg_from_psi(psi_rad: float) -> float:
    """psi (rad, CCW from +x) -> SUMO angle (deg, 0 = north, clockwise), in [0, 360)."""
    return (90.0 - math.degrees(psi_rad)) % 360.0


def psi_from_compass_deg(angle_deg: float) -> float:
    """SUMO angle (deg, 0 = north, clockwise) -> psi (rad, CCW from +x), in (-pi, pi]."""
    psi = math.remainder(math.radians(90.0 - angle_deg), 2.0 * math.pi)  # [-pi, pi]
    return psi + 2.0 * math.pi if psi <= -math.pi else psi


def front_from_centre(
    x_m: float, y_m: float, psi_rad: float, length_m: float
) -> tuple[float, float, float]:
    """Centre pose -> (front-bumper x, front-bumper y, SUMO angle in degrees)."""
    half = 0.5 * length_m
    return (
        x_m + half * math.cos(psi_rad),
        y_m + half * math.sin(psi_rad),
        compass_deg_from_psi(psi_rad),
    )


def centre_from_front(
    front_x_m: float, front_y_m: float, angle_deg: float, length_m: float
) -> tuple[float, float, float]:
    """SUMO front bumper + angle -> (centre x, centre y, psi in radians)."""
    psi = psi_from_compass_deg(angle_deg)
    half = 0.5 * length_m
    return front_x_m - half * math.cos(psi), front_y_m - half * math.sin(psi), psi
