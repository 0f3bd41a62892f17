"""Vectorised microscopic traffic simulator in pure torch (no RL imports, no rewards).

Layouts are built with :class:`RoadNetwork` and compiled into a :class:`Network`; a
:class:`World` steps ``[num_envs, n_slots]`` vehicles along their routes on any device.
"""

from __future__ import annotations

from microtraffic.sim.geometry import arc, bezier, line, rectangles_overlap
from microtraffic.sim.interaction import Interaction, interact
from microtraffic.sim.layouts import (
    intersection,
    intersection_network,
    roundabout,
    roundabout_network,
)
from microtraffic.sim.network import Lane, Network, RoadNetwork
from microtraffic.sim.vehicle import VehicleParams
from microtraffic.sim.world import StepOutput, World, WorldConfig

__all__ = [
    "Interaction",
    "Lane",
    "Network",
    "RoadNetwork",
    "StepOutput",
    "VehicleParams",
    "World",
    "WorldConfig",
    "arc",
    "bezier",
    "interact",
    "intersection",
    "intersection_network",
    "line",
    "rectangles_overlap",
    "roundabout",
    "roundabout_network",
]
