"""Built-in layouts: a single-lane roundabout and an unsignalised major/minor intersection.

Both are plain uses of the :class:`~microtraffic.sim.network.RoadNetwork` builder, so they double
as examples for plugin layouts. Right-hand traffic; the roundabout circulates counter-clockwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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
    arm_length: float = 40.0,
    lane_width: float = 3.5,
    angles: Sequence[float] | None = None,
) -> RoadNetwork:
    """Builder of a single-lane roundabout; ``radius`` is the ring centreline radius (m),
    ``arm_length`` the distance from the ring centreline to the far end of each arm, ``angles``
    the arm directions in degrees (default: evenly spaced)."""
    _check_common(arms, arm_length, lane_width)
    if not radius > 0:
        raise ValueError(f"radius must be > 0 (metres), got {radius!r}")
    if angles is None:
        angles = [360.0 * k / arms for k in range(arms)]
    if len(angles) != arms:
        raise ValueError(f"angles must list {arms} arm directions, got {len(angles)}")
    theta = sorted(math.radians(a) % (2 * math.pi) for a in angles)
    d = lane_width / 2
    delta = (d + 4.0) / radius  # angular offset of the merge / diverge points from the arm axis
    gaps = [(theta[(k + 1) % arms] - theta[k]) % (2 * math.pi) or 2 * math.pi for k in range(arms)]
    if min(gaps) < 2 * delta + 8.0 / radius:
        raise ValueError(
            f"radius {radius} m is too small for {arms} arms at {list(angles)} degrees: "
            f"expected a radius of at least {(2 * d + 16.0) / min(gaps):.1f} m"
        )
    reach = 8.0  # radial extent of the curved part of an arm beyond the ring
    if arm_length < reach + 5.0:
        raise ValueError(f"arm_length must be >= {reach + 5.0} m, got {arm_length!r}")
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
        far, near = at(radius + arm_length, d), at(radius + reach, d)
        ctrl = _tangent_join(near, (-u[0], -u[1]), p2, d2)
        pts = torch.cat([line(far, near), bezier(near, ctrl, p2)[1:]])
        net.add_lane(f"in{k}", pts, priority=0, arm=k)
        specials.append((phi % (2 * math.pi), "merge", k))
        # exit: mirror image of the entry
        phi = th - delta
        p0 = (radius * math.cos(phi), radius * math.sin(phi))
        tan = (-math.sin(phi), math.cos(phi))
        rad = (math.cos(phi), math.sin(phi))
        d0 = (math.cos(alpha) * tan[0] + math.sin(alpha) * rad[0],
              math.cos(alpha) * tan[1] + math.sin(alpha) * rad[1])
        near, far = at(radius + reach, -d), at(radius + arm_length, -d)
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
    arm_length: float = 40.0,
    lane_width: float = 3.5,
    angles: Sequence[float] | None = None,
    ds: float = 0.5,
) -> Network:
    """Compiled single-lane roundabout (no U-turns). Entering traffic yields to the ring."""
    net = roundabout_network(arms, radius, arm_length, lane_width, angles)
    return net.compile(ds=ds, route_filter=_no_uturn)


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
