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

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

from microtraffic.sim.geometry import (
    _as_points,
    cumulative_length,
    rectangles_overlap_paired,
    resample,
    segment_intersections,
)

CROSS, MERGE, DIVERGE = 0, 1, 2


@dataclass
class Lane:
    """One lane centreline; ``arm`` tags the approach it belongs to (entries and exits);
    ``demand`` is an entry lane's design arrival rate (vehicles/hour), used when the world
    sets none."""

    name: str
    points: Tensor
    priority: int = 0
    arm: int | None = None
    length: float = 0.0
    demand: float | None = None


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
        demand: float | None = None,
    ) -> str:
        """Add a lane centreline (points in metres, in driving direction). ``demand`` is the
        design arrival rate (vehicles/hour) of an entry lane: the layout's default demand."""
        if name in self.lanes:
            raise ValueError(f"lane {name!r} already exists")
        pts = _as_points(points)
        length = float(cumulative_length(pts)[-1])
        if length <= 0:
            raise ValueError(f"lane {name!r} has zero length")
        if demand is not None and not float(demand) >= 0:
            raise ValueError(f"lane {name!r}: demand must be >= 0 (vehicles/hour), got "
                             f"{demand!r}")
        demand = None if demand is None else float(demand)
        self.lanes[name] = Lane(name, pts, int(priority), arm, length, demand)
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
    c_kind: Tensor | None = None  # [R, R, K] int8: CROSS, MERGE or DIVERGE
    lane_yield: Tensor | None = None  # [lanes, lanes] bool: lane a gives way to lane b
    # a union of layouts (see ``union``): the layouts, and the one each route and entry is in
    parts: list[Network] | None = None
    route_part: Tensor | None = None  # [R] long
    entry_part: Tensor | None = None  # [entries] long

    @property
    def entry_demand(self) -> tuple[float | None, ...]:
        """Design arrival rate of each entry lane (vehicles/hour; None: not set)."""
        by_name = {lane.name: lane for lane in self.lanes}
        return tuple(by_name[name].demand for name in self.entry_lanes)

    @property
    def num_parts(self) -> int:
        """How many layouts this table holds (1 unless built by :func:`union`)."""
        return 1 if self.parts is None else len(self.parts)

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
        if self.parts is not None:
            kw["parts"] = [p.to(device) for p in self.parts]
        return Network(**kw)

    def conflict_tables(self, lengths: Sequence[float]) -> ConflictTables:
        """The compiled zones as :class:`ConflictTables` for vehicles of the given lengths
        (not grown for their footprints: :func:`vehicle_conflicts` does that)."""
        C = len(lengths)
        L = torch.tensor([float(x) for x in lengths], device=self.c_in.device)
        ego = L[:, None, None, None, None].expand(C, C, *self.c_in.shape)
        exit_ = torch.where(self.c_merge, self.c_point, self.c_out + ego)
        diverge = (self.c_kind == DIVERGE) & self.c_valid
        return ConflictTables(
            *(x.expand(C, C, *x.shape) for x in (self.c_valid, self.c_point, self.c_in)),
            exit_, *(x.expand(C, C, *x.shape) for x in (self.c_merge, self.c_yield, diverge)))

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


# Swept-path conflicts of vehicles of given sizes (see ``vehicle_conflicts``)
FOOTPRINT_MARGIN = 0.3  # m added around every body, lengthwise and sideways, when testing contact
STOP_MARGIN = 1.0  # m between a stop line and first contact: room for a waiting vehicle's creep
CONFLICT_WINDOW = 30.0  # m of the other route around its conflict point that form its swept path


