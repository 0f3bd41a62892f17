"""PettingZoo face: the official parallel API and seed tests, vehicles coming and going, strict
infos, and the fixed-slot mode for vector-env tools."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import parallel_api_test, parallel_seed_test

from microtraffic import envs
from microtraffic.envs.pettingzoo_face import make_pettingzoo
from microtraffic.sim.features import num_features

INFO_KEYS = {"speed", "arrived", "crashed", "timed_out", "travel_time", "entry_gap"}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_parallel_api_test_passes(scenario):
    env = envs.make_pettingzoo(scenario, max_steps=100, seed=0, density=0.5)
    parallel_api_test(env, num_cycles=120)


@pytest.mark.parametrize("agent_mode", ["vehicles", "slots"])
@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_parallel_seed_test_passes(scenario, agent_mode):
    parallel_seed_test(lambda: make_pettingzoo(scenario, max_steps=60, seed=0, density=0.5,
                                               agent_mode=agent_mode))


def _run(env, steps, seed, action=None):
    """Every output of ``steps`` steps with seeded random (or constant) actions."""
    rng = np.random.default_rng(seed)
    outputs = [env.reset(seed=seed)]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: int(rng.integers(3)) if action is None else action for a in env.agents}
        outputs.append(env.step(actions))
    return outputs


@pytest.mark.parametrize("agent_mode", ["vehicles", "slots"])
def test_same_seed_same_run_infos_included(agent_mode):
    """parallel_seed_test stops after its first step; this compares 150 steps, infos too (a NaN
    in them, as the env's 'not measured' travel_time and entry_gap, would never compare equal)."""
    runs = [_run(make_pettingzoo("roundabout", max_steps=150, density=0.5,
                                 agent_mode=agent_mode), 150, seed=7) for _ in range(2)]
    assert len(runs[0]) == 151
    assert data_equivalence(runs[0], runs[1], exact=True)
    other = _run(make_pettingzoo("roundabout", max_steps=150, density=0.5,
                                 agent_mode=agent_mode), 150, seed=8)
    assert not data_equivalence(runs[0], other)


def test_infos_have_fixed_keys_and_finite_values():
    env = make_pettingzoo("roundabout", max_steps=300, density=0.6)
    ended, gaps = [], []
    for out in _run(env, 300, seed=2, action=2)[1:]:
        obs, rew, term, trunc, infos = out
        for name, info in infos.items():
            assert set(info) == INFO_KEYS, name
            assert all(not (isinstance(v, float) and math.isnan(v)) for v in info.values())
            assert math.isfinite(info["travel_time"]) and info["travel_time"] >= 0
            if math.isfinite(info["entry_gap"]):
                gaps.append(info["entry_gap"])
            if term[name] or trunc[name]:
                ended.append(info)
    arrived = [i for i in ended if i["arrived"]]
    assert len(arrived) > 20 and len(gaps) > 10
    # a trip's time is its steps on the road times dt: a few dozen steps at dt = 0.2 s
    assert all(5.0 < i["travel_time"] < 60.0 for i in arrived)
    assert all(g >= 0 for g in gaps)


def test_travel_time_and_entry_gap_match_the_torchrl_face():
    """At a vehicle's end, ``travel_time`` is the env's; a finite ``entry_gap`` is the env's
    (the same seed and actions drive the same world through both faces)."""
    par = make_pettingzoo("roundabout", max_steps=200, density=0.6)
    par.reset(seed=4)
    env = envs.make("roundabout", num_envs=1, density=0.6, seed=4)
    td = env.rollout(199, lambda td: td.set(("car", "action"), torch.full((1, 8), 2)),
                     break_when_any_done=False)
    info = td["next", "car", "info"]
    checked_travel = checked_gap = 0
    for t in range(199):
        _, _, term, trunc, infos = par.step({a: 2 for a in par.agents})
        travel, gap = info["travel_time"][0, t, :, 0], info["entry_gap"][0, t, :, 0]
        ended = sorted(i["travel_time"] for a, i in infos.items() if term[a] or trunc[a])
        assert ended == pytest.approx(sorted(travel[~torch.isnan(travel)].tolist()), abs=1e-4)
        pz_gaps = sorted(i["entry_gap"] for i in infos.values() if math.isfinite(i["entry_gap"]))
        assert pz_gaps == pytest.approx(sorted(gap[~torch.isnan(gap)].tolist()), abs=1e-5)
        checked_travel += len(ended)
        checked_gap += len(pz_gaps)
    assert checked_travel > 10 and checked_gap > 10


def test_agents_come_and_go_with_unique_names():
    env = envs.make_pettingzoo("roundabout", max_steps=200, seed=1, density=0.6)
    obs, _ = env.reset(seed=1)
    seen, finished = set(env.agents), set()
    assert set(obs) == set(env.agents)
    for _ in range(200):
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rew, term, trunc, info = env.step(actions)
        for a in env.agents:
            assert a not in finished
        finished |= {a for a in term if term[a] or trunc[a]}
        seen |= set(env.agents)
        if not env.agents:
            break
    assert len(seen) > 8  # more vehicles than slots came through
    assert any(i["arrived"] for i in info.values()) or len(finished) > 8
    assert not env.agents  # the horizon truncates everybody


def test_reset_answers_every_possible_agent_but_lists_the_live_ones():
    env = make_pettingzoo("roundabout", max_steps=40, seed=0)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == set(env.agents) and 0 < len(env.agents) <= 8
    absent = next(a for a in env.possible_agents if a not in env.agents)
    assert absent not in obs
    assert np.array_equal(obs[absent], np.zeros(num_features(4), np.float32))
    assert infos[absent] == {"speed": 0.0, "arrived": False, "crashed": False,
                             "timed_out": False, "travel_time": 0.0, "entry_gap": math.inf}
    with pytest.raises(KeyError):
        obs["nobody_3"]


def test_parallel_api_test_passes_in_raster_mode():
    env = envs.make_pettingzoo("roundabout", max_steps=40, seed=0, obs_mode="raster",
                               raster_frames=2, typologies={"car": 4})
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=0)
    name, first = next(iter(obs.items()))
    assert first["pixels"].shape == (5, 84, 84) and first["observation"].shape == (4,)
    assert env.observation_space(name).contains(first) and first["pixels"].any()


