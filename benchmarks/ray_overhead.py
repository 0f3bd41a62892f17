"""What the Ray backend costs against the local one, on the same machine, in one run.

CartPole-v1 (8 lanes per worker, n_steps 5, 2 workers: the README's composition), seeds as
given: frames per second over a fixed frame budget, and time and frames to solve (mean return
of the last 20 training episodes >= 475) with each backend, side by side; start-up (``train()``
to the first update) is reported apart from the steady state (frames between the first and the
last update of any worker), and both are given with start-up included. Then the main job's
recipe for ``--main-job-seconds`` on each backend (steady-state frames/s). The goal for each
ratio Ray / local: >= 0.8. Also the parameter server's cost per push at the roundabout net's
size (a push sends the gradients and gets the weights back), which bounds how many workers
one server can feed (docs/distributed.md).

``--simulate`` also prints a discrete-event model of one parameter server fed by many workers
(a first-come first-served queue): the staleness of a push (updates applied by others between
a worker's pull and its own push) and the pushes per second, against the worker count, from a
segment time and the measured cost per push.

Usage: ``python benchmarks/ray_overhead.py [--seeds 0 1 2] [--frames 40000]
[--solve-frames 400000] [--main-job-seconds 60] [--simulate] [--segment-ms 67]``. Not a timed
test: it prints what it measured and the machine.

Measured on a 2-core x86-64 Linux machine, idle, torch 2.13 CPU (medians of seeds 0-2):

| | before | after |
|---|---:|---:|
| CartPole frames/s, Ray / local, start-up included | 0.32 | 0.40 |
| CartPole time to solve, local / Ray, start-up included | 0.39 | 0.42 |
| CartPole frames/s after start-up, Ray / local | - | 0.50 |
| main job (16 lanes) frames/s after start-up, Ray / local (two runs) | - | 0.73, 0.92 |
| push round trip, roundabout nets | 9.36 ms | 3.49 ms |

Per component, CartPole, one Ray worker's segment (about 20 ms; a local worker's: about 9 ms):
the push round trip went from about 10 ms (plus 2.7 ms for the separate frame count) to about
5.7 ms, of which the server's work (unpack, Adam step, pack) is 1.2 ms and Ray's bare actor
call about 2.5 ms; the server process takes about a third of one of the two cores.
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


def _run(backend: str, seed: int, frames: int, target: float | None) -> tuple[float, float, Any]:
    """(wall seconds of ``train()``, seconds from its start to the first update, the result)."""
    env_factory = functools.partial(make, "gym", id="CartPole-v1", num_envs=8)
    config = A3CConfig(num_workers=2, n_steps=5, lr=1e-3, total_frames=frames, seed=seed,
                       backend=backend, target_return=target, checkpoint_interval=None)
    trainer = A3C(env_factory, mlp_actor_critic, config, progress=False, logger=None)
    start, clock = time.perf_counter(), time.monotonic()
    result = trainer.train()
    # worker_spans are time.monotonic() stamps of each worker's first and last update
    first = min(span[0] for span in result.worker_spans.values())
    return time.perf_counter() - start, first - clock, result


def _run_main_job(backend: str, seconds: float) -> Any:
    """The main job's recipe (roundabout, its lanes x 10 steps per segment) for ``seconds``."""
    from microtraffic import recipes

    recipe = recipes.load_recipe("roundabout")
    config = A3CConfig(**recipe["a3c"], max_seconds=seconds, backend=backend,
                       checkpoint_interval=None)
    trainer = A3C(recipes.env_factory(recipe), recipes.nets_factory(recipe), config,
                  progress=False, logger=None)
    return trainer.train()


def _steady_fps(result: Any) -> float:
    """Frames per second between the first update of any worker and the last of any."""
    spans = result.worker_spans.values()
    return result.frames / (max(s[1] for s in spans) - min(s[0] for s in spans))