@dataclass
class ConflictTables:
    """Conflict tables per pair of vehicle sizes, ``[C, C, R, R, K]``: size class of the ego
    vehicle, of the other vehicle, their routes, conflicts. As :class:`Network`'s ``c_*``,
    except ``exit``: the front position at which the ego vehicle has left the zone (its rear
    past ``c_out`` at a crossing or diverge, its front past the point at a merge)."""

    valid: Tensor
    point: Tensor
    c_in: Tensor
    exit: Tensor
    merge: Tensor
    yields: Tensor
    diverge: Tensor

    def pack(self) -> tuple[Tensor, Tensor]:
        """``[3, C * C * R * R, K]`` floats (stop line, point, exit) and bools (valid, yields,
        diverge), gathered by the step with one ``index_select`` each."""
        K = self.valid.shape[-1]
        f = torch.stack([self.c_in, self.point, self.exit]).reshape(3, -1, K)
        b = torch.stack([self.valid, self.yields, self.diverge]).reshape(3, -1, K)
        return f.contiguous(), b.contiguous()

    def to(self, device: torch.device | str) -> ConflictTables:
        return ConflictTables(*(getattr(self, f.name).to(device) for f in fields(self)))

    def junctions(self) -> tuple[Tensor, Tensor]:
        """Per ego size and route, the junctions it passes: ``[C, R, M]`` start (its first
        give-way line there, plus ``STOP_MARGIN``: a waiting vehicle may creep that far) and end
        (the last exit of the zones whose lines chain from it), padded with ``(inf, -inf)``.
        A vehicle between the two has entered the junction and is clearing it."""
        C, _, R = self.valid.shape[:3]
        spans: list[list[list[tuple[float, float]]]] = []
        for p in range(C):
            row = []
            for a in range(R):
                gives = self.valid[p, :, a] & self.yields[p, :, a]  # [C, R, K]
                zones = sorted(zip(self.c_in[p, :, a][gives].tolist(),
                                   self.exit[p, :, a][gives].tolist()))
                merged: list[tuple[float, float]] = []
                for lo, hi in zones:
                    if merged and lo <= merged[-1][1]:
                        merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
                    else:
                        merged.append((lo, hi))
                row.append([(lo + STOP_MARGIN, hi) for lo, hi in merged])
            spans.append(row)
        M = max([len(r) for row in spans for r in row], default=0) or 1
        start = torch.full((C, R, M), math.inf)
        end = torch.full((C, R, M), -math.inf)
        for p, row in enumerate(spans):
            for a, r in enumerate(row):
                for m, (lo, hi) in enumerate(r):
                    start[p, a, m], end[p, a, m] = lo, hi
        return start.to(self.c_in.device), end.to(self.c_in.device)


def _along(points: Tensor, ds: float, s: Tensor) -> Tensor:
    """Points ``[P, 2]`` at arc positions ``s`` of one route's table (as the world does)."""
    sc = s.clamp_min(0.0) / ds
    i0 = sc.floor().long().clamp(0, points.shape[0] - 2)
    frac = (sc - i0).clamp(0.0, 1.0)[:, None]
    return torch.lerp(points[i0], points[i0 + 1], frac)


def _footprints(net: Network, length: float) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Per route: front positions every ``ds`` (from ``length`` on, where a vehicle exists) and
    the body's centre and heading there (front and rear on the route, heading along the chord:
    the world's :meth:`~microtraffic.sim.world.World.pose`)."""
    out = []
    pts = net.points.detach().cpu().double()
    for r in range(net.num_routes):
        total = float(net.length[r])
        s = torch.arange(0.0, total + 1e-9, net.ds, dtype=torch.float64)
        s = s[s >= length - 1e-9]
        if len(s) == 0:
            s = torch.tensor([total], dtype=torch.float64)
        front, rear = _along(pts[r], net.ds, s), _along(pts[r], net.ds, s - length)
        chord = front - rear
        out.append((s, 0.5 * (front + rear), torch.atan2(chord[:, 1], chord[:, 0])))
    return out


