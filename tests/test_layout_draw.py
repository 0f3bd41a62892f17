"""Roundabouts drawn from a distribution, and the union that runs one layout per environment."""

from __future__ import annotations

import pytest
import torch

from microtraffic.agents.idm import IDMParams, idm_accel
from microtraffic.envs.traffic import make_roundabout
from microtraffic.sim import World, roundabout
from microtraffic.sim.layouts import RoundaboutDraw, min_radius
from microtraffic.sim.network import union, vehicle_conflicts
from microtraffic.sim.vehicle import VehicleParams


@pytest.fixture(scope="module")
def drawn():
    return RoundaboutDraw().layouts(4, seed=11)


def test_draws_stay_in_their_ranges_and_repeat_with_their_seed():
    draw = RoundaboutDraw(arms=(3, 5), radius=(10.0, 25.0), arm_length=(30.0, 60.0),
                          angle_jitter=15.0, demand=(600.0, 900.0))
    gen = torch.Generator().manual_seed(0)
    samples = [draw.sample(gen) for _ in range(40)]
    assert {s["arms"] for s in samples} == {3, 4, 5}
    for s in samples:
        n = s["arms"]
        assert len(s["angles"]) == len(s["arm_length"]) == len(s["demand"]) == n
        assert max(min_radius(s["angles"]), 10.0) <= s["radius"] <= 25.0
        assert all(30.0 <= x <= 60.0 for x in s["arm_length"])
        assert all(600.0 <= x <= 900.0 for x in s["demand"])
        even = [360.0 * k / n for k in range(n)]
        assert all(abs(a - e) <= 15.0 + 1e-6 for a, e in zip(s["angles"], even, strict=True))
    again = [draw.sample(torch.Generator().manual_seed(0)) for _ in range(1)]
    assert again[0] == samples[0]
    other = draw.sample(torch.Generator().manual_seed(1))
    assert other != samples[0]
    # the drawn demand is the layout's design demand (arms in the order of their angle)
    net = roundabout(**samples[0])
    assert sorted(net.entry_demand) == pytest.approx(sorted(samples[0]["demand"]))


def test_union_keeps_each_layout_apart(drawn):
    net = union(drawn)
    assert net.num_parts == 4
    assert net.num_routes == sum(n.num_routes for n in drawn)
    assert len(net.entry_lanes) == sum(len(n.entry_lanes) for n in drawn)
    part = net.route_part
    same = part[:, None] == part[None, :]
    assert not bool((net.c_valid & ~same[..., None]).any())  # no conflict across layouts
    assert bool(torch.isnan(net.smap[~same]).all())  # nor shared positions
    sizes = [(4.5, 1.8), (12.0, 2.5)]
    whole = vehicle_conflicts(net, sizes)
    r0 = 0
    for k, n in enumerate(drawn):
        r1 = r0 + n.num_routes
        own = vehicle_conflicts(n, sizes)
        K = own.valid.shape[-1]
        assert torch.equal(whole.valid[:, :, r0:r1, r0:r1, :K], own.valid)
        assert torch.equal(whole.point[:, :, r0:r1, r0:r1, :K], own.point)
        assert not bool(whole.valid[:, :, r0:r1, r0:r1, K:].any())
        assert bool((net.entry_part[net.entry[r0:r1]] == k).all())
        r0 = r1


def test_every_environment_drives_its_own_layout_and_idm_never_crashes(drawn):
    net = union(drawn)
    E = 8
    world = World(net, [VehicleParams()] * 8, E, dt=0.4,
                  generator=torch.Generator().manual_seed(0))
    assert world.layout_of_env.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    world.reset()
    crashes = arrivals = 0
    idm = IDMParams()
    for _ in range(300):
        out = world.step(idm_accel(world.interaction, world.v, world.target_speed,
                                   world.length, idm))
        crashes += int(out.crashed.sum())
        arrivals += int(out.arrived.sum())
        on = net.route_part.to(world.route.device)[world.route]
        assert bool((on == world.layout_of_env[:, None])[world.active].all())
    assert crashes == 0
    assert arrivals > 100
    # every layout got traffic
    assert set(net.route_part[world.route[world.active]].tolist()) == {0, 1, 2, 3}


