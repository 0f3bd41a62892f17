"""Batched world state and step: motion along routes, crashes, arrivals, spawning, events.

State tensors are ``[E, N]`` (environments x vehicle slots, all typologies side by side). A
slot is ``active`` while it holds a vehicle. A vehicle that ends (arrived, crashed or timed out)
in step ``t`` stays in its slot for that step's output and is removed at the start of step
``t + 1``; the slot can take a new vehicle from step ``t + 2`` on, so an old vehicle's last
transition and a new vehicle's first observation never share a step.

The world knows physics, geometry and events, not rewards: each step reports, per vehicle,
whether it arrived, crashed or timed out, and three events of its driving: ``danger`` (it
crossed a give-way line while a priority vehicle was less than ``danger_time`` s from the
conflict), ``yield_violation`` (inside a zone where it should give way, a priority vehicle
would need to brake harder than ``violation_brake`` m/s^2 to stop before it) and ``standing``
(still, although nothing is in its way). The envs turn them into reward terms
(:mod:`microtraffic.envs.reward`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from microtraffic.sim.geometry import rectangles_overlap
from microtraffic.sim.interaction import Interaction, _other_slot, interact
from microtraffic.sim.network import Network, vehicle_conflicts
from microtraffic.sim.vehicle import VehicleParams

# Named constants of the world's rules (units in the names' comments)
SPAWN_GAP = 2.0  # m kept free behind a spawning vehicle, besides its length and stopping room
SPAWN_HEADWAY = 1.5  # s of spawn speed kept free in front of a spawning vehicle
SPAWN_BRAKE = 2.0  # m/s^2 of braking assumed for a spawning vehicle's stopping room
SPAWN_OFFSET = 0.05  # m past the route's start (the rear bumper) where a vehicle appears
MIN_STOP_DISTANCE = 0.5  # m: floor of a priority vehicle's distance in the braking test
STANDING_SPEED = 0.5  # m/s: below it a vehicle is standing
STANDING_LOOKAHEAD = 10.0  # m: how far before a stop line standing still counts as waiting
STANDING_CLEAR_TIME = 4.0  # s: a priority vehicle further away than this leaves the way clear
STANDING_CLEAR_GAP = 10.0  # m: a leader further ahead than this leaves the way clear
ARRIVAL_SPEED = 5.0  # m/s a slower vehicle is expected to pull away to (arrival times)
SECONDS_PER_HOUR = 3600.0
DEFAULT_DENSITY = 0.3  # vehicles/s per entry (1080 veh/h) where neither world nor layout says
WAITING_PER_ENTRY = 8  # arrivals per entry that may wait off the map for admission


@dataclass
class StepOutput:
    """What one step produced, all ``[E, N]``."""

    acted: Tensor  # the slot held a vehicle that moved in this step
    is_init: Tensor  # a vehicle was spawned into the slot in this step
    arrived: Tensor
    crashed: Tensor
    timed_out: Tensor
    danger: Tensor  # crossed a give-way line with a priority vehicle < danger_time s away
    yield_violation: Tensor  # forced a priority vehicle to brake harder than violation_brake
    standing: Tensor  # still although nothing is in the way
    travel_time: Tensor  # s, NaN unless the vehicle ended in this step
    entry_gap: Tensor  # s, NaN unless the vehicle crossed a give-way line in this step
    # crashed only because its follower ran into it from behind, outside a junction (None: a
    # simulator that does not tell; the reward's ``rear_ended`` term is then 0)
    rear_ended: Tensor | None = None


@dataclass(frozen=True)
class WorldConfig:
    """The rules of a world besides its layout and its vehicles; checked when built.

    ``dt`` (s) is the physics step and the decision interval. ``demand`` is the arrival rate
    at every entry in vehicles/hour (Poisson), or one rate per entry in the layout's entry
    order (``inf``: always one waiting); ``density`` is the older form of it, in vehicles/s
    (``0.3`` is 1080 veh/h). Without either, an entry arrives at its lane's design demand
    (:meth:`RoadNetwork.add_lane <microtraffic.sim.network.RoadNetwork.add_lane>`), else at
    ``DEFAULT_DENSITY``. ``max_vehicle_steps`` is a vehicle's time limit (steps);
    ``spawn_speed`` (m/s) its entry speed; ``danger_time`` (s) and ``violation_brake``
    (m/s^2) set when the ``danger`` and ``yield_violation`` events fire. ``spawn_ahead`` (m)
    lets a new vehicle appear part-way down its entry lane, up to that far past the lane's
    start (uniformly drawn), with room left to stop before the lane's end and nobody between
    it and the start: a training situation with little time before the give-way line, as on
    short arms, without drawing short arms (0: at the start, the default). A layout with an
    entry lane too short for the spawn clearance keeps every vehicle at the start.
    """

    dt: float = 0.2
    density: float | None = None
    demand: float | tuple[float, ...] | None = None
    max_vehicle_steps: int = 300
    spawn_speed: float = 5.0
    danger_time: float = 2.0
    violation_brake: float = 3.0
    spawn_ahead: float = 0.0

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0 (seconds), got {self.dt!r}")
        if self.density is not None and not self.density >= 0:
            raise ValueError(
                f"density must be >= 0 (vehicles per second per entry), got {self.density!r}")
        if self.density is not None and self.demand is not None:
            raise ValueError("give demand (vehicles/hour) or density (vehicles/s), not both")
        if self.demand is not None:
            rates = (self.demand,) if isinstance(self.demand, (int, float)) else self.demand
            try:
                rates = tuple(float(x) for x in rates)
            except (TypeError, ValueError):
                raise ValueError(f"demand must be a number or a sequence of numbers (vehicles "
                                 f"per hour per entry), got {self.demand!r}") from None
            if not rates or not all(x >= 0 for x in rates):
                raise ValueError(
                    f"demand must be >= 0 (vehicles per hour per entry), got {self.demand!r}")
            if not isinstance(self.demand, (int, float)):
                object.__setattr__(self, "demand", rates)  # lists from recipes: hashable
        if not self.danger_time > 0:
            raise ValueError(f"danger_time must be > 0 (seconds), got {self.danger_time!r}")
        if not self.violation_brake > 0:
            raise ValueError(
                f"violation_brake must be > 0 (m/s^2), got {self.violation_brake!r}")
        if not self.spawn_speed >= 0:
            raise ValueError(f"spawn_speed must be >= 0 (m/s), got {self.spawn_speed!r}")
        if isinstance(self.spawn_ahead, bool) or not (
                isinstance(self.spawn_ahead, (int, float)) and self.spawn_ahead >= 0):
            raise ValueError(
                f"spawn_ahead must be a number >= 0 (metres), got {self.spawn_ahead!r}")
        if isinstance(self.max_vehicle_steps, bool) or int(self.max_vehicle_steps) < 1:
            raise ValueError(
                f"max_vehicle_steps must be >= 1, got {self.max_vehicle_steps!r}")

    @classmethod
    def resolve(cls, world: WorldConfig | None, options: Mapping[str, Any],
                owner: str) -> WorldConfig:
        """``world``, or one built from its fields given as keyword arguments of ``owner``
        (an env's ``__init__``): an unknown field is a ``TypeError``, both at once an error."""
        if world is None:
            fields = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(options) - fields)
            if unknown:
                raise TypeError(f"{owner}() got an unexpected keyword argument {unknown[0]!r}")
            return cls(**options)
        if options:
            raise ValueError(f"pass world= or the world options {sorted(options)}, not both")
        return world

    def arrival_rates(self, layout: Sequence[float | None]) -> tuple[float, ...]:
        """Arrival rate of every entry, in vehicles/s, given the layout's design demands
        ``layout`` (vehicles/hour per entry, None where unset)."""
        n_entries = len(layout)
        if self.demand is None:
            if self.density is not None:
                return (float(self.density),) * n_entries
            return tuple(DEFAULT_DENSITY if d is None else d / SECONDS_PER_HOUR for d in layout)
        if isinstance(self.demand, (int, float)):
            return (float(self.demand) / SECONDS_PER_HOUR,) * n_entries
        if len(self.demand) != n_entries:
            raise ValueError(f"demand lists {len(self.demand)} rates, but the layout has "
                             f"{n_entries} entries")
        return tuple(float(x) / SECONDS_PER_HOUR for x in self.demand)