def _contacts(fa: tuple[Tensor, Tensor, Tensor], size_a: tuple[float, float],
              fb: tuple[Tensor, Tensor, Tensor], size_b: tuple[float, float]) -> Tensor:
    """``[P_a, P_b]``: the body of size ``size_a`` with its front at each position of route a
    touches the body of size ``size_b`` at each position of route b (both grown by
    ``FOOTPRINT_MARGIN``); the exact test runs only where bounding circles meet."""
    (_, ca, ha), (_, cb, hb) = fa, fb
    m = FOOTPRINT_MARGIN
    hla, hwa = size_a[0] / 2 + m, size_a[1] / 2 + m
    hlb, hwb = size_b[0] / 2 + m, size_b[1] / 2 + m
    reach = math.hypot(hla, hwa) + math.hypot(hlb, hwb)
    near = torch.cdist(ca, cb) < reach
    out = torch.zeros_like(near)
    i, j = near.nonzero(as_tuple=True)
    if len(i):
        hit = rectangles_overlap_paired(ca[i], ha[i], hla, hwa, cb[j], hb[j], hlb, hwb)
        out[i[hit], j[hit]] = True
    return out


def _runs(flags: Tensor) -> list[tuple[int, int]]:
    """``(first, last)`` index of every run of True in a bool vector."""
    idx = flags.nonzero()[:, 0].tolist()
    runs: list[tuple[int, int]] = []
    for i in idx:
        if runs and i == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    return runs


def _lane_at(net: Network, route: int, s: float) -> int:
    """Index (in ``net.lanes``) of the lane of ``route`` at arc position ``s``."""
    index = {lane.name: k for k, lane in enumerate(net.lanes)}
    acc = 0.0
    names = net.route_lanes[route]
    for name in names:
        acc += net.lanes[index[name]].length
        if s < acc:
            return index[name]
    return index[names[-1]]


