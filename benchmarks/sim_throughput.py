"""Simulator throughput: agent-steps per second through the TorchRL env step (random actions).

Measures microtraffic's roundabout for ``num_envs`` in {1, 64, 1024} x ``obs_mode`` in
{features, raster}, and in the same run highway-env ``roundabout-v0`` and VMAS ``navigation``
(and ``road_traffic`` when it builds), then prints ratios and the machine.

Units. An agent-step is one vehicle advancing one env step. microtraffic steps ``dt = 0.2`` s of
simulated time; highway-env's ``roundabout-v0`` env step is 1 s (15 simulation sub-steps at its
default policy frequency of 1 Hz), so its vehicle-steps are counted per env step for every
vehicle on its road, and the simulated-seconds ratio (vehicle-seconds of traffic per wall-clock
second) is printed too. VMAS agents are counted per env step (``dt = 0.1`` s).

Usage: ``python benchmarks/sim_throughput.py [--quick] [--threads N] [--tune-allocator]``.

Measured on the development VM (2 vCPUs, Linux 6.18, torch 2.13.0 CPU, torchrl 0.14.1), always
while another job (a two-worker A3C training run, load average 3.7-3.9) shared both cores, so
these are lower bounds and vary run to run (agent-steps/s, ``--threads 1 --tune-allocator``):

==================  ===========  ===========  ===========
num_envs            1            64           1024
==================  ===========  ===========  ===========
features (run A)    2,509        126,654      470,731
features (run B)    3,986        135,779      379,136
raster (run A)      2,637        16,997       24,177
raster (run B)      1,551        14,595       32,590
features (run C)    3,171        122,217      401,490
raster (run C)      1,886        16,000       (skipped)
==================  ===========  ===========  ===========

(run C: final code, ``--quick``, load average 6.8.)

* The bare env step at 1024 envs x 8 cars, timed alone in the same conditions: 13.9 ms, i.e.
  about 590k agent-steps/s; the end-to-end loop above also pays the random-action sampling.
* Raster with 2 threads at a lighter moment (load 2.8): 45k (64 envs) and 53k (256 envs) with
  ``tune_allocator()``, 11k and 15k without it.
* With 2 threads while the other job used both cores, everything collapsed (features at 1024
  envs: 5-12k agent-steps/s): OpenMP threads oversubscribed. Use 1 thread on shared cores.
* highway-env ``roundabout-v0``: 119-167 vehicle-steps/s (about 4 vehicles, one env step = 1 s
  simulated), so features at 1024 envs is 2,800-3,200x its vehicle-steps/s (560-640x in
  simulated vehicle-seconds per second, our step being 0.2 s).
* VMAS ``navigation`` (4 agents): 581-642 / 33.6-38.8k / 118-122k agent-steps/s, microtraffic
  features 3.2-6.2x faster at each size; ``road_traffic``: 66-135 / 871-1,142 agent-steps/s
  (18-156x), too slow to run at 1024 envs here.

A later ``--quick --threads 1`` run with the machine otherwise idle (load 1.0): features 3,620 /
111,673 / 482,249 agent-steps/s at 1 / 64 / 1024 envs; raster 2,523 / 6,980 at 1 / 64 envs
(default allocator); highway-env 133.6 vehicle-steps/s, so features@1024 is 3,610x; VMAS
navigation 490 / 29,501 / 128,885 (microtraffic 7.4x / 3.8x / 3.7x); road_traffic 157 / 946.
After the features gained two arrival times per neighbour (36 floats instead of 28), the same
command (load 1.5): features 3,731 / 157,353 / 488,076; raster 2,499 / 9,859; highway-env
209.9 (features@1024 2,326x); VMAS navigation 1,242 / 59,108 / 229,674 (3.0x / 2.7x / 2.1x).

Against the targets: highway-env >= 1000x is met; features >= 500k at 1024 envs was reached by
the bare step timing (590k) but not by the end-to-end loop under contention (379-471k); raster
>= 30k was reached only with ``tune_allocator()`` (24-53k), not with the default allocator.

What profiling found:

* The step is dominated by the pairwise relation pass (``sim/interaction.py``): a handful of
  gathers from the route tables and about forty element-wise ops on ``[E, N, N, K]``. Advanced
  indexing (``t[idx]``) on CPU was 3-5x slower than ``torch.take`` / ``index_select`` on the same
  data, and reading bool flags out of a packed float table with strides cost more than the
  arithmetic; both were replaced.
* An in-place ``|=`` on the slot mask aliased the "acted" output of the same step (a test caught
  it); state tensors are now rebound, never mutated, inside ``World.step``.
* Raster mode is bound by memory traffic, not arithmetic: a fresh float32 ``[E, n, 7, 84, 84]``
  tensor is 197 kB per agent, and on this VM a freshly allocated (page-faulting) 100 MB buffer
  costs ~40 ms to fill, against ~15 ms in place. Static layers (navigable space, own path,
  give-way lines) are precomputed every metre of every route, bit-packed (1 byte per pixel) and
  gathered; obstacles are splatted as ~55 points per footprint and written with one
  ``index_put_``; the output is written once (no ``cat``/``where`` passes). The affine-grid crop
  is only used once, at construction.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import torch


def _rate(step: Callable[[], int], seconds: float, warmup: int = 3, min_steps: int = 3) -> float:
    """Agent-steps per second of ``step`` (which returns the agent-steps it did)."""
    for _ in range(warmup):
        step()
    done, n, t0 = 0, 0, time.perf_counter()
    while n < min_steps or time.perf_counter() - t0 < seconds:
        done += step()
        n += 1
    return done / (time.perf_counter() - t0)


def bench_microtraffic(num_envs: int, obs_mode: str, seconds: float, cars: int = 8) -> float:
    from microtraffic import envs

    env = envs.make("roundabout", num_envs=num_envs, typologies={"car": cars},
                    obs_mode=obs_mode, seed=0)
    state = {"td": env.reset()}

    def step() -> int:
        td = env.rand_action(state["td"])
        _, state["td"] = env.step_and_maybe_reset(td)
        return num_envs * cars

    return _rate(step, seconds)


def bench_highway(seconds: float) -> tuple[float, float] | None:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("roundabout-v0")
    env.reset(seed=0)
    cfg = env.unwrapped.config
    step_seconds = 1.0 / cfg["policy_frequency"]

    def step() -> int:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n = len(env.unwrapped.road.vehicles)
        if term or trunc:
            env.reset()
        return n

    rate = _rate(step, seconds, warmup=2)
    return rate, rate * step_seconds


def bench_vmas(scenario: str, num_envs: int, seconds: float) -> float | None:
    try:
        from torchrl.envs.libs.vmas import VmasEnv
    except ImportError:
        return None
    try:
        env = VmasEnv(scenario, num_envs=num_envs, device="cpu", seed=0)
    except Exception as err:  # a scenario may need files or options we do not have
        print(f"  vmas {scenario}: not run ({type(err).__name__}: {err})")
        return None
    n_agents = env.n_agents
    state = {"td": env.reset()}

    def step() -> int:
        td = env.rand_action(state["td"])
        _, state["td"] = env.step_and_maybe_reset(td)
        return num_envs * n_agents

    return _rate(step, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (about a minute)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--seconds", type=float, default=None, help="time per measurement")
    parser.add_argument("--no-peers", action="store_true", help="skip highway-env and VMAS")
    parser.add_argument("--tune-allocator", action="store_true",
                        help="call microtraffic.sim.raster.tune_allocator() first (glibc)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.tune_allocator:
        from microtraffic.sim.raster import tune_allocator

        print(f"tune_allocator(): {tune_allocator()}")
    seconds = args.seconds or (1.0 if args.quick else 4.0)
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs{load}, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads)")
    sizes = (1, 64, 1024)
    ours: dict[tuple[int, str], float] = {}
    for obs_mode in ("features", "raster"):
        for n in sizes:
            if obs_mode == "raster" and n == 1024 and args.quick:
                continue
            rate = bench_microtraffic(n, obs_mode, seconds if n < 1024 else max(seconds, 2.0))
            ours[(n, obs_mode)] = rate
            print(f"microtraffic roundabout {obs_mode:8s} num_envs={n:5d}: "
                  f"{rate:12,.0f} agent-steps/s")
    if args.no_peers:
        return
    hw = bench_highway(seconds * 2)
    if hw is None:
        print("highway-env: not installed (pip install highway-env)")
    else:
        print(f"highway-env roundabout-v0: {hw[0]:12,.1f} vehicle-steps/s "
              f"({hw[1]:,.1f} simulated vehicle-seconds/s)")
        best = ours[(1024, "features")]
        print(f"  ratio features@1024 / highway-env: {best / hw[0]:,.0f}x vehicle-steps, "
              f"{best * 0.2 / hw[1]:,.0f}x simulated vehicle-seconds")
        if (64, "raster") in ours:
            print(f"  ratio raster@64 / highway-env: {ours[(64, 'raster')] / hw[0]:,.0f}x")
    # road_traffic takes over a minute per step at 1024 envs on 2 cores: measured up to 64
    for scenario, scen_sizes in (("navigation", sizes), ("road_traffic", sizes[:2])):
        for n in scen_sizes:
            rate = bench_vmas(scenario, n, seconds)
            if rate is None:
                break
            mine = ours[(n, "features")]
            print(f"vmas {scenario:12s} num_envs={n:5d}: {rate:12,.0f} agent-steps/s; "
                  f"microtraffic features / vmas = {mine / rate:.2f}x")


if __name__ == "__main__":
    main()
