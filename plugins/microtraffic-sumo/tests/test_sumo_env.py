"""The SUMO env's TorchRL face: the built-in roundabout's keys and specs, external control,
the life cycle of a slot, resets by reloading, seeded demand, styles as vTypes."""

from __future__ import annotations

import math

import pytest
import torch
from microtraffic_sumo import process_counts, style_attributes
from microtraffic_sumo.env import _libsumo
from microtraffic_sumo.state import events
from microtraffic_sumo.vtypes import LEARNER_TYPE
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from microtraffic import plugins
from microtraffic.envs import make
from microtraffic.envs.reward import REWARD_TERMS
from microtraffic.sim import layouts
from microtraffic.sim.vehicle import VehicleParams
from microtraffic.sim.world import World, WorldConfig
from microtraffic.transforms.style import DrivingStyle


def _spec_table(spec) -> dict:
    return {k: (tuple(v.shape), v.dtype, type(v).__name__)
            for k, v in spec.items(True, True)}


def test_registered_through_entry_points_with_checked_kwargs():
    assert {"sumo", "sumo-roundabout"} <= set(plugins.names(plugins.ENVS))
    with pytest.raises(ValueError, match="did you mean 'density'"):
        make("sumo-roundabout", densty=0.2)


def test_specs_are_the_builtin_roundabouts(roundabout):
    env = roundabout(typologies={"car": 8})
    ref = make("roundabout", num_envs=1, typologies={"car": 8}, obs_mode="features", dt=0.4)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec",
                 "full_done_spec"):
        assert _spec_table(getattr(env, name)) == _spec_table(getattr(ref, name)), name
    check_env_specs(env)
    styled = TransformedEnv(env, DrivingStyle(seed=0))
    check_env_specs(styled)  # the style transform finds is_init, mask and reward_terms
    td = styled.reset()
    assert td["car", "observation"].shape == (1, 8, 36 + 2)


def test_learners_follow_the_chosen_acceleration(roundabout):
    """Speed mode off: a learner's speed changes by exactly a * dt per decision, SUMO moves it
    by the trapezoid (v0 + v1) dt / 2, and it ignores the right of way (it does not stop)."""
    env = roundabout(typologies={"car": 1}, density=0.0, seed=1)
    ls = _libsumo()
    td = env.reset()  # one arrival per entry at a reset; with one slot, one car
    vid = env._slot_vid[0]
    assert vid is not None and ls.vehicle.getTypeID(vid) == LEARNER_TYPE
    assert ls.vehicle.getSpeedMode(vid) == 0
    v, s = float(env.state.v[0, 0]), float(env.state.s[0, 0])
    checked = 0
    for _ in range(12):
        td["car", "action"] = torch.tensor([[2]])  # +1 m/s^2
        td = env.step_and_maybe_reset(td)[1]
        if not bool(td["car", "mask"][0, 0]):
            break
        v1, s1 = float(env.state.v[0, 0]), float(env.state.s[0, 0])
        assert v1 == pytest.approx(min(v + 1.0 * env.dt, 14.0), abs=1e-4)
        assert ls.vehicle.getSpeed(vid) == pytest.approx(v1, abs=1e-4)
        assert s1 - s == pytest.approx(0.5 * (v + v1) * env.dt, abs=0.02)
        v, s = v1, s1
        checked += 1
    assert checked >= 10 and v > 9.0


def test_slot_life_cycle_and_reward_terms(roundabout):
    """As in microtraffic: done ends the mask in that step, the slot is empty (zeros, no
    reward) for at least a step, a new vehicle starts with is_init and mask; goal and crash
    terms are +1 and -1 exactly where vehicles arrived and crashed."""
    env = roundabout(typologies={"car": 6}, seed=2, density=0.6)
    td = env.reset()
    steps = []
    for _ in range(150):
        td["car", "action"] = torch.full((1, 6), 2)  # full throttle: arrivals and crashes
        out, td = env.step_and_maybe_reset(td)
        steps.append(out["next"])
    run = torch.stack(steps, 1)[0]  # [T, n]
    g = run["car"]
    done, mask = g["done"].squeeze(-1), g["mask"]
    init = g["is_init"].squeeze(-1)
    arrived, crashed = g["info", "arrived"].squeeze(-1), g["info", "crashed"].squeeze(-1)
    assert int(arrived.sum()) >= 10 and int(crashed.sum()) >= 2
    assert not bool((done & mask).any())
    assert bool((init <= mask).all())
    empty = ~mask[1:] & ~done[1:] & done[:-1]  # the step after an end
    assert bool(empty.equal(done[:-1]))  # a slot is always empty right after its vehicle
    assert not bool(init[1:][done[:-1]].any())  # nobody spawns there in that step
    assert float(g["observation"][1:][done[:-1]].abs().sum()) == 0.0
    assert float(g["reward"][1:][done[:-1]].abs().sum()) == 0.0
    assert set(g["reward_terms"].keys()) == set(REWARD_TERMS)
    torch.testing.assert_close(g["reward_terms", "goal"].squeeze(-1), arrived.float())
    torch.testing.assert_close(g["reward_terms", "crash"].squeeze(-1), -crashed.float())
    assert bool((g["terminated"].squeeze(-1) == (arrived | crashed)).all())
    travel = g["info", "travel_time"].squeeze(-1)
    assert bool(torch.isfinite(travel[done]).all()) and bool(torch.isnan(travel[~done]).all())


