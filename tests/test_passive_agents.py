"""Passive agents (Fig. 2.5): background vehicles driven by a frozen learned policy."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from microtraffic import recipes
from microtraffic.a3c import A3C, A3CConfig, load_checkpoint
from microtraffic.agents import IDMPolicy
from microtraffic.envs import make
from microtraffic.nets import traffic_actor_critic
from microtraffic.pretrained import pretrained_path
from microtraffic.sim.features import features, num_features

# the features the shipped model was trained on (with the needed braking behind the leader?)
_TRAINED_LB = bool(load_checkpoint(pretrained_path())["meta"]["env"]["kwargs"].get(
    "leader_braking", False))


def _env(**kw):
    return make("roundabout", num_envs=4, typologies={"car": 4}, background={"car": 4},
                background_policy="pretrained", seed=3, dt=0.4, max_vehicle_steps=150,
                danger_time=4.0, **kw)


@pytest.mark.parametrize(("leader_braking", "leader_brake"),
                         [(False, 2.0), (True, 2.0), (True, 4.0)])
def test_background_vehicles_follow_the_frozen_policy_and_are_no_agents(leader_braking,
                                                                        leader_brake):
    """Whatever the env's own learners observe (a harder-braking leader in their needed
    braking too), the frozen policy reads the features it was trained on."""
    env = _env(background_style={"aggressiveness": 0.2, "target_speed": 7.0},
               leader_braking=leader_braking, leader_brake=leader_brake)
    check_env_specs(env)
    assert env.action_spec["car", "action"].shape == (4, 4)  # learners only
    frozen = recipes.load_policy(pretrained_path(), num_envs=1).actors["car"]
    w, bg = env.world, slice(4, 8)
    td = env.reset()
    asked, wanted = [], []
    for _ in range(60):
        td = IDMPolicy(env)(td)
        a = env._accelerations(td)[:, bg]  # what the env asks of the background slots
        feats = features(w, 4, leader_braking=_TRAINED_LB)[:, bg]
        active = w.active[:, bg]
        style = torch.tensor([0.2, 0.7]).expand(4, 4, 2) * active[..., None]
        obs = torch.cat([feats, style], -1)  # as the style transform shows it
        obs = torch.cat([obs, torch.zeros_like(obs)], 1)  # its nets take 8 slots
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            act = frozen(TensorDict({("car", "observation"): obs}, [4]))["car", "action"][:, :4]
        values = torch.tensor(env.typologies["car"].actions)
        asked.append(a[active])
        wanted.append(values[act][active])
        _, td = env.step_and_maybe_reset(td)
    asked, wanted = torch.cat(asked), torch.cat(wanted)
    assert asked.numel() > 100
    torch.testing.assert_close(asked, wanted)
    assert len(set(asked.tolist())) > 1  # not a constant driver


def test_passive_drivers_complete_trips_and_a3c_trains_only_the_learners():
    env = _env()
    w, bg = env.world, slice(4, 8)
    td = env.reset()
    ended = 0
    for _ in range(300):
        _, td = env.step_and_maybe_reset(IDMPolicy(env)(td))
        ended += int(w.ending[:, bg].sum())
    assert ended > 40  # the frozen policy drives its vehicles through the roundabout
    config = A3CConfig(num_workers=1, n_steps=5, total_frames=400, seed=0,
                       checkpoint_interval=None)
    trainer = A3C(functools.partial(_env), traffic_actor_critic, config, progress=False,
                  logger=None)
    assert set(trainer.global_nets) == {"car"}
    result = trainer.train()
    assert result.updates > 0


@pytest.mark.parametrize("kw,pattern", [
    ({"background_style": {"mood": 1.0}}, r"background_style keys \['mood'\]"),
    ({"neighbours": 2}, f"reads observations of width {num_features(4, _TRAINED_LB) + 2}"),
])
def test_bad_passive_options_are_named(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        env = _env(**kw)
        env.rollout(2, break_when_any_done=False)


def test_background_style_without_a_policy_is_refused():
    with pytest.raises(ValueError, match="background_style needs background_policy"):
        make("roundabout", num_envs=1, background={"car": 2},
             background_style={"aggressiveness": 1.0})
