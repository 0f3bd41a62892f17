"""Built-in layouts: a single-lane roundabout and an unsignalised major/minor intersection.

Both are plain uses of the :class:`~microtraffic.sim.network.RoadNetwork` builder, so they double
as examples for plugin layouts. Right-hand traffic; the roundabout circulates counter-clockwise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch

from microtraffic.sim.geometry import arc, bezier, line
from microtraffic.sim.network import Lane, Network, RoadNetwork

# Design demand of the intersection's arms (vehicles/hour): within the minor road's capacity
# with room to spare (docs/simulator.md: at 1080 veh/h per arm, the density 0.3 veh/s that
# suits the roundabout, the minor road cannot keep up and its drivers time out)
MAJOR_DEMAND = 200.0
MINOR_DEMAND = 100.0


def _no_uturn(lanes: list[Lane]) -> bool:
    return lanes[0].arm is None or lanes[0].arm != lanes[-1].arm


def _tangent_join(p0, d0, p2, d2) -> tuple[float, float]:
    """Control point where the line through ``p0`` along ``d0`` meets the line through ``p2``
    along ``d2`` (falls back to the midpoint when they are parallel)."""
    (x0, y0), (ax, ay), (x2, y2), (bx, by) = p0, d0, p2, d2
    den = ax * by - ay * bx
    if abs(den) < 1e-9:
        return ((x0 + x2) / 2, (y0 + y2) / 2)
    t = ((x2 - x0) * by - (y2 - y0) * bx) / den
    return (x0 + t * ax, y0 + t * ay)


def _per_arm(value, arms: int, what: str) -> list:
    """One value per arm from a number, None, or a sequence of ``arms`` values."""
    if value is None or isinstance(value, (int, float)):
        return [None if value is None else float(value)] * max(int(arms), 0)
    values = [float(x) for x in value]
    if len(values) != arms:
        raise ValueError(f"{what} must be one number or {arms} (one per arm), got {value!r}")
    return values


def min_radius(angles: Sequence[float], lane_width: float = 3.5) -> float:
    """Smallest ring radius (m) that fits arms at ``angles`` (degrees): each pair of
    neighbouring arms needs room for an exit, an entry and 8 m of ring between them."""
    theta = sorted(math.radians(a) % (2 * math.pi) for a in angles)
    n = len(theta)
    gaps = [(theta[(k + 1) % n] - theta[k]) % (2 * math.pi) or 2 * math.pi for k in range(n)]
    return (lane_width + 16.0) / min(gaps)


def _check_common(arms: int, arm_length: float, lane_width: float) -> None:
    if not isinstance(arms, int) or isinstance(arms, bool) or arms < 2:
        raise ValueError(f"arms must be an integer >= 2, got {arms!r}")
    if not lane_width > 0:
        raise ValueError(f"lane_width must be > 0, got {lane_width!r}")
    if not arm_length > 0:
        raise ValueError(f"arm_length must be > 0, got {arm_length!r}")


def roundabout_network(
    arms: int = 3,
    radius: float = 15.0,
    arm_length: float | Sequence[float] = 40.0,
    lane_width: float = 3.5,
    angles: Sequence[float] | None = None,
    demand: float | Sequence[float] | None = None,
) -> RoadNetwork:
    """Builder of a single-lane roundabout; ``radius`` is the ring centreline radius (m),
    ``arm_length`` the distance from the ring centreline to the far end of each arm (one value,
    or one per arm), ``angles`` the arm directions in degrees (default: evenly spaced),
    ``demand`` the entries' design arrival rate in vehicles/hour (one value, or one per arm)."""
    lengths = _per_arm(arm_length, arms, "arm_length")
    demands = _per_arm(demand, arms, "demand")
    _check_common(arms, min(lengths), lane_width)
    if not radius > 0:
        raise ValueError(f"radius must be > 0 (metres), got {radius!r}")
    if angles is None:
        angles = [360.0 * k / arms for k in range(arms)]
    if len(angles) != arms:
        raise ValueError(f"angles must list {arms} arm directions, got {len(angles)}")
    d = lane_width / 2
    rmin = min_radius(angles, lane_width)
    if radius < rmin:
        raise ValueError(
            f"radius {radius} m is too small for {arms} arms at {list(angles)} degrees: "
            f"expected a radius of at least {rmin:.1f} m"
        )
    reach = 8.0  # radial extent of the curved part of an arm beyond the ring
    if min(lengths) < reach + 5.0:
        raise ValueError(f"arm_length must be >= {reach + 5.0} m, got {arm_length!r}")
    order = sorted(range(arms), key=lambda k: math.radians(angles[k]) % (2 * math.pi))
    theta = [math.radians(angles[k]) % (2 * math.pi) for k in order]
    lengths = [lengths[k] for k in order]
    demands = [demands[k] for k in order]
    delta = (d + 4.0) / radius  # angular offset of the merge / diverge points from the arm axis
    alpha = math.radians(30.0)  # angle at which entries meet the ring

    net = RoadNetwork(lane_width)
    specials: list[tuple[float, str, int]] = []
    for k, th in enumerate(theta):
        u = (math.cos(th), math.sin(th))
        t = (-math.sin(th), math.cos(th))

        def at(x: float, y: float, u=u, t=t) -> tuple[float, float]:
            return (x * u[0] + y * t[0], x * u[1] + y * t[1])

        # entry: straight inbound lane, then a curve joining the ring at angle alpha
        phi = th + delta
        p2 = (radius * math.cos(phi), radius * math.sin(phi))
        tan = (-math.sin(phi), math.cos(phi))
        rad = (math.cos(phi), math.sin(phi))
        d2 = (math.cos(alpha) * tan[0] - math.sin(alpha) * rad[0],
              math.cos(alpha) * tan[1] - math.sin(alpha) * rad[1])
        far, near = at(radius + lengths[k], d), at(radius + reach, d)
        ctrl = _tangent_join(near, (-u[0], -u[1]), p2, d2)
        pts = torch.cat([line(far, near), bezier(near, ctrl, p2)[1:]])
        net.add_lane(f"in{k}", pts, priority=0, arm=k, demand=demands[k])
        specials.append((phi % (2 * math.pi), "merge", k))
        # exit: mirror image of the entry
        phi = th - delta
        p0 = (radius * math.cos(phi), radius * math.sin(phi))
        tan = (-math.sin(phi), math.cos(phi))
        rad = (math.cos(phi), math.sin(phi))
        d0 = (math.cos(alpha) * tan[0] + math.sin(alpha) * rad[0],
              math.cos(alpha) * tan[1] + math.sin(alpha) * rad[1])
        near, far = at(radius + reach, -d), at(radius + lengths[k], -d)
        ctrl = _tangent_join(near, (-u[0], -u[1]), p0, (-d0[0], -d0[1]))
        pts = torch.cat([bezier(p0, ctrl, near), line(near, far)[1:]])
        net.add_lane(f"out{k}", pts, priority=0, arm=k)
        specials.append((phi % (2 * math.pi), "diverge", k))
    specials.sort()
    n = len(specials)
    for i in range(n):
        a0 = specials[i][0]
        a1 = specials[(i + 1) % n][0]
        if a1 <= a0:
            a1 += 2 * math.pi
        net.add_lane(f"ring{i}", arc((0.0, 0.0), radius, a0, a1), priority=1)
    for i in range(n):
        net.connect(f"ring{i}", f"ring{(i + 1) % n}")
        angle, kind, k = specials[i]
        if kind == "merge":
            net.connect(f"in{k}", f"ring{i}")
        else:
            net.connect(f"ring{(i - 1) % n}", f"out{k}")
    return net