def test_pettingzoo_face_rejects_batched_worlds_and_unknown_modes():
    with pytest.raises(ValueError, match="num_envs=4"):
        envs.make_pettingzoo("roundabout", num_envs=4)
    with pytest.raises(ValueError, match="agent_mode"):
        envs.make_pettingzoo("roundabout", agent_mode="lanes")


# ---------------------------------------------------------------------- fixed slots
def test_slots_are_fixed_agents_with_a_done_per_vehicle():
    """The slot face runs the same world as the vehicle face: with the same seed and actions,
    every step ends as many vehicles and pays the same rewards; an ended vehicle's slot stays an
    agent, observes zeros and earns 0 until the next vehicle spawns there."""
    slots = make_pettingzoo("roundabout", max_steps=200, density=0.6, agent_mode="slots")
    vehicles = make_pettingzoo("roundabout", max_steps=200, density=0.6)
    assert slots.possible_agents == [f"car_{i}" for i in range(8)]
    a_runs, b_runs = _run(slots, 200, seed=3, action=2), _run(vehicles, 200, seed=3, action=2)
    assert len(a_runs) == len(b_runs) == 201
    obs, infos = a_runs[0]
    assert set(obs) == set(slots.possible_agents)
    empty_after_end = per_slot_ends = 0
    was_done = dict.fromkeys(slots.possible_agents, False)
    for (o, r, te, tr, i), (_, r2, te2, tr2, _) in zip(a_runs[1:-1], b_runs[1:-1]):
        assert set(o) == set(r) == set(te) == set(i) == set(slots.possible_agents)
        assert sum(te.values()) + sum(tr.values()) == sum(te2.values()) + sum(tr2.values())
        assert sum(r.values()) == pytest.approx(sum(r2.values()), abs=1e-5)
        for a in slots.possible_agents:
            if not i[a]["present"]:
                assert not o[a].any() and r[a] == 0.0 and not (te[a] or tr[a])
            if was_done[a]:  # the step after a vehicle's end: its slot is empty
                assert not i[a]["present"] and not o[a].any()
                empty_after_end += 1
            if te[a] or tr[a]:
                assert i[a]["present"]
                per_slot_ends += 1
            was_done[a] = te[a] or tr[a]
    assert per_slot_ends >= 10 and empty_after_end == per_slot_ends
    *_, (o, r, te, tr, i) = a_runs
    assert all(te[a] or tr[a] for a in slots.possible_agents) and not slots.agents  # horizon


def test_slots_are_not_a_strict_parallel_env():
    """On purpose (docs/simulator.md): a slot goes on after its vehicle's done, which the strict
    API refuses; the vehicle face is the strict one."""
    env = make_pettingzoo("roundabout", max_steps=200, seed=0, density=0.6, agent_mode="slots")
    with pytest.raises(AssertionError, match=r"'car_\d'.* != "):  # agents != live agents
        parallel_api_test(env, num_cycles=200)


def test_slots_pass_through_supersuit_vector_wrappers():
    ss = pytest.importorskip("supersuit")
    par = make_pettingzoo("roundabout", max_steps=100, seed=0, density=0.6, agent_mode="slots")
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(par), 2, num_cpus=0,
                                 base_class="gymnasium")
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (16, num_features(4)) and venv.num_envs == 16
    dones = world_resets = 0
    for t in range(1, 251):
        obs, rew, term, trunc, infos = venv.step(np.full(16, 2))
        assert obs.shape == (16, num_features(4))
        assert rew.shape == term.shape == trunc.shape == (16,)
        if (term | trunc).all():
            world_resets += 1  # the horizon: every slot truncated, both worlds reset
            assert t % 100 == 0 and all("terminal_observation" in i for i in infos)
        else:
            dones += int((term | trunc).sum())
    assert world_resets == 2 and dones >= 10
