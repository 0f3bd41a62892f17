"""Batched world state and step: motion along routes, crashes, arrivals, spawning, reward terms.

State tensors are ``[E, N]`` (environments x vehicle slots, all typologies side by side). A
slot is ``active`` while it holds a vehicle. A vehicle that ends (arrived, crashed or timed out)
in step ``t`` stays in its slot for that step's output and is removed at the start of step
``t + 1``; the slot can take a new vehicle from step ``t + 2`` on, so an old vehicle's last
transition and a new vehicle's first observation never share a step.

Reward terms are signed so that the neutral reward is a weighted sum with non-negative
weights: ``goal`` (+1 on arrival), ``crash`` (-1), ``danger`` (-1 when crossing a stop line while
a priority vehicle is less than ``danger_time`` s away), ``yield_violation`` (-1 per step while
inside a zone where the vehicle should give way and a priority vehicle would need to brake
harder than ``violation_brake`` m/s^2 to stop before it), ``indecision`` (-1 per step standing
still with the way clear) and ``speed`` (``-|v - v_target| / v_target``, clipped to [-1, 0]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from microtraffic.sim.geometry import rectangles_overlap
from microtraffic.sim.interaction import Interaction, interact
from microtraffic.sim.network import Network
from microtraffic.sim.vehicle import VehicleParams

REWARD_TERMS: tuple[str, ...] = (
    "goal",
    "crash",
    "danger",
    "yield_violation",
    "indecision",
    "speed",
)
NEUTRAL_WEIGHTS: dict[str, float] = {
    "goal": 1.0,
    "crash": 1.0,
    "danger": 0.2,
    "yield_violation": 0.05,
    "indecision": 0.01,
    "speed": 0.01,
}


@dataclass
class StepOutput:
    """What one step produced, all ``[E, N]``."""

    acted: Tensor  # the slot held a vehicle that moved in this step
    is_init: Tensor  # a vehicle was spawned into the slot in this step
    arrived: Tensor
    crashed: Tensor
    timed_out: Tensor
    terms: dict[str, Tensor]
    travel_time: Tensor  # s, NaN unless the vehicle ended in this step
    entry_gap: Tensor  # s, NaN unless the vehicle crossed a give-way line in this step


class World:
    """Vehicles of ``num_envs`` independent copies of one layout (see the module docstring)."""

    def __init__(
        self,
        net: Network,
        slots: Sequence[VehicleParams],
        num_envs: int = 1,
        *,
        dt: float = 0.2,
        density: float = 0.3,
        max_vehicle_steps: int = 300,
        spawn_speed: float = 5.0,
        danger_time: float = 2.0,
        violation_brake: float = 3.0,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0 (seconds), got {dt!r}")
        if not density >= 0:
            raise ValueError(
                f"density must be >= 0 (vehicles per second per entry), got {density!r}"
            )
        if not danger_time > 0:
            raise ValueError(f"danger_time must be > 0 (seconds), got {danger_time!r}")
        if not violation_brake > 0:
            raise ValueError(f"violation_brake must be > 0 (m/s^2), got {violation_brake!r}")
        if int(max_vehicle_steps) < 1:
            raise ValueError(f"max_vehicle_steps must be >= 1, got {max_vehicle_steps!r}")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
        if len(slots) < 1:
            raise ValueError("the world needs at least one vehicle slot")
        self.device = torch.device(device)
        self.net = net.to(self.device)
        self.E, self.N = int(num_envs), len(slots)
        self.dt, self.density = float(dt), float(density)
        self.max_vehicle_steps = int(max_vehicle_steps)
        self.danger_time, self.violation_brake = float(danger_time), float(violation_brake)
        self.generator = generator
        f = dict(device=self.device, dtype=torch.float32)
        self.length = torch.tensor([p.length for p in slots], **f)
        self.width = torch.tensor([p.width for p in slots], **f)
        self.max_speed = torch.tensor([p.max_speed for p in slots], **f)
        self.max_accel = torch.tensor([p.max_accel for p in slots], **f)
        self.max_brake = torch.tensor([p.max_brake for p in slots], **f)
        self.cruise = torch.tensor([p.cruise_speed for p in slots], **f)
        self.spawn_speed = torch.minimum(self.max_speed, torch.tensor(float(spawn_speed), **f))
        # spawn clearance: own length + room to stop from the spawn speed + 2 m
        self.spawn_clear = float(
            self.length.max() + 2.0 + self.spawn_speed.max() * 1.5
             + self.spawn_speed.max() ** 2 / (2 * 2.0)
        )
        min_slot = float(self.length.min()) + 2.0
        capacity = int(net.lane_capacity_m // min_slot)
        if self.N > capacity:
            raise ValueError(
                f"{self.N} vehicle slots per environment do not fit on this layout: its lanes "
                f"({net.lane_capacity_m:.0f} m) hold at most {capacity} vehicles"
            )
        # routes grouped by entry, for spawning
        n_entries = len(net.entry_lanes)
        per_entry = [
            [r for r in range(net.num_routes) if int(net.entry[r]) == e] for e in range(n_entries)
        ]
        width = max(len(x) for x in per_entry)
        table = torch.tensor([x + [x[0]] * (width - len(x)) for x in per_entry])
        self.entry_routes = table.to(self.device)
        self.entry_counts = torch.tensor([len(x) for x in per_entry], device=self.device)
        self.n_entries = n_entries
        self._entry_ids = torch.arange(n_entries, device=self.device)
        entry_len = min(
            next(lane.length for lane in net.lanes if lane.name == name)
            for name in net.entry_lanes
        )
        self._short_entries = entry_len < self.spawn_clear + 1.0
        E, N = self.E, self.N
        z = dict(device=self.device)
        self.active = torch.zeros(E, N, dtype=torch.bool, **z)
        self.ending = torch.zeros(E, N, dtype=torch.bool, **z)
        self.route = torch.zeros(E, N, dtype=torch.long, **z)
        self.s = torch.zeros(E, N, **f)
        self.v = torch.zeros(E, N, **f)
        self.accel = torch.zeros(E, N, **f)
        self.age = torch.zeros(E, N, dtype=torch.long, **z)
        self.steps = torch.zeros(E, dtype=torch.long, **z)
        self.target_speed = self.cruise.expand(E, N).clone()
        self.interaction: Interaction = self._interact()

    # ------------------------------------------------------------------ helpers
    def _rand(self, *shape: int) -> Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def alive(self) -> Tensor:
        """Vehicles that stay in the world after this step (not ending)."""
        return self.active & ~self.ending

    def _interact(self) -> Interaction:
        return interact(self.net, self.route, self.s, self.v, self.length, self.alive())

    def pose(self, s: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Centre ``[E, N, 2]`` and heading ``[E, N]`` of every slot from the route geometry."""
        s = self.s if s is None else s
        net = self.net
        sc = (s - self.length / 2).clamp_min(0.0) / net.ds
        i0 = sc.floor().long().clamp(0, net.num_samples - 2)
        frac = (sc - i0).clamp(0.0, 1.0)[..., None]
        base = self.route * net.num_samples + i0
        pts = net.points.reshape(-1, 2)
        xy = pts[base] * (1 - frac) + pts[base + 1] * frac
        heading = net.heading.reshape(-1)[base]
        return xy, heading

    def remaining(self) -> Tensor:
        """Distance from the front bumper to the end of the route (m)."""
        return self.net.length[self.route] - self.s

    # ------------------------------------------------------------------ reset / spawn
    def reset(self, envs: Tensor | None = None) -> Tensor:
        """Empty the given environments (bool ``[E]``, default all) and seed one vehicle per
        entry where slots allow; returns the ``[E, N]`` mask of spawned slots."""
        envs = torch.ones(self.E, dtype=torch.bool, device=self.device) if envs is None else envs
        m = envs[:, None].expand(self.E, self.N)
        # rebind instead of mutating: earlier StepOutputs may hold these tensors
        self.active = self.active & ~m
        self.ending = self.ending & ~m
        self.s = self.s.masked_fill(m, 0.0)
        self.v = self.v.masked_fill(m, 0.0)
        self.accel = self.accel.masked_fill(m, 0.0)
        self.age = self.age.masked_fill(m, 0)
        self.steps = self.steps.masked_fill(envs, 0)
        self.target_speed = torch.where(m, self.cruise.expand_as(m), self.target_speed)
        spawned = self._spawn(envs, rate=math.inf, eligible=~self.active & m)
        self.interaction = self._interact()
        return spawned

    def _spawn(self, envs: Tensor, rate: float, eligible: Tensor) -> Tensor:
        """At most one new vehicle per entry per environment, at random times (Poisson with
        ``rate`` vehicles/s per entry), where the first metres of the entry are clear."""
        E, N, ne = self.E, self.N, self.n_entries
        p = 1.0 - math.exp(-rate * self.dt) if math.isfinite(rate) else 1.0
        request = (self._rand(E, ne) < p) & envs[:, None]
        # entry clear: no alive vehicle's rear within spawn_clear of the start of the entry
        alive = self.active & ~self.ending
        if self._short_entries:
            # other routes may join within spawn_clear: look through the route map
            rep = self.entry_routes[:, 0]  # [ne]
            net, S = self.net, self.net.num_samples
            blocked = torch.zeros(E, ne, dtype=torch.bool, device=self.device)
            for pos in (self.s, self.s - self.length):
                idx = (pos / net.ds).round().long().clamp(0, S - 1)  # [E, N]
                flat = (rep[None, :, None] * net.num_routes + self.route[:, None, :]) * S
                on = torch.take(net.smap, flat + idx[:, None, :])  # [E, ne, N]
                blocked |= ((on < self.spawn_clear) & alive[:, None, :]).any(-1)
        else:
            # an entry lane has no predecessor: only vehicles that started there are on it
            near = alive & (self.s - self.length < self.spawn_clear)
            entry = self.net.entry[self.route]  # [E, N]
            hit = near[:, :, None] & (entry[:, :, None] == self._entry_ids)  # [E, N, ne]
            blocked = hit.any(1)
        request &= ~blocked
        # give the r-th request of an env the r-th eligible slot in a random order
        score = self._rand(E, N) + (~eligible).float() * 2.0
        order = score.argsort(dim=1)
        n_free = eligible.sum(1, keepdim=True)
        rank = request.long().cumsum(1) - 1
        ok = request & (rank < n_free)
        slot = torch.gather(order, 1, rank.clamp(0, N - 1))  # [E, ne]
        pick = (self._rand(E, ne) * self.entry_counts).long()
        pick = pick.clamp_max(self.entry_routes.shape[1] - 1)
        routes = self.entry_routes[torch.arange(ne, device=self.device)[None, :], pick]
        slot = torch.where(ok, slot, N)  # failed requests write into a spare column
        spawned = torch.zeros(E, N + 1, dtype=torch.bool, device=self.device)
        spawned.scatter_(1, slot, ok)
        spawned = spawned[:, :N]
        route_new = torch.zeros(E, N + 1, dtype=torch.long, device=self.device)
        route_new.scatter_(1, slot, routes.expand(E, ne))
        self.route = torch.where(spawned, route_new[:, :N], self.route)
        self.active = self.active | spawned
        self.s = torch.where(spawned, self.length.expand(E, N) + 0.05, self.s)
        self.v = torch.where(spawned, self.spawn_speed.expand(E, N), self.v)
        self.accel = self.accel.masked_fill(spawned, 0.0)
        self.age = self.age.masked_fill(spawned, 0)
        self.target_speed = torch.where(spawned, self.cruise.expand(E, N), self.target_speed)
        return spawned

    # ------------------------------------------------------------------ step
    def step(self, accel: Tensor) -> StepOutput:
        """Advance every environment by ``dt`` with the requested accelerations ``[E, N]``."""
        E, dt = self.E, self.dt
        freed = self.ending
        self.active = self.active & ~freed
        self.ending = torch.zeros_like(freed)
        acted = self.active
        self.steps = self.steps + 1

        a = torch.maximum(torch.minimum(accel.to(self.s.dtype), self.max_accel), -self.max_brake)
        v_new = torch.minimum(torch.clamp(self.v + a * dt, min=0.0), self.max_speed)
        s_prev = self.s
        self.s = torch.where(acted, self.s + 0.5 * (self.v + v_new) * dt, self.s)
        self.accel = torch.where(acted, (v_new - self.v) / dt, torch.zeros_like(a))
        self.v = torch.where(acted, v_new, self.v)
        self.age = self.age + acted.long()

        crashed = self._crashes(acted)
        arrived = acted & (self.s >= self.net.length[self.route]) & ~crashed
        timed_out = acted & (self.age >= self.max_vehicle_steps) & ~crashed & ~arrived
        self.ending = crashed | arrived | timed_out

        travel = torch.where(self.ending, self.age.float() * dt, torch.full_like(self.s, math.nan))
        eligible = ~self.active & ~freed
        all_envs = torch.ones(E, dtype=torch.bool, device=self.device)
        spawned = self._spawn(all_envs, self.density, eligible)
        # one relation pass per step; new vehicles are already there (they never moved)
        inter = self.interaction = self._interact()
        terms, entry_gap = self._terms(inter, acted, s_prev, arrived, crashed)
        return StepOutput(
            acted=acted,
            is_init=spawned,
            arrived=arrived,
            crashed=crashed,
            timed_out=timed_out,
            terms=terms,
            travel_time=travel,
            entry_gap=entry_gap,
        )

    def _crashes(self, acted: Tensor) -> Tensor:
        """Vehicles whose footprint overlaps another one; the exact separating-axis test runs
        only on the pairs whose bounding circles touch."""
        xy, heading = self.pose()
        d2 = (xy[:, :, None, :] - xy[:, None, :, :]).square().sum(-1)  # [E, N, N]
        radius = 0.5 * torch.sqrt(self.length**2 + self.width**2)
        reach = (radius[:, None] + radius[None, :]) ** 2
        cand = (d2 < reach) & acted[:, :, None] & acted[:, None, :]
        cand &= ~torch.eye(self.N, dtype=torch.bool, device=self.device)
        crashed = torch.zeros_like(acted)
        e, i, j = cand.nonzero(as_tuple=True)
        if len(e) == 0:
            return crashed
        pair_xy = torch.stack([xy[e, i], xy[e, j]], 1)[None]  # [1, M, 2, 2]
        pair_h = torch.stack([heading[e, i], heading[e, j]], 1)[None]
        hl = torch.stack([self.length[i], self.length[j]], 1)[None] / 2
        hw = torch.stack([self.width[i], self.width[j]], 1)[None] / 2
        hit = rectangles_overlap(pair_xy[0], pair_h[0], hl[0], hw[0])[:, 0, 1]
        crashed[e[hit], i[hit]] = True
        return crashed

    def _terms(
        self, it: Interaction, acted: Tensor, s_prev: Tensor, arrived: Tensor, crashed: Tensor
    ) -> tuple[dict[str, Tensor], Tensor]:
        s = self.s
        zero = torch.zeros_like(s)
        # crossing a give-way stop line in this step
        c_in = it.d_stop + s[:, :, None, None]  # stop line position on the own route
        crossed = it.yields & (s_prev[:, :, None, None] <= c_in) & (s[:, :, None, None] > c_in)
        coming = crossed & it.other_coming
        t_other = torch.where(coming, it.other_time, torch.inf)
        gap = t_other.amin((-1, -2))
        entry_gap = torch.where(crossed.any(-1).any(-1), gap, torch.full_like(s, math.nan))
        entry_gap = torch.where(torch.isinf(entry_gap), torch.full_like(s, math.nan), entry_gap)
        danger = (gap < self.danger_time) & acted
        # forcing a priority vehicle to brake hard
        vj = self.v[:, None, :, None]
        need = vj * vj / (2 * it.other_d_stop.clamp_min(0.5))
        violating = it.yields & it.ego_occ & it.other_before & (need > self.violation_brake)
        violation = violating.any(-1).any(-1) & acted
        # standing still although nothing is in the way
        near_stop = it.ego_before & (it.d_stop < 10.0)
        blocked = near_stop & (it.other_occ | (it.yields & it.other_coming & (it.other_time < 4.0)))
        clear = ~blocked.any(-1).any(-1) & (it.leader_gap > 10.0)
        indecision = acted & (self.v < 0.5) & clear
        target = self.target_speed.clamp_min(0.1)
        speed = -((self.v - target).abs() / target).clamp_max(1.0)
        terms = {
            "goal": arrived.float(),
            "crash": -crashed.float(),
            "danger": -danger.float(),
            "yield_violation": -violation.float(),
            "indecision": -indecision.float(),
            "speed": torch.where(acted, speed, zero),
        }
        return terms, entry_gap
