"""Batched world: kinematic limits, crashes, spawning and the IDM driver."""

from __future__ import annotations

import pytest
import torch

from microtraffic.agents.idm import IDMParams, idm_accel
from microtraffic.sim import VehicleParams, World, roundabout


@pytest.fixture(scope="module")
def net():
    return roundabout(arms=3)


def yielding_merge(net):
    """(a, b, k): an entering route ``a`` that gives way to a ring route ``b`` at merge ``k``."""
    return next(
        (a, b, k) for a, b, k in net.c_valid.nonzero().tolist()
        if net.c_yield[a, b, k] and net.c_merge[a, b, k]
    )


def stop_line(w, slot, other, a, b, k):
    """The stop line of route ``a`` at its conflict ``k`` with route ``b`` for the vehicle in
    ``slot`` against the one in ``other``: the world's zones, grown for their footprints."""
    p, q = int(w.size_of[slot]), int(w.size_of[other])
    return float(w.conflicts.c_in[p, q, a, b, k])


def make_world(net, n=8, envs=8, seed=0, **kw):
    gen = torch.Generator().manual_seed(seed)
    return World(net, [VehicleParams()] * n, envs, generator=gen, **kw)


def test_speeds_stay_within_limits_and_never_go_negative(net):
    w = make_world(net, density=0.5)
    w.reset()
    gen = torch.Generator().manual_seed(1)
    vmax = float(w.max_speed.max())
    for _ in range(200):
        accel = (torch.rand(w.E, w.N, generator=gen) - 0.5) * 30.0  # far beyond the limits
        s_before = w.s.clone()
        active_before = w.active & ~w.ending
        out = w.step(accel)
        assert (w.v >= 0).all()
        assert (w.v <= vmax + 1e-5).all()
        moved = out.acted
        # nobody drives backwards, and the realised acceleration respects the limits
        assert (w.s[moved] >= s_before[moved] - 1e-5).all()
        assert (w.accel[moved] <= w.max_accel.expand_as(w.accel)[moved] + 1e-4).all()
        assert (w.accel[moved] >= -w.max_brake.expand_as(w.accel)[moved] - 1e-4).all()
        assert (moved == active_before).all()


def test_forced_collision_ends_both_vehicles(net):
    w = make_world(net, n=3, envs=2)
    w.reset(torch.zeros(2, dtype=torch.bool))  # keep the world empty
    w.active[0, :2] = True
    w.route[0, :2] = 0
    w.s[0, 0], w.v[0, 0] = 20.0, 10.0  # follower, fast
    w.s[0, 1], w.v[0, 1] = 20.0 + 4.5 + 0.5, 0.0  # leader standing 0.5 m ahead
    out = w.step(torch.zeros(2, 3))
    assert out.crashed[0, 0] and out.crashed[0, 1]
    assert not out.crashed[0, 2] and not out.crashed[1].any()
    assert w.ending[0, :2].all()
    out = w.step(torch.zeros(2, 3))
    assert not w.active[0, :2].any()  # removed at the start of the next step
    assert not out.acted[0, :2].any()


def test_rear_end_is_not_reported_for_vehicles_far_apart(net):
    w = make_world(net, n=2, envs=1)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0] = True
    w.route[0] = 0
    w.s[0] = torch.tensor([20.0, 40.0])
    w.v[0] = torch.tensor([5.0, 5.0])
    out = w.step(torch.zeros(1, 2))
    assert not out.crashed.any()


def test_spawning_respects_free_slots_and_clear_entries(net):
    w = make_world(net, n=6, envs=16, density=2.0)
    w.reset()
    for _ in range(300):
        before_free = ~w.active
        freed = w.ending.clone()
        out = w.step(torch.zeros(w.E, w.N))
        # new vehicles only appear in slots that were empty for at least one step
        assert not (out.is_init & ~before_free).any()
        assert not (out.is_init & freed).any()
        assert (out.is_init <= w.active).all()
        xy, _ = w.pose()
        assert torch.isfinite(xy).all()


def idm_run(net, envs=24, steps=600, density=0.25, seed=3, params=None):
    params = params or IDMParams()
    w = make_world(net, n=8, envs=envs, seed=seed, density=density)
    w.reset()
    arrived = crashed = started = 0
    started += int(w.active.sum())
    for _ in range(steps):
        a = idm_accel(w.interaction, w.v, w.target_speed, w.length, params)
        out = w.step(a)
        arrived += int(out.arrived.sum())
        crashed += int(out.crashed.sum())
        started += int(out.is_init.sum())
    return arrived, crashed, started