def test_a_drawn_env_runs_with_rasters_and_pictures():
    env = make_roundabout(num_envs=4, draw={"arms": [3, 4], "radius": [12.0, 20.0]}, layouts=2,
                          obs_mode="raster", raster_size=32, seed=5)
    td = env.reset()
    for _ in range(20):
        td = env.rand_step(td)["next"]
    pix = td["car", "pixels"]
    mask = td["car", "mask"]
    # every acting vehicle stands on navigable space (layer 0) at the image centre
    c = pix.shape[-1] // 2
    assert bool((pix[..., 0, c - 1: c + 1, c - 1: c + 1].amax((-1, -2)) > 0)[mask].all())
    a, b = env.render(0), env.render(1)
    assert a.shape == b.shape == (512, 512, 3)
    assert (a != b).any()  # two different roundabouts


def test_a_drawn_raster_table_holds_each_layout_s_own_layers_at_its_route_offsets():
    env = make_roundabout(num_envs=2, draw={"arms": [3, 5], "arm_length": [30.0, 60.0]},
                          layouts=2, obs_mode="raster", raster_size=16, seed=3)
    raster = env.raster
    parts = env.world.net.parts
    HW = raster.size * raster.size
    table = raster.static[:-1].view(-1, raster.Q, 3, HW)
    assert raster.static[-1].sum() == 0  # the blank row of empty slots
    first = 0
    own_positions = []
    for part in parts:
        own = raster._positions(part)
        own_positions.append(own)
        alone = torch.zeros(part.num_routes, own, 3, HW, dtype=torch.uint8)
        raster._precompute(part, alone)
        rows = table[first:first + part.num_routes]
        assert torch.equal(rows[:, :own], alone)
        # past a route's own positions the table repeats its last one
        assert torch.equal(rows[:, own:], alone[:, -1:].expand(-1, raster.Q - own, -1, -1))
        assert alone[:, :, 0].sum() > 0  # navigable space shows
        first += part.num_routes
    assert first * raster.Q + 1 == raster.static.shape[0]
    assert min(own_positions) < raster.Q  # the padding was exercised


def test_layout_pools_are_seeded():
    a = make_roundabout(draw=True, layouts=3, seed=1)
    b = make_roundabout(draw=True, layouts=3, seed=1)
    c = make_roundabout(draw=True, layouts=3, layout_seed=2, seed=1)
    assert torch.equal(a.world.net.length, b.world.net.length)
    assert a.world.net.num_routes != c.world.net.num_routes or not torch.equal(
        a.world.net.length, c.world.net.length)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"draw": True, "arms": 4}, ValueError, "a layout .*arms.* or a draw"),
    ({"draw": {"arm": [3, 5]}}, ValueError, "unknown draw fields \\['arm'\\]"),
    ({"draw": {"arms": [5, 3]}}, ValueError, "arms must be a number or a range"),
    ({"draw": {"arms": [2, 3]}}, ValueError, "arms must be >= 3"),
    ({"draw": {"radius": [10.0, 12.0], "arms": 5}}, ValueError, "no roundabout of 5 arms"),
    ({"draw": True, "layouts": 0}, ValueError, "layouts must be an integer >= 1"),
    ({"draw": "yes"}, TypeError, "draw must be a RoundaboutDraw"),
])
def test_bad_draws_fail_clearly(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        make_roundabout(**kwargs)


def test_bad_layout_assignment_fails_clearly(drawn):
    net = union(drawn[:2])
    with pytest.raises(ValueError, match="layout_of_env must lie in \\[0, 2\\)"):
        World(net, [VehicleParams()], 2, layout_of_env=[0, 2])
    with pytest.raises(ValueError, match="one integer per environment \\(2\\)"):
        World(net, [VehicleParams()], 2, layout_of_env=[0])
    with pytest.raises(ValueError, match="union of unions"):
        union([net])


def test_fewer_lanes_than_layouts_compile_only_the_layouts_they_drive():
    full = make_roundabout(num_envs=5, draw=True, layouts=5, seed=3).world.net
    few = make_roundabout(num_envs=2, draw=True, layouts=5, seed=3).world.net
    assert (full.num_parts, few.num_parts) == (5, 2)
    for a, b in zip(few.parts, full.parts[:2], strict=True):
        assert torch.equal(a.length, b.length)  # the same draws: the pool's first two
