"""Simulator fidelity: bodies that follow their path, size-aware conflict zones, the baseline
drivers crash-free and not starving at the default demand, demand in veh/h, time steps."""

from __future__ import annotations

import math

import pytest
import torch

from microtraffic.agents import IDMPolicy
from microtraffic.agents.idm import IDMParams, idm_accel
from microtraffic.envs import make
from microtraffic.sim import VehicleParams, World, intersection, roundabout
from microtraffic.sim.geometry import rectangles_overlap_paired
from microtraffic.sim.network import vehicle_conflicts
from microtraffic.sim.world import DEFAULT_DENSITY, WorldConfig

LONG = VehicleParams(length=12.0, width=2.55, max_speed=10.0, max_accel=1.0, max_brake=4.5,
                     cruise_speed=7.0)  # the longest rigid vehicle EU rules allow
CAR = VehicleParams()


def builtin_layouts():
    return {"roundabout": roundabout(), "roundabout4": roundabout(arms=4),
            "intersection": intersection()}


def tightest_curve(layouts):
    """(layout name, route) whose centreline turns the most within 6 m: the tightest curve."""
    best, radius = None, math.inf
    for name, net in layouts.items():
        window = round(6.0 / net.ds)
        for r in range(net.num_routes):
            n = int(net.length[r] / net.ds)
            h = net.heading[r, :n].double()
            turn = torch.remainder(h[window:] - h[:-window] + math.pi, 2 * math.pi) - math.pi
            rad = 6.0 / float(turn.abs().max().clamp_min(1e-9))
            if rad < radius:
                best, radius = (name, r), rad
    return best, radius


def tangent_pose(net, route, s, length):
    """The former footprint: centred on the centreline half a length behind the front, along
    the centreline's heading there (its ends swing out on a curve)."""
    i = ((s - length / 2) / net.ds).round().long()
    return net.points[route, i], net.heading[route, i]


def neighbour_bands(net, route):
    """Pieces (centre, heading, half length, half width) of the lanes next to ``route``: lanes
    off the route whose centreline never comes within 90 % of a lane width of it."""
    own = {name for name in net.route_lanes[route]}
    pts = net.points[route, : int(net.length[route] / net.ds) + 1]
    bands = []
    for lane in net.lanes:
        if lane.name in own:
            continue
        c = lane.points.float()
        if float(torch.cdist(c, pts).min()) < 0.9 * net.lane_width:
            continue
        mid, seg = (c[1:] + c[:-1]) / 2, c[1:] - c[:-1]
        bands.append((mid, torch.atan2(seg[:, 1], seg[:, 0]), seg.norm(dim=-1) / 2))
    return bands


def sweep_overlaps(net, route, centre, heading, length, width):
    """Whether the footprints ``centre [P, 2], heading [P]`` touch any neighbouring band."""
    hit = torch.zeros(len(heading), dtype=torch.bool)
    for mid, h, half in neighbour_bands(net, route):
        touch = rectangles_overlap_paired(
            centre[:, None], heading[:, None], length / 2, width / 2,
            mid[None], h[None], half[None], net.lane_width / 2)
        hit |= touch.any(1)
    return hit


def test_a_12_m_vehicle_alone_on_the_tightest_curve_stays_in_its_lane():
    layouts = builtin_layouts()
    (name, route), radius = tightest_curve(layouts)
    assert radius < 10.0, (name, radius)  # a real test: the intersection's right turns
    net = layouts[name]
    w = World(net, [LONG], 1, demand=0.0)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0, 0], w.route[0, 0] = True, route
    s = torch.arange(LONG.length + 0.05, float(net.length[route]), 0.25)
    centre, heading = [], []
    for x in s.tolist():
        w.s = torch.tensor([[x]])
        c, h = w.pose()
        centre.append(c[0, 0])
        heading.append(h[0, 0])
    centre, heading = torch.stack(centre), torch.stack(heading)
    new = sweep_overlaps(net, route, centre, heading, LONG.length, LONG.width)
    assert not new.any(), (name, net.route_lanes[route], s[new][:5])
    # the rigid body tangent at its centre swings its ends over the neighbouring lanes there
    old_c, old_h = tangent_pose(net, route, s, LONG.length)
    old = sweep_overlaps(net, route, old_c, old_h, LONG.length, LONG.width)
    assert old.any()


