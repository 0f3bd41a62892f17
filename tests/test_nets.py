"""Default nets: discrete and bounded-continuous policies, single- and multi-agent."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from microtraffic import transforms
from microtraffic.a3c import ActorCritic
from microtraffic.envs import make
from microtraffic.film import FiLMMLP
from microtraffic.nets import mlp_actor_critic, multiagent_mlp_actor_critic
from microtraffic.objectives import A3CLoss


def _fit(actor, critic, batch, steps=20, lr=3e-3):
    """``steps`` Adam steps of the A3C loss (no entropy bonus: exact, not Monte-Carlo) on the
    fixed ``batch``; returns the losses and the policy's mode before and after."""
    loss = A3CLoss(actor, critic, entropy_coeff=0.0)
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=lr)

    def measure():
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = loss(batch)
            mode = actor(batch.clone())["action"].mean()
        return float(out["loss_objective"]), float(out["loss_critic"]), float(mode)

    before = measure()
    for _ in range(steps):
        opt.zero_grad()
        A3CLoss.total(loss(batch)).backward()
        opt.step()
    return before, measure()


def test_continuous_policy_stays_in_bounds_and_trains():
    torch.manual_seed(0)
    env = make("gym", id="Pendulum-v1", num_envs=3)
    env.set_seed(0)
    actor, critic = mlp_actor_critic(env)
    with torch.no_grad():
        batch = env.rollout(8, actor, break_when_any_done=False)
    assert batch["action"].abs().max() <= 2.0  # Pendulum's torque bound
    out = A3CLoss(actor, critic)(batch)
    assert torch.isfinite(out["entropy"])  # TanhNormal: a Monte-Carlo estimate
    # a fixed batch: every step took the torque 1.5 with the advantage +1 (or -1), and the value
    # targets are a function of the state the critic can fit
    batch["action"] = torch.full_like(batch["action"], 1.5)
    batch["value_target"] = 1.0 + 2.0 * batch["observation"][..., :1]
    initial = {k: v.clone() for k, v in ActorCritic(actor, critic).state_dict().items()}
    results = {}
    for sign in (1.0, -1.0):
        ActorCritic(actor, critic).load_state_dict(initial)
        batch["advantage"] = torch.full_like(batch["next", "reward"], sign)
        results[sign] = _fit(actor, critic, batch)
    (obj0, critic0, mode0), (obj1, critic1, mode1) = results[1.0]
    # positive advantage: log pi(1.5 | s) = -loss_objective rises, and the mode moves to 1.5
    assert obj1 < obj0 - LOG_PROB_GAIN, results
    assert abs(mode1 - 1.5) < 0.4 * abs(mode0 - 1.5) and mode1 > 1.0, results
    # the critic moves toward its targets
    assert critic1 < 0.25 * critic0, results
    # negative advantage: the same steps push log pi(1.5 | s) down instead
    (neg0, _, _), (neg1, _, _) = results[-1.0]
    assert neg1 < neg0 - LOG_PROB_GAIN, results  # loss_objective = +log pi here


# 20 Adam steps at lr 3e-3, torch seeds 0-9: -log pi(1.5 | s) fell by 1.65-3.0 nats (advantage
# +1), the mode moved from -0.51..0.45 to 1.21-1.51, the critic's squared error fell to 3-11 %
# of its start (0.17-4.4 -> 0.008-0.17); with advantage -1, log pi(1.5 | s) fell by thousands.
LOG_PROB_GAIN = 1.0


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


def test_film_net_starts_as_the_plain_mlp_and_lets_the_condition_scale_its_units():
    torch.manual_seed(0)
    net = FiLMMLP(6, 3, [8, 8], n_condition=2)
    x = torch.randn(4, 5, 6)
    l1, l2 = net.layers
    plain = net.out(torch.tanh(l2(torch.tanh(l1(x)))))
    torch.testing.assert_close(net(x), plain)  # gamma = beta = 0 at the start
    with torch.no_grad():
        for film in net.films:
            film.weight.normal_()
    other = x.clone()
    other[..., -2:] += 1.0  # another style, the same traffic
    gain = (net(other) - net(x)).abs().amax()
    with torch.no_grad():
        for film in net.films:
            film.weight.zero_()
    assert gain > 2 * (net(other) - net(x)).abs().amax()  # the modulation adds to the input's
    with pytest.raises(ValueError, match="n_condition=6"):
        FiLMMLP(6, 3, [8], n_condition=6)
    with pytest.raises(ValueError, match="at least one positive hidden size"):
        FiLMMLP(6, 3, [])


def test_style_film_nets_need_the_style_and_shared_parameters():
    plain = make("roundabout", num_envs=2, typologies={"car": 3}, seed=0)
    with pytest.raises(ValueError, match="needs the style transform"):
        multiagent_mlp_actor_critic(plain, style_film=True)
    styled = TransformedEnv(plain, transforms.make("style", seed=0))
    with pytest.raises(ValueError, match="needs share_params=True"):
        multiagent_mlp_actor_critic(styled, share_params=False, style_film=True)
    actor, critic = multiagent_mlp_actor_critic(styled, style_film=True)["car"]
    assert isinstance(actor.module[0].module, FiLMMLP)
    td = styled.reset()
    actor(td)
    critic(td)
    assert td["car", "logits"].shape == (2, 3, 3) and td["car", "state_value"].shape == (2, 3, 1)
