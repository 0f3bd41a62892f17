"""SharedMultiAgentMLP computes what TorchRL's parameter-shared MultiAgentMLP computes, with the
same parameters and names, and stays bound to its current weights whatever replaced them."""

from __future__ import annotations

import copy
import io

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MultiAgentMLP

from microtraffic.envs import make
from microtraffic.nets import multiagent_mlp_actor_critic
from microtraffic.shared_mlp import SharedMultiAgentMLP

KW = dict(n_agent_inputs=5, n_agent_outputs=3, n_agents=4, centralized=False,
          share_params=True, num_cells=(16, 16), activation_class=nn.Tanh)


def pair() -> tuple[MultiAgentMLP, SharedMultiAgentMLP]:
    stock = MultiAgentMLP(**KW)
    ours = SharedMultiAgentMLP(**KW)
    ours.load_state_dict(stock.state_dict())
    return stock, ours


@pytest.mark.parametrize("shape", [(4, 5), (7, 4, 5), (3, 6, 4, 5)])
def test_same_outputs_as_torchrl_bit_for_bit(shape):
    torch.manual_seed(0)
    stock, ours = pair()
    x = torch.randn(shape)
    assert torch.equal(ours(x), stock(x))


def test_same_parameter_names_and_no_duplicates():
    stock, ours = pair()
    assert list(ours.state_dict()) == list(stock.state_dict())
    assert [n for n, _ in ours.named_parameters()] == [n for n, _ in stock.named_parameters()]
    assert len(list(ours.named_parameters(remove_duplicate=False))) == len(list(stock.parameters()))


def test_gradients_reach_the_registered_parameters():
    torch.manual_seed(1)
    stock, ours = pair()
    x = torch.randn(8, 4, 5)
    stock(x).square().sum().backward()
    ours(x).square().sum().backward()
    for (name, p), q in zip(ours.named_parameters(), stock.parameters()):
        assert p.grad is not None, name
        assert torch.allclose(p.grad, q.grad), name


def test_an_optimiser_step_moves_the_outputs():
    torch.manual_seed(2)
    _, ours = pair()
    x = torch.randn(8, 4, 5)
    before = ours(x).detach()
    opt = torch.optim.SGD(ours.parameters(), lr=0.5)
    ours(x).sum().backward()
    opt.step()
    assert not torch.allclose(ours(x), before)


def test_load_state_dict_in_place_and_assigned():
    torch.manual_seed(3)
    stock, ours = pair()
    other = MultiAgentMLP(**KW)
    x = torch.randn(2, 4, 5)
    ours.load_state_dict(other.state_dict())
    assert torch.equal(ours(x), other(x))
    ours.load_state_dict(stock.state_dict(), assign=True)  # new Parameter objects
    assert torch.equal(ours(x), stock(x))


def test_a_functional_swap_of_the_weights_is_honoured():
    torch.manual_seed(4)
    stock, ours = pair()
    x = torch.randn(2, 4, 5)
    zeros = TensorDict.from_module(ours).data.clone().zero_()
    with zeros.to_module(ours):
        assert torch.equal(ours(x), torch.zeros(2, 4, 3))
    assert torch.equal(ours(x), stock(x))


def test_deepcopy_pickle_and_dtype_keep_their_own_weights():
    torch.manual_seed(5)
    stock, ours = pair()
    x = torch.randn(2, 4, 5)
    clone = copy.deepcopy(ours)
    with torch.no_grad():
        for p in clone.parameters():
            p.add_(1.0)
    assert torch.equal(ours(x), stock(x))  # the original is untouched
    assert not torch.allclose(clone(x), ours(x))
    buffer = io.BytesIO()
    torch.save(ours, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=False)
    assert torch.equal(loaded(x), stock(x))
    double = copy.deepcopy(ours).double()
    out = double(x.double())
    assert out.dtype == torch.float64
    assert torch.allclose(out, stock(x).double(), atol=1e-5)


def test_shared_memory_keeps_the_binding():
    torch.manual_seed(6)
    stock, ours = pair()
    ours.share_memory()
    x = torch.randn(2, 4, 5)
    assert torch.equal(ours(x), stock(x))


def test_bad_input_and_unsupported_options_are_errors():
    _, ours = pair()
    with pytest.raises(ValueError, match="shape\\[-2\\]=4"):
        ours(torch.randn(2, 3, 5))
    with pytest.raises(ValueError, match="share_params=True, got False"):
        SharedMultiAgentMLP(**{**KW, "share_params": False})
    with pytest.raises(ValueError, match="centralized=False"):
        SharedMultiAgentMLP(**{**KW, "centralized": True})
    with pytest.raises(ValueError, match="n_agent_inputs, got None"):
        SharedMultiAgentMLP(**{**KW, "n_agent_inputs": None})


def test_the_default_multiagent_nets_build_it_only_when_sharing():
    env = make("roundabout", num_envs=2, seed=0)
    for share, cls in ((True, SharedMultiAgentMLP), (False, MultiAgentMLP)):
        (actor, critic), = multiagent_mlp_actor_critic(env, share_params=share).values()
        nets = [m for m in (*actor.modules(), *critic.modules()) if isinstance(m, MultiAgentMLP)]
        assert nets and all(type(m) is cls for m in nets)
