"""Agent typologies: what a vehicle class is to the simulator (footprint, limits, actions, colour).

Typologies are registered in the ``microtraffic.agent_types`` entry-point group; each one
becomes its own agent group in the TorchRL environment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from microtraffic.sim.vehicle import VehicleParams


@dataclass(frozen=True)
class Typology:
    """A vehicle class: ``params`` (footprint, limits), discrete ``actions`` (accelerations in
    m/s^2) and an RGB ``colour`` (0-255) for rendering."""

    name: str
    params: VehicleParams = field(default_factory=VehicleParams)
    actions: tuple[float, ...] = (-2.0, 0.0, 1.0)
    colour: tuple[int, int, int] = (40, 110, 230)

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"typology name must be an identifier, got {self.name!r}")
        validate_actions(self.actions, self.params, where=f"typology {self.name!r}")
        if len(self.colour) != 3 or not all(0 <= int(c) <= 255 for c in self.colour):
            raise ValueError(f"colour must be 3 integers in 0..255, got {self.colour!r}")

    def with_actions(self, actions: Sequence[float]) -> Typology:
        """A copy with another action set."""
        return Typology(self.name, self.params, tuple(float(a) for a in actions), self.colour)


def validate_actions(actions: Sequence[float], params: VehicleParams, where: str = "") -> None:
    """Raise a clear error unless ``actions`` is a non-empty set of feasible accelerations."""
    acts = tuple(float(a) for a in actions)
    if len(acts) < 1:
        raise ValueError(f"{where}: the action set must hold at least one acceleration")
    for a in acts:
        if not (-params.max_brake <= a <= params.max_accel):
            raise ValueError(
                f"{where}: action {a} m/s^2 is outside the vehicle limits "
                f"[-{params.max_brake}, {params.max_accel}]"
            )


CAR = Typology("car", VehicleParams(), (-2.0, 0.0, 1.0), (40, 110, 230))
"""The built-in passenger car: 4.5 x 1.8 m, cruise 8 m/s, actions brake / keep / accelerate."""
