"""The simulator, the raster and one A3C update on every device: CPU always, CUDA where there
is a GPU (skipped otherwise). The same test body runs on both, so the CPU run checks the test."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.objectives import ValueEstimators

from microtraffic.a3c import A3CConfig
from microtraffic.a3c.worker import make_loss
from microtraffic.envs import make
from microtraffic.nets import raster_actor_critic, traffic_actor_critic
from microtraffic.objectives import A3CLoss

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="needs a CUDA GPU")),
]


@pytest.mark.parametrize("device", DEVICES)
def test_the_simulator_runs_on_the_device(device):
    env = make("roundabout", num_envs=16, seed=0, device=device)
    td = env.rollout(120, break_when_any_done=False)
    assert td.device == torch.device(device)
    obs, nxt = td["car", "observation"], td["next", "car"]
    assert obs.device.type == torch.device(device).type and torch.isfinite(obs).all()
    assert torch.isfinite(nxt["reward"]).all()
    ended = nxt["done"].sum()
    assert ended > 0  # vehicles arrive or crash within 24 s of traffic
    # a vehicle's validity ends with it: an ended vehicle's slot is not valid at the next root
    # step (rollouts are [envs, time, ...]) unless a new vehicle starts there
    valid_next = td["car", "mask"][:, 1:].unsqueeze(-1)
    assert not (nxt["done"][:, :-1] & valid_next & ~td["car", "is_init"][:, 1:]).any()


@pytest.mark.parametrize("device", DEVICES)
def test_the_raster_runs_on_the_device(device):
    env = make("roundabout", num_envs=4, typologies={"car": 4}, obs_mode="raster", seed=0,
               device=device)
    td = env.rollout(10, break_when_any_done=False)
    pix = td["car", "pixels"]
    assert pix.device.type == torch.device(device).type and pix.dtype == torch.uint8
    assert set(pix.unique().tolist()) <= {0, 1} and pix.any()
    actor, critic = raster_actor_critic(env)["car"]
    actor, critic = actor.to(device), critic.to(device)
    out = critic(actor(td[-1].clone()))
    assert out["car", "state_value"].device.type == torch.device(device).type


@pytest.mark.parametrize("device", DEVICES)
def test_an_a3c_update_runs_on_the_device(device):
    """One segment collected by TorchRL's collector on the device, A3CLoss and backward there,
    and the update moves the weights."""
    env = make("roundabout", num_envs=8, seed=0, device=device)
    actor, critic = traffic_actor_critic(env)["car"]
    actor, critic = actor.to(device), critic.to(device)
    loss = make_loss(A3CConfig(total_frames=1), actor, critic, "car")
    collector = Collector(env, actor, frames_per_batch=8 * 10, total_frames=8 * 10,
                          device=device)
    segment = next(iter(collector))
    collector.shutdown()
    assert segment.device.type == torch.device(device).type
    before = [p.detach().clone() for p in loss.parameters()]
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    out = loss(segment)
    A3CLoss.total(out).backward()
    opt.step()
    assert all(torch.isfinite(v).all() for v in out.values())
    assert any(not torch.equal(b, p) for b, p in zip(before, loss.parameters(), strict=True))


@pytest.mark.parametrize("device", DEVICES)
def test_a_raster_a3c_update_runs_the_shared_trunk_once_on_the_device(device):
    """The paper's net through the worker's loss: the trunk runs once with gradients (and once
    on the next states), and losses and gradients equal those of the whole networks."""
    env = make("roundabout", num_envs=2, typologies={"car": 3}, obs_mode="raster", seed=0,
               device=device)
    actor, critic = raster_actor_critic(env)["car"]
    actor, critic = actor.to(device), critic.to(device)
    collector = Collector(env, actor, frames_per_batch=2 * 6, total_frames=2 * 6, device=device)
    segment = next(iter(collector))
    collector.shutdown()
    assert make_loss(A3CConfig(total_frames=1), actor, critic, "car").common is actor.module[0]
    trunk_calls = []
    actor.module[0].register_forward_hook(lambda *_: trunk_calls.append(1))
    results = []
    for share in (False, True):
        loss = A3CLoss(actor, critic, group="car", share_common=share)
        loss.make_value_estimator(ValueEstimators.TD1, gamma=0.98, deactivate_vmap=True)
        trunk_calls.clear()
        actor.zero_grad(set_to_none=True)
        critic.zero_grad(set_to_none=True)
        out = loss(segment.clone())
        A3CLoss.total(out).backward()
        params = {id(p): p for p in [*actor.parameters(), *critic.parameters()]}.values()
        results.append((out, [p.grad.clone() for p in params], len(trunk_calls)))
    (whole, grads_whole, calls_whole), (shared, grads_shared, calls_shared) = results
    # whole nets: the bootstrap next states, the critic over the states, the actor's
    # log-probabilities; shared: the bootstrap next states, then the states once
    assert (calls_whole, calls_shared) == (3, 2)
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(shared[key], whole[key])
    for gw, gs in zip(grads_whole, grads_shared, strict=True):
        torch.testing.assert_close(gs, gw, rtol=1e-4, atol=1e-6)