def test_the_body_runs_from_the_rear_to_the_front_point_of_its_path():
    net = roundabout()
    w = World(net, [LONG], 1, demand=0.0)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0, 0] = True
    for route in range(net.num_routes):
        w.route[0, 0] = route
        for s in (LONG.length + 1.0, float(net.length[route]) / 2, float(net.length[route])):
            w.s = torch.tensor([[s]])
            (c,), (h,) = w.pose()
            axis = torch.stack([torch.cos(h[0]), torch.sin(h[0])])
            front = w._route_point(torch.tensor([[s]]))[0, 0]
            rear = w._route_point(torch.tensor([[s - LONG.length]]))[0, 0]
            # both ends of the path lie on the body's axis, inside its length
            for p in (front, rear):
                d = p - c[0]
                assert abs(float(d[0] * -axis[1] + d[1] * axis[0])) < 1e-3
                assert abs(float(d @ axis)) <= LONG.length / 2 + 1e-3


def test_conflict_zones_grow_for_long_and_wide_bodies_and_never_shrink():
    net = intersection()
    t = vehicle_conflicts(net, [(CAR.length, CAR.width), (10.0, 2.5)])
    valid = net.c_valid
    K = valid.shape[-1]
    for p in range(2):
        for q in range(2):
            assert (t.c_in[p, q, ..., :K][valid] <= net.c_in[valid] + 1e-4).all()
    # a truck stops earlier for a truck than a car for a car, somewhere
    assert (t.c_in[1, 1, ..., :K][valid] < t.c_in[0, 0, ..., :K][valid] - 0.5).any()
    # and routes that share no lane and whose centrelines never meet within the clearance
    # conflict for trucks (a truck cutting the inside of a left turn past a right turner)
    new_for_trucks = t.valid[1, 1].any(-1) & ~valid.any(-1)
    assert new_for_trucks.any()
    assert not (t.valid[0, 0].any(-1) & ~valid.any(-1)).any()  # nothing new for cars


def _baseline(name, typologies, steps=300, envs=8, seed=0, life=150, **kw):
    env = make(name, num_envs=envs, typologies=typologies, seed=seed, dt=0.4,
               max_vehicle_steps=life, **kw)
    policy, w = IDMPolicy(env), env.world
    net = w.net
    priority = {lane.name: lane.priority for lane in net.lanes}
    lowest = min(priority[n] for n in net.entry_lanes)
    minor = torch.tensor([priority[r[0]] == lowest for r in net.route_lanes])
    tot = dict(ended=0, crashed=0, timed_out=0, minor=0, minor_out=0)
    td = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            td = policy(td)
            out, td = env.step_and_maybe_reset(td)
            for g in env.groups:
                nxt, sl = out["next", g], env.group_slices[g]
                done, to = nxt["done"][..., 0], nxt["info", "timed_out"][..., 0]
                on_minor = minor[w.route[:, sl]]
                tot["ended"] += int(done.sum())
                tot["crashed"] += int(nxt["info", "crashed"].sum())
                tot["timed_out"] += int(to.sum())
                tot["minor"] += int((done & on_minor).sum())
                tot["minor_out"] += int((to & on_minor).sum())
    return tot


def _mixes():
    heavy = pytest.importorskip("microtraffic_heavy_vehicles")
    truck = heavy.TRUCK
    return [{"car": 8}, {"car": 6, truck: 2}, {truck: 6}]


@pytest.mark.parametrize("layout", ["roundabout", "roundabout4", "intersection", "t_junction"])
def test_the_baseline_drivers_do_not_crash_with_any_car_truck_mix(layout):
    mixes = _mixes()
    name, kw = {"roundabout4": ("roundabout", {"arms": 4})}.get(layout, (layout, {}))
    for mix in mixes:
        tot = _baseline(name, mix, steps=250, envs=6, **kw)
        assert tot["ended"] > 60, (layout, mix, tot)
        assert tot["crashed"] <= 0.001 * tot["ended"], (layout, mix, tot)


# Minor-road timeouts at the default demand (seeds 0-4, 16 worlds x 600 decisions): 0.0-1.3 %
# of about 230 minor-road vehicles per seed, with 8 cars; 1080 veh/h per arm (the former
# default, density 0.3) gave 10-36 % on the same road
def test_the_minor_road_does_not_starve_at_the_default_demand():
    tot = _baseline("intersection", {"car": 8}, steps=600, envs=16, seed=1)
    assert tot["minor"] > 150
    assert tot["minor_out"] <= 0.02 * tot["minor"], tot
    assert tot["crashed"] == 0