class World:
    """Vehicles of ``num_envs`` independent copies of one layout (see the module docstring).

    Its rules are ``config``, or a :class:`WorldConfig` built from ``options``.
    """

    def __init__(
        self,
        net: Network,
        slots: Sequence[VehicleParams],
        num_envs: int = 1,
        config: WorldConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
        layout_of_env: Tensor | Sequence[int] | None = None,
        **options: float,
    ) -> None:
        if config is None:
            config = WorldConfig(**options)  # type: ignore[arg-type]
        elif options:
            raise TypeError(f"pass config or options, not both (got {sorted(options)})")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
        if len(slots) < 1:
            raise ValueError("the world needs at least one vehicle slot")
        self.device = torch.device(device)
        # conflict zones for the sizes of vehicles in this world (cached on the layout)
        sizes = sorted({(float(p.length), float(p.width)) for p in slots})
        size_of = torch.tensor([sizes.index((float(p.length), float(p.width))) for p in slots])
        tables = self.conflicts = vehicle_conflicts(net, sizes).to(self.device)
        self.size_of = size_of.to(self.device)  # [N] slot -> index into the tables' sizes
        self._conflicts, self._junctions = tables.pack(), tables.junctions()
        C, R = len(sizes), net.num_routes
        self._pair_offset = ((size_of[:, None] * C + size_of[None, :]) * (R * R)).to(self.device)
        self.net = net.to(self.device)
        self.E, self.N = int(num_envs), len(slots)
        self.config = config
        self.dt = float(config.dt)
        self.max_vehicle_steps = int(config.max_vehicle_steps)
        self.danger_time = float(config.danger_time)
        self.violation_brake = float(config.violation_brake)
        self.generator = generator
        f = dict(device=self.device, dtype=torch.float32)
        self.length = torch.tensor([p.length for p in slots], **f)
        self.width = torch.tensor([p.width for p in slots], **f)
        self.max_speed = torch.tensor([p.max_speed for p in slots], **f)
        self.max_accel = torch.tensor([p.max_accel for p in slots], **f)
        self.max_brake = torch.tensor([p.max_brake for p in slots], **f)
        self.cruise = torch.tensor([p.cruise_speed for p in slots], **f)
        # the crash test's bounding-circle reach of every slot pair
        radius = 0.5 * torch.sqrt(self.length**2 + self.width**2)
        self._crash_reach = (radius[:, None] + radius[None, :]) ** 2  # [N, N]
        self.spawn_speed = torch.minimum(self.max_speed,
                                         torch.tensor(float(config.spawn_speed), **f))
        # spawn clearance: own length + room to stop from the spawn speed + 2 m
        self.spawn_clear = float(
            self.length.max() + SPAWN_GAP + self.spawn_speed.max() * SPAWN_HEADWAY
            + self.spawn_speed.max() ** 2 / (2 * SPAWN_BRAKE)
        )
        min_slot = float(self.length.min()) + SPAWN_GAP
        capacity = int(net.lane_capacity_m // min_slot)
        if self.N > capacity:
            raise ValueError(
                f"{self.N} vehicle slots per environment do not fit on this layout: its lanes "
                f"({net.lane_capacity_m:.0f} m) hold at most {capacity} vehicles"
            )
        # routes grouped by entry, for spawning
        n_all = len(net.entry_lanes)
        per_entry = [
            [r for r in range(net.num_routes) if int(net.entry[r]) == e] for e in range(n_all)
        ]
        width = max(len(x) for x in per_entry)
        table = torch.tensor([x + [x[0]] * (width - len(x)) for x in per_entry])
        counts = torch.tensor([len(x) for x in per_entry])
        lane_len = [next(lane.length for lane in net.lanes if lane.name == name)
                    for name in net.entry_lanes]
        self._short_entries = min(lane_len) < self.spawn_clear + 1.0
        rates = torch.tensor(config.arrival_rates(net.entry_demand), dtype=torch.float64)
        self.arrival_rate = rates.float().to(self.device)  # vehicles/s per entry of the table
        E, N = self.E, self.N
        self.layout_of_env = self._layouts(net, layout_of_env)
        # an environment's entries are its own layout's: local entry j of environment e is
        # entry ``entry_of[e, j]`` of the table (a single layout: j itself); a layout with
        # fewer entries than the most pads with entries that never see an arrival
        part = (net.entry_part if net.entry_part is not None
                else torch.zeros(n_all, dtype=torch.long)).cpu()
        groups = [(part == k).nonzero()[:, 0].tolist() for k in range(net.num_parts)]
        n_entries = max(len(g) for g in groups)
        entry_map = torch.tensor([g + [g[0]] * (n_entries - len(g)) for g in groups])
        real = torch.tensor([[j < len(g) for j in range(n_entries)] for g in groups])
        lay = self.layout_of_env.cpu()
        self.n_entries = n_entries
        self.entry_of = entry_map[lay].to(self.device)  # [E, n_entries]
        self._own_entries = real[lay].to(self.device)  # [E, n_entries] False on padding
        self.entry_routes = table[entry_map[lay]].to(self.device)  # [E, n_entries, width]
        self.entry_counts = counts[entry_map[lay]].to(self.device)  # [E, n_entries]
        self._entry_rates = rates[entry_map[lay]]  # [E, n_entries] vehicles/s, float64 on CPU
        # how far down its entry lane a new vehicle may appear: spawn_ahead, but with room to
        # stop before the lane's end from the spawn speed plus two spawn gaps (10.25 m at the
        # default 5 m/s); none on short entries, which spawn through the route map
        stop_room = float(self.spawn_speed.max() ** 2 / (2 * SPAWN_BRAKE)) + 2 * SPAWN_GAP
        room = (torch.tensor(lane_len, **f)[entry_map[lay].to(self.device)]
                - float(self.length.max()) - SPAWN_OFFSET - stop_room)
        room = room.clamp(0.0, float(config.spawn_ahead))
        self._ahead_room = None if self._short_entries or not bool((room > 0).any()) else room
        self.set_demand_scale(1.0)
        z = dict(device=self.device)
        self.active = torch.zeros(E, N, dtype=torch.bool, **z)
        self.ending = torch.zeros(E, N, dtype=torch.bool, **z)
        self.route = torch.zeros(E, N, dtype=torch.long, **z)
        self.s = torch.zeros(E, N, **f)
        self.v = torch.zeros(E, N, **f)
        self.accel = torch.zeros(E, N, **f)
        self.age = torch.zeros(E, N, dtype=torch.long, **z)
        self.steps = torch.zeros(E, dtype=torch.long, **z)
        # (env, slot, other slot) of the overlaps found in the last step, both ways round
        self.crash_pairs = self._no_crash_pairs = torch.zeros(0, 3, dtype=torch.long, **z)
        self.target_speed = self.cruise.expand(E, N).clone()
        # arrivals waiting off the map: per entry a ring of arrival steps, its head and length
        self.queue = torch.zeros(E, n_entries, WAITING_PER_ENTRY, **f)
        self.queue_head = torch.zeros(E, n_entries, dtype=torch.long, **z)
        self.waiting = torch.zeros(E, n_entries, dtype=torch.long, **z)
        self.arrivals = torch.zeros(E, n_entries, dtype=torch.long, **z)  # counted per entry
        self.lost = torch.zeros(E, n_entries, dtype=torch.long, **z)  # no room to wait
        self.interaction: Interaction = self._interact()

    def _layouts(self, net: Network, layout_of_env: Tensor | Sequence[int] | None) -> Tensor:
        """``[E]`` index of each environment's layout in a union (:func:`~microtraffic.sim.
        network.union`); all 0 for a single layout. Default: layout ``e % num_parts``."""
        L = net.num_parts
        if layout_of_env is None:
            return torch.arange(self.E, device=self.device) % L
        idx = torch.as_tensor(layout_of_env).to(self.device)
        if idx.shape != (self.E,) or idx.is_floating_point() or idx.dtype == torch.bool:
            raise ValueError(f"layout_of_env must hold one integer per environment ({self.E}), "
                             f"got {tuple(idx.shape)} of {idx.dtype}")
        if bool(((idx < 0) | (idx >= L)).any()):
            raise ValueError(f"layout_of_env must lie in [0, {L}) (the layouts of this "
                             f"network), got {idx.tolist()}")
        return idx.long()

    # ------------------------------------------------------------------ helpers
    def _rand(self, *shape: int) -> Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def alive(self) -> Tensor:
        """Vehicles that stay in the world after this step (not ending)."""
        return self.active & ~self.ending

    def _interact(self) -> Interaction:
        return interact(self.net, self.route, self.s, self.v, self.length, self.alive(),
                        arrival_speed=self._expected_speed(), conflicts=self._conflicts,
                        pair_offset=self._pair_offset, junctions=self._junctions,
                        size_of=self.size_of)

    def _route_point(self, s: Tensor) -> Tensor:
        """Points ``[..., E, N, 2]`` at arc positions ``s`` ``[..., E, N]`` of every slot's
        route (linear between the samples; the tables run on straight past a route's end)."""
        net = self.net
        sc = s.clamp_min(0.0) * (1.0 / net.ds)
        i0 = sc.floor().long().clamp(0, net.num_samples - 2)
        frac = (sc - i0).clamp(0.0, 1.0)[..., None]
        base = self.route * net.num_samples + i0
        pts = net.points.reshape(-1, 2)
        return torch.lerp(pts[base], pts[base + 1], frac)

    def _expected_speed(self) -> Tensor:
        """The speed others expect each vehicle to reach on its way to a conflict: its own,
        or, when slower, ``ARRIVAL_SPEED`` (it may pull away), not above its target."""
        return torch.maximum(self.v, self.target_speed.clamp_max(ARRIVAL_SPEED))

    def pose(self, s: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Centre ``[E, N, 2]`` and heading ``[E, N]`` of every slot's body.

        The body follows its path: front bumper at ``s`` and rear bumper at ``s - length`` on
        the route, heading along the chord between them, centre at the chord's midpoint. On a
        curve a long vehicle thus cuts the inside as a real one does, instead of swinging its
        ends ``L^2 / (8 r)`` out over the neighbouring lane as a body tangent at its centre.
        """
        s = self.s if s is None else s
        # both bumpers in one pass through the route tables (half the ops of two)
        front, rear = self._route_point(torch.stack([s, s - self.length])).unbind(0)
        chord = front - rear
        heading = torch.atan2(chord[..., 1], chord[..., 0])
        return 0.5 * (front + rear), heading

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
        self.waiting = self.waiting.masked_fill(envs[:, None], 0)
        self.arrivals = self.arrivals.masked_fill(envs[:, None], 0)
        self.lost = self.lost.masked_fill(envs[:, None], 0)
        ahead = self._spawn_ahead()
        request = envs[:, None] & self._own_entries & ~self._entry_blocked(ahead)
        spawned = self._place(request, eligible=~self.active & m, ahead=ahead)
        self.interaction = self._interact()
        return spawned

    def _spawn_ahead(self) -> Tensor | None:
        """``[E, n_entries]`` metres past its entry's start where the next vehicle would
        appear (``spawn_ahead``); None at the start. Drawn only when asked for, so seeded runs
        without it keep their random stream."""
        if self._ahead_room is None:
            return None
        return self._rand(self.E, self.n_entries) * self._ahead_room

    def _entry_blocked(self, ahead: Tensor | None = None) -> Tensor:
        """``[E, n_entries]``: an alive vehicle's rear is within ``spawn_clear`` of the entry's
        start (or of the spawn point ``ahead`` metres down it), so nobody can appear there."""
        E, ne = self.E, self.n_entries
        alive = self.active & ~self.ending
        if self._short_entries:
            # other routes may join within spawn_clear: look through the route map
            rep = self.entry_routes[:, :, 0]  # [E, ne]
            net, S = self.net, self.net.num_samples
            blocked = torch.zeros(E, ne, dtype=torch.bool, device=self.device)
            for pos in (self.s, self.s - self.length):
                idx = (pos / net.ds).round().long().clamp(0, S - 1)  # [E, N]
                flat = (rep[:, :, None] * net.num_routes + self.route[:, None, :]) * S
                on = torch.take(net.smap, flat + idx[:, None, :])  # [E, ne, N]
                blocked |= ((on < self.spawn_clear) & alive[:, None, :]).any(-1)
            return blocked
        # an entry lane has no predecessor: only vehicles that started there are on it
        entry = self.net.entry[self.route]  # [E, N]
        # how far from the entry's start a rear blocks it: a number, or [E, 1, ne] with ahead
        reach = self.spawn_clear if ahead is None else self.spawn_clear + ahead[:, None, :]
        near = alive[:, :, None] & ((self.s - self.length)[:, :, None] < reach)
        return (near & (entry[:, :, None] == self.entry_of[:, None, :])).any(1)

    def set_demand_scale(self, scale: float) -> None:
        """Arrive at ``scale`` times every entry's rate from the next step on (1: the demand
        the world was built with). Vehicles on the map and waiting lines are untouched, so a
        curriculum may move demand while the world runs."""
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale >= 0:
            raise ValueError(f"demand scale must be a number >= 0, got {scale!r}")
        self.demand_scale = float(scale)
        p_arrival = -torch.expm1(-self._entry_rates * self.demand_scale * self.dt)
        p_arrival = p_arrival.float().to(self.device)
        self._p_arrival = torch.where(self._own_entries, p_arrival, 0.0)

    def _arrive_and_admit(self, eligible: Tensor) -> Tensor:
        """New arrivals (Poisson per entry) join their entry's waiting line off the map; the
        earliest waiting arrivals of the world claim its free slots, and a claim turns into a
        vehicle as soon as its entry is clear (at most one per entry and step). A claim holds
        while its entry is blocked: when slots are scarce, an entry whose queue reaches back to
        its start keeps its turn instead of handing every freed slot to the others (which
        starved minor roads); with slots to spare, entries do not wait for each other."""
        E, ne, W = self.E, self.n_entries, WAITING_PER_ENTRY
        new = self._rand(E, ne) < self._p_arrival
        fits = new & (self.waiting < W)
        tail = ((self.queue_head + self.waiting) % W)[..., None]  # [E, ne, 1]
        now = self.steps.to(self.queue.dtype)[:, None].expand(E, ne)
        kept = self.queue.gather(2, tail)[..., 0]
        self.queue = self.queue.scatter(2, tail, torch.where(fits, now, kept)[..., None])
        self.waiting = self.waiting + fits.long()
        self.arrivals = self.arrivals + new.long()
        self.lost = self.lost + (new & ~fits).long()
        # the earliest heads (ties in a random order) claim the free slots
        waits = self.waiting > 0
        head_time = self.queue.gather(2, self.queue_head[..., None])[..., 0]
        head_time = torch.where(waits, head_time, torch.inf)
        rank = (head_time + 0.5 * self._rand(E, ne)).argsort(1).argsort(1)
        claim = (rank < eligible.sum(1, keepdim=True)) & waits
        ahead = self._spawn_ahead()
        admit = claim & ~self._entry_blocked(ahead)
        self.queue_head = torch.where(admit, (self.queue_head + 1) % W, self.queue_head)
        self.waiting = self.waiting - admit.long()
        return self._place(admit, eligible, ahead)

    def _place(self, request: Tensor, eligible: Tensor, ahead: Tensor | None = None) -> Tensor:
        """One new vehicle at each requested entry ``[E, n_entries]`` (clear entries only), in
        a random eligible slot, on a uniformly random route from that entry, ``ahead`` metres
        down it (default: at its start)."""
        E, N, ne = self.E, self.N, self.n_entries
        # drawn before the early return: the random stream is the same whether or not
        # anything is placed, so seeded runs do not depend on this shortcut
        shuffle, draw = self._rand(E, N), self._rand(E, ne)
        if not bool(request.any()):  # most steps of a few lanes: nothing to place
            return torch.zeros(E, N, dtype=torch.bool, device=self.device)
        # give the r-th request of an env the r-th eligible slot in a random order
        score = shuffle + (~eligible).float() * 2.0
        order = score.argsort(dim=1)
        n_free = eligible.sum(1, keepdim=True)
        rank = request.long().cumsum(1) - 1
        ok = request & (rank < n_free)
        slot = torch.gather(order, 1, rank.clamp(0, N - 1))  # [E, ne]
        pick = (draw * self.entry_counts).long()
        pick = pick.clamp_max(self.entry_routes.shape[-1] - 1)
        routes = self.entry_routes.gather(2, pick[..., None])[..., 0]  # [E, ne]
        slot = torch.where(ok, slot, N)  # failed requests write into a spare column
        spawned = torch.zeros(E, N + 1, dtype=torch.bool, device=self.device)
        spawned.scatter_(1, slot, ok)
        spawned = spawned[:, :N]
        route_new = torch.zeros(E, N + 1, dtype=torch.long, device=self.device)
        route_new.scatter_(1, slot, routes)
        self.route = torch.where(spawned, route_new[:, :N], self.route)
        self.active = self.active | spawned
        start = self.length.expand(E, N) + SPAWN_OFFSET
        if ahead is not None:
            ahead_new = torch.zeros(E, N + 1, device=self.device)
            ahead_new.scatter_(1, slot, ahead)
            start = start + ahead_new[:, :N]
        self.s = torch.where(spawned, start, self.s)
        self.v = torch.where(spawned, self.spawn_speed.expand(E, N), self.v)
        self.accel = self.accel.masked_fill(spawned, 0.0)
        self.age = self.age.masked_fill(spawned, 0)
        self.target_speed = torch.where(spawned, self.cruise.expand(E, N), self.target_speed)
        return spawned

    # ------------------------------------------------------------------ step
    def step(self, accel: Tensor) -> StepOutput:
        """Advance every environment by ``dt`` with the requested accelerations ``[E, N]``."""
        dt = self.dt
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

        crashed, rear_ended = self._crashes(acted)
        arrived = acted & (self.s >= self.net.length[self.route]) & ~crashed
        timed_out = acted & (self.age >= self.max_vehicle_steps) & ~crashed & ~arrived
        self.ending = crashed | arrived | timed_out

        travel = torch.where(self.ending, self.age.float() * dt, torch.full_like(self.s, math.nan))
        eligible = ~self.active & ~freed
        spawned = self._arrive_and_admit(eligible)
        # one relation pass per step; new vehicles are already there (they never moved)
        inter = self.interaction = self._interact()
        danger, violation, standing, entry_gap = self._events(inter, acted, s_prev)
        return StepOutput(
            acted=acted,
            is_init=spawned,
            arrived=arrived,
            crashed=crashed,
            timed_out=timed_out,
            danger=danger,
            yield_violation=violation,
            standing=standing,
            travel_time=travel,
            entry_gap=entry_gap,
            rear_ended=rear_ended,
        )

    def _crashes(self, acted: Tensor) -> tuple[Tensor, Tensor]:
        """Vehicles whose footprint overlaps another one, and those of them that were only
        run into from behind (see :meth:`_rear_ended`); the exact separating-axis test runs
        only on the pairs whose bounding circles touch. The overlapping pairs are kept in
        ``crash_pairs`` (what :mod:`microtraffic.eval.crashes` classifies)."""
        xy, heading = self.pose()
        d2 = (xy[:, :, None, :] - xy[:, None, :, :]).square().sum(-1)  # [E, N, N]
        cand = (d2 < self._crash_reach) & (acted[:, :, None] & acted[:, None, :]
                                           & _other_slot(self.N, self.device))
        crashed = torch.zeros_like(acted)
        e, i, j = cand.nonzero(as_tuple=True)
        self.crash_pairs = self._no_crash_pairs
        if len(e) == 0:
            return crashed, torch.zeros_like(acted)  # two tensors: neither aliases the other
        pair_xy = torch.stack([xy[e, i], xy[e, j]], 1)[None]  # [1, M, 2, 2]
        pair_h = torch.stack([heading[e, i], heading[e, j]], 1)[None]
        hl = torch.stack([self.length[i], self.length[j]], 1)[None] / 2
        hw = torch.stack([self.width[i], self.width[j]], 1)[None] / 2
        hit = rectangles_overlap(pair_xy[0], pair_h[0], hl[0], hw[0])[:, 0, 1]
        crashed[e[hit], i[hit]] = True
        self.crash_pairs = torch.stack([e[hit], i[hit], j[hit]], 1)
        return crashed, self._rear_ended(crashed, e[hit], i[hit], j[hit])

    def _rear_ended(self, crashed: Tensor, e: Tensor, i: Tensor, j: Tensor) -> Tensor:
        """The crashed vehicles that did nothing the crash should teach them: in every pair
        ``(e, i, j)`` they are in, ``i`` was ``j``'s leader at the step's start (not the other
        way round) and was outside a junction then (in a queue, on the ring or an exit). A car
        that nosed into the ring and was hit there was inside its junction: it keeps the blame.
        The relations are those the step started from, as :mod:`microtraffic.eval.crashes`
        classifies a rear-end."""
        it = self.interaction  # not yet recomputed: the relations before the move
        struck = ((it.leader[e, j] == i) & (it.leader[e, i] != j) & ~it.in_junction[e, i])
        at_fault = torch.zeros_like(crashed)
        at_fault[e[~struck], i[~struck]] = True
        return crashed & ~at_fault

    def _events(self, it: Interaction, acted: Tensor, s_prev: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return step_events(it, self.s, s_prev, self.v, acted, self.danger_time,
                           self.violation_brake)


def step_events(it: Interaction, s: Tensor, s_prev: Tensor, v: Tensor, acted: Tensor,
                danger_time: float, violation_brake: float
                ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``danger``, ``yield_violation`` and ``standing`` ``[E, N]`` of a step that moved the
    vehicles from ``s_prev`` to ``s`` (speeds ``v``, relations ``it`` at the step's start), and
    the accepted gap (s) of the vehicles that crossed a give-way line in it (NaN for the
    others). Public so that other simulators' envs (the SUMO plugin) report the same events."""
    # crossing a give-way stop line in this step
    c_in = it.d_stop + s[:, :, None, None]  # stop line position on the own route
    crossed = it.yields & (s_prev[:, :, None, None] <= c_in) & (s[:, :, None, None] > c_in)
    coming = crossed & it.other_coming
    t_other = torch.where(coming, it.other_time, torch.inf)
    gap = t_other.amin((-1, -2))
    seen = crossed.any((-1, -2)) & ~torch.isinf(gap)  # crossed with a priority vehicle coming
    entry_gap = torch.where(seen, gap, math.nan)
    danger = (gap < danger_time) & acted
    # forcing a priority vehicle to brake hard
    vj = v[:, None, :, None]
    need = vj * vj / (2 * it.other_d_stop.clamp_min(MIN_STOP_DISTANCE))
    violating = it.yields & it.ego_occ & it.other_before & (need > violation_brake)
    violation = violating.any((-1, -2)) & acted
    # standing still although nothing is in the way
    near_stop = it.ego_before & (it.d_stop < STANDING_LOOKAHEAD)
    blocked = near_stop & (it.other_occ | (it.yields & it.other_coming
                                           & (it.other_time < STANDING_CLEAR_TIME)))
    clear = ~blocked.any((-1, -2)) & (it.leader_gap > STANDING_CLEAR_GAP)
    standing = acted & (v < STANDING_SPEED) & clear
    return danger, violation, standing, entry_gap
