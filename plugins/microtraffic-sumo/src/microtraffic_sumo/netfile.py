"""A SUMO ``.net.xml`` read into microtraffic's road model, so that features mean the same.

microtraffic's features (next conflict point, leader, conflicting vehicles and their arrival
times) are computed on compiled routes, conflict points and stop lines. Here every SUMO lane a
car may use -- normal lanes and the internal (junction) lanes alike -- becomes a
:class:`~microtraffic.sim.network.RoadNetwork` lane with SUMO's own lane shape, connected as
SUMO connects them (through ``via`` lanes). Who gives way is SUMO's: internal lanes of major
links (state ``M``/``O``) outrank minor ones, and each junction's right-of-way matrix
(``<request response=...>``) becomes explicit ``give_way`` pairs. microtraffic's compiler then
finds merges, crossings and stop lines from this geometry as it does for its own layouts.

A vehicle's SUMO position (lane, position on the lane) maps onto arc length along its compiled
route: the lane's offset on the route plus the lane position scaled from SUMO's lane length to
the shape's length (they differ slightly on curved internal lanes).

The file is checked before SUMO ever reads it: SUMO 1.28 crashes on some malformed networks.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from microtraffic.sim.network import Lane, Network, RoadNetwork

__all__ = ["SumoLane", "SumoNet", "RouteMap", "read_net", "road_network", "compile_net"]

CAR_CLASS = "passenger"
CONNECT_TOLERANCE = 0.5  # m: microtraffic joins lanes whose end and start are this close
MAJOR_STATES = frozenset("MO")


@dataclass(frozen=True)
class SumoLane:
    """One SUMO lane: its id, edge, SUMO length (m), shape (m) and speed limit (m/s)."""

    id: str
    edge: str
    length: float
    shape: tuple[tuple[float, float], ...]
    speed: float
    internal: bool

    @property
    def shape_length(self) -> float:
        return sum(math.dist(a, b) for a, b in zip(self.shape, self.shape[1:]))


@dataclass
class SumoNet:
    """What the env needs of a SUMO network: car lanes, their links and SUMO's priorities."""

    path: Path
    lanes: dict[str, SumoLane]
    edge_lanes: dict[str, list[str]]  # normal edge -> its car lanes
    edge_priority: dict[str, int]
    links: list[tuple[str, str]]  # lane -> lane, through internal lanes where SUMO has them
    major: dict[str, bool]  # internal lane -> its link has the right of way
    give_way: list[tuple[str, str]] = field(default_factory=list)  # (yields, to)
    lane_width: float = 3.2  # m, the median of the car lanes'


def _allows_cars(el: ET.Element) -> bool:
    allow, disallow = el.get("allow"), el.get("disallow")
    if allow is not None:
        words = allow.split()
        return "all" in words or CAR_CLASS in words
    if disallow is not None:
        words = disallow.split()
        return not ("all" in words or CAR_CLASS in words)
    return True


def _parse_shape(text: str | None, where: str) -> tuple[tuple[float, float], ...]:
    if not text:
        raise ValueError(f"{where} has no shape")
    pts = []
    try:
        for item in text.split():
            xy = item.split(",")
            pts.append((float(xy[0]), float(xy[1])))
    except (ValueError, IndexError):
        raise ValueError(f"{where} has a malformed shape {text[:60]!r}") from None
    if len(pts) < 2:
        raise ValueError(f"{where} has a shape of fewer than 2 points")
    return tuple(pts)


