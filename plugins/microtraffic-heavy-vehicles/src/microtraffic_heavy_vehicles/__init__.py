"""microtraffic-heavy-vehicles: a third-party microtraffic plugin package.

Everything here reaches microtraffic through entry points declared in this package's
``pyproject.toml`` only; microtraffic itself knows nothing of it:

* ``microtraffic.agent_types``: ``truck`` (:data:`TRUCK`),
* ``microtraffic.envs``: ``t_junction`` (:func:`make_t_junction`),
* ``microtraffic.transforms``: ``comfort`` (:func:`make_comfort`).
"""

from __future__ import annotations

from microtraffic_heavy_vehicles.comfort import ComfortTransform, make_comfort
from microtraffic_heavy_vehicles.layout import make_t_junction, t_junction, t_junction_network
from microtraffic_heavy_vehicles.typology import TRUCK, TRUCK_PARAMS

__version__ = "0.1.0"

__all__ = [
    "TRUCK",
    "TRUCK_PARAMS",
    "ComfortTransform",
    "make_comfort",
    "make_t_junction",
    "t_junction",
    "t_junction_network",
]
