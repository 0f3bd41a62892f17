"""SUMO's vehicles as a microtraffic world state, so that microtraffic computes the features.

:class:`SumoState` holds, per slot, what :func:`microtraffic.sim.features.features` reads of a
:class:`~microtraffic.sim.world.World` (route, arc position, speed, realised acceleration, age,
presence, the relations of :func:`~microtraffic.sim.interaction.interact`); the env fills it
from libsumo each step. Features, relations and reward terms are then microtraffic's own code
on SUMO's positions: nothing is re-implemented but the world's driving events
(:func:`events`, the formulas of ``World._events``, kept equal by a test that runs both on a
microtraffic world).
"""

from __future__ import annotations

import inspect
from typing import cast

import numpy as np
import torch
from torch import Tensor

from microtraffic.sim.interaction import Interaction, interact
from microtraffic.sim.network import Network, vehicle_conflicts
from microtraffic.sim.world import ARRIVAL_SPEED, World, step_events

__all__ = ["SumoState", "events"]

# microtraffic's relations read the realised accelerations (who pulls out at a give-way line)
# in the versions that take them
_TAKES_ACCEL = "accel" in inspect.signature(interact).parameters


class SumoState:
    """Per-slot state ``[1, N]`` of one SUMO simulation, readable as a microtraffic world."""

    active: Tensor  # a vehicle is in the slot
    ending: Tensor  # it ended in this step (leaves the slot at the next one)
    route: Tensor  # compiled route index
    s: Tensor  # front bumper's arc position on the route (m)
    v: Tensor  # speed (m/s)
    accel: Tensor  # realised acceleration over the last step (m/s^2)
    age: Tensor  # steps since it spawned
    route_end: Tensor  # arc position where it arrives (m)
    target_speed: Tensor  # m/s, for the speed term and the expected arrival speeds

    def __init__(self, net: Network, n_slots: int, max_vehicle_steps: int,
                 size: tuple[float, float]) -> None:
        self.net = net
        self.E, self.N = 1, int(n_slots)
        self.max_vehicle_steps = int(max_vehicle_steps)
        tables = vehicle_conflicts(net, [size])
        self._conflicts, self._junctions = tables.pack(), tables.junctions()
        self._pair_offset = torch.zeros(self.N, self.N, dtype=torch.long)
        self._size_of = torch.zeros(self.N, dtype=torch.long)
        self.length = torch.full((self.N,), float(size[0]))
        self.clear()

    def clear(self) -> None:
        """Every slot empty. Each tensor is a view of a NumPy array (``self.np``), so the env
        writes single slots at NumPy's cost and microtraffic reads tensors."""
        N = self.N
        self.np = {
            "active": np.zeros((1, N), dtype=bool), "ending": np.zeros((1, N), dtype=bool),
            "route": np.zeros((1, N), dtype=np.int64), "s": np.zeros((1, N), np.float32),
            "v": np.zeros((1, N), np.float32), "accel": np.zeros((1, N), np.float32),
            "age": np.zeros((1, N), dtype=np.int64),
            "route_end": np.ones((1, N), np.float32),
            "target_speed": np.full((1, N), 8.0, np.float32),
        }
        for name, array in self.np.items():
            setattr(self, name, torch.from_numpy(array))
        self.interaction = self.relate()

    def assign(self, name: str, value: Tensor) -> None:
        """Replace a whole state tensor, keeping it a view of its NumPy array."""
        self.np[name][...] = value.numpy()

    def alive(self) -> Tensor:
        return self.active & ~self.ending

    def remaining(self) -> Tensor:
        """Distance from the front bumper to where the vehicle arrives (m)."""
        return self.route_end - self.s

    def relate(self) -> Interaction:
        """microtraffic's pairwise relations of the alive vehicles (as ``World._interact``)."""
        expected = torch.maximum(self.v, self.target_speed.clamp_max(ARRIVAL_SPEED))
        extra = {"accel": self.accel} if _TAKES_ACCEL else {}
        return interact(self.net, self.route, self.s, self.v, self.length, self.alive(),
                        arrival_speed=expected, conflicts=self._conflicts,
                        pair_offset=self._pair_offset, junctions=self._junctions,
                        size_of=self._size_of, **extra)

    def as_world(self) -> World:
        """This state where microtraffic's functions expect a world (they read only the
        attributes above)."""
        return cast(World, self)


def events(it: Interaction, s: Tensor, s_prev: Tensor, v: Tensor, acted: Tensor,
           danger_time: float, violation_brake: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``danger``, ``yield_violation``, ``standing`` ``[E, N]`` and the accepted entry gap of a
    step: microtraffic's own :func:`~microtraffic.sim.world.step_events`."""
    return step_events(it, s, s_prev, v, acted, danger_time, violation_brake)