def test_idm_on_a_busy_roundabout_moves_traffic_without_crashes(net):
    arrived, crashed, started = idm_run(net)
    assert arrived > 0.5 * started
    assert crashed <= 0.001 * started, (crashed, started)


@pytest.mark.parametrize("layout", ["roundabout4", "intersection"])
def test_idm_on_other_layouts_moves_traffic_without_crashes(layout):
    from microtraffic.sim import intersection

    net = roundabout(arms=4) if layout == "roundabout4" else intersection()
    arrived, crashed, started = idm_run(net, envs=16, steps=500, density=0.3, seed=7)
    assert arrived > 0.4 * started
    assert crashed <= 0.001 * started, (crashed, started)


def test_idm_style_maps_onto_parameters():
    calm, bold = IDMParams.from_style(0.0), IDMParams.from_style(1.0)
    assert bold.t_critical < calm.t_critical
    assert bold.t_followup < calm.t_followup
    assert bold.time_headway < calm.time_headway
    assert IDMParams.from_style(0.5, target_speed=6.0).target_speed == 6.0
    with pytest.raises(ValueError, match="time_headway"):
        IDMParams(time_headway=0.0)


def test_same_seed_gives_the_same_trajectories(net):
    def trace(seed):
        w = make_world(net, envs=4, seed=seed, density=0.4)
        w.reset()
        xs = []
        for _ in range(60):
            w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length))
            xs.append(torch.where(w.active, w.s, -1.0).clone())
        return torch.stack(xs)

    a, b, c = trace(5), trace(5), trace(6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_too_many_slots_fail_clearly(net):
    with pytest.raises(ValueError, match="do not fit"):
        World(net, [VehicleParams()] * 500, 1)


def test_pruned_crash_detection_matches_the_dense_overlap_test(net):
    from microtraffic.sim.geometry import rectangles_overlap

    w = make_world(net, envs=32, density=0.8, seed=2)
    w.reset()
    gen = torch.Generator().manual_seed(3)
    crashes = 0
    for _ in range(150):
        out = w.step((torch.rand(w.E, w.N, generator=gen) - 0.3) * 6.0)  # reckless drivers
        xy, h = w.pose()
        dense = rectangles_overlap(xy, h, w.length / 2, w.width / 2)
        dense &= out.acted[:, :, None] & out.acted[:, None, :]
        assert torch.equal(dense.any(-1), out.crashed)
        crashes += int(out.crashed.sum())
    assert crashes > 0  # the comparison saw real crashes


def test_cutting_in_front_of_a_priority_vehicle_is_dangerous_and_a_violation(net):
    a, b, k = yielding_merge(net)
    w = make_world(net, n=3, envs=1, density=0.0)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0, :2] = True
    w.route[0, :2] = torch.tensor([a, b])
    # about to run its line, fast enough to be past the creep margin (1 m) after the step
    w.s[0, 0], w.v[0, 0] = stop_line(w, 0, 1, a, b, k) - 0.3, 8.0
    w.s[0, 1], w.v[0, 1] = stop_line(w, 1, 0, b, a, k) - 5.0, 8.0  # priority car 5 m away, fast
    w.interaction = w._interact()
    out = w.step(torch.zeros(1, 3))
    assert out.danger[0, 0] and not out.danger[0, 1]
    assert out.yield_violation[0, 0] and not out.yield_violation[0, 1]
    assert 0.0 <= float(out.entry_gap[0, 0]) < 2.0
    assert torch.isnan(out.entry_gap[0, 1])
    # the same move with the priority car far away is neither
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0, :2] = True
    w.route[0, :2] = torch.tensor([a, b])
    w.s[0, 0], w.v[0, 0] = stop_line(w, 0, 1, a, b, k) - 0.3, 8.0
    w.s[0, 1], w.v[0, 1] = 1.0 + 4.5, 0.0
    w.interaction = w._interact()
    out = w.step(torch.zeros(1, 3))
    assert not out.danger[0, 0] and not out.yield_violation[0, 0]
    assert float(out.entry_gap[0, 0]) > 2.0