def roundabout(
    arms: int = 3,
    radius: float = 15.0,
    arm_length: float | Sequence[float] = 40.0,
    lane_width: float = 3.5,
    angles: Sequence[float] | None = None,
    ds: float = 0.5,
    demand: float | Sequence[float] | None = None,
) -> Network:
    """Compiled single-lane roundabout (no U-turns). Entering traffic yields to the ring."""
    net = roundabout_network(arms, radius, arm_length, lane_width, angles, demand)
    return net.compile(ds=ds, route_filter=_no_uturn)


def _span(value: Any, what: str, integer: bool = False) -> tuple[float, float]:
    """``(low, high)`` from one number or a pair, checked."""
    pair = (value, value) if isinstance(value, (int, float)) else tuple(value)
    if len(pair) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                 for x in pair) or pair[0] > pair[1]:
        raise ValueError(f"{what} must be a number or a range [low, high] with low <= high, "
                         f"got {value!r}")
    if integer and not all(float(x).is_integer() for x in pair):
        raise ValueError(f"{what} must hold integers, got {value!r}")
    return (float(pair[0]), float(pair[1]))


@dataclass(frozen=True)
class RoundaboutDraw:
    """A distribution of single-lane roundabouts, so drivers learn what holds on every
    roundabout rather than the one they trained on (the driver-quality issue's point 2).

    Each draw takes an arm count uniformly from ``arms``, arm directions evenly spaced then
    each turned by up to ``angle_jitter`` degrees, a ring radius uniformly from ``radius``
    (above the smallest that fits those arms: :func:`min_radius`), every arm's length from
    ``arm_length`` and every entry's design demand (vehicles/hour) from ``demand``; ranges are
    ``(low, high)``, a single number pins a value. A world's own ``demand`` or ``density``
    overrides the drawn demand.
    """

    arms: tuple[float, float] = (3, 5)
    radius: tuple[float, float] = (10.0, 25.0)
    arm_length: tuple[float, float] = (30.0, 60.0)
    angle_jitter: float = 15.0
    demand: tuple[float, float] = (720.0, 1440.0)

    def __post_init__(self) -> None:
        arms = _span(self.arms, "arms", integer=True)
        if arms[0] < 3:
            raise ValueError(f"arms must be >= 3, got {self.arms!r}")
        radius = _span(self.radius, "radius")
        arm_length = _span(self.arm_length, "arm_length")
        demand = _span(self.demand, "demand")
        if radius[0] <= 0 or arm_length[0] < 13.0 or demand[0] < 0:
            raise ValueError(f"expected radius > 0 m, arm_length >= 13 m and demand >= 0 "
                             f"veh/h, got {radius}, {arm_length}, {demand}")
        if not 0 <= self.angle_jitter < 90:
            raise ValueError(f"angle_jitter must be in [0, 90) degrees, got {self.angle_jitter!r}")
        for name, v in (("arms", arms), ("radius", radius), ("arm_length", arm_length),
                        ("demand", demand)):
            object.__setattr__(self, name, v)

    @classmethod
    def of(cls, spec: RoundaboutDraw | Mapping[str, Any] | bool) -> RoundaboutDraw:
        """A draw from itself, a mapping of its fields (e.g. a recipe's table) or True."""
        if isinstance(spec, RoundaboutDraw):
            return spec
        if spec is True:
            return cls()
        if not isinstance(spec, Mapping):
            raise TypeError(f"draw must be a RoundaboutDraw, a mapping of its fields or True, "
                            f"got {spec!r}")
        unknown = set(spec) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown draw fields {sorted(unknown)}; expected some of "
                             f"{[f.name for f in fields(cls)]}")
        return cls(**spec)

    def sample(self, generator: torch.Generator) -> dict[str, Any]:
        """Keyword arguments of :func:`roundabout` for one roundabout of the distribution."""
        def u(lo: float, hi: float, n: int = 1) -> list[float]:
            return (lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64)
                    ).tolist()

        lo, hi = int(self.arms[0]), int(self.arms[1])
        arms = lo + int(torch.randint(hi - lo + 1, (1,), generator=generator))
        for _ in range(100):
            angles = [360.0 * k / arms + j for k, j in
                      enumerate(u(-self.angle_jitter, self.angle_jitter, arms))]
            rmin = max(self.radius[0], min_radius(angles))
            if rmin <= self.radius[1]:
                break
        else:
            raise ValueError(f"no roundabout of {arms} arms fits radius {self.radius} m; "
                             f"expected a larger radius range or fewer arms")
        return {"arms": arms, "radius": round(u(rmin, self.radius[1])[0], 3),
                "angles": [round(a, 3) for a in angles],
                "arm_length": [round(x, 3) for x in u(*self.arm_length, arms)],
                "demand": [round(x, 1) for x in u(*self.demand, arms)]}

    def samples(self, count: int, seed: int) -> list[dict[str, Any]]:
        """``count`` draws (:meth:`sample`) with ``seed``: the first ``n`` do not depend on
        ``count``."""
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"layouts must be an integer >= 1, got {count!r}")
        gen = torch.Generator().manual_seed(int(seed))
        return [self.sample(gen) for _ in range(count)]

    def layouts(self, count: int, seed: int, lane_width: float = 3.5) -> list[Network]:
        """``count`` compiled roundabouts drawn with ``seed``."""
        return [roundabout(**kw, lane_width=lane_width) for kw in self.samples(count, seed)]