def vehicle_conflicts(net: Network, sizes: Sequence[tuple[float, float]]) -> ConflictTables:
    """The network's conflicts as seen by vehicles of the given ``(length, width)`` sizes.

    The compiled zones come from centrelines and a fixed clearance, which suits cars; a long or
    wide body sweeps more. Here every zone is grown (never shrunk) to where the body, following
    its route (:meth:`World.pose <microtraffic.sim.world.World.pose>`), would touch the other
    vehicle's swept path, less ``STOP_MARGIN`` for the stop line; and routes that share no lane
    but whose swept paths touch get a conflict of their own (e.g. a truck cutting the inside of
    a left turn past a right turner), given way by the lower-priority lane. Cached on ``net``.
    """
    key = ("vehicle_conflicts", tuple((float(a), float(b)) for a, b in sizes))
    if key in net.extras:
        return net.extras[key]
    if net.parts is not None:  # layouts never meet: each one's tables, block by block
        t = _block_tables([vehicle_conflicts(p, sizes) for p in net.parts])
        net.extras[key] = t
        return t
    R, C, ds = net.num_routes, len(sizes), net.ds
    valid, point = net.c_valid.cpu(), net.c_point.cpu().double()
    c_in, c_out = net.c_in.cpu().double(), net.c_out.cpu().double()
    merge, yields = net.c_merge.cpu(), net.c_yield.cpu()
    kind = net.c_kind.cpu() if net.c_kind is not None else torch.where(merge, MERGE, CROSS)
    lane_yield = net.lane_yield
    prints = [_footprints(net, float(length)) for length, _ in sizes]
    lanes = [set(r) for r in net.route_lanes]
    contacts: dict[tuple[int, int, int, int], Tensor] = {}

    def contact_of(p: int, q: int, a: int, b: int) -> Tensor:
        """:func:`_contacts` of sizes p, q on routes a, b, each pair made once (the test is
        symmetric: b's against a's is the transpose)."""
        if (q, p, b, a) in contacts:
            return contacts[(q, p, b, a)].T
        if (p, q, a, b) not in contacts:
            contacts[(p, q, a, b)] = _contacts(prints[p][a], sizes[p], prints[q][b], sizes[q])
        return contacts[(p, q, a, b)]

    # per (ego size, other size, ego route, other route): (point, in, exit, kind, yields)
    items: dict[tuple[int, int, int, int], list[tuple[float, float, float, int, bool]]] = {}
    for p, q in itertools.product(range(C), range(C)):
        for a, b in itertools.product(range(R), range(R)):
            if a == b:
                continue
            fa, fb = prints[p][a], prints[q][b]
            contact = None
            out = items.setdefault((p, q, a, b), [])
            for k in valid[a, b].nonzero()[:, 0].tolist():
                sa, sb, kd = float(point[a, b, k]), float(point[b, a, k]), int(kind[a, b, k])
                lo, hi = {MERGE: (sb - CONFLICT_WINDOW, sb),
                          DIVERGE: (sb + ds, sb + CONFLICT_WINDOW)}.get(
                              kd, (sb - CONFLICT_WINDOW, sb + CONFLICT_WINDOW))
                if contact is None:
                    contact = contact_of(p, q, a, b)
                window = (fb[0] >= lo - 1e-9) & (fb[0] <= hi + 1e-9)
                touch = contact[:, window].any(1)
                s_in, s_out = float(c_in[a, b, k]), float(c_out[a, b, k])
                runs = _runs(touch)
                if runs:
                    sa_i = int(torch.searchsorted(fa[0], torch.tensor(sa, dtype=torch.float64)))
                    first, last = min(runs, key=lambda r: 0 if r[0] <= sa_i <= r[1] + 1
                                      else min(abs(r[0] - sa_i), abs(r[1] - sa_i)))
                    if kd != DIVERGE:
                        before = float(fa[0][first - 1]) if first > 0 else 0.0
                        s_in = max(0.0, min(s_in, before - STOP_MARGIN))
                    if kd != MERGE:
                        after = float(fa[0][last + 1]) if last + 1 < len(fa[0]) else float(
                            net.length[a])
                        s_out = max(s_out, after - sizes[p][0])
                exit_ = sa if kd == MERGE else s_out + sizes[p][0]
                out.append((sa, s_in, exit_, kd, bool(yields[a, b, k])))
    # swept paths of routes that share no lane
    for p, q in itertools.product(range(C), range(C)):
        for a, b in itertools.combinations(range(R), 2):
            if lanes[a] & lanes[b]:
                continue
            fa, fb = prints[p][a], prints[q][b]
            contact = contact_of(p, q, a, b)
            for ra in _runs(contact.any(1)):
                for rb in _runs(contact[ra[0]: ra[1] + 1].any(0)):
                    block = contact[ra[0]: ra[1] + 1, rb[0]: rb[1] + 1]
                    if not bool(block.any()):
                        continue
                    sa0, sa1 = float(fa[0][ra[0]]), float(fa[0][ra[1]])
                    if any(z[1] <= sa1 and sa0 <= z[2]
                           for z in items[(p, q, a, b)][: int(valid[a, b].sum())]):
                        continue  # the compiled conflict covers it (and was grown above)
                    d = torch.cdist(fa[1][ra[0]: ra[1] + 1], fb[1][rb[0]: rb[1] + 1])
                    d = torch.where(block, d, torch.inf)
                    ia, ib = divmod(int(d.argmin()), d.shape[1])
                    pa, pb = float(fa[0][ra[0] + ia]), float(fb[0][rb[0] + ib])
                    la, lb = _lane_at(net, a, pa), _lane_at(net, b, pb)
                    a_yields = bool(lane_yield[la, lb]) if lane_yield is not None else a > b
                    for (e, o, x, y, rx, sx, px, yx) in (
                        (p, q, a, b, ra, fa, pa, a_yields), (q, p, b, a, rb, fb, pb, not a_yields)
                    ):
                        before = float(sx[0][rx[0] - 1]) if rx[0] > 0 else 0.0
                        after = (float(sx[0][rx[1] + 1]) if rx[1] + 1 < len(sx[0])
                                 else float(net.length[x]))
                        items[(e, o, x, y)].append(
                            (px, max(0.0, before - STOP_MARGIN), after, CROSS, yx))
    K = max([len(v) for v in items.values()], default=0) or 1
    shape = (C, C, R, R, K)
    t = ConflictTables(
        valid=torch.zeros(shape, dtype=torch.bool),
        point=torch.zeros(shape, dtype=torch.float32),
        c_in=torch.zeros(shape, dtype=torch.float32),
        exit=torch.zeros(shape, dtype=torch.float32),
        merge=torch.zeros(shape, dtype=torch.bool),
        yields=torch.zeros(shape, dtype=torch.bool),
        diverge=torch.zeros(shape, dtype=torch.bool),
    )
    for (p, q, a, b), rows in items.items():
        for k, (pt, s_in, s_exit, kd, yl) in enumerate(rows):
            t.valid[p, q, a, b, k] = True
            t.point[p, q, a, b, k] = pt
            t.c_in[p, q, a, b, k] = s_in
            t.exit[p, q, a, b, k] = s_exit
            t.merge[p, q, a, b, k] = kd == MERGE
            t.diverge[p, q, a, b, k] = kd == DIVERGE
            t.yields[p, q, a, b, k] = yl
    net.extras[key] = t
    return t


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
    """Compile a layout into tables, step by step (each step is one function below)."""
    if not net.lanes:
        raise ValueError("the network has no lanes")
    if not ds > 0:
        raise ValueError(f"ds must be > 0, got {ds!r}")
    routes, entry_lanes, exit_lanes = _select_routes(net, route_filter, max_routes)
    tables = _route_tables(net, routes, ds)
    smap = _position_map(tables, ds, tol=min(2.2, 0.65 * net.lane_width))
    pairs = _route_pair_conflicts(net, routes, tables.offsets, _lane_conflicts(net, clearance))
    zones = _conflict_zones(pairs, tables, ds, clearance)
    c = _pack_zones(zones, len(routes))
    f32 = torch.float32
    return Network(
        ds=float(ds),
        lane_width=net.lane_width,
        lanes=list(net.lanes.values()),
        route_lanes=routes,
        points=tables.points.to(f32),
        heading=tables.heading.to(f32),
        length=tables.lengths.to(f32),
        entry=torch.tensor([entry_lanes.index(r[0]) for r in routes]),
        exit=torch.tensor([exit_lanes.index(r[-1]) for r in routes]),
        entry_lanes=entry_lanes,
        exit_lanes=exit_lanes,
        smap=smap.to(f32),
        c_valid=c["valid"],
        c_point=c["point"].to(f32),
        c_in=c["in"].to(f32),
        c_out=c["out"].to(f32),
        c_merge=c["merge"],
        c_yield=c["yield"],
        lane_capacity_m=sum(lane.length for lane in net.lanes.values()),
        c_kind=c["kind"],
        lane_yield=torch.tensor([[a != b and net._yields(a, b) for b in net.lanes]
                                 for a in net.lanes], dtype=torch.bool),
    )


