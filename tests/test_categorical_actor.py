"""CategoricalActor: the stock ProbabilisticActor's outputs, draw for draw, for less."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, set_interaction_type
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.modules.distributions import OneHotCategorical

from microtraffic.categorical_actor import CategoricalActor
from microtraffic.envs import make
from microtraffic.nets import mlp_actor_critic, multiagent_mlp_actor_critic

N_ACTIONS = 5


def _pair(one_hot: bool, multi_agent: bool) -> tuple[ProbabilisticActor, CategoricalActor]:
    """The same logits net under the stock actor and under ours."""
    torch.manual_seed(0)
    if multi_agent:
        net = MultiAgentMLP(n_agent_inputs=3, n_agent_outputs=N_ACTIONS, n_agents=4,
                            centralized=False, share_params=True, num_cells=[16])
        obs, logits, action = ("car", "observation"), ("car", "logits"), ("car", "action")
    else:
        net = MLP(in_features=3, out_features=N_ACTIONS, num_cells=[16])
        obs, logits, action = "observation", "logits", "action"
    spec = OneHot(N_ACTIONS) if one_hot else Categorical(N_ACTIONS)
    kwargs = dict(in_keys={"logits": logits}, out_keys=[action], spec=spec,
                  distribution_class=OneHotCategorical if one_hot
                  else torch.distributions.Categorical, return_log_prob=True)
    stock = ProbabilisticActor(TensorDictModule(net, [obs], [logits]), **kwargs)
    ours = CategoricalActor(TensorDictModule(net, [obs], [logits]), **kwargs)
    return stock, ours


def _batch(multi_agent: bool) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    if multi_agent:
        return TensorDict({"car": TensorDict({"observation": torch.randn(6, 4, 3, generator=g)},
                                             [6, 4])}, [6])
    return TensorDict({"observation": torch.randn(6, 3, generator=g)}, [6])


@pytest.mark.parametrize("one_hot", [False, True])
@pytest.mark.parametrize("multi_agent", [False, True])
@pytest.mark.parametrize("mode", [InteractionType.RANDOM, InteractionType.MODE,
                                  InteractionType.DETERMINISTIC, None])
def test_same_keys_draws_and_log_probs_as_the_stock_actor(one_hot, multi_agent, mode):
    stock, ours = _pair(one_hot, multi_agent)
    batch = _batch(multi_agent)
    outs = []
    for actor in (stock, ours):
        torch.manual_seed(123)
        with torch.no_grad(), set_interaction_type(mode):
            outs.append(actor(batch.clone()))
    expected, got = outs
    assert set(got.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert got[key].dtype == expected[key].dtype, key
        torch.testing.assert_close(got[key], expected[key], msg=f"{key}")
    if mode is InteractionType.RANDOM:  # a real draw: not every row took the mode
        index = got.get(stock.module[-1].dist_sample_keys[0])
        index = index.argmax(-1) if one_hot else index
        logits = got.get(stock.module[0].out_keys[0])
        assert (index != logits.argmax(-1)).any()


def test_random_draws_follow_the_softmax():
    _, ours = _pair(one_hot=False, multi_agent=False)
    batch = TensorDict({"observation": torch.zeros(20000, 3)}, [20000])
    torch.manual_seed(0)
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        out = ours(batch)
    probs = out["logits"][0].softmax(-1)
    freq = torch.bincount(out["action"], minlength=N_ACTIONS).float() / 20000
    assert (freq - probs).abs().max() < 0.015, (freq, probs)


def test_gradients_flow_and_get_dist_is_torchrls():
    stock, ours = _pair(one_hot=False, multi_agent=True)
    batch = _batch(multi_agent=True)
    with set_interaction_type(InteractionType.RANDOM):
        out = ours(batch.clone())
    out.get(("car", "action_log_prob")).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in ours.parameters())
    # the loss's path: the same distribution as the stock actor's
    with torch.no_grad():
        lp_ours = ours.get_dist(out).log_prob(out.get(("car", "action")))
        lp_stock = stock.get_dist(out).log_prob(out.get(("car", "action")))
    torch.testing.assert_close(lp_ours, lp_stock)
    torch.testing.assert_close(lp_ours, out.get(("car", "action_log_prob")).detach())


def test_other_calls_fall_back_to_torchrl():
    stock, ours = _pair(one_hot=False, multi_agent=False)
    batch = _batch(multi_agent=False)
    torch.manual_seed(5)
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        expected = stock(observation=batch["observation"])
    torch.manual_seed(5)
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        got = ours(observation=batch["observation"])  # keyword inputs: TorchRL's dispatch
    for e, g in zip(expected, got, strict=True):
        torch.testing.assert_close(g, e)


def test_rejects_what_it_cannot_sample():
    net = TensorDictModule(nn.Linear(3, 2), ["observation"], ["loc"])
    with pytest.raises(TypeError, match="distribution_class"):
        CategoricalActor(net, in_keys=["loc"], out_keys=["action"], distribution_class=TanhNormal)
    two_outputs = TensorDictModule(nn.Linear(3, 2), ["observation"], ["logits", "extra"])
    with pytest.raises(TypeError, match="one in_key and one out_key"):
        CategoricalActor(two_outputs, in_keys=["logits"], out_keys=["action"],
                         distribution_class=torch.distributions.Categorical)


def test_default_nets_use_it_and_checkpoints_keep_their_names():
    env = make("gym", id="CartPole-v1", num_envs=2)
    actor, _ = mlp_actor_critic(env)
    assert isinstance(actor, CategoricalActor)
    stock = ProbabilisticActor(actor.module[0], in_keys=["logits"], out_keys=["action"],
                               distribution_class=OneHotCategorical, return_log_prob=True)
    assert list(actor.state_dict()) == list(stock.state_dict())
    traffic = make("roundabout", num_envs=2)
    nets = multiagent_mlp_actor_critic(traffic)
    assert all(isinstance(a, CategoricalActor) for a, _ in nets.values())
