"""Multi-agent A3C (Algorithm 5): one global net per typology, parameter sharing, masks."""

from __future__ import annotations

import functools

import pytest
import torch
from marl_helpers import leaving_agents, navigation, two_typologies
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import check_env_specs

from microtraffic.a3c import A3C, A3CConfig, ActorCritic, push_gradients
from microtraffic.a3c.episodes import EpisodeReturns
from microtraffic.envs import make
from microtraffic.nets import multiagent_mlp_actor_critic
from microtraffic.objectives import A3CLoss


def _rollout(env, nets, steps=12):
    policy = TensorDictSequential(*[actor for actor, _ in nets.values()])
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def test_each_group_net_gets_gradients_from_its_own_agents_only():
    env = two_typologies()
    assert set(env.group_map) == {"agent_0", "agent_1"}
    torch.manual_seed(0)
    nets = multiagent_mlp_actor_critic(env)
    local = {g: ActorCritic(*pair) for g, pair in nets.items()}
    global_ = {g: ActorCritic(*pair) for g, pair in multiagent_mlp_actor_critic(env).items()}
    batch = _rollout(env, nets)
    fired: dict[str, set[str]] = {g: set() for g in local}
    for g, net in local.items():
        for p in net.parameters():
            p.register_hook(lambda grad, g=g: fired[g].add("hit") or grad)

    grads = {}
    for g, net in local.items():
        for other in fired.values():
            other.clear()
        loss = A3CLoss(net.actor, net.critic, group=g)
        A3CLoss.total(loss(batch)).backward()
        assert fired[g] and not any(fired[o] for o in fired if o != g)  # hooks: own group only
        push_gradients(net, global_[g])
        grads[g] = [p.grad.clone() for p in global_[g].parameters()]
        for o in global_:
            if o != g and g == "agent_0":
                assert all(p.grad is None for p in global_[o].parameters())

    # changing the other group's experience leaves a group's gradient unchanged
    changed = batch.clone()
    changed["next", "agent_1", "reward"] += 10.0
    changed["agent_1", "observation"] += 1.0
    for g, net in local.items():
        net.zero_grad()
        A3CLoss.total(A3CLoss(net.actor, net.critic, group=g)(changed)).backward()
        same = all(torch.allclose(p.grad, q) for p, q in zip(net.parameters(), grads[g]))
        assert same == (g == "agent_0")


@pytest.mark.parametrize("share", [True, False])
def test_parameter_sharing_flag(share):
    env = make("vmas", scenario="navigation", num_envs=4, n_agents=3)
    torch.manual_seed(0)
    shared = multiagent_mlp_actor_critic(env, share_params=True)["agents"][0]
    torch.manual_seed(0)
    actor = multiagent_mlp_actor_critic(env, share_params=share)["agents"][0]
    n_shared = sum(p.numel() for p in shared.parameters())
    n = sum(p.numel() for p in actor.parameters())
    assert n == (n_shared if share else 3 * n_shared)  # one set per group, or one per agent
    td = env.reset()
    td["agents", "observation"] = td["agents", "observation"][:, :1].expand(4, 3, -1).clone()
    logits = actor(td)["agents", "logits"]
    same_output = torch.allclose(logits[:, 0], logits[:, 1])
    assert same_output == share  # identical observations -> identical policy iff shared


def test_two_typologies_train_in_separate_global_nets():
    config = A3CConfig(num_workers=2, n_steps=5, total_frames=2_000, log_interval=0.2, seed=1)
    trainer = A3C(functools.partial(two_typologies, 8), multiagent_mlp_actor_critic, config,
                  progress=False)
    assert set(trainer.global_nets) == {"agent_0", "agent_1"}
    before = {g: [p.detach().clone() for p in n.parameters()]
              for g, n in trainer.global_nets.items()}
    result = trainer.train()
    for g, net in trainer.global_nets.items():
        assert all(not torch.equal(b, p) for b, p in zip(before[g], net.parameters()))
        p0 = next(net.parameters())
        assert int(trainer.optimizers[g].state[p0]["step"]) == result.updates  # each group stepped
    assert trainer.optimizers["agent_0"] is not trainer.optimizers["agent_1"]
    assert set(result.group_returns) == {"agent_0", "agent_1"}