@pytest.mark.parametrize(("danger_time", "danger"), [(2.0, False), (4.0, True)])
def test_danger_time_sets_the_gap_that_counts_as_dangerous(net, danger_time, danger):
    a, b, k = yielding_merge(net)
    w = make_world(net, n=2, envs=1, density=0.0, danger_time=danger_time)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0] = True
    w.route[0] = torch.tensor([a, b])
    w.s[0, 0], w.v[0, 0] = stop_line(w, 0, 1, a, b, k) - 0.3, 5.0  # about to cross its line
    # priority car expected at the zone in about 3 s (cruising at 5 m/s: 15 m)
    w.s[0, 1], w.v[0, 1] = stop_line(w, 1, 0, b, a, k) - 15.0 - 5.0 * 0.2, 5.0
    w.interaction = w._interact()
    out = w.step(torch.zeros(1, 2))
    assert 2.0 < float(out.entry_gap[0, 0]) < 4.0
    assert bool(out.danger[0, 0]) == danger


def test_standing_still_on_a_clear_road_is_an_event(net):
    w = make_world(net, n=2, envs=1, density=0.0)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0, 0] = True
    w.route[0, 0] = 0
    w.s[0, 0], w.v[0, 0] = 10.0, 0.0
    w.interaction = w._interact()
    out = w.step(torch.zeros(1, 2))
    assert out.standing[0, 0] and not out.standing[0, 1]
    w.v[0, 0] = float(w.cruise[0])
    out = w.step(torch.zeros(1, 2))
    assert not out.standing[0, 0]


def test_no_spawn_into_an_occupied_entry(net):
    w = make_world(net, n=8, envs=4, density=50.0)  # a spawn request at every entry, every step
    w.reset(torch.zeros(4, dtype=torch.bool))
    entry0 = int(w.entry_routes[0, 0, 0])  # env 0, entry 0, its first route
    w.active[:, 0] = True
    w.route[:, 0] = entry0
    w.s[:, 0], w.v[:, 0] = 10.0, 0.0  # a car standing 5.5 m into entry 0
    w.interaction = w._interact()
    for _ in range(20):
        w.step(torch.zeros(w.E, w.N).index_fill_(1, torch.tensor([0]), -5.0))
    others = w.active[:, 1:]
    entries = w.net.entry[w.route[:, 1:]]
    assert others.any()  # the other entries did spawn
    assert not (others & (entries == 0)).any()  # entry 0 stayed blocked


def test_spawn_ahead_places_new_vehicles_part_way_down_a_clear_entry(net):
    entry_len = min(lane.length for lane in net.lanes if lane.name in net.entry_lanes)
    w = make_world(net, n=8, envs=16, seed=1, density=1.0, spawn_ahead=1000.0)
    starts, spawned = [], w.reset()
    for _ in range(150):
        starts.append(w.s[spawned])
        a = idm_accel(w.interaction, w.v, w.target_speed, w.length)
        out = w.step(a)
        assert not out.crashed.any()
        spawned = out.is_init
    starts = torch.cat(starts)
    rear = starts - w.length[0]
    assert rear.min() < 1.0 < 10.0 < rear.max()  # at the start and well down the lane
    assert float(starts.max()) <= entry_len - 10.0  # room left to stop before the line
    # at most 5 m ahead: the draw's bound, not the lane's
    w = make_world(net, n=8, envs=8, seed=1, spawn_ahead=5.0)
    spawned = w.reset()
    s = w.s[spawned]
    assert 0 < float((s - w.length[0]).max()) <= 5.1
    with pytest.raises(ValueError, match="spawn_ahead"):
        make_world(net, spawn_ahead=-1.0)


def test_spawn_ahead_keeps_the_random_stream_of_a_world_without_it(net):
    def trace(**kw):
        w = make_world(net, envs=4, seed=5, density=0.4, **kw)
        w.reset()
        for _ in range(40):
            w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length))
        return torch.where(w.active, w.s, -1.0)

    assert torch.equal(trace(), trace(spawn_ahead=0.0))
    assert not torch.equal(trace(), trace(spawn_ahead=20.0))


def test_short_entry_lanes_use_the_route_map_for_spawn_clearance():
    from microtraffic.sim import RoadNetwork, line

    rn = RoadNetwork()
    rn.add_lane("in", line((-10, 0), (0, 0)), arm=0)
    rn.add_lane("out", line((0, 0), (80, 0)), arm=1)
    rn.connect("in", "out")
    w = World(rn.compile(), [VehicleParams()] * 4, 2, density=50.0,
              generator=torch.Generator().manual_seed(0))
    assert w._short_entries
    w.reset()
    for _ in range(100):
        out = w.step(torch.zeros(2, 4))
        assert not out.crashed.any()
    assert int(w.active.sum()) >= 2