def _push_cost(pushes: int = 200) -> tuple[float, int]:
    """Seconds per push (round trip) to a parameter server of the roundabout nets."""
    import ray

    from microtraffic import recipes
    from microtraffic.a3c.ray_backend import _remote_classes, pack_grads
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
        for n in nets.values():
            for p in n.parameters():
                p.grad = torch.randn_like(p) * 1e-3
        grads = {k: pack_grads(list(n.parameters())) for k, n in nets.items()}
        ray.get(server.push.remote(grads, 0))
        start = time.perf_counter()
        for _ in range(pushes):
            ray.get(server.push.remote(grads, 0))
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
    parser.add_argument("--main-job-seconds", type=float, default=60.0,
                        help="seconds of the main job's recipe per backend (0: skip)")
    parser.add_argument("--simulate", action="store_true",
                        help="only the parameter-server model (measures the push cost first)")
    parser.add_argument("--segment-ms", type=float, default=67.0,
                        help="a worker's segment time in the model (main job at 16 lanes x 10 "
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
    rows: dict[str, dict[str, list[float]]] = {
        b: {"fps": [], "steady": [], "startup": [], "solve": [], "learn": []}
        for b in ("local", "ray")}
    for seed in args.seeds:
        for backend in ("local", "ray"):  # side by side, alternating
            row = rows[backend]
            seconds, startup, result = _run(backend, seed, args.frames, None)
            row["fps"].append(result.frames / seconds)
            row["steady"].append(_steady_fps(result))
            row["startup"].append(startup)
            seconds, startup, result = _run(backend, seed, args.solve_frames, 475.0)
            solved = result.solved_at
            row["solve"].append(solved[1] if solved else float("inf"))
            row["learn"].append(solved[1] - startup if solved else float("inf"))
            print(f"seed {seed} {backend:5s}: {row['fps'][-1]:6,.0f} frames/s over "
                  f"{args.frames:,} frames incl. start-up, {row['steady'][-1]:6,.0f} after it "
                  f"(start-up {row['startup'][-1]:.1f} s); solved "
                  + (f"at {solved[0]:,} frames, {solved[1]:.1f} s after train() and "
                     f"{row['learn'][-1]:.1f} s after the first update" if solved else "not"))
    med = {b: {k: statistics.median(v) for k, v in row.items()} for b, row in rows.items()}
    loc, ray = med["local"], med["ray"]
    print("medians over seeds        |    local |      ray | ray/local (goal >= 0.8)")
    print(f"frames/s after start-up   | {loc['steady']:8,.0f} | {ray['steady']:8,.0f} | "
          f"{ray['steady'] / loc['steady']:.2f}")
    print(f"time to solve after it    | {loc['learn']:7.1f}s | {ray['learn']:7.1f}s | "
          f"{loc['learn'] / ray['learn']:.2f}")
    print(f"start-up (train() to the first update) | {loc['startup']:.1f} s | "
          f"{ray['startup']:.1f} s |")
    print(f"frames/s incl. start-up   | {loc['fps']:8,.0f} | {ray['fps']:8,.0f} | "
          f"{ray['fps'] / loc['fps']:.2f}")
    print(f"time to solve incl. it    | {loc['solve']:7.1f}s | {ray['solve']:7.1f}s | "
          f"{loc['solve'] / ray['solve']:.2f}")
    if args.main_job_seconds > 0:
        steady = {b: _steady_fps(_run_main_job(b, args.main_job_seconds))
                  for b in ("local", "ray")}
        print(f"main job (roundabout recipe, {args.main_job_seconds:.0f} s each), frames/s "
              f"after start-up: local {steady['local']:,.0f}, ray {steady['ray']:,.0f}; "
              f"ratio {steady['ray'] / steady['local']:.2f} (goal >= 0.8)")
    per_push, n_params = _push_cost()
    print(f"parameter server, roundabout nets ({n_params:,} parameters, "
          f"{n_params * 4 / 1024:.0f} KiB each way): {per_push * 1e3:.2f} ms per push round "
          f"trip, so one server serves at most {1 / per_push:,.0f} pushes/s")


if __name__ == "__main__":
    main()