def _select_routes(net: RoadNetwork, route_filter: Callable[[list[Lane]], bool] | None,
                   max_routes: int) -> tuple[list[list[str]], list[str], list[str]]:
    """Step 1: every route from an entry lane to an exit lane (filtered), and the entry and
    exit lanes in the order they were added."""
    routes = _routes(net, max_routes)
    if route_filter is not None:
        routes = [r for r in routes if route_filter([net.lanes[n] for n in r])]
    routes = [r for r in routes if len(r) >= 1]
    if not routes:
        raise ValueError("the network has no route from an entry lane to an exit lane")
    order = list(net.lanes).index
    entry_lanes = sorted({r[0] for r in routes}, key=order)
    exit_lanes = sorted({r[-1] for r in routes}, key=order)
    return routes, entry_lanes, exit_lanes


@dataclass
class _RouteTables:
    offsets: list[dict[str, float]]  # per route: lane -> arc position of its start
    points: Tensor  # [R, S, 2] float64, resampled every ds and extended past the end
    heading: Tensor  # [R, S]
    lengths: Tensor  # [R]
    nsamp: Tensor  # [R] samples on the route itself


def _route_tables(net: RoadNetwork, routes: list[list[str]], ds: float) -> _RouteTables:
    """Step 2: route polylines, lane offsets and resampled tables (float64 while compiling)."""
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
    return _RouteTables(offsets, points, heading, lengths, nsamp)