def intersection_network(
    arms: int = 4, arm_length: float = 40.0, lane_width: float = 3.5,
    major_demand: float = MAJOR_DEMAND, minor_demand: float = MINOR_DEMAND,
) -> RoadNetwork:
    """Builder of an unsignalised junction: arms 0 (east) and 2 (west) form the major road,
    arms 1 (north) and 3 (south) the minor road with give-way signs. ``arms`` 3 drops arm 3.
    ``major_demand`` and ``minor_demand`` (vehicles/hour per arm) are the default demand."""
    _check_common(arms, arm_length, lane_width)
    if arms not in (3, 4):
        raise ValueError(f"intersection supports 3 or 4 arms, got {arms!r}")
    d = lane_width / 2
    h = 1.5 * lane_width + 2.0  # half size of the junction box
    if arm_length < h + 10.0:
        raise ValueError(f"arm_length must be >= {h + 10.0} m, got {arm_length!r}")
    net = RoadNetwork(lane_width)
    frames = []
    for k in range(arms):
        th = math.pi / 2 * k
        u = (math.cos(th), math.sin(th))
        t = (-math.sin(th), math.cos(th))
        frames.append((u, t))
        major = k in (0, 2)

        def at(x: float, y: float, u=u, t=t) -> tuple[float, float]:
            return (x * u[0] + y * t[0], x * u[1] + y * t[1])

        net.add_lane(f"in{k}", line(at(arm_length, d), at(h, d)), priority=2 if major else 0, arm=k,
                     demand=major_demand if major else minor_demand)
        net.add_lane(f"out{k}", line(at(h, -d), at(arm_length, -d)), priority=0, arm=k)
    for k in range(arms):
        major = k in (0, 2)
        (u, t) = frames[k]
        start = (h * u[0] + d * t[0], h * u[1] + d * t[1])
        for turn, j in (("straight", k + 2), ("right", k + 1), ("left", k - 1)):
            j %= 4
            if j >= arms:
                continue
            uj, tj = frames[j]
            end = (h * uj[0] - d * tj[0], h * uj[1] - d * tj[1])
            if turn == "straight":
                pts = line(start, end)
            else:
                ctrl = _tangent_join(start, (-u[0], -u[1]), end, uj)
                pts = bezier(start, ctrl, end)
            if major:
                prio = 2 if turn == "left" else 3
            else:
                prio = 0 if turn == "left" else 1
            name = f"c{k}{turn[0]}"
            net.add_lane(name, pts, priority=prio)
            net.connect(f"in{k}", name)
            net.connect(name, f"out{j}")
    return net


def intersection(
    arms: int = 4, arm_length: float = 40.0, lane_width: float = 3.5, ds: float = 0.5
) -> Network:
    """Compiled major/minor intersection (no U-turns)."""
    return intersection_network(arms, arm_length, lane_width).compile(ds=ds, route_filter=_no_uturn)
