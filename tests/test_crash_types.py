"""Crashed vehicles classified by type (rear-end, at a conflict zone) and place."""

from __future__ import annotations

import pytest
import torch
from traffic_helpers import constant_driver, empty_world, merge_conflict, place

from microtraffic.envs.traffic import make_roundabout
from microtraffic.eval import traffic_metrics
from microtraffic.eval.crashes import CrashRecorder
from microtraffic.sim import roundabout


@pytest.fixture(scope="module")
def net():
    return roundabout(arms=3)




def _drive(w, steps):
    w.interaction = w._interact()
    rec = CrashRecorder(w)
    crashed = torch.zeros(1, 2, dtype=torch.bool)
    for _ in range(steps):
        crashed |= w.step(torch.zeros(1, 2)).crashed
        rec.observe()
    return rec, crashed


def test_running_into_a_standing_leader_is_a_rear_end_crash_outside_the_junction(net):
    w = empty_world(net)
    place(w, 1, 0, 30.0, 0.0)  # standing on the approach
    place(w, 0, 0, 30.0 - float(w.length[0]) - 3.0, 10.0)  # 3 m behind it at 10 m/s
    rec, crashed = _drive(w, 5)
    assert crashed.all()
    types = rec.result()
    assert (types.rear_end, types.at_conflict, types.other) == (2, 0, 0)
    assert types.in_junction == 0
    assert rec.result(slice(0, 1)).rear_end == 1  # per slot range, as per group


def test_two_cars_meeting_at_a_merge_crash_at_a_conflict(net):
    a, b, k = merge_conflict(net)
    w = empty_world(net)
    # both fronts 6 m before the merge point at the same speed: they reach it side by side
    place(w, 1, b, float(w.conflicts.point[0, 0, b, a, k]) - 6.0, 5.0)  # on the ring
    place(w, 0, a, float(w.conflicts.point[0, 0, a, b, k]) - 6.0, 5.0)  # entering
    rec, crashed = _drive(w, 8)
    assert crashed.all()
    types = rec.result()
    assert (types.rear_end, types.at_conflict, types.other) == (0, 2, 0)
    # the entering car had crossed its give-way line (inside the junction); the ring car is
    # counted outside: a junction spans a route from its give-way line to the merge point
    assert (rec.result(slice(0, 1)).in_junction, rec.result(slice(1, 2)).in_junction) == (1, 0)


def test_traffic_metrics_count_every_crash_by_type():
    env = make_roundabout(num_envs=4, seed=0)
    m = traffic_metrics(env, constant_driver(2), steps=150)["car"]  # always accelerate
    assert m.crashed > 10
    assert m.crashed_rear_end + m.crashed_at_conflict + m.crashed_other == m.crashed
    assert 0 <= m.crashed_in_junction <= m.crashed
    assert m.to_dict()["rear_end_share"] == pytest.approx(m.crashed_rear_end / m.crashed)
