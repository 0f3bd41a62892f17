"""What kind of crash: rear-end, at a conflict zone, or other; inside a junction or not.

A crash ratio says how often, not how: a traffic engineer reads crash types (police reports
classify rear-end, angle and sideswipe collisions) because each points at a different driving
error. Learned drivers that run into queues need a different fix from ones that merge into
priority traffic. Each crashed vehicle is classified by its relation, in the step before the
crash, to the vehicle it overlapped with:

* **rear-end**: one was the other's leader on its route (leaders through merges included, as
  the drivers see them);
* **at a conflict**: otherwise, their routes share a conflict zone (a merge or a crossing:
  the angle crashes of right of way);
* **other**: neither (e.g. two bodies that touch across neighbouring lanes).

and whether it was inside a junction then (past its give-way line, not yet through the merge or
crossing: an entering car; ring traffic between two entries counts as outside). The world's
overlapping pairs are read here, so this works on microtraffic's own simulator only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from microtraffic.sim.world import World

REAR_END, AT_CONFLICT, OTHER = 0, 1, 2


@dataclass
class CrashTypes:
    """Crashed vehicles of one group, by type and place (see the module docstring)."""

    rear_end: int
    at_conflict: int
    other: int
    in_junction: int

    def summary(self) -> dict[str, int]:
        return {"crashed_rear_end": self.rear_end, "crashed_at_conflict": self.at_conflict,
                "crashed_other": self.other, "crashed_in_junction": self.in_junction}


class CrashRecorder:
    """Feed it the world after every step (:meth:`observe`); :meth:`result` per slot range."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._before = world.interaction  # the relations the step about to be taken starts from
        self._slots: list[Tensor] = []
        self._types: list[Tensor] = []
        self._in_junction: list[Tensor] = []

    def observe(self) -> None:
        """Classify the crashes of the step the world just took."""
        w, it = self.world, self._before
        pairs = w.crash_pairs  # [M, 3] (env, slot, other), both ways round
        if pairs.numel():
            e, i, j = pairs.unbind(1)
            rear = (it.leader[e, i] == j) | (it.leader[e, j] == i)
            conflict = it.valid[e, i, j].any(-1)
            kind = torch.where(rear, REAR_END, torch.where(conflict, AT_CONFLICT, OTHER))
            # a vehicle that overlapped several others gets its most telling type
            ids = e * w.N + i
            vehicle, inverse = ids.unique(return_inverse=True)
            best = torch.full_like(vehicle, OTHER).scatter_reduce(0, inverse, kind, "amin")
            env, slot = vehicle // w.N, vehicle % w.N
            self._slots.append(slot.cpu())
            self._types.append(best.cpu())
            self._in_junction.append(it.in_junction[env, slot].cpu())
        self._before = w.interaction

    def result(self, slots: slice | None = None) -> CrashTypes:
        """Counts of the crashed vehicles in ``slots`` (default all)."""
        if not self._slots:
            return CrashTypes(0, 0, 0, 0)
        slot, kind = torch.cat(self._slots), torch.cat(self._types)
        inside = torch.cat(self._in_junction)
        sl = slots or slice(0, self.world.N)
        lo, hi = sl.start or 0, sl.stop if sl.stop is not None else self.world.N
        keep = (slot >= lo) & (slot < hi)
        kind, inside = kind[keep], inside[keep]
        return CrashTypes(rear_end=int((kind == REAR_END).sum()),
                          at_conflict=int((kind == AT_CONFLICT).sum()),
                          other=int((kind == OTHER).sum()),
                          in_junction=int(inside.sum()))
