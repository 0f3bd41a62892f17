"""The policy's forward as the collector calls it: TorchRL's ``ProbabilisticActor`` against
microtraffic's ``CategoricalActor`` (the same net, the same draws), side by side in one run.

Cases: CartPole-v1 at 8 lanes (``benchmarks/a3c_cartpole.py``'s worker: an MLP over a flat
observation, one-hot actions) and the main job's roundabout recipe (a parameter-shared
``MultiAgentMLP`` over 8 cars per lane) at 1, 16 and 64 lanes. Each call runs under
``torch.no_grad()`` and ``InteractionType.RANDOM``, as in collection; the two actors alternate
in rounds and each figure is the median of the rounds, in microseconds per call.

Usage: ``python benchmarks/policy_forward.py [--rounds 7] [--calls 300]``. One torch thread.

Measured on the development VM (2 vCPUs, Linux 6.18, torch 2.13.0 CPU, torchrl 0.14.1), idle
machine (load average 0.2), ``python benchmarks/policy_forward.py``, microseconds per call:

=================================  ===========  =======  ========
case                               TorchRL      ours     speed-up
=================================  ===========  =======  ========
CartPole, 8 lanes                  476          280      1.70x
roundabout, 1 lane x 8 cars        632          454      1.39x
roundabout, 16 lanes x 8 cars      770          569      1.35x
roundabout, 64 lanes x 8 cars      1,155        987      1.17x
=================================  ===========  =======  ========

(An earlier run just after other jobs, load average 2.2 falling to 1.6: 829 / 509, 1,083 / 767,
1,126 / 850, 1,856 / 1,530: the same ratios within 0.07.)

What is left of ours (cProfile, 16 lanes): the ``MultiAgentMLP`` about 60 % (its linear layers
and tanh a third of that, TorchRL binding the shared parameters to the net with ``to_module``
on every call most of the rest), ``torch.multinomial`` and ``logsumexp`` about 13 %. One
CartPole worker (``A3CConfig(num_workers=1, n_steps=5, total_frames=40_000)``, the worker's
own seconds, 5 runs of each in turns): 1,742-1,896 frames/s before, 1,762-2,149 after, the
pairs' ratio 1.01-1.23, median 1.08. In the roundabout's training loop the policy is about a
tenth of a step at 64 lanes, and ``benchmarks/sim_throughput.py --loop-only --quick`` varied
more between runs than this moves it.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import ProbabilisticActor

from microtraffic.categorical_actor import CategoricalActor
from microtraffic.envs import make
from microtraffic.nets import agent_groups, mlp_actor_critic, multiagent_mlp_actor_critic

sys.path.insert(0, str(Path(__file__).parent))
from sim_throughput import _recipe_env  # noqa: E402  (the main job's env, as benchmarked there)


def as_stock(actor: CategoricalActor) -> ProbabilisticActor:
    """The same logits module under TorchRL's own actor."""
    dist = actor.module[-1]
    return ProbabilisticActor(actor.module[0], in_keys=dict(zip(dist.dist_keys, dist.in_keys)),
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
    print(f"{'case':34s} {'TorchRL us':>11s} {'ours us':>9s} {'speed-up':>9s}")
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        for name, ours, td in cases():
            stock = as_stock(ours)
            for actor in (stock, ours):  # warm-up
                per_call_us(actor, td, 50)
            times: dict[str, list[float]] = {"stock": [], "ours": []}
            for _ in range(args.rounds):
                times["stock"].append(per_call_us(stock, td, args.calls))
                times["ours"].append(per_call_us(ours, td, args.calls))
            s, o = statistics.median(times["stock"]), statistics.median(times["ours"])
            print(f"{name:34s} {s:11.1f} {o:9.1f} {s / o:8.2f}x")
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}{load}")


if __name__ == "__main__":
    main()
