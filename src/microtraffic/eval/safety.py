"""Surrogate safety measures: how close vehicles came, not only whether they crashed.

Crashes are rare events; traffic engineers judge a driver model by the near misses around
them (as FHWA's Surrogate Safety Assessment Model does from trajectories). Two measures, taken
from the world's state after every step of an evaluation:

* **PET** (post-encroachment time), at every merge and crossing: the time from the moment the
  first vehicle's rear clears the conflict point to the moment the second vehicle's front
  reaches its own (the same place). One value per passage of a second vehicle, credited to it;
  0 where it arrives while the first is still on the point. Diverges are not conflicts: the two
  leave each other. Values above ``HORIZON`` s are counted as ``HORIZON``.
* **TTC** (time to collision) with the vehicle ahead: ``gap / (v - v_leader)`` while closing
  in on it (leaders through merges included, via the route map); one value per vehicle, its
  minimum over its trip (``HORIZON`` if it never closed in faster than that).

The share of values under ``THRESHOLD`` (1.5 s, the usual line between a conflict and normal
driving) is what the report compares between learned drivers and the IDM baseline. The world's
trajectories are read here, so this works on microtraffic's own simulator only; TorchRL has no
such measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from microtraffic.sim.world import World

THRESHOLD = 1.5  # s: under it, a passage or an approach counts as a traffic conflict
HORIZON = 10.0  # s: PET and TTC are recorded up to this value
BIN = 0.5  # s: histogram bin width


@dataclass
class SafetyMeasures:
    """PET and minimum-TTC samples of one group of vehicles (see the module docstring)."""

    pet: Tensor  # [P] s, capped at HORIZON
    min_ttc: Tensor  # [V] s, capped at HORIZON

    @staticmethod
    def _share(x: Tensor) -> float:
        return float((x < THRESHOLD).float().mean()) if x.numel() else math.nan

    @staticmethod
    def _median(x: Tensor) -> float:
        return float(x.median()) if x.numel() else math.nan

    @staticmethod
    def histogram(x: Tensor) -> list[int]:
        """Counts per ``BIN`` s from 0 to ``HORIZON`` (the last bin holds ``HORIZON``)."""
        bins = int(round(HORIZON / BIN))
        idx = (x / BIN).floor().long().clamp(0, bins - 1)
        return torch.bincount(idx, minlength=bins).tolist()

    def summary(self) -> dict[str, object]:
        return {
            "pet_events": int(self.pet.numel()),
            "pet_below_1_5s": self._share(self.pet),
            "median_pet": self._median(self.pet),
            "ttc_vehicles": int(self.min_ttc.numel()),
            "ttc_below_1_5s": self._share(self.min_ttc),
            "median_min_ttc": self._median(self.min_ttc),
            "pet_histogram": self.histogram(self.pet),
            "min_ttc_histogram": self.histogram(self.min_ttc),
        }


class SafetyRecorder:
    """Feed it the world after every step (:meth:`observe`); :meth:`result` per slot range.

    It keeps the last ``HORIZON`` s of every slot's rear position, so a clearing time is read
    back exactly (interpolated within its step) when a second vehicle reaches the point.
    """

    def __init__(self, world: World) -> None:
        self.world = world
        E, N, dev = world.E, world.N, world.device
        self.H = max(2, int(math.ceil(HORIZON / world.dt)) + 1)
        self.rear = torch.full((E, N, self.H), -math.inf, device=dev)  # newest last
        self.t = 0.0
        self.times = torch.arange(-self.H + 1, 1, device=dev, dtype=torch.float32) * world.dt
        self.prev_s = world.s.clone()
        self.prev_active = world.active.clone()
        self.min_ttc = torch.full((E, N), HORIZON, device=dev)
        self.pet: list[tuple[Tensor, Tensor]] = []  # (values, slot of the second vehicle)
        self.ttc: list[tuple[Tensor, Tensor]] = []  # (values, slot)
        c = world.conflicts
        self._point, self._ok = c.point, c.valid & ~c.diverge  # [C, C, R, R, K]
        self._rear_now()

    def _rear_now(self) -> None:
        w = self.world
        rear = torch.where(w.active, w.s - w.length, torch.full_like(w.s, -math.inf))
        self.rear = torch.cat([self.rear[..., 1:], rear[..., None]], -1)
        self.times = torch.cat([self.times[1:], self.times.new_full((1,), self.t)])

    def observe(self) -> None:
        """Record the step the world just took."""
        w = self.world
        self.t += w.dt
        active, s, s_prev = w.active, w.s, self.prev_s
        new = active & ~self.prev_active  # a freed slot stays empty for a step at least
        self._finish(self.prev_active & ~active)
        self.min_ttc = torch.where(new, HORIZON, self.min_ttc)
        self.rear = torch.where(new[..., None], -math.inf, self.rear)
        moved = active & ~new & (s > s_prev)
        self._pet(moved, s, s_prev)
        self._rear_now()
        it = w.interaction
        closing = w.v - it.leader_speed
        ttc = torch.where(closing > 1e-6, it.leader_gap.clamp_min(0.0) / closing, math.inf)
        ttc = torch.where(active & torch.isfinite(it.leader_gap), ttc, math.inf)
        self.min_ttc = torch.minimum(self.min_ttc, ttc.clamp_max(HORIZON))
        self.prev_s, self.prev_active = s.clone(), active.clone()

    def _finish(self, mask: Tensor) -> None:
        e, n = mask.nonzero(as_tuple=True)
        if e.numel():
            self.ttc.append((self.min_ttc[e, n].cpu(), n.cpu()))

    def _pet(self, moved: Tensor, s: Tensor, s_prev: Tensor) -> None:
        w = self.world
        size, route = w.size_of, w.route
        E, N = route.shape
        ci = size[None, :, None].expand(E, N, N)
        cj = size[None, None, :].expand(E, N, N)
        ri, rj = route[:, :, None].expand(E, N, N), route[:, None, :].expand(E, N, N)
        point = self._point[ci, cj, ri, rj]  # [E, N, N, K]: ego i's point of conflict with j
        ok = self._ok[ci, cj, ri, rj] & w.active[:, :, None, None] & w.active[:, None, :, None]
        ok &= ~torch.eye(N, dtype=torch.bool, device=w.device)[None, :, :, None]
        # the second vehicle (ego i) reaches its point in this step
        arrive = ok & moved[:, :, None, None] & (s_prev[:, :, None, None] < point) & (
            s[:, :, None, None] >= point)
        e, i, j, k = arrive.nonzero(as_tuple=True)
        if not e.numel():
            return
        p_i = point[e, i, j, k]
        frac = (p_i - s_prev[e, i]) / (s[e, i] - s_prev[e, i])
        t_arrive = self.t - w.dt + frac * w.dt
        # the first vehicle (j): when did its rear clear its own point of this conflict?
        p_j = point[e, j, i, k]
        rear_j = torch.cat([self.rear[e, j], (w.s - w.length)[e, j, None]], -1)  # [P, H + 1]
        times = torch.cat([self.times, self.times.new_full((1,), self.t)])
        idx = torch.searchsorted(rear_j, p_j[:, None].contiguous()).squeeze(-1)  # first >= p_j
        cleared = idx < rear_j.shape[-1]
        first = cleared & (idx > 0)
        lo = (idx - 1).clamp_min(0)
        hi = idx.clamp_max(rear_j.shape[-1] - 1)
        r0, r1 = rear_j.gather(1, lo[:, None])[:, 0], rear_j.gather(1, hi[:, None])[:, 0]
        f = ((p_j - r0) / (r1 - r0).clamp_min(1e-9)).clamp(0.0, 1.0)
        f = torch.where(torch.isfinite(r0), f, 1.0)  # it appeared past the point
        t_clear = torch.where(first, times[lo] + f * (times[hi] - times[lo]),
                              torch.full_like(p_j, -math.inf))  # before the window: long ago
        pet = (t_arrive - t_clear).clamp(0.0, HORIZON)
        # not cleared yet: the first one is on the point (PET 0), or it is the second one
        on_point = ~cleared & (w.s[e, j] >= p_j)
        keep = cleared | on_point
        pet = torch.where(on_point, 0.0, pet)
        self.pet.append((pet[keep].cpu(), i[keep].cpu()))

    def result(self, slots: slice | None = None) -> SafetyMeasures:
        """The measures of the vehicles in ``slots`` (default all), the trips still under way
        included (their minimum TTC so far)."""
        open_trips = self.min_ttc[self.prev_active].cpu(), self.prev_active.nonzero()[:, 1].cpu()
        sl = slots or slice(0, self.world.N)

        def pick(parts: list[tuple[Tensor, Tensor]]) -> Tensor:
            if not parts:
                return torch.zeros(0)
            values = torch.cat([v for v, _ in parts])
            slot = torch.cat([n for _, n in parts])
            lo, hi = sl.start or 0, sl.stop if sl.stop is not None else self.world.N
            return values[(slot >= lo) & (slot < hi)]

        return SafetyMeasures(pet=pick(self.pet), min_ttc=pick([*self.ttc, open_trips]))