def test_features_describe_the_conflict_ahead(net):
    from microtraffic.sim.features import OWN_FEATURES, features

    a, b, k = yielding_merge(net)
    w = make_world(net, n=2, envs=1, density=0.0)
    w.reset(torch.zeros(1, dtype=torch.bool))
    w.active[0] = True
    w.route[0] = torch.tensor([a, b])
    pa, pb = float(net.c_point[a, b, k]), float(net.c_point[b, a, k])
    w.s[0] = torch.tensor([pa - 12.0, pb - 20.0])
    w.v[0] = torch.tensor([4.0, 8.0])
    w.interaction = w._interact()
    f = features(w)[0]
    entering, circulating = f[0], f[1]
    assert entering[0] == pytest.approx(0.4) and circulating[0] == pytest.approx(0.8)
    assert entering[2] == pytest.approx(12.0 / 50, abs=0.02)
    assert entering[3] == 1 and circulating[3] == 0  # who gives way at the next conflict
    # first neighbour of the entering car: the circulating one, 20 m from the point, priority
    n0 = entering[OWN_FEATURES:OWN_FEATURES + 7]
    assert n0[0] == 1
    assert n0[1] == pytest.approx(20.0 / 50, abs=0.02)
    assert n0[2] == pytest.approx(0.8) and n0[3] == 1
    assert n0[4] == pytest.approx(12.0 / 50, abs=0.02)
    # expected arrival times at the point (s / 10): the circulating car 20/8, the own 12/4
    assert n0[5] == pytest.approx(20.0 / 8.0 / 10, abs=0.005)
    assert n0[6] == pytest.approx(12.0 / 4.0 / 10, abs=0.005)
    assert circulating[OWN_FEATURES + 3] == 0  # seen from the ring, the entering car yields
    assert circulating[OWN_FEATURES + 5] == pytest.approx(12.0 / 4.0 / 10, abs=0.005)


def test_features_give_the_braking_needed_behind_the_leader(net):
    """A follower closing on a slower leader on the same route: the needed deceleration to
    stop behind it should it brake at 2 m/s^2, / 3; the leader, with nobody ahead, needs 0."""
    from microtraffic.sim.features import LEADER_BRAKE, OWN_FEATURES, features, num_features

    a, _, _ = yielding_merge(net)
    w = make_world(net, n=2, envs=3, density=0.0)
    w.reset(torch.zeros(3, dtype=torch.bool))
    w.active[:] = True
    w.route[:] = a
    w.s[:] = torch.tensor([[12.0, 2.0], [30.0, 2.0], [6.5, 2.0]])  # leader, follower
    w.v[:] = torch.tensor([[2.0, 6.0], [0.0, 8.0], [0.0, 8.0]])
    w.interaction = w._interact()
    gap = w.interaction.leader_gap[:, 1]
    assert torch.isinf(w.interaction.leader_gap[:, 0]).all() and torch.isfinite(gap).all()
    assert features(w).shape[-1] == num_features(4)  # an option: off by default
    f = features(w, leader_braking=True)[..., OWN_FEATURES]
    assert features(w, leader_braking=True).shape[-1] == num_features(4, True) == 9 + 7 * 4
    room = gap + w.v[:, 0] ** 2 / (2 * LEADER_BRAKE)
    expected = (w.v[:, 1] ** 2 / (2 * room.clamp_min(0.5)) / 3.0).clamp(0, 1)
    torch.testing.assert_close(f[:, 1], expected)
    assert (f[:, 0] == 0).all()  # no leader
    assert 0 < f[1, 1] < f[0, 1] < 1 and f[2, 1] == 1  # nearer a slow leader: more braking
    # a leader that can brake at 4 m/s^2 leaves less room: more braking needed, and only then
    hard = features(w, leader_braking=True, leader_brake=4.0)[..., OWN_FEATURES]
    room4 = gap + w.v[:, 0] ** 2 / (2 * 4.0)
    torch.testing.assert_close(hard[:, 1], (w.v[:, 1] ** 2 / (2 * room4.clamp_min(0.5))
                                            / 3.0).clamp(0, 1))
    assert hard[0, 1] > f[0, 1] and hard[1, 1] == f[1, 1]  # a stopped leader: no difference
    assert (hard[:, 0] == 0).all()


def test_discrete_idm_picks_the_largest_action_within_the_tolerance():
    from microtraffic.agents.idm import discretise

    values = torch.tensor([-2.0, 0.0, 1.0])
    accel = torch.tensor([[-5.0, -1.0, -0.1, 0.3, 0.9, 3.0]])
    idx = discretise(accel, values, tolerance=0.25)
    assert idx.tolist() == [[0, 0, 1, 1, 2, 2]]
    assert ((values[idx] <= accel + 0.25) | (idx == 0)).all()