def read_net(path: str | Path) -> SumoNet:
    """Read and check a SUMO network file (FileNotFoundError or ValueError saying what is
    wrong, before SUMO sees it)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no SUMO network file at {str(path)!r}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ValueError(f"{str(path)!r} is not a valid SUMO network: malformed XML "
                         f"({err})") from None
    if root.tag != "net":
        raise ValueError(f"{str(path)!r} is not a SUMO network: its root element is "
                         f"<{root.tag}>, expected <net> (a .net.xml written by netconvert)")
    lanes: dict[str, SumoLane] = {}
    edge_lanes: dict[str, list[str]] = {}
    edge_priority: dict[str, int] = {}
    widths: list[float] = []
    for edge in root.iter("edge"):
        eid = edge.get("id")
        function = edge.get("function", "normal")
        if eid is None or function not in ("normal", "internal"):
            continue  # crossings, walking areas, connectors
        internal = function == "internal"
        for lane in edge.iter("lane"):
            lid = lane.get("id")
            if lid is None or not _allows_cars(lane):
                continue
            where = f"{str(path)!r}: lane {lid!r}"
            try:
                length = float(lane.get("length", "nan"))
                speed = float(lane.get("speed", "nan"))
            except ValueError:
                raise ValueError(f"{where} has a non-numeric length or speed") from None
            if not length > 0 or not speed > 0:
                raise ValueError(f"{where} needs a positive length and speed")
            lanes[lid] = SumoLane(lid, eid, length, _parse_shape(lane.get("shape"), where),
                                  speed, internal)
            if not internal:
                edge_lanes.setdefault(eid, []).append(lid)
                try:
                    widths.append(float(lane.get("width", "3.2")))
                except ValueError:
                    widths.append(3.2)
        if not internal:
            try:
                edge_priority[eid] = int(float(edge.get("priority", "0")))
            except ValueError:
                edge_priority[eid] = 0
    if not edge_lanes:
        raise ValueError(f"{str(path)!r} has no edge that cars may use")
    links: list[tuple[str, str]] = []
    major: dict[str, bool] = {}
    for conn in root.iter("connection"):
        frm, to = conn.get("from"), conn.get("to")
        fl, tl, via = conn.get("fromLane"), conn.get("toLane"), conn.get("via")
        if frm is None or to is None or fl is None or tl is None:
            raise ValueError(f"{str(path)!r}: a <connection> lacks from/to/fromLane/toLane")
        a, b = f"{frm}_{fl}", f"{to}_{tl}"
        if a not in lanes or b not in lanes:
            continue  # a link of another mode
        if via and via in lanes:
            links.append((a, via))
            major[via] = conn.get("state", "M") in MAJOR_STATES
        else:
            links.append((a, b))
    give_way: list[tuple[str, str]] = []
    for junction in root.iter("junction"):
        internal = junction.get("intLanes", "").split()
        for req in junction.iter("request"):
            try:
                i = int(req.get("index", "-1"))
            except ValueError:
                continue
            response = (req.get("response") or "")[::-1]  # bit j: link i yields to link j
            if not 0 <= i < len(internal) or internal[i] not in lanes:
                continue
            for j, bit in enumerate(response):
                if bit == "1" and j < len(internal) and internal[j] in lanes and j != i:
                    give_way.append((internal[i], internal[j]))
    width = sorted(widths)[len(widths) // 2] if widths else 3.2
    return SumoNet(path, lanes, edge_lanes, edge_priority, links, major, give_way,
                   width if width > 0 else 3.2)


def road_network(net: SumoNet) -> RoadNetwork:
    """The network as a microtraffic builder (lanes named by their SUMO ids)."""
    rn = RoadNetwork(lane_width=net.lane_width)
    for lid, lane in net.lanes.items():
        if lane.shape_length <= 0.05:
            # a degenerate lane (SUMO keeps stubs of a few cm): stretch it to a usable segment
            (x0, y0), (x1, y1) = lane.shape[0], lane.shape[-1]
            pts = [(x0, y0), (x1 + 1e-3, y1 + 1e-3)] if (x0, y0) == (x1, y1) else [(x0, y0),
                                                                                    (x1, y1)]
        else:
            pts = list(lane.shape)
        if lane.internal:
            priority = 1 if net.major.get(lid, True) else 0
        else:
            priority = net.edge_priority.get(lane.edge, 0)
        rn.add_lane(lid, torch.tensor(pts, dtype=torch.float64), priority=priority)
    for a, b in net.links:
        gap = math.dist(net.lanes[a].shape[-1], net.lanes[b].shape[0])
        if gap > CONNECT_TOLERANCE:
            raise ValueError(f"{str(net.path)!r}: lane {a!r} ends {gap:.2f} m from the start of "
                             f"{b!r}, which it connects to (microtraffic needs <= "
                             f"{CONNECT_TOLERANCE} m)")
        rn.connect(a, b)
    for a, b in net.give_way:
        rn.give_way(a, to=b)
    return rn


@dataclass
class RouteMap:
    """Compiled routes and how SUMO positions map onto them."""

    network: Network
    lanes: list[list[str]]  # per route: its SUMO lanes
    edges: list[tuple[str, ...]]  # per route: its normal edges, in order
    offset: list[dict[str, float]]  # per route: lane -> arc position of the lane's start
    scale: dict[str, float]  # lane -> shape length / SUMO length
    routes_of_lane: dict[str, list[int]]
    edge_end: list[dict[str, float]]  # per route: normal edge -> arc position of its end
    lane_edges: list[list[str | None]]  # per route and lane: its normal edge (None: internal)

    def position(self, route: int, lane: str, pos: float) -> float:
        """Arc position on ``route`` of SUMO's (``lane``, ``pos``)."""
        return self.offset[route][lane] + pos * self.scale[lane]

    def match(self, lane: str, edges: Sequence[str], index: int) -> int | None:
        """The route on which a vehicle on ``lane`` with SUMO route ``edges``, now at route
        position ``index``, drives: one through ``lane`` whose normal edges from there on begin
        with the vehicle's remaining ones (None if no compiled route fits)."""
        internal = lane.startswith(":")
        ahead = tuple(edges[index + 1:] if internal else edges[index:])
        for r in self.routes_of_lane.get(lane, []):
            k = self.lanes[r].index(lane)
            mine = [e for e in self.lane_edges[r][k:] if e is not None]
            if tuple(mine[: len(ahead)]) == ahead:
                return r
        return None

    def route_end(self, route: int, edges: Sequence[str]) -> float:
        """Arc position where a vehicle with SUMO route ``edges`` arrives (its last edge's
        end on ``route``)."""
        ends = self.edge_end[route]
        return ends.get(edges[-1], float(self.network.length[route])) if edges else float(
            self.network.length[route])