def test_the_minor_road_starves_only_when_demand_exceeds_its_capacity():
    """With slots to spare and 100 veh/h on each minor arm: the default 200 veh/h per major
    arm leaves the minor road well within its capacity; 900 veh/h per major arm leaves it far
    less capacity than its demand (Harders with the drivers' gaps, about 6.5 s and 3.2 s:
    ~70 veh/h), and its drivers time out."""
    kw = dict(steps=450, envs=8)
    light = _baseline("intersection", {"car": 16}, demand=(200.0, 100.0, 200.0, 100.0), **kw)
    heavy = _baseline("intersection", {"car": 16}, demand=(900.0, 100.0, 900.0, 100.0), **kw)
    assert light["minor"] > 50 and light["minor_out"] <= 0.03 * light["minor"], light
    assert heavy["minor_out"] >= 0.2 * max(1, heavy["minor"]), heavy


def test_demand_is_an_arrival_rate_per_entry_in_vehicles_per_hour():
    net = roundabout()
    w = World(net, [CAR] * 6, 32, dt=0.4, demand=(900.0, 0.0, 450.0),
              generator=torch.Generator().manual_seed(0))
    w.reset(torch.zeros(32, dtype=torch.bool))
    seconds = 120.0
    for _ in range(round(seconds / 0.4)):
        w.step(torch.full((w.E, w.N), -10.0))  # everyone stops: arrivals queue off the map
    rate = w.arrivals.sum(0).float() / (32 * seconds / 3600.0)
    assert rate[0] == pytest.approx(900.0, rel=0.08)
    assert rate[1] == 0
    assert rate[2] == pytest.approx(450.0, rel=0.1)
    # an entry whose start is blocked keeps its arrivals waiting (up to a bound), not lost
    assert (w.waiting[:, 0] > 0).all()
    with pytest.raises(ValueError, match="3 entries"):
        World(net, [CAR] * 4, 1, demand=(900.0, 0.0))
    with pytest.raises(ValueError, match="not both"):
        WorldConfig(demand=600.0, density=0.2)
    with pytest.raises(ValueError, match="demand must be >= 0"):
        WorldConfig(demand=-1.0)


def test_density_keeps_its_meaning_and_the_defaults_come_from_the_layout():
    net = roundabout()  # no design demand: the former default, 0.3 veh/s = 1080 veh/h
    assert WorldConfig().arrival_rates(net.entry_demand) == (DEFAULT_DENSITY,) * 3
    # a checkpoint's density-free kwargs on the roundabout see exactly 0.3 veh/s per entry
    env = make("roundabout", num_envs=1)
    assert torch.allclose(env.world.arrival_rate, torch.tensor(0.3))

    def trace(**kw):
        w = World(net, [CAR] * 8, 4, generator=torch.Generator().manual_seed(3), **kw)
        w.reset()
        xs = []
        for _ in range(100):
            w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length))
            xs.append(torch.where(w.active, w.s, -1.0))
        return torch.stack(xs)

    assert torch.equal(trace(density=0.25), trace(demand=900.0))  # 0.25 veh/s = 900 veh/h
    # the intersection's design demand: major arms 200, minor arms 100 veh/h
    rates = WorldConfig().arrival_rates(intersection().entry_demand)
    assert [round(r * 3600) for r in rates] == [200, 100, 200, 100]
    assert WorldConfig(density=0.3).arrival_rates(intersection().entry_demand) == (0.3,) * 4


def test_the_baseline_agrees_across_time_steps():
    """Crash-free, throughput within 12 % and mean speed within 0.4 m/s at dt 0.1, 0.2 and
    0.4 s (120 s of a busy roundabout; benchmarks/sim_validation.py states the tolerance)."""
    net = roundabout()
    figures = {}
    for dt in (0.1, 0.2, 0.4):
        w = World(net, [CAR] * 8, 8, dt=dt, max_vehicle_steps=round(60 / dt),
                  generator=torch.Generator().manual_seed(4))
        w.reset()
        arrived = crashed = 0
        speed, n = 0.0, 0
        for _ in range(round(120 / dt)):
            out = w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length, IDMParams()))
            arrived += int(out.arrived.sum())
            crashed += int(out.crashed.sum())
            speed += float(w.v[w.active].sum())
            n += int(w.active.sum())
        figures[dt] = (arrived, crashed, speed / n)
    flows = [f[0] for f in figures.values()]
    speeds = [f[2] for f in figures.values()]
    assert all(f[1] == 0 for f in figures.values()), figures
    assert max(flows) - min(flows) <= 0.12 * sum(flows) / 3, figures
    assert max(speeds) - min(speeds) <= 0.4, figures