def _position_map(t: _RouteTables, ds: float, tol: float) -> Tensor:
    """Step 3: for every pair of routes, the arc position on route ``a`` of each sample of
    route ``b`` (the nearest sample within ``tol`` m, headings within 40 degrees; NaN if none).
    One distance matrix per route ``a``, against every route's samples at once."""
    points, heading, nsamp = t.points, t.heading, t.nsamp
    R, S = points.shape[:2]
    n = nsamp.tolist()
    # every route's own samples, end to end, and where each lands in a [R, S] row
    others = torch.cat([points[b, : n[b]] for b in range(R)])
    others_heading = torch.cat([heading[b, : n[b]] for b in range(R)])
    slots = torch.cat([b * S + torch.arange(n[b]) for b in range(R)])

    smap = torch.full((R, R * S), math.nan, dtype=torch.float64)
    for a in range(R):
        dmin, k = torch.cdist(others, points[a, : n[a]]).min(-1)
        aligned = torch.cos(others_heading - heading[a, k]) > math.cos(math.radians(40))
        smap[a, slots] = torch.where((dmin < tol) & aligned, k.double() * ds, math.nan)
    smap = smap.view(R, R, S)
    for a in range(R):
        smap[a, a, : n[a]] = torch.arange(n[a], dtype=torch.float64) * ds
    return smap


def _lane_conflicts(net: RoadNetwork, clearance: float) -> list[_LaneConflict]:
    """Step 4: lane-level conflicts: the manual ones, crossings from the geometry, and near
    misses closer than ``clearance``."""

    lane_conf: list[_LaneConflict] = list(net._manual)
    names = list(net.lanes)
    fine: dict[str, Tensor] = {}  # lane -> its centreline every 0.25 m, made once

    def fine_points(name: str) -> Tensor:
        if name not in fine:
            fine[name] = resample(net.lanes[name].points, 0.25)
        return fine[name]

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
                pa, pb = fine_points(a), fine_points(b)
                dist = torch.cdist(pa, pb)
                if float(dist.min()) < clearance:
                    ia, ib = divmod(int(dist.argmin()), dist.shape[1])
                    hits.append((ia * 0.25, ib * 0.25))
            for sa, sb in hits:
                lane_conf.append(_LaneConflict(a, sa, b, sb, net._yields(a, b)))
    return lane_conf


_PairConflicts = dict[tuple[int, int], list[tuple[float, float, int, bool]]]


def _route_pair_conflicts(net: RoadNetwork, routes: list[list[str]],
                          offsets: list[dict[str, float]],
                          lane_conf: list[_LaneConflict]) -> _PairConflicts:
    """Step 5: per ordered pair of routes, its conflicts ``(s_a, s_b, kind, a_yields)``: merges
    from the topology, diverges, and the lane conflicts both routes pass."""
    R = len(routes)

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
    return pair


_Zones = dict[tuple[int, int], list[tuple[float, float, float, bool, bool, float, int]]]


