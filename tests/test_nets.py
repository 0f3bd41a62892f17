"""Default nets: discrete and bounded-continuous policies, single- and multi-agent."""

from __future__ import annotations

import pytest
import torch

from microtraffic.envs import make
from microtraffic.nets import mlp_actor_critic, multiagent_mlp_actor_critic
from microtraffic.objectives import A3CLoss


def test_continuous_policy_stays_in_bounds_and_trains():
    env = make("gym", id="Pendulum-v1", num_envs=3)
    actor, critic = mlp_actor_critic(env)
    with torch.no_grad():
        batch = env.rollout(8, actor, break_when_any_done=False)
    assert batch["action"].abs().max() <= 2.0  # Pendulum's torque bound
    out = A3CLoss(actor, critic)(batch)
    assert torch.isfinite(out["entropy"])  # TanhNormal: a Monte-Carlo estimate
    A3CLoss.total(out).backward()
    assert all(p.grad is not None for p in actor.parameters())


def test_multiagent_continuous_traffic_policy():
    env = make("roundabout", num_envs=2, typologies={"car": 3}, action_mode="continuous")
    actor, _ = multiagent_mlp_actor_critic(env)["car"]
    td = actor(env.reset())
    spec = env.full_action_spec["car", "action"]
    assert spec.is_in(td["car", "action"])


def test_flat_observation_required():
    env = make("roundabout", num_envs=1)
    with pytest.raises(ValueError, match="expects a flat vector"):
        mlp_actor_critic(env, observation_key=("car", "observation"))
