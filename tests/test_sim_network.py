"""Road network builder and the built-in layouts: geometry, routes, conflicts, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from microtraffic.sim import RoadNetwork, intersection, line, roundabout
from microtraffic.sim.geometry import rectangles_overlap


@pytest.fixture(scope="module", params=["roundabout3", "roundabout4", "intersection"])
def net(request):
    if request.param == "roundabout3":
        return roundabout(arms=3)
    if request.param == "roundabout4":
        return roundabout(arms=4, radius=18.0)
    return intersection()


def test_routes_are_continuous_and_headings_follow_the_path(net):
    for r in range(net.num_routes):
        n = int(net.length[r] / net.ds)
        pts = net.points[r, : n + 1].double()
        step = torch.linalg.norm(pts[1:] - pts[:-1], dim=-1)
        # uniform arc-length sampling: no jumps between consecutive lanes
        assert step.max() < net.ds * 1.01, (r, float(step.max()))
        assert step.min() > net.ds * 0.9, (r, float(step.min()))
        d = pts[1:] - pts[:-1]
        h = torch.atan2(d[:, 1], d[:, 0])
        dh = torch.remainder(h - net.heading[r, :n].double() + math.pi, 2 * math.pi) - math.pi
        assert dh.abs().max() < 1e-3
        # heading changes smoothly: at most the 30 degree angle at which entries meet the ring
        turn = torch.remainder(h[1:] - h[:-1] + math.pi, 2 * math.pi) - math.pi
        assert turn.abs().max() < math.radians(35)


def test_routes_go_from_an_entry_arm_to_another_exit_arm(net):
    arms = {lane.name: lane.arm for lane in net.lanes}
    for lanes in net.route_lanes:
        assert lanes[0].startswith("in") and lanes[-1].startswith("out")
        assert arms[lanes[0]] != arms[lanes[-1]]


def test_roundabout_route_count_and_ring_priority():
    net = roundabout(arms=4)
    assert net.num_routes == 4 * 3
    seen = 0
    for a, b, k in net.c_valid.nonzero().tolist():
        if not net.c_merge[a, b, k]:
            continue
        # at a merge the vehicle coming from its entry arm gives way to the ring
        point = float(net.c_point[a, b, k])
        entering = point == pytest.approx(
            next(lane.length for lane in net.lanes if lane.name == net.route_lanes[a][0])
        )
        assert bool(net.c_yield[a, b, k]) == entering
        assert bool(net.c_yield[a, b, k]) != bool(net.c_yield[b, a, k])
        assert net.c_in[a, b, k] < net.c_point[a, b, k]
        seen += 1
    assert seen > 0


def test_intersection_minor_road_gives_way_to_major_straight():
    net = intersection()
    names = ["_".join(r) for r in net.route_lanes]
    major = names.index("in0_c0s_out2")
    minor = names.index("in1_c1s_out3")
    k = net.c_valid[minor, major].nonzero()[0, 0]
    assert bool(net.c_yield[minor, major, k]) and not bool(net.c_yield[major, minor, k])


def test_builder_lets_a_plugin_add_a_layout_in_a_few_lines():
    net = RoadNetwork()
    net.add_lane("in0", line((-40, 0), (0, 0)), arm=0)
    net.add_lane("in1", line((0, -40), (0, 0)), arm=1)
    net.add_lane("out", line((0, 0), (40, 0)), arm=2, priority=1)
    net.connect("in0", "out")
    net.connect("in1", "out")
    net.give_way("in1", to="in0")
    c = net.compile()
    assert c.num_routes == 2
    a, b = 0, 1  # in0 -> out, in1 -> out
    assert bool(c.c_valid[a, b].any())
    assert not bool(c.c_yield[a, b, 0]) and bool(c.c_yield[b, a, 0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": 0.0}, "radius must be > 0"),
        ({"radius": -3.0}, "radius must be > 0"),
        ({"arms": 1}, "arms must be an integer >= 2"),
        ({"arms": 4, "radius": 5.0}, "too small"),
        ({"arm_length": 5.0}, "arm_length"),
    ],
)
def test_bad_roundabout_parameters_fail_clearly(kwargs, match):
    with pytest.raises(ValueError, match=match):
        roundabout(**kwargs)


def test_bad_builder_input_fails_clearly():
    net = RoadNetwork()
    net.add_lane("a", line((0, 0), (10, 0)))
    net.add_lane("b", line((20, 0), (30, 0)))
    with pytest.raises(ValueError, match="apart"):
        net.connect("a", "b")
    with pytest.raises(KeyError, match="unknown lane 'zz'"):
        net.connect("a", "zz")
    with pytest.raises(ValueError, match="already exists"):
        net.add_lane("a", line((0, 0), (1, 0)))
    with pytest.raises(ValueError, match="at least 2 points"):
        net.add_lane("c", [[0.0, 0.0]])


def test_rectangle_overlap_matches_simple_cases():
    centre = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [0.0, 1.5], [10.0, 10.0]]])
    heading = torch.tensor([[0.0, 0.0, math.pi / 2, 0.3]])
    hl = torch.full((4,), 2.25)
    hw = torch.full((4,), 0.9)
    ov = rectangles_overlap(centre, heading, hl, hw)[0]
    assert ov[0, 1] and ov[1, 0]  # bumper to bumper overlap (4 m < 4.5 m)
    assert ov[0, 2]  # rotated car overlapping the first one's side
    assert not ov[0, 3] and not ov[3, 0]
    assert not ov.diagonal().any()
    # touching corners of rotated boxes: 45 degrees apart, separated along the diagonal
    far = torch.tensor([[[0.0, 0.0], [3.2, 3.2]]])
    ov2 = rectangles_overlap(far, torch.tensor([[0.0, math.pi / 4]]), hl[:2], hw[:2])[0]
    assert not ov2[0, 1]


def test_entry_lanes_carry_a_design_demand():
    rn = RoadNetwork()
    rn.add_lane("a", line((-50, 0), (0, 0)), arm=0, demand=450)
    rn.add_lane("b", line((0, -50), (0, 0)), arm=1)
    rn.add_lane("out", line((0, 0), (50, 0)), arm=2)
    rn.connect("a", "out")
    rn.connect("b", "out")
    net = rn.compile()
    assert net.entry_lanes == ["a", "b"]
    assert net.entry_demand == (450.0, None)
    assert intersection().entry_demand == (200.0, 100.0, 200.0, 100.0)
    assert roundabout().entry_demand == (None, None, None)
    with pytest.raises(ValueError, match="demand must be >= 0"):
        rn.add_lane("c", line((0, 0), (1, 1)), demand=-5)
