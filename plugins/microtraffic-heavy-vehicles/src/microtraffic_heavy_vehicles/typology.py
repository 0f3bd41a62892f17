"""The ``truck`` agent typology: a long, heavy, slow vehicle class for the simulator.

Registered in ``microtraffic.agent_types`` as ``truck``; ``typologies={"car": 4, "truck": 2}``
then gives an env a ``truck`` agent group next to the ``car`` one (one group per typology, so
A3C trains one global net per typology: Algorithm 5).
"""

from __future__ import annotations

from microtraffic.agents import Typology
from microtraffic.sim import VehicleParams

TRUCK_PARAMS = VehicleParams(
    length=10.0,
    width=2.5,
    max_speed=10.0,
    max_accel=1.2,
    max_brake=4.5,
    cruise_speed=7.0,
)
"""10 x 2.5 m (a rigid heavy truck); accelerates at most 1.2 m/s^2 (a car: 3), brakes at most
4.5 m/s^2 (a car: 6), tops out at 10 m/s (a car: 14) and cruises at 7 m/s (a car: 8)."""

TRUCK = Typology(
    name="truck",
    params=TRUCK_PARAMS,
    actions=(-1.5, 0.0, 1.0),
    colour=(230, 140, 30),
)
"""Brake / keep / accelerate at -1.5, 0 and +1.0 m/s^2 (within the limits above: from rest to
its 7 m/s cruise in 7 s, a rigid truck's start; at +0.6 a truck needed so long to clear a
junction that minor-road trucks waited out their time limit), drawn orange."""

__all__ = ["TRUCK", "TRUCK_PARAMS"]
