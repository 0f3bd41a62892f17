"""Surrogate safety measures (PET, minimum TTC) against hand-computed timings."""

from __future__ import annotations

import math

import pytest
import torch
from traffic_helpers import constant_driver, empty_world, merge_conflict, place

from microtraffic.agents import IDMParams, IDMPolicy
from microtraffic.envs.traffic import make_roundabout
from microtraffic.eval import traffic_metrics
from microtraffic.eval.metrics import gap_share_below
from microtraffic.eval.safety import HORIZON, SafetyMeasures, SafetyRecorder
from microtraffic.sim import roundabout


@pytest.fixture(scope="module")
def net():
    return roundabout(arms=3)




@pytest.mark.parametrize("lag", [0.8, 2.5])
def test_pet_is_the_time_between_one_rear_clearing_and_the_other_front_arriving(net, lag):
    a, b, k = merge_conflict(net)
    w = empty_world(net)
    p_ring = float(w.conflicts.point[0, 0, b, a, k])
    p_entry = float(w.conflicts.point[0, 0, a, b, k])
    L, v = float(w.length[0]), 5.0
    # the ring car's rear clears the merge point at t = 1 s; the entering car arrives lag later
    place(w, 1, b, p_ring + L - 1.0 * v, v)
    place(w, 0, a, p_entry - (1.0 + lag) * v, v)
    w.interaction = w._interact()
    rec = SafetyRecorder(w)
    for _ in range(int((2.0 + lag) / w.dt) + 2):
        w.step(torch.zeros(1, 2))
        rec.observe()
    m = rec.result()
    assert m.pet.numel() == 1
    assert float(m.pet[0]) == pytest.approx(lag, abs=1e-3)
    assert float(rec.result(slice(1, 2)).pet.numel()) == 0  # credited to the second vehicle


def test_min_ttc_is_the_gap_over_the_closing_speed(net):
    w = empty_world(net)
    route = 0
    place(w, 1, route, 30.0, 3.0)  # the leader, slower
    place(w, 0, route, 30.0 - w.length[0].item() - 12.0, 5.0)  # 12 m behind, 2 m/s faster
    w.interaction = w._interact()
    rec = SafetyRecorder(w)
    steps = 10
    for _ in range(steps):
        w.step(torch.zeros(1, 2))
        rec.observe()
    ttc = rec.result(slice(0, 1)).min_ttc
    assert ttc.numel() == 1  # a trip under way counts, with its minimum so far
    assert float(ttc[0]) == pytest.approx((12.0 - 2.0 * steps * w.dt) / 2.0, abs=1e-3)
    lead = rec.result(slice(1, 2)).min_ttc
    assert float(lead[0]) == HORIZON  # nobody ahead of the leader


def test_summary_shares_and_histograms():
    m = SafetyMeasures(pet=torch.tensor([0.0, 1.0, 2.0, 12.0]), min_ttc=torch.tensor([10.0]))
    s = m.summary()
    assert s["pet_events"] == 4 and s["pet_below_1_5s"] == 0.5
    assert s["ttc_below_1_5s"] == 0.0
    assert sum(s["pet_histogram"]) == 4 and s["pet_histogram"][-1] == 1
    empty = SafetyMeasures(pet=torch.zeros(0), min_ttc=torch.zeros(0)).summary()
    assert math.isnan(empty["pet_below_1_5s"]) and empty["pet_histogram"] == [0] * 20


@pytest.fixture(scope="module")
def idm_and_reckless():
    """IDM and an always-accelerating driver on the same roundabouts, 300 steps each."""
    env = make_roundabout(num_envs=4, dt=0.4, max_vehicle_steps=150, seed=0)
    idm = traffic_metrics(env, IDMPolicy(env, IDMParams()), 300)["car"]
    env = make_roundabout(num_envs=4, dt=0.4, max_vehicle_steps=150, seed=0)
    reckless = traffic_metrics(env, constant_driver(2), 300)["car"]
    return idm, reckless


def test_idm_keeps_clear_of_conflicts_that_random_driving_creates(idm_and_reckless):
    idm, reckless = idm_and_reckless
    assert idm.pet_events > 100 and idm.ttc_vehicles > 100
    assert idm.pet_below_1_5s < 0.01 and idm.ttc_below_1_5s < 0.02
    assert reckless.pet_below_1_5s > idm.pet_below_1_5s + 0.05
    assert reckless.ttc_below_1_5s > idm.ttc_below_1_5s + 0.05


def test_the_accepted_gap_histogram_tells_the_short_gaps_from_the_mean(idm_and_reckless):
    idm, reckless = idm_and_reckless
    for m in (idm, reckless):
        assert len(m.entry_gap_histogram) == 20 and sum(m.entry_gap_histogram) > 30
        assert m.to_dict()["entry_gap_histogram"] == m.entry_gap_histogram  # in metrics.json
    # IDM waits for its critical gap; always accelerating takes whatever comes
    assert reckless.entry_gap_share_below(2.0) > idm.entry_gap_share_below(2.0) + 0.1
    assert gap_share_below([2, 1, 1] + [0] * 17, 1.0) == 0.75
    assert math.isnan(gap_share_below([0] * 20, 4.0))
    for bad in (1.2, 0.0, 10.0):
        with pytest.raises(ValueError, match=rf"seconds={bad!r}; expected a multiple of 0.5"):
            idm.entry_gap_share_below(bad)
