"""Road network: a small builder (lanes, connections, priorities) compiled into route tables.

A layout is described at lane level -- centreline polylines joined by connections -- and
compiled into what the batched step needs:

* routes: every simple lane sequence from an entry lane (no predecessor) to an exit lane (no
  successor), resampled every ``ds`` metres into ``points[R, S, 2]`` and ``heading[R, S]``;
* a route-to-route position map ``smap[a, b, k]``: the arc position on route ``a`` of sample
  ``k`` of route ``b`` when the two centrelines coincide there (shared lanes, the first metres
  of a diverge, the last metres of a merge), NaN elsewhere; this is how followers find leaders
  on other routes without any geometry at step time;
* conflicts ``[R, R, K]`` between route pairs where lanes merge or cross, each with the point
  on both routes, the zone limits on both routes and who yields. Zone limits come from the
  geometry: the stop line is the last position before the point where the centrelines are at
  least ``clearance`` metres apart.

Priorities: at a merge the predecessor lane with the higher ``priority`` has the right of way;
at a crossing, the crossing lane with the higher ``priority``. Ties go to the lane added first.
``RoadNetwork.give_way(lane, to=other)`` overrides either rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from microtraffic.sim.geometry import (
    _as_points,
    cumulative_length,
    resample,
    segment_intersections,
)

CROSS, MERGE, DIVERGE = 0, 1, 2


@dataclass
class Lane:
    """One lane centreline; ``arm`` tags the approach it belongs to (entries and exits)."""

    name: str
    points: Tensor
    priority: int = 0
    arm: int | None = None
    length: float = 0.0


@dataclass
class _LaneConflict:
    lane_a: str
    s_a: float
    lane_b: str
    s_b: float
    a_yields: bool


class RoadNetwork:
    """Builder of a road layout; call :meth:`compile` to get the tables the simulator uses.

    >>> net = RoadNetwork()
    >>> net.add_lane("in", line((-50, 0), (0, 0)), arm=0)  # doctest: +SKIP
    >>> net.add_lane("out", line((0, 0), (50, 0)), arm=1)  # doctest: +SKIP
    >>> net.connect("in", "out")  # doctest: +SKIP
    """

    def __init__(self, lane_width: float = 3.5) -> None:
        if not lane_width > 0:
            raise ValueError(f"lane_width must be > 0, got {lane_width!r}")
        self.lane_width = float(lane_width)
        self.lanes: dict[str, Lane] = {}
        self.successors: dict[str, list[str]] = {}
        self.predecessors: dict[str, list[str]] = {}
        self._give_way: set[tuple[str, str]] = set()
        self._manual: list[_LaneConflict] = []

    def add_lane(
        self,
        name: str,
        points: Tensor | Sequence[Sequence[float]],
        *,
        priority: int = 0,
        arm: int | None = None,
    ) -> str:
        """Add a lane centreline (points in metres, in driving direction)."""
        if name in self.lanes:
            raise ValueError(f"lane {name!r} already exists")
        pts = _as_points(points)
        length = float(cumulative_length(pts)[-1])
        if length <= 0:
            raise ValueError(f"lane {name!r} has zero length")
        self.lanes[name] = Lane(name, pts, int(priority), arm, length)
        self.successors[name] = []
        self.predecessors[name] = []
        return name

    def _lane(self, name: str) -> Lane:
        if name not in self.lanes:
            raise KeyError(f"unknown lane {name!r}; lanes: {sorted(self.lanes)}")
        return self.lanes[name]

    def connect(self, src: str, dst: str) -> None:
        """Let traffic flow from the end of ``src`` into the start of ``dst``."""
        a, b = self._lane(src), self._lane(dst)
        gap = float(torch.linalg.norm(a.points[-1] - b.points[0]))
        if gap > 0.5:
            raise ValueError(
                f"cannot connect {src!r} to {dst!r}: end and start are {gap:.2f} m apart "
                "(expected <= 0.5 m)"
            )
        if dst not in self.successors[src]:
            self.successors[src].append(dst)
            self.predecessors[dst].append(src)

    def give_way(self, lane: str, to: str) -> None:
        """Traffic on ``lane`` yields to traffic on ``to`` wherever the two merge or cross."""
        self._lane(lane), self._lane(to)
        self._give_way.add((lane, to))
        self._give_way.discard((to, lane))

    def add_conflict(self, lane_a: str, s_a: float, lane_b: str, s_b: float, *, yielder: str):
        """Declare a conflict point by hand (arc positions on both lanes); ``yielder`` gives way."""
        self._lane(lane_a), self._lane(lane_b)
        if yielder not in (lane_a, lane_b):
            raise ValueError(f"yielder must be {lane_a!r} or {lane_b!r}, got {yielder!r}")
        conflict = _LaneConflict(lane_a, float(s_a), lane_b, float(s_b), yielder == lane_a)
        self._manual.append(conflict)

    def _yields(self, a: str, b: str) -> bool:
        """Whether lane ``a`` gives way to lane ``b``."""
        if (a, b) in self._give_way:
            return True
        if (b, a) in self._give_way:
            return False
        pa, pb = self.lanes[a].priority, self.lanes[b].priority
        if pa != pb:
            return pa < pb
        order = list(self.lanes)
        return order.index(a) > order.index(b)

    def compile(
        self,
        *,
        ds: float = 0.5,
        clearance: float = 2.5,
        route_filter: Callable[[list[Lane]], bool] | None = None,
        max_routes: int = 256,
    ) -> Network:
        """Build the route, map and conflict tables (on CPU; move with :meth:`Network.to`)."""
        return _compile(self, ds, clearance, route_filter, max_routes)


@dataclass
class Network:
    """Compiled tables of a layout (see the module docstring). ``R`` routes, ``S`` samples."""

    ds: float
    lane_width: float
    lanes: list[Lane]
    route_lanes: list[list[str]]
    points: Tensor  # [R, S, 2] float32
    heading: Tensor  # [R, S]
    length: Tensor  # [R]
    entry: Tensor  # [R] long, index of the entry lane among entry_lanes
    exit: Tensor  # [R] long
    entry_lanes: list[str]
    exit_lanes: list[str]
    smap: Tensor  # [R, R, S]
    c_valid: Tensor  # [R, R, K] bool
    c_point: Tensor  # [R, R, K] arc position of the conflict point on the first route
    c_in: Tensor  # [R, R, K] stop line (front position) on the first route
    c_out: Tensor  # [R, R, K] rear must pass this to leave the zone (crossings)
    c_merge: Tensor  # [R, R, K] bool
    c_yield: Tensor  # [R, R, K] bool, the first route gives way
    lane_capacity_m: float = 0.0
    extras: dict = field(default_factory=dict)

    @property
    def num_routes(self) -> int:
        return self.points.shape[0]

    @property
    def num_samples(self) -> int:
        return self.points.shape[1]

    def to(self, device: torch.device | str) -> Network:
        """A copy with every tensor on ``device``."""
        kw = {}
        for name, value in vars(self).items():
            kw[name] = value.to(device) if isinstance(value, Tensor) else value
        kw["extras"] = {}
        return Network(**kw)

    def conflict_pack(self) -> tuple[Tensor, Tensor]:
        """Conflict tables packed as ``[3, R * R, K]`` floats (stop line, point, zone exit) and
        bools (valid, yields, merge), so the step gathers each with one ``index_select``."""
        pack = self.extras.get("conflict_pack")
        if pack is None or pack[0].device != self.c_in.device:
            R, K = self.num_routes, self.c_valid.shape[-1]
            f = torch.stack([self.c_in, self.c_point, self.c_out]).reshape(3, R * R, K)
            b = torch.stack([self.c_valid, self.c_yield, self.c_merge]).reshape(3, R * R, K)
            pack = (f.contiguous(), b.contiguous())
            self.extras["conflict_pack"] = pack
        return pack

    def route_conflicts(self) -> tuple[Tensor, Tensor]:
        """Per route, the sorted arc positions of its conflict points ``[R, M]`` (padded with
        inf) and whether the route gives way there ``[R, M]``."""
        cached = self.extras.get("route_conflicts")
        if cached is not None and cached[0].device == self.c_in.device:
            return cached
        R = self.num_routes
        rows: list[list[tuple[float, bool]]] = []
        for a in range(R):
            pts: dict[float, bool] = {}
            for b, k in self.c_valid[a].nonzero().tolist():
                key = round(float(self.c_point[a, b, k]), 2)
                pts[key] = pts.get(key, False) or bool(self.c_yield[a, b, k])
            rows.append(sorted(pts.items()))
        M = max([len(r) for r in rows], default=0) or 1
        pos = torch.full((R, M), math.inf)
        yl = torch.zeros(R, M, dtype=torch.bool)
        for a, r in enumerate(rows):
            for m, (p, y) in enumerate(r):
                pos[a, m], yl[a, m] = p, y
        cached = (pos.to(self.c_in.device), yl.to(self.c_in.device))
        self.extras["route_conflicts"] = cached
        return cached

    def yield_lines(self) -> list[tuple[int, float]]:
        """``(route, arc position)`` of the first give-way line of every route that has one
        (the junction entrance; lines inside a junction are not drawn)."""
        out = []
        yl = self.c_valid & self.c_yield
        for a in range(self.num_routes):
            if bool(yl[a].any()):
                out.append((a, float(self.c_in[a][yl[a]].min())))
        return out


def _routes(net: RoadNetwork, max_routes: int) -> list[list[str]]:
    entries = [n for n in net.lanes if not net.predecessors[n]]
    routes: list[list[str]] = []

    def walk(path: list[str]) -> None:
        if len(routes) > max_routes:
            raise ValueError(f"layout has more than max_routes={max_routes} routes")
        succ = net.successors[path[-1]]
        if not succ:
            routes.append(list(path))
            return
        for nxt in succ:
            if nxt not in path:
                walk(path + [nxt])

    for e in entries:
        walk([e])
    return routes


def _min_dist(points: Tensor, other: Tensor) -> Tensor:
    """Distance from each of ``points [P, 2]`` to the nearest of ``other [Q, 2]``."""
    if other.shape[0] == 0:
        return points.new_full((points.shape[0],), math.inf)
    return torch.cdist(points, other).min(-1).values


def _compile(
    net: RoadNetwork,
    ds: float,
    clearance: float,
    route_filter: Callable[[list[Lane]], bool] | None,
    max_routes: int,
) -> Network:
    if not net.lanes:
        raise ValueError("the network has no lanes")
    if not ds > 0:
        raise ValueError(f"ds must be > 0, got {ds!r}")
    routes = _routes(net, max_routes)
    if route_filter is not None:
        routes = [r for r in routes if route_filter([net.lanes[n] for n in r])]
    routes = [r for r in routes if len(r) >= 1]
    if not routes:
        raise ValueError("the network has no route from an entry lane to an exit lane")
    entry_lanes = sorted({r[0] for r in routes}, key=list(net.lanes).index)
    exit_lanes = sorted({r[-1] for r in routes}, key=list(net.lanes).index)

    # --- route polylines, lane offsets, resampled tables (float64 while compiling)
    offsets: list[dict[str, float]] = []
    polys: list[Tensor] = []
    for r in routes:
        pts = [net.lanes[r[0]].points]
        off = {r[0]: 0.0}
        acc = net.lanes[r[0]].length
        for name in r[1:]:
            off[name] = acc
            lane = net.lanes[name]
            pts.append(lane.points[1:])
            acc += lane.length
        polys.append(torch.cat(pts))
        offsets.append(off)
    samples = [resample(p, ds) for p in polys]
    lengths = torch.tensor([float(cumulative_length(p)[-1]) for p in polys], dtype=torch.float64)
    R = len(routes)
    S = max(len(x) for x in samples) + 2
    points = torch.zeros(R, S, 2, dtype=torch.float64)
    for i, x in enumerate(samples):
        n = len(x)
        points[i, :n] = x
        d = x[-1] - x[-2]
        d = d / torch.linalg.norm(d).clamp_min(1e-9)
        extra = torch.arange(1, S - n + 1, dtype=torch.float64)[:, None] * ds
        points[i, n:] = x[-1] + extra * d
    diff = points[:, 1:] - points[:, :-1]
    heading = torch.atan2(diff[..., 1], diff[..., 0])
    heading = torch.cat([heading, heading[:, -1:]], 1)
    nsamp = torch.tensor([len(x) for x in samples])

    # --- position map between routes: nearest sample within tolerance and aligned heading
    tol = min(2.2, 0.65 * net.lane_width)
    smap = torch.full((R, R, S), math.nan, dtype=torch.float64)
    for a in range(R):
        pa = points[a, : nsamp[a]]
        ha = heading[a, : nsamp[a]]
        for b in range(R):
            pb = points[b, : nsamp[b]]
            if a == b:
                smap[a, b, : nsamp[b]] = torch.arange(int(nsamp[b]), dtype=torch.float64) * ds
                continue
            dist = torch.cdist(pb, pa)
            dmin, k = dist.min(-1)
            aligned = torch.cos(heading[b, : nsamp[b]] - ha[k]) > math.cos(math.radians(40))
            ok = (dmin < tol) & aligned
            smap[a, b, : nsamp[b]] = torch.where(ok, k.double() * ds, math.nan)

    # --- lane-level conflicts: merges from the topology, crossings from the geometry
    lane_conf: list[_LaneConflict] = list(net._manual)
    names = list(net.lanes)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if b in net.successors[a] or a in net.successors[b]:
                continue
            la, lb = net.lanes[a], net.lanes[b]
            hits = []
            for sa, sb in segment_intersections(la.points, lb.points):
                near_a = sa < 0.5 or sa > la.length - 0.5
                near_b = sb < 0.5 or sb > lb.length - 0.5
                if not (near_a and near_b):  # not lanes that only touch at a common lane
                    hits.append((sa, sb))
            adjacent = bool(
                set(net.predecessors[a]) & set(net.predecessors[b])
                or set(net.successors[a]) & set(net.successors[b])
            )
            if not hits and not adjacent:
                # near miss: centrelines that pass closer than the clearance also conflict
                pa, pb = resample(la.points, 0.25), resample(lb.points, 0.25)
                dist = torch.cdist(pa, pb)
                if float(dist.min()) < clearance:
                    ia, ib = divmod(int(dist.argmin()), dist.shape[1])
                    hits.append((ia * 0.25, ib * 0.25))
            for sa, sb in hits:
                lane_conf.append(_LaneConflict(a, sa, b, sb, net._yields(a, b)))

    # route pair conflicts: (a, b) -> list of (s_a, s_b, merge, a_yields)
    pair: dict[tuple[int, int], list[tuple[float, float, int, bool]]] = {}
    for a in range(R):
        for b in range(a + 1, R):
            found: list[tuple[float, float, int, bool]] = []
            ra, rb = routes[a], routes[b]
            # merges: the same lane entered from different predecessors
            for pos in range(1, len(ra)):
                lane = ra[pos]
                if lane not in rb:
                    continue
                qb = rb.index(lane)
                if qb == 0 or ra[pos - 1] in rb[:qb] or rb[qb - 1] in ra[:pos]:
                    continue  # same start, or they were already together before
                ya = net._yields(ra[pos - 1], rb[qb - 1])
                found.append((offsets[a][lane], offsets[b][lane], MERGE, ya))
            # diverges: nobody yields, but the first metres after the split are shared space
            for pos in range(1, len(ra)):
                prev = ra[pos - 1]
                if ra[pos] in rb or prev not in rb:
                    continue
                qb = rb.index(prev)
                if qb + 1 < len(rb):
                    lb = rb[qb + 1]
                    found.append((offsets[a][ra[pos]], offsets[b][lb], DIVERGE, False))
            for c in lane_conf:
                for la, sa, lb, sb, ya in (
                    (c.lane_a, c.s_a, c.lane_b, c.s_b, c.a_yields),
                    (c.lane_b, c.s_b, c.lane_a, c.s_a, not c.a_yields),
                ):
                    if la in ra and lb in rb and not (la in rb or lb in ra):
                        found.append((offsets[a][la] + sa, offsets[b][lb] + sb, CROSS, ya))
            if found:
                found.sort()
                pair[(a, b)] = found
                pair[(b, a)] = [
                    (sb, sa, m, (not ya) if m != DIVERGE else False) for sa, sb, m, ya in found
                ]
    window = 30.0
    min_diverge_zone = 5.0
    zones: dict[tuple[int, int], list[tuple[float, float, float, bool, bool, float]]] = {}
    for (a, b), items in pair.items():
        out = []
        for sa, sb, kind, ya in items:
            sa_pts = points[a, : nsamp[a]]
            sb_pts = points[b, : nsamp[b]]
            s_grid_a = torch.arange(int(nsamp[a]), dtype=torch.float64) * ds
            s_grid_b = torch.arange(int(nsamp[b]), dtype=torch.float64) * ds
            if kind == MERGE:
                lo_b, hi_b = sb - window, sb
            elif kind == DIVERGE:
                lo_b, hi_b = sb + ds, sb + window
            else:
                lo_b, hi_b = sb - window, sb + window
            other = sb_pts[(s_grid_b >= lo_b) & (s_grid_b <= hi_b)]
            d = _min_dist(sa_pts, other)
            if kind == DIVERGE:
                s_in = sa
            else:
                before = (s_grid_a <= sa) & (d >= clearance)
                idx_in = before.nonzero()
                s_in = float(s_grid_a[idx_in[-1, 0]]) if len(idx_in) else 0.0
                s_in = min(s_in, sa)
            if kind == MERGE:
                s_out = sa
            else:
                after = (s_grid_a >= sa) & (d >= clearance)
                idx_out = after.nonzero()
                s_out = float(s_grid_a[idx_out[0, 0]]) if len(idx_out) else float(lengths[a])
            # a diverge that separates within about a car length is covered by the leader map
            # (the rear of the vehicle ahead stays on the own route); only slow splits, such
            # as turning lanes leaving a junction entry, need a shared-space zone
            span = s_out - s_in if kind == DIVERGE else math.inf
            out.append((sa, s_in, s_out, kind == MERGE, ya, span))
        zones[(a, b)] = out
    for (a, b), items in list(zones.items()):
        if a < b:
            mirror = zones[(b, a)]
            keep = [max(x[5], y[5]) > min_diverge_zone for x, y in zip(items, mirror)]
            zones[(a, b)] = [x for x, k in zip(items, keep) if k]
            zones[(b, a)] = [y for y, k in zip(mirror, keep) if k]
    K = max([len(v) for v in zones.values()], default=0) or 1
    shape = (R, R, K)
    c_valid = torch.zeros(shape, dtype=torch.bool)
    c_point = torch.zeros(shape, dtype=torch.float64)
    c_in = torch.zeros(shape, dtype=torch.float64)
    c_out = torch.zeros(shape, dtype=torch.float64)
    c_merge = torch.zeros(shape, dtype=torch.bool)
    c_yield = torch.zeros(shape, dtype=torch.bool)
    for (a, b), items in zones.items():
        for k, (sa, s_in, s_out, merge, ya, _) in enumerate(items):
            c_valid[a, b, k] = True
            c_point[a, b, k] = sa
            c_in[a, b, k] = s_in
            c_out[a, b, k] = s_out
            c_merge[a, b, k] = merge
            c_yield[a, b, k] = ya
    capacity = sum(lane.length for lane in net.lanes.values())
    f32 = torch.float32
    return Network(
        ds=float(ds),
        lane_width=net.lane_width,
        lanes=list(net.lanes.values()),
        route_lanes=routes,
        points=points.to(f32),
        heading=heading.to(f32),
        length=lengths.to(f32),
        entry=torch.tensor([entry_lanes.index(r[0]) for r in routes]),
        exit=torch.tensor([exit_lanes.index(r[-1]) for r in routes]),
        entry_lanes=entry_lanes,
        exit_lanes=exit_lanes,
        smap=smap.to(f32),
        c_valid=c_valid,
        c_point=c_point.to(f32),
        c_in=c_in.to(f32),
        c_out=c_out.to(f32),
        c_merge=c_merge,
        c_yield=c_yield,
        lane_capacity_m=capacity,
    )
