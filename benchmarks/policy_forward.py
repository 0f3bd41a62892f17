"""The policy's forward as the collector calls it: TorchRL's ``ProbabilisticActor`` and
``MultiAgentMLP`` against microtraffic's ``CategoricalActor`` and ``SharedMultiAgentMLP`` (the
same net, the same weights, the same draws), side by side in one run.

Cases: CartPole-v1 at 8 lanes (``benchmarks/a3c_cartpole.py``'s worker: an MLP over a flat
observation, one-hot actions) and the main job's roundabout recipe (a parameter-shared
multi-agent MLP over 8 cars per lane) at 1, 16 and 64 lanes. Each call runs under
``torch.no_grad()`` and ``InteractionType.RANDOM``, as in collection; the variants alternate
in rounds and each figure is the median of the rounds, in microseconds per call. Columns:
``TorchRL`` (the stock actor and MLP), ``actor`` (``CategoricalActor`` over TorchRL's
``MultiAgentMLP``), ``ours`` (``CategoricalActor`` over ``SharedMultiAgentMLP``, what the
default nets build); the speed-up is TorchRL's over ours. CartPole's net is a plain MLP, so its
two right columns are the same net.

Usage: ``python benchmarks/policy_forward.py [--rounds 7] [--calls 300]``. One torch thread.

Measured on the development VM (2 vCPUs, Linux 6.18, torch 2.13.0 CPU, torchrl 0.14.1), idle
machine (load average 0.5-0.7), ``python benchmarks/policy_forward.py``, microseconds per call:

=================================  ===========  =======  =======  ========
case                               TorchRL      actor    ours     speed-up
=================================  ===========  =======  =======  ========
CartPole, 8 lanes                  427          255      254      1.68x
roundabout, 1 lane x 8 cars        557          397      289      1.93x
roundabout, 16 lanes x 8 cars      677          512      402      1.68x
roundabout, 64 lanes x 8 cars      996          831      721      1.38x
=================================  ===========  =======  =======  ========

Before ``SharedMultiAgentMLP`` (``CategoricalActor`` alone, a session earlier, load average
0.2): 476 / 280, 632 / 454, 770 / 569, 1,155 / 987 (TorchRL / ours), i.e. 1.70x, 1.39x,
1.35x, 1.17x. The shared MLP bound to its weights once saves about 0.11 ms a call, at every
lane count: that is TorchRL's ``to_module`` binding on every forward.

What is left of ours at 64 lanes: the net's two tanh layers (about 0.1 ms each on 512 x 64
values: ``torch.tanh`` costs three times ``torch.sigmoid`` on this CPU), its three linear
layers, then ``torch.multinomial`` and ``logsumexp``. One CartPole worker
(``A3CConfig(num_workers=1, n_steps=5, total_frames=40_000)``, the worker's own seconds, 5 runs
of each in turns): 1,742-1,896 frames/s before ``CategoricalActor``, 1,762-2,149 after, the
pairs' ratio 1.01-1.23, median 1.08. In the roundabout's training loop the policy is about a
tenth of a step at 64 lanes; ``benchmarks/sim_throughput.py``'s docstring has the loop's rows.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor

from microtraffic.categorical_actor import CategoricalActor
from microtraffic.envs import make
from microtraffic.nets import agent_groups, mlp_actor_critic, multiagent_mlp_actor_critic
from microtraffic.shared_mlp import SharedMultiAgentMLP

sys.path.insert(0, str(Path(__file__).parent))
from sim_throughput import _recipe_env  # noqa: E402  (the main job's env, as benchmarked there)


def with_torchrl_mlp(actor: CategoricalActor) -> CategoricalActor:
    """A copy of ``actor`` (the same weights) whose shared MLP is TorchRL's own
    ``MultiAgentMLP`` again, binding the weights on every call."""
    actor = copy.deepcopy(actor)
    for module in actor.modules():
        if isinstance(module, SharedMultiAgentMLP):
            module.__class__ = MultiAgentMLP
    return actor


def as_stock(actor: CategoricalActor) -> ProbabilisticActor:
    """The same net under TorchRL's own actor and TorchRL's own ``MultiAgentMLP``."""
    dist = actor.module[-1]
    return ProbabilisticActor(with_torchrl_mlp(actor).module[0],
                              in_keys=dict(zip(dist.dist_keys, dist.in_keys)),
                              out_keys=dist.dist_sample_keys,
                              distribution_class=dist.distribution_class, return_log_prob=True)


def cases() -> list[tuple[str, CategoricalActor, TensorDictBase]]:
    out = []
    env = make("gym", id="CartPole-v1", num_envs=8)
    actor, _ = mlp_actor_critic(env)
    td = env.reset()
    out.append(("CartPole, 8 lanes", actor, td))
    for lanes in (1, 16, 64):
        env = _recipe_env(lanes)
        nets = multiagent_mlp_actor_critic(env)
        actor, _ = nets[agent_groups(env)[0]]
        out.append((f"roundabout, {lanes} lanes x 8 cars", actor, env.reset()))
    return out


def per_call_us(actor: torch.nn.Module, td: TensorDictBase, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        actor(td)  # in place, as the collector calls it
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--calls", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{'case':34s} {'TorchRL us':>11s} {'actor us':>9s} {'ours us':>9s} {'speed-up':>9s}")
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        for name, ours, td in cases():
            variants = {"stock": as_stock(ours), "actor": with_torchrl_mlp(ours), "ours": ours}
            for actor in variants.values():  # warm-up
                per_call_us(actor, td, 50)
            times: dict[str, list[float]] = {k: [] for k in variants}
            for _ in range(args.rounds):
                for k, actor in variants.items():
                    times[k].append(per_call_us(actor, td, args.calls))
            s, a, o = (statistics.median(times[k]) for k in variants)
            print(f"{name:34s} {s:11.1f} {a:9.1f} {o:9.1f} {s / o:8.2f}x")
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}{load}")


if __name__ == "__main__":
    main()