def _forward_probability(actor, env) -> torch.Tensor:
    """Each agent's probability of stepping forward at the start of an episode."""
    with torch.no_grad():
        return actor(env.reset())["agent", "logits"].softmax(-1)[..., 1]


def _garble(batch, where):
    """A copy of ``batch`` with huge rewards and observations in the ``where`` entries."""
    out = batch.clone()
    for key, value in ((("agent", "observation"), 1e3), (("next", "agent", "observation"), -1e3),
                       (("next", "agent", "reward"), 1e3)):
        out.get(key)[where] = value
    return out


def test_pettingzoo_plugin_with_masks_trains(test_seed):
    from torchrl.collectors import Collector

    env = leaving_agents()
    check_env_specs(env)
    assert ("agent", "mask") in env.full_observation_spec.keys(True)
    torch.manual_seed(0)
    actor, critic = multiagent_mlp_actor_critic(env)["agent"]
    collector = Collector(env, actor, frames_per_batch=60, total_frames=60)
    batch = next(iter(collector))
    collector.shutdown()
    mask = batch["agent", "mask"]
    # agents really leave mid-episode: some slots are masked while the others still act
    assert (~mask).any() and (~mask & mask.any(-1, keepdim=True)).any()

    # an agent's episode ends once, when it leaves (or the episode is truncated); TorchRL keeps
    # a gone agent "done" at every step, which must not count as more episodes
    ended = len(EpisodeReturns(("agent", "reward")).update(batch))
    resets = int(batch["next", "done"].sum())  # whole episodes (every agent gone)
    n_agents = mask.shape[-1]
    assert n_agents * resets <= ended <= n_agents * (resets + 1), (ended, resets)

    # masked entries contribute nothing: garbage there leaves every loss term unchanged ...
    loss = A3CLoss(actor, critic, group="agent")
    clean = loss(batch.clone())
    dirty = loss(_garble(batch, ~mask))
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(dirty[key], clean[key], msg=key)
    # ... while the same garbage in one valid entry, or without the mask, changes them
    one = torch.zeros_like(mask)
    one[mask.nonzero()[0].unbind()] = True
    assert not torch.isclose(loss(_garble(batch, one))["loss_critic"], clean["loss_critic"])
    loss.loss_mask_key = None
    assert not torch.isclose(loss(_garble(batch, ~mask))["loss_critic"], clean["loss_critic"])

    # A3C through the plugin learns the task: stepping forward is the only way out
    config = A3CConfig(num_workers=2, n_steps=5, total_frames=600, log_interval=0.2,
                       seed=test_seed)
    trainer = A3C(leaving_agents, multiagent_mlp_actor_critic, config, progress=False,
                  logger=None)
    before = _forward_probability(trainer.global_nets["agent"].actor, env)
    result = trainer.train()
    after = _forward_probability(trainer.global_nets["agent"].actor, env)
    assert result.updates > 0 and result.episodes > 0
    assert (before - 0.5).abs().max() < 0.1 and (after > FORWARD).all(), (before, after)


# Forward probability at the start of an episode after 600 frames: 0.97-0.99 on seeds 0-5
# (from 0.47-0.51 untrained; 4-13 s on 2 shared cores).
FORWARD = 0.9


# Random policy: about -0.34 per agent and episode. Seeds 0-2 reached 1.33-1.57 with this budget
# (25-50 s on 2 cores) when it was chosen; 0.5 needs agents that reach their goals.
THRESHOLD = 0.5


@pytest.mark.slow
def test_multiagent_a3c_learns_vmas_navigation(test_seed):
    config = A3CConfig(num_workers=2, n_steps=10, lr=1e-3, total_frames=200_000, seed=test_seed,
                       return_window=200)
    result = A3C(navigation, multiagent_mlp_actor_critic, config, progress=False).train()
    assert len(result.returns) == 200
    assert result.recent_return >= THRESHOLD, result.recent_return