def _conflict_zones(pair: _PairConflicts, t: _RouteTables, ds: float,
                    clearance: float) -> _Zones:
    """Step 6: each conflict's zone on route ``a``, from where the routes come closer than
    ``clearance`` to where they part; short diverge zones are dropped."""
    points, nsamp, lengths = t.points, t.nsamp, t.lengths

    window = 30.0
    min_diverge_zone = 5.0
    zones: _Zones = {}
    for (a, b), items in pair.items():
        out = []
        sa_pts, sb_pts = points[a, : nsamp[a]], points[b, : nsamp[b]]
        s_grid_a = torch.arange(int(nsamp[a]), dtype=torch.float64) * ds
        s_grid_b = torch.arange(int(nsamp[b]), dtype=torch.float64) * ds
        for sa, sb, kind, ya in items:
            if kind == MERGE:
                lo_b, hi_b = sb - window, sb
            elif kind == DIVERGE:
                lo_b, hi_b = sb + ds, sb + window
            else:
                lo_b, hi_b = sb - window, sb + window
            d = _min_dist(sa_pts, sb_pts[(s_grid_b >= lo_b) & (s_grid_b <= hi_b)])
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
            out.append((sa, s_in, s_out, kind == MERGE, ya, span, kind))
        zones[(a, b)] = out
    for (a, b), items in list(zones.items()):
        if a < b:
            mirror = zones[(b, a)]
            keep = [max(x[5], y[5]) > min_diverge_zone for x, y in zip(items, mirror)]
            zones[(a, b)] = [x for x, k in zip(items, keep) if k]
            zones[(b, a)] = [y for y, k in zip(mirror, keep) if k]
    return zones


def _pack_zones(zones: _Zones, R: int) -> dict[str, Tensor]:
    """Step 7: the zones as ``[R, R, K]`` tables (valid, point, in, out, merge, yield)."""

    K = max([len(v) for v in zones.values()], default=0) or 1
    shape = (R, R, K)
    c_valid = torch.zeros(shape, dtype=torch.bool)
    c_point = torch.zeros(shape, dtype=torch.float64)
    c_in = torch.zeros(shape, dtype=torch.float64)
    c_out = torch.zeros(shape, dtype=torch.float64)
    c_merge = torch.zeros(shape, dtype=torch.bool)
    c_yield = torch.zeros(shape, dtype=torch.bool)
    c_kind = torch.full(shape, CROSS, dtype=torch.int8)
    for (a, b), items in zones.items():
        for k, (sa, s_in, s_out, merge, ya, _, kind) in enumerate(items):
            c_kind[a, b, k] = kind
            c_valid[a, b, k] = True
            c_point[a, b, k] = sa
            c_in[a, b, k] = s_in
            c_out[a, b, k] = s_out
            c_merge[a, b, k] = merge
            c_yield[a, b, k] = ya
    return {"valid": c_valid, "point": c_point, "in": c_in, "out": c_out, "merge": c_merge,
            "yield": c_yield, "kind": c_kind}