def test_timeouts_truncate_and_leave_sumo(roundabout):
    env = roundabout(typologies={"car": 3}, seed=0, density=0.0, max_vehicle_steps=8)
    ls = _libsumo()
    td = env.reset()
    vids = [v for v in env._slot_vid[:3] if v is not None]
    assert len(vids) == 3
    for i in range(8):  # as in microtraffic: max_vehicle_steps=8 truncates at the 8th step
        td["car", "action"] = torch.zeros(1, 3, dtype=torch.long)  # brake to a standstill
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next", "car"]
        if i < 7:
            assert not bool(nxt["done"].any())
    assert bool(nxt["truncated"].all()) and not bool(nxt["terminated"].any())
    assert bool(nxt["info", "timed_out"].all())
    assert set(vids) <= set(ls.vehicle.getIDList())  # still there in the step they ended
    td["car", "action"] = torch.zeros(1, 3, dtype=torch.long)
    env.step_and_maybe_reset(td)
    assert not set(vids) & set(ls.vehicle.getIDList())  # and gone at the next one


def test_resets_reload_sumo_and_restart_the_clock(roundabout):
    env = roundabout(typologies={"car": 4}, seed=5)
    ls = _libsumo()
    env.reset()
    before = process_counts()
    for _ in range(3):
        td = env.reset()
        for _ in range(5):
            td["car", "action"] = torch.ones(1, 4, dtype=torch.long)
            td = env.step_and_maybe_reset(td)[1]
        assert ls.simulation.getTime() == pytest.approx(0.1 + 5 * env.dt, abs=1e-6)
    after = process_counts()
    assert after["starts"] == before["starts"]  # SUMO was never started again
    assert after["loads"] == before["loads"] + 3


def test_same_seed_same_arrivals_whoever_drives(roundabout):
    logs = []
    for drivers, seed in (("learned", 7), ("sumo", 7), ("learned", 8)):
        env = roundabout(typologies={"car": 4}, seed=seed, drivers=drivers)
        td = env.reset()
        for _ in range(60):
            td["car", "action"] = torch.full((1, 4), 2)
            td = env.step_and_maybe_reset(td)[1]
        logs.append(list(env.arrival_log))
        env.close()
    assert len(logs[0]) >= 20
    n = min(len(x) for x in logs[:2])
    assert logs[0][:n] == logs[1][:n]
    assert logs[0][:10] != logs[2][:10]


def test_sumo_drivers_get_the_styles_vtypes(roundabout):
    """drivers="sumo": the slots are SUMO drivers whose vType carries the style the
    transform drew (accel, decel, tau, minGap, speedFactor, impatience)."""
    base = roundabout(typologies={"car": 3}, seed=4, drivers="sumo", density=0.0)
    env = TransformedEnv(base, DrivingStyle(fixed={"aggressiveness": 1.0, "target_speed": 6.0},
                                            seed=0))
    ls = _libsumo()
    td = env.reset()
    td["car", "action"] = torch.zeros(1, 3, dtype=torch.long)  # ignored: SUMO drives
    env.step_and_maybe_reset(td)
    want = style_attributes(1.0, 6.0, speed_limit=14.0)
    vids = [v for v in base._slot_vid[:3] if v is not None]
    assert vids
    for vid in vids:
        assert ls.vehicle.getSpeedMode(vid) != 0  # SUMO's own driver
        assert ls.vehicle.getAccel(vid) == pytest.approx(want["accel"])
        assert ls.vehicle.getDecel(vid) == pytest.approx(want["decel"])
        assert ls.vehicle.getTau(vid) == pytest.approx(want["tau"])
        assert ls.vehicle.getMinGap(vid) == pytest.approx(want["minGap"])
        assert ls.vehicle.getSpeedFactor(vid) == pytest.approx(6.0 / 14.0, rel=1e-3)  # 4 digits
        assert ls.vehicle.getImpatience(vid) == pytest.approx(want["impatience"])
    calm = style_attributes(0.0, 6.0, speed_limit=14.0)
    assert calm["tau"] > want["tau"] and calm["jmTimegapMinor"] > want["jmTimegapMinor"]


def test_driving_events_are_the_worlds():
    """The env's copy of the world's events (danger, yield violation, standing, entry gap)
    equals microtraffic's on a microtraffic world, step by step."""
    net = layouts.roundabout()
    gen = torch.Generator().manual_seed(0)
    world = World(net, [VehicleParams()] * 8, 16, WorldConfig(dt=0.4, density=0.6,
                                                              danger_time=4.0), generator=gen)
    world.reset()
    seen = {"danger": 0, "standing": 0, "gap": 0}
    for _ in range(120):
        s_prev = world.s.clone()
        accel = torch.tensor([-2.0, 0.0, 1.0])[torch.randint(0, 3, (16, 8), generator=gen)]
        out = world.step(accel)
        danger, violation, standing, gap = events(world.interaction, world.s, s_prev, world.v,
                                                  out.acted, world.danger_time,
                                                  world.violation_brake)
        assert torch.equal(danger, out.danger)
        assert torch.equal(violation, out.yield_violation)
        assert torch.equal(standing, out.standing)
        torch.testing.assert_close(gap, out.entry_gap, equal_nan=True)
        seen["danger"] += int(danger.sum())
        seen["standing"] += int(standing.sum())
        seen["gap"] += int((~torch.isnan(gap)).sum())
    assert min(seen.values()) > 0, seen
    assert not math.isnan(float(world.s.sum()))
