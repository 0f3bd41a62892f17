"""PettingZoo face: the official parallel API test, and vehicles coming and going."""

from __future__ import annotations

import pytest
from pettingzoo.test import parallel_api_test

from microtraffic import envs


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_parallel_api_test_passes(scenario):
    env = envs.make_pettingzoo(scenario, max_steps=100, seed=0, density=0.5)
    parallel_api_test(env, num_cycles=120)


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


def test_parallel_api_test_passes_in_raster_mode():
    env = envs.make_pettingzoo("roundabout", max_steps=40, seed=0, obs_mode="raster",
                               raster_frames=2, typologies={"car": 4})
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=0)
    first = next(iter(obs.values()))
    assert first["pixels"].shape == (5, 84, 84) and first["observation"].shape == (4,)


def test_pettingzoo_face_rejects_batched_worlds():
    with pytest.raises(ValueError, match="num_envs=4"):
        envs.make_pettingzoo("roundabout", num_envs=4)