def union(nets: Sequence[Network]) -> Network:
    """Several layouts in one table, so one batched :class:`~microtraffic.sim.world.World`
    can run a different layout in each environment (``World(layout_of_env=...)``).

    Routes, entries and exits are the layouts' own, one layout after the other; lane names get
    the prefix ``"k/"`` of their layout. Routes of different layouts have no conflicts and no
    shared positions, and the layouts keep their own coordinates: an environment only ever
    holds vehicles of its own layout, so they never meet. Geometry that looks at all lanes
    (rasters, pictures, swept paths) goes through ``parts``.
    """
    nets = list(nets)
    if not nets:
        raise ValueError("union needs at least one layout")
    for n in nets:
        if not isinstance(n, Network):
            raise TypeError(f"union takes compiled Networks, got {type(n).__name__}")
        if n.parts is not None:
            raise ValueError("union of unions: pass the layouts themselves")
        if n.ds != nets[0].ds or n.lane_width != nets[0].lane_width:
            raise ValueError(
                f"layouts in a union must share ds and lane_width, got ds {n.ds} / "
                f"{nets[0].ds} and lane_width {n.lane_width} / {nets[0].lane_width}")
    nets = [n.to("cpu") for n in nets]
    R = sum(n.num_routes for n in nets)
    S = max(n.num_samples for n in nets)
    K = max(n.c_valid.shape[-1] for n in nets)
    nl = sum(len(n.lanes) for n in nets)
    points = torch.zeros(R, S, 2)
    heading = torch.zeros(R, S)
    smap = torch.full((R, R, S), math.nan)
    dtypes = {"c_valid": torch.bool, "c_point": torch.float32, "c_in": torch.float32,
              "c_out": torch.float32, "c_merge": torch.bool, "c_yield": torch.bool,
              "c_kind": torch.int8}
    c = {name: torch.zeros(R, R, K, dtype=dt) for name, dt in dtypes.items()}
    lane_yield = torch.zeros(nl, nl, dtype=torch.bool)
    lanes: list[Lane] = []
    route_lanes: list[list[str]] = []
    entry, exit_, entry_lanes, exit_lanes = [], [], [], []
    route_part, entry_part = [], []
    r0 = l0 = 0
    for k, n in enumerate(nets):
        r1, l1, s1 = r0 + n.num_routes, l0 + len(n.lanes), n.num_samples
        points[r0:r1, :s1] = n.points
        # past its table a route runs on straight, as every route does past its end
        step = n.points[:, -1] - n.points[:, -2]
        extra = torch.arange(1, S - s1 + 1, dtype=points.dtype)[None, :, None]
        points[r0:r1, s1:] = n.points[:, -1:] + extra * step[:, None]
        heading[r0:r1, :s1] = n.heading
        heading[r0:r1, s1:] = n.heading[:, -1:]
        smap[r0:r1, r0:r1, :s1] = n.smap
        k_n = n.c_valid.shape[-1]
        for name in c:
            value = getattr(n, name)
            if value is None:  # c_kind of hand-made tables
                value = torch.where(n.c_merge, MERGE, CROSS).to(torch.int8)
            c[name][r0:r1, r0:r1, :k_n] = value.to(c[name].dtype)
        if n.lane_yield is not None:
            lane_yield[l0:l1, l0:l1] = n.lane_yield
        prefix = f"{k}/"
        lanes += [replace(la, name=prefix + la.name) for la in n.lanes]
        route_lanes += [[prefix + name for name in r] for r in n.route_lanes]
        entry.append(n.entry + len(entry_lanes))
        exit_.append(n.exit + len(exit_lanes))
        entry_lanes += [prefix + name for name in n.entry_lanes]
        exit_lanes += [prefix + name for name in n.exit_lanes]
        route_part += [k] * n.num_routes
        entry_part += [k] * len(n.entry_lanes)
        r0, l0 = r1, l1
    return Network(
        ds=nets[0].ds, lane_width=nets[0].lane_width, lanes=lanes, route_lanes=route_lanes,
        points=points, heading=heading, length=torch.cat([n.length for n in nets]),
        entry=torch.cat(entry), exit=torch.cat(exit_), entry_lanes=entry_lanes,
        exit_lanes=exit_lanes, smap=smap, **c,
        # every environment holds one layout: the smallest bounds the slots
        lane_capacity_m=min(n.lane_capacity_m for n in nets),
        lane_yield=lane_yield, parts=nets,
        route_part=torch.tensor(route_part), entry_part=torch.tensor(entry_part))


def _block_tables(tables: Sequence[ConflictTables]) -> ConflictTables:
    """Per-layout conflict tables ``[C, C, R_k, R_k, K_k]`` as one block-diagonal table."""
    C = tables[0].valid.shape[0]
    R = sum(t.valid.shape[2] for t in tables)
    K = max(t.valid.shape[-1] for t in tables)
    out = {}
    for f in fields(ConflictTables):
        x = torch.zeros(C, C, R, R, K, dtype=getattr(tables[0], f.name).dtype)
        r0 = 0
        for t in tables:
            part = getattr(t, f.name)
            r1 = r0 + part.shape[2]
            x[:, :, r0:r1, r0:r1, : part.shape[-1]] = part
            r0 = r1
        out[f.name] = x
    return ConflictTables(**out)
