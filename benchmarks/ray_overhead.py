"""What the Ray backend costs against the local one, on the same machine, in one run.

CartPole-v1 (8 lanes per worker, n_steps 5, 2 workers: the README's composition), seeds as
given: frames per second over a fixed frame budget, and time and frames to solve (mean return
of the last 20 training episodes >= 475) with each backend, side by side; then the ratio Ray /
local (the goal: >= 0.8). Also the parameter server's cost per push at the roundabout net's
size (a push sends the gradients and gets the weights back), which bounds how many workers
one server can feed (docs/distributed.md).

``--simulate`` also prints a discrete-event model of one parameter server fed by many workers
(a first-come first-served queue): the staleness of a push (updates applied by others between
a worker's pull and its own push) and the pushes per second, against the worker count, from a
segment time and the measured cost per push.

Usage: ``python benchmarks/ray_overhead.py [--seeds 0 1 2] [--frames 40000]
[--solve-frames 400000] [--simulate] [--segment-ms 67]``. Not a timed test: it prints what it
measured and the machine.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time
from typing import Any

import torch

from microtraffic.a3c import A3C, A3CConfig
from microtraffic.envs import make
from microtraffic.nets import mlp_actor_critic


def _run(backend: str, seed: int, frames: int, target: float | None) -> tuple[float, Any]:
    env_factory = functools.partial(make, "gym", id="CartPole-v1", num_envs=8)
    config = A3CConfig(num_workers=2, n_steps=5, lr=1e-3, total_frames=frames, seed=seed,
                       backend=backend, target_return=target, checkpoint_interval=None)
    trainer = A3C(env_factory, mlp_actor_critic, config, progress=False, logger=None)
    start = time.perf_counter()
    result = trainer.train()
    return time.perf_counter() - start, result


def _push_cost(pushes: int = 200) -> tuple[float, int]:
    """Seconds per push (round trip) to a parameter server of the roundabout nets."""
    import ray

    from microtraffic import recipes
    from microtraffic.a3c.ray_backend import _remote_classes
    from microtraffic.a3c.sync import ActorCritic, as_learner_nets

    recipe = recipes.load_recipe("roundabout")
    env_factory = recipes.env_factory(recipe)
    nets_factory = recipes.nets_factory(recipe)
    env = env_factory()
    nets = {k: ActorCritic(a, c) for k, (a, c) in as_learner_nets(nets_factory(env)).items()}
    config = A3CConfig(total_frames=1)
    from microtraffic.optim import make_shared_optimizer

    opts = {k: make_shared_optimizer("adam", n.parameters(), 1e-3) for k, n in nets.items()}
    state = {"nets": {k: n.state_dict() for k, n in nets.items()},
             "optimizers": {k: o.state_dict() for k, o in opts.items()},
             "frames": 0, "updates": 0}
    n_params = sum(p.numel() for n in nets.values() for p in n.parameters())
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        server_cls, _ = _remote_classes()
        server = server_cls.remote(env_factory, nets_factory, config, state)
        grads = {k: [torch.randn_like(p) * 1e-3 for p in n.parameters()]
                 for k, n in nets.items()}
        ray.get(server.push.remote(grads))
        start = time.perf_counter()
        for _ in range(pushes):
            ray.get(server.push.remote(grads))
        return (time.perf_counter() - start) / pushes, n_params
    finally:
        ray.shutdown()


def simulate_staleness(workers: int, segment_s: float, push_s: float, pushes: int = 20_000,
                       jitter: float = 0.2, seed: int = 0) -> tuple[float, float, float]:
    """Mean staleness, pushes/s and server utilisation of ``workers`` workers whose segments
    take ``segment_s`` (+- ``jitter``) and whose pushes the server serves one at a time in
    ``push_s`` each (the measured round trip; the worker waits for the reply)."""
    import heapq
    import random

    rng = random.Random(seed)
    ready = [(segment_s * rng.uniform(1 - jitter, 1 + jitter), w) for w in range(workers)]
    heapq.heapify(ready)
    server_free, applied = 0.0, 0
    pulled = [0] * workers  # updates applied when each worker last pulled
    stale, busy, end = 0, 0.0, 0.0
    for _ in range(pushes):
        t, w = heapq.heappop(ready)
        begin = max(t, server_free)
        server_free = begin + push_s
        busy += push_s
        stale += applied - pulled[w]
        applied += 1
        pulled[w] = applied
        end = server_free
        heapq.heappush(ready, (server_free + segment_s * rng.uniform(1 - jitter, 1 + jitter), w))
    return stale / pushes, pushes / end, busy / end


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=40_000, help="budget of the fps runs")
    parser.add_argument("--solve-frames", type=int, default=400_000,
                        help="budget of the time-to-solve runs")
    parser.add_argument("--simulate", action="store_true",
                        help="only the parameter-server model (measures the push cost first)")
    parser.add_argument("--segment-ms", type=float, default=67.0,
                        help="a worker's segment time in the model (main job: 16 lanes x 10 "
                             "steps at about 2,400 lane-steps/s)")
    args = parser.parse_args()
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs{load}, "
          f"torch {torch.__version__}")
    if args.simulate:
        per_push, n_params = _push_cost()
        print(f"parameter server, roundabout nets ({n_params:,} parameters): "
              f"{per_push * 1e3:.2f} ms per push round trip")
        print(f"model: segments of {args.segment_ms:.0f} ms, pushes of {per_push * 1e3:.2f} ms")
        print(" workers | mean staleness (updates) | pushes/s | server busy")
        for w in (1, 2, 4, 8, 16, 32, 64, 128, 256):
            st, rate, busy = simulate_staleness(w, args.segment_ms / 1e3, per_push)
            print(f" {w:7d} | {st:24.1f} | {rate:8,.0f} | {busy:10.0%}")
        return
    fps: dict[str, list[float]] = {"local": [], "ray": []}
    solve: dict[str, list[float]] = {"local": [], "ray": []}
    for seed in args.seeds:
        for backend in ("local", "ray"):  # side by side, alternating
            seconds, result = _run(backend, seed, args.frames, None)
            fps[backend].append(result.frames / seconds)
            seconds, result = _run(backend, seed, args.solve_frames, 475.0)
            solved = result.solved_at
            solve[backend].append(solved[1] if solved else float("inf"))
            print(f"seed {seed} {backend:5s}: {fps[backend][-1]:8,.0f} frames/s (incl. start-up "
                  f"over {args.frames:,} frames); solved "
                  + (f"at {solved[0]:,} frames, {solved[1]:.1f} s" if solved else "not"))
    med = {b: statistics.median(v) for b, v in fps.items()}
    print(f"median frames/s: local {med['local']:,.0f}, ray {med['ray']:,.0f}; "
          f"ratio ray/local {med['ray'] / med['local']:.2f} (goal >= 0.8)")
    ms = {b: statistics.median(v) for b, v in solve.items()}
    print(f"median time to solve: local {ms['local']:.1f} s, ray {ms['ray']:.1f} s; ratio "
          f"local/ray {ms['local'] / ms['ray']:.2f} (goal >= 0.8)")
    per_push, n_params = _push_cost()
    print(f"parameter server, roundabout nets ({n_params:,} parameters, "
          f"{n_params * 4 / 1024:.0f} KiB each way): {per_push * 1e3:.2f} ms per push round "
          f"trip, so one server serves at most {1 / per_push:,.0f} pushes/s")


if __name__ == "__main__":
    main()
