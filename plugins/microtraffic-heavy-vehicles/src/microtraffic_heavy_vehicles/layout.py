"""A T-junction layout, built with the simulator's public builder API, registered as an env.

The major road runs east (arm 0) - west (arm 2); the stem (arm 1) joins it from the south at
``stem_angle`` degrees from the eastern arm (90: a square T; 60..120: a skewed one). Stem
traffic gives way; on the major road, the left turn into the stem gives way to oncoming
straight traffic. Right-hand traffic, single lanes, no U-turns.

The junction is roomier than the built-in intersection's (stop lines ``1.5 * lane_width + 10``
metres from the centre instead of ``+ 2``), so that trucks turn at a larger radius. The
simulator sizes conflict zones for the vehicles in the world (a 10 m truck's body cuts the
inside of a turn), so IDM drivers do not crash on either (README: the measured figures). Unless
the env is given ``demand=`` or ``density=``, vehicles arrive at the design demand below.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

from microtraffic.envs.traffic import TrafficEnv
from microtraffic.sim import Network, RoadNetwork, bezier, line

Point = tuple[float, float]

# design demand (vehicles/hour per arm): what the env uses unless given ``demand=`` or
# ``density=``; within the stem's capacity (README: at 1080 veh/h per arm its drivers time out)
MAJOR_DEMAND = 200.0
STEM_DEMAND = 100.0

# priorities of the connector lanes (higher wins at a crossing or merge)
_MAJOR_STRAIGHT_OR_RIGHT, _MAJOR_LEFT, _MINOR_RIGHT, _MINOR_LEFT = 3, 2, 1, 0


def _control_point(p0: Point, d0: Point, p2: Point, d2: Point) -> Point:
    """Where the ray from ``p0`` along ``d0`` meets the line through ``p2`` along ``d2``, so a
    quadratic Bezier through it leaves and arrives tangentially (midpoint if parallel)."""
    den = d0[0] * d2[1] - d0[1] * d2[0]
    if abs(den) < 1e-9:
        return ((p0[0] + p2[0]) / 2, (p0[1] + p2[1]) / 2)
    t = ((p2[0] - p0[0]) * d2[1] - (p2[1] - p0[1]) * d2[0]) / den
    return (p0[0] + t * d0[0], p0[1] + t * d0[1])


def t_junction_network(
    stem_angle: float = 90.0,
    arm_length: float = 50.0,
    lane_width: float = 3.5,
    junction_size: float | None = None,
) -> RoadNetwork:
    """Builder of the T-junction (see the module docstring); lengths in metres.
    ``junction_size`` is the distance from the centre to the stop lines of a square T
    (default ``1.5 * lane_width + 10``; divided by ``sin(stem_angle)`` for a skewed one)."""
    if not 60.0 <= float(stem_angle) <= 120.0:
        raise ValueError(f"stem_angle must be in [60, 120] degrees, got {stem_angle!r}")
    if not lane_width > 0:
        raise ValueError(f"lane_width must be > 0 (metres), got {lane_width!r}")
    if junction_size is None:
        junction_size = 1.5 * lane_width + 10.0
    if not junction_size >= 1.5 * lane_width:
        raise ValueError(
            f"junction_size must be >= {1.5 * lane_width} m (1.5 lane widths), "
            f"got {junction_size!r}"
        )
    skew = math.sin(math.radians(float(stem_angle)))
    h = float(junction_size) / skew  # distance from the centre to each arm's stop line
    if not arm_length >= h + 10.0:
        raise ValueError(f"arm_length must be >= {h + 10.0:.1f} m, got {arm_length!r}")
    d = lane_width / 2
    directions = {0: 0.0, 1: -math.radians(float(stem_angle)), 2: math.pi}
    major = {0, 2}
    frames: dict[int, tuple[Point, Point]] = {}
    net = RoadNetwork(lane_width)
    for k, th in directions.items():
        u = (math.cos(th), math.sin(th))  # outwards along the arm
        t = (-u[1], u[0])  # its left-hand normal
        frames[k] = (u, t)

        def at(x: float, y: float, u: Point = u, t: Point = t) -> Point:
            return (x * u[0] + y * t[0], x * u[1] + y * t[1])

        net.add_lane(f"in{k}", line(at(arm_length, d), at(h, d)),
                     priority=2 if k in major else 0, arm=k,
                     demand=MAJOR_DEMAND if k in major else STEM_DEMAND)
        net.add_lane(f"out{k}", line(at(h, -d), at(arm_length, -d)), priority=0, arm=k)
    for k, (u, t) in frames.items():
        start = (h * u[0] + d * t[0], h * u[1] + d * t[1])
        heading_in = (-u[0], -u[1])
        for j, (uj, tj) in frames.items():
            if j == k:
                continue
            end = (h * uj[0] - d * tj[0], h * uj[1] - d * tj[1])
            turn = heading_in[0] * uj[1] - heading_in[1] * uj[0]  # > 0: a left turn
            if abs(turn) < 1e-6:
                pts, left = line(start, end), False
            else:
                pts, left = bezier(start, _control_point(start, heading_in, end, uj), end), turn > 0
            if k in major:
                prio = _MAJOR_LEFT if left else _MAJOR_STRAIGHT_OR_RIGHT
            else:
                prio = _MINOR_LEFT if left else _MINOR_RIGHT
            name = f"c{k}{j}"
            net.add_lane(name, pts, priority=prio)
            net.connect(f"in{k}", name)
            net.connect(name, f"out{j}")
    return net


@functools.lru_cache(maxsize=16)
def t_junction(
    stem_angle: float = 90.0,
    arm_length: float = 50.0,
    lane_width: float = 3.5,
    junction_size: float | None = None,
    ds: float = 0.5,
) -> Network:
    """The compiled T-junction (cached: compiling is the slow part of building an env)."""
    return t_junction_network(stem_angle, arm_length, lane_width, junction_size).compile(ds=ds)


def make_t_junction(
    num_envs: int = 1,
    typologies: Mapping[str, int] | None = None,
    obs_mode: str = "features",
    stem_angle: float = 90.0,
    arm_length: float = 50.0,
    lane_width: float = 3.5,
    junction_size: float | None = None,
    **kwargs: Any,
) -> TrafficEnv:
    """Entry point of the ``t_junction`` env: a :class:`TrafficEnv` on :func:`t_junction`.

    Takes the same common keyword arguments as ``make("roundabout", ...)`` (``num_envs``,
    ``typologies``, ``obs_mode``, ``seed``, ``device``, ``demand``, ``density``, ...), passed
    to :class:`~microtraffic.envs.traffic.TrafficEnv`.
    """
    size = None if junction_size is None else float(junction_size)
    net = t_junction(float(stem_angle), float(arm_length), float(lane_width), size)
    return TrafficEnv(net, num_envs=num_envs, typologies=typologies, obs_mode=obs_mode, **kwargs)


__all__ = ["make_t_junction", "t_junction", "t_junction_network"]
