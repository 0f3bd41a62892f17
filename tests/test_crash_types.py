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
    """The recorder, and per slot whether it crashed and whether the world flagged it as run
    into from behind."""
    w.interaction = w._interact()
    rec = CrashRecorder(w)
    crashed = torch.zeros(1, 2, dtype=torch.bool)
    rear_ended = torch.zeros(1, 2, dtype=torch.bool)
    for _ in range(steps):
        out = w.step(torch.zeros(1, 2))
        crashed |= out.crashed
        rear_ended |= out.rear_ended
        rec.observe()
    return rec, crashed, rear_ended


def test_running_into_a_standing_leader_is_a_rear_end_crash_outside_the_junction(net):
    w = empty_world(net)
    place(w, 1, 0, 30.0, 0.0)  # standing on the approach
    place(w, 0, 0, 30.0 - float(w.length[0]) - 3.0, 10.0)  # 3 m behind it at 10 m/s
    rec, crashed, rear_ended = _drive(w, 5)
    assert crashed.all()
    types = rec.result()
    assert (types.rear_end, types.at_conflict, types.other) == (2, 0, 0)
    assert types.in_junction == 0
    assert rec.result(slice(0, 1)).rear_end == 1  # per slot range, as per group
    # the world tells the one run into (slot 1) from the one that ran into it
    assert rear_ended.tolist() == [[False, True]]


def test_a_car_hit_from_behind_inside_its_junction_keeps_the_blame(net):
    a, b, k = merge_conflict(net)
    w = empty_world(net)
    point = float(w.conflicts.point[0, 0, a, b, k])
    place(w, 1, a, point - 1.0, 0.0)  # entering: past its give-way line, stopped short of the ring
    place(w, 0, a, point - 1.0 - float(w.length[0]) - 3.0, 10.0)  # 3 m behind it at 10 m/s
    w.interaction = w._interact()
    assert w.interaction.in_junction[0].tolist() == [False, True]
    rec, crashed, rear_ended = _drive(w, 5)
    assert crashed.all() and rec.result().rear_end == 2
    assert not rear_ended.any()  # it stood where it should not: the crash is its too


def test_two_cars_meeting_at_a_merge_crash_at_a_conflict(net):
    a, b, k = merge_conflict(net)
    w = empty_world(net)
    # both fronts 6 m before the merge point at the same speed: they reach it side by side
    place(w, 1, b, float(w.conflicts.point[0, 0, b, a, k]) - 6.0, 5.0)  # on the ring
    place(w, 0, a, float(w.conflicts.point[0, 0, a, b, k]) - 6.0, 5.0)  # entering
    rec, crashed, rear_ended = _drive(w, 8)
    assert crashed.all()
    types = rec.result()
    assert (types.rear_end, types.at_conflict, types.other) == (0, 2, 0)
    # the entering car had crossed its give-way line (inside the junction); the ring car is
    # counted outside: a junction spans a route from its give-way line to the merge point
    assert (rec.result(slice(0, 1)).in_junction, rec.result(slice(1, 2)).in_junction) == (1, 0)
    assert not rear_ended.any()  # side by side: neither was run into from behind


def test_traffic_metrics_count_every_crash_by_type():
    env = make_roundabout(num_envs=4, seed=0)
    m = traffic_metrics(env, constant_driver(2), steps=150)["car"]  # always accelerate
    assert m.crashed > 10
    assert m.crashed_rear_end + m.crashed_at_conflict + m.crashed_other == m.crashed
    assert 0 <= m.crashed_in_junction <= m.crashed
    assert m.to_dict()["rear_end_share"] == pytest.approx(m.crashed_rear_end / m.crashed)


def test_the_rear_ended_term_takes_the_crash_price_off_the_car_run_into(net):
    from microtraffic.envs.reward import NEUTRAL_WEIGHTS, combine, reward_terms

    w = empty_world(net)
    place(w, 1, 0, 30.0, 0.0)  # standing on the approach
    place(w, 0, 0, 30.0 - float(w.length[0]) - 3.0, 10.0)
    w.interaction = w._interact()
    for _ in range(5):
        out = w.step(torch.zeros(1, 2))
        if out.crashed.any():
            break
    assert out.crashed.all()
    terms = reward_terms(out, w.v, w.target_speed)
    assert terms["rear_ended"].tolist() == [[0.0, 1.0]]
    assert NEUTRAL_WEIGHTS["rear_ended"] == 0  # off unless a style or the env's weights say
    both = combine(terms, {**NEUTRAL_WEIGHTS, "crash": 5.0}).tolist()[0]
    blamed = combine(terms, {**NEUTRAL_WEIGHTS, "crash": 5.0, "rear_ended": 5.0}).tolist()[0]
    assert blamed[0] == pytest.approx(both[0])  # the follower pays the crash in full
    assert blamed[1] == pytest.approx(both[1] + 5.0)  # the car it ran into pays none of it