def compile_net(net: SumoNet, *, route_filter: Callable[[list[str]], bool] | None = None,
                max_routes: int = 64, ds: float = 0.5) -> RouteMap:
    """Compile the network's routes (every lane path from a lane without predecessor to one
    without successor, kept by ``route_filter`` on its normal edge ids)."""
    rn = road_network(net)

    def keep(lanes: list[Lane]) -> bool:
        edges = [net.lanes[lane.name].edge for lane in lanes if not net.lanes[lane.name].internal]
        return bool(edges) and (route_filter is None or route_filter(edges))

    try:
        compiled = rn.compile(ds=ds, route_filter=keep, max_routes=max_routes)
    except ValueError as err:
        raise ValueError(f"{str(net.path)!r}: {err}") from None
    lengths = {lane.name: lane.length for lane in compiled.lanes}
    lanes_r, edges_r, offsets, ends, lane_edges = [], [], [], [], []
    routes_of_lane: dict[str, list[int]] = {}
    for r, names in enumerate(compiled.route_lanes):
        acc, off, end = 0.0, {}, {}
        for name in names:
            off[name] = acc
            acc += lengths[name]
            if not net.lanes[name].internal:
                end[net.lanes[name].edge] = acc
            routes_of_lane.setdefault(name, []).append(r)
        lanes_r.append(list(names))
        lane_edges.append([None if net.lanes[n].internal else net.lanes[n].edge for n in names])
        edges_r.append(tuple(net.lanes[n].edge for n in names if not net.lanes[n].internal))
        offsets.append(off)
        ends.append(end)
    scale = {lid: lengths[lid] / lane.length for lid, lane in net.lanes.items() if lid in lengths}
    return RouteMap(compiled, lanes_r, edges_r, offsets, scale, routes_of_lane, ends, lane_edges)
