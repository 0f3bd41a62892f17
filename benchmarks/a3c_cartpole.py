"""Time and frames to solve CartPole-v1: microtraffic A3C against synchronous A2C baselines.

"Solved" = the mean return of the last 20 training episodes reaches 475. For each method the
median over the seeds is reported, all measured in one run on one machine, and the ratios are
printed. Methods:

* ``a3c-1``, ``a3c-2``: microtraffic A3C with 1 and 2 worker processes; each worker runs a
  TorchRL ``Collector`` over its own 8-lane gymnasium vector env, ``n_steps=5``, Adam 1e-3.
* ``torchrl-a2c``: TorchRL's synchronous A2C in one process: a single ``Collector`` over the same
  8-lane env, ``A2CLoss`` with the same networks, TD(1) targets, 40 frames per update.
* ``sb3-a2c``: Stable-Baselines3's ``A2C("MlpPolicy")`` with its defaults (8 envs, n_steps 5,
  RMSprop 7e-4), the tool most users would reach for.

Usage: ``python benchmarks/a3c_cartpole.py [--seeds 0 1 2 3 4] [--max-seconds 240]``. Every
learner runs with one torch thread (one core each; the A3C workers set it themselves).

Measured on the development VM (2 vCPUs, Linux 6.18, torch 2.13.0 CPU, nothing else running),
``--max-seconds 150``, seeds 0-4, medians (every run solved; seconds from the call, process
start-up included; "learning" is frames/s from the first update on, start-up left out):

==============  =========  =========  ==========  ==========
method          seconds    frames     frames/s    learning
==============  =========  =========  ==========  ==========
a3c-1           32.8       127,600    3,579       4,099
a3c-2           29.7       217,000    7,025       8,328
torchrl-a2c     22.5       67,760     3,391       3,401
sb3-a2c         14.4       102,896    7,151       7,154
==============  =========  =========  ==========  ==========

Per seed, frames to solve: a3c-1 127,600 / 337,240 / 57,400 / 66,360 / 132,360, a3c-2
114,520 / 217,000 / 264,640 / 487,880 / 98,280; seconds: a3c-1 32.8 / 85.3 / 17.6 / 20.2 /
37.0, a3c-2 18.6 / 29.7 / 37.7 / 60.4 / 15.2, sb3-a2c 14.6 / 14.4 / 15.7 / 13.6 / 9.2.
Against the throughput issue's targets (the ratios this script prints):

* one worker's frames/s at least SB3's: 0.50 (0.57 while learning), missed;
* two workers at least 1.8x one worker's frames/s: 1.96 (2.03 while learning), met;
* two workers needing no more frames to solve than one: 1.70, missed (two workers needed
  fewer frames in seeds 0 and 4, more in 1-3; 0.47 in the run below, so the seeds' spread is
  larger than the effect);
* two workers' median time to solve at most half of SB3's: 2.06, missed.

Tried for the two workers' frames: Adam 5e-4 per worker instead of 1e-3 (``--methods a3c-2
--a3c-lr 1e-3 5e-4``, seeds 0-2): 276,560 / 326,040 / 144,560 frames against 114,520 /
217,000 / 264,640, not kept.

An earlier session's run (seeds 0-4, ``--max-seconds 150``, without the "learning" column):
a3c-1 40.6 s, 127,600 frames, 2,935 frames/s; a3c-2 15.6 s, 60,040 frames, 4,171
frames/s; torchrl-a2c 23.4 s; sb3-a2c 16.1 s, 6,395 frames/s (two-worker runs were short, so
the start-up of two processes weighed on their frames/s: 1.42x one worker's).

The run before that (seeds 0-2, the older loss that ran the critic over every next state and twice
over the states): a3c-1 40.6 s, 127,360 frames, 3,138 frames/s; a3c-2 50.4 s, 347,560
frames, 6,152 frames/s; torchrl-a2c 19.5 s; sb3-a2c 13.9 s, 7,421 frames/s (the baselines then
with torch's default two threads, one core each since).

Where one worker's segment goes now (cProfile of the worker's loop in one process, 8 s; the
segment is 9.8 ms at 4,100 frames/s unprofiled): the collector's rollout 56 % (the env step
37 %: TorchRL's ``EnvBase.step``, ``GymWrapper`` and the partial reset around gymnasium's own
10 %; the policy 14 %), the loss and its backward 27 %, the push and the optimiser 13 %. SB3
spends 5.6 ms on the same 40 frames, so parity needs 4 ms cut from a segment, more than
TorchRL's plumbing of the env step alone (about 2.7 ms). An earlier profile of a segment
(8 lanes x 5 steps = 40 frames, 1 thread, this machine): collection about 8 ms (TorchRL
``Collector``: policy forward about 0.9 ms a step, of which the ``ProbabilisticActor``
plumbing is most; ``GymWrapper`` step about 0.9 ms; partial reset about 0.4 ms), loss about
2.4 ms (then: ``A2CLoss`` ran the critic on s and s' and again),
backward 0.5 ms, gradient push + shared Adam step 0.8 ms, weight copy 0.1 ms. The per-step cost
barely grows with the number of lanes (16 lanes cost about 1.1x the time of 8), so lanes per
worker are the cheapest speed-up; the per-segment costs are paid once per update.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time
from collections import deque
from dataclasses import dataclass

import torch

from microtraffic.a3c import A3C, A3CConfig
from microtraffic.envs import make
from microtraffic.nets import mlp_actor_critic

SOLVED = 475.0
WINDOW = 20
LANES = 8
N_STEPS = 5


@dataclass
class Run:
    method: str
    seed: int
    solved: bool
    seconds: float
    frames: int
    learning_seconds: float = 0.0  # from the first update on: start-up (processes, imports,
    # env construction) left out

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0

    @property
    def learning_fps(self) -> float:
        return self.frames / self.learning_seconds if self.learning_seconds else 0.0


def run_a3c(workers: int, seed: int, max_seconds: float, max_frames: int,
            lr: float = 1e-3) -> Run:
    env_factory = functools.partial(make, "gym", id="CartPole-v1", num_envs=LANES)
    config = A3CConfig(num_workers=workers, n_steps=N_STEPS, lr=lr, seed=seed,
                       total_frames=max_frames, max_seconds=max_seconds,
                       target_return=SOLVED, return_window=WINDOW, log_interval=0.2)
    start = time.monotonic()  # the workers' update times are on this clock too
    result = A3C(env_factory, mlp_actor_critic, config, progress=False, logger=None).train()
    wall = time.monotonic() - start
    first_update = min(span[0] for span in result.worker_spans.values()) - start
    if result.solved_at is not None:
        frames, _ = result.solved_at
        # wall clock from the call (process start-up included), up to the moment it was seen
        seconds = wall - (result.seconds - result.solved_at[1])
        return Run(f"a3c-{workers}", seed, True, seconds, frames, seconds - first_update)
    last_update = max(span[1] for span in result.worker_spans.values()) - start
    return Run(f"a3c-{workers}", seed, False, wall, result.frames, last_update - first_update)


def run_torchrl_a2c(seed: int, max_seconds: float, max_frames: int) -> Run:
    from torchrl.collectors import Collector
    from torchrl.envs import RewardSum, TransformedEnv
    from torchrl.objectives import A2CLoss
    from torchrl.objectives.utils import ValueEstimators

    torch.manual_seed(seed)
    start = time.perf_counter()
    env = TransformedEnv(make("gym", id="CartPole-v1", num_envs=LANES, seed=seed), RewardSum())
    actor, critic = mlp_actor_critic(env)
    loss = A2CLoss(actor, critic, entropy_coeff=0.01, critic_coeff=0.5,
                   loss_critic_type="l2", functional=False)
    loss.make_value_estimator(ValueEstimators.TD1, gamma=0.99)
    params = list(torch.nn.ModuleList([actor, critic]).parameters())
    optim = torch.optim.Adam(params, lr=1e-3)
    collector = Collector(env, actor, frames_per_batch=LANES * N_STEPS, total_frames=-1,
                          auto_register_policy_transforms=False)
    window: deque[float] = deque(maxlen=WINDOW)
    frames = 0
    first = None
    for batch in collector:
        if first is None:
            first = time.perf_counter() - start
        out = loss(batch)
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        optim.step()
        optim.zero_grad()
        frames += batch.numel()
        done = batch["next", "done"]
        window.extend(batch["next", "episode_reward"][done].tolist())
        elapsed = time.perf_counter() - start
        if len(window) == WINDOW and sum(window) / WINDOW >= SOLVED:
            collector.shutdown()
            return Run("torchrl-a2c", seed, True, elapsed, frames, elapsed - first)
        if elapsed > max_seconds or frames >= max_frames:
            collector.shutdown()
            return Run("torchrl-a2c", seed, False, elapsed, frames, elapsed - first)
    raise AssertionError("unreachable")


def run_sb3_a2c(seed: int, max_seconds: float, max_frames: int) -> Run:
    from stable_baselines3 import A2C
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    start = time.perf_counter()

    class Stop(BaseCallback):
        solved = False
        first: float | None = None

        def _on_step(self) -> bool:
            if Stop.first is None:
                Stop.first = time.perf_counter() - start
            buf = list(self.model.ep_info_buffer)[-WINDOW:]
            if len(buf) == WINDOW and sum(e["r"] for e in buf) / WINDOW >= SOLVED:
                Stop.solved = True
                return False
            return time.perf_counter() - start < max_seconds

    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = A2C("MlpPolicy", env, seed=seed, device="cpu")
    model.learn(total_timesteps=max_frames, callback=Stop())
    seconds = time.perf_counter() - start
    return Run("sb3-a2c", seed, Stop.solved, seconds, model.num_timesteps,
               seconds - (Stop.first or 0.0))


def summarise(runs: list[Run]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for method in dict.fromkeys(r.method for r in runs):
        rs = [r for r in runs if r.method == method]
        out[method] = {
            "solved": sum(r.solved for r in rs), "runs": len(rs),
            "seconds": statistics.median(r.seconds for r in rs),
            "frames": statistics.median(r.frames for r in rs),
            "fps": statistics.median(r.fps for r in rs),
            "learning_fps": statistics.median(r.learning_fps for r in rs),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--max-seconds", type=float, default=240.0)
    parser.add_argument("--max-frames", type=int, default=1_000_000)
    parser.add_argument("--methods", nargs="+",
                        default=["a3c-1", "a3c-2", "torchrl-a2c", "sb3-a2c"])
    parser.add_argument("--a3c-lr", type=float, nargs=2, default=[1e-3, 1e-3],
                        metavar=("ONE", "TWO"),
                        help="Adam's learning rate of a3c-1 and of a3c-2 (every worker's)")
    args = parser.parse_args()
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, python {platform.python_version()}")
    runners = {
        "a3c-1": functools.partial(run_a3c, 1, lr=args.a3c_lr[0]),
        "a3c-2": functools.partial(run_a3c, 2, lr=args.a3c_lr[1]),
        "torchrl-a2c": run_torchrl_a2c,
        "sb3-a2c": run_sb3_a2c,
    }
    runs = []
    threads = torch.get_num_threads()
    for seed in args.seeds:
        for method in args.methods:
            torch.set_num_threads(1)  # one core per learner, as each A3C worker has
            try:
                run = runners[method](seed, args.max_seconds, args.max_frames)
            finally:
                torch.set_num_threads(threads)
            runs.append(run)
            print(f"  {run.method:12s} seed {seed}: {'solved' if run.solved else 'NOT solved'} "
                  f"in {run.seconds:6.1f} s, {run.frames:8d} frames, {run.fps:7.0f} frames/s, "
                  f"{run.learning_fps:7.0f} while learning", flush=True)
    table = summarise(runs)
    print(f"\nmedian over seeds {args.seeds} (solved = mean of last {WINDOW} training "
          f"returns >= {SOLVED:g}):")
    print(f"  {'method':12s} {'solved':>7s} {'seconds':>8s} {'frames':>9s} {'frames/s':>9s} "
          f"{'learning':>9s}")
    for method, row in table.items():
        print(f"  {method:12s} {row['solved']:>3.0f}/{row['runs']:<3.0f} {row['seconds']:8.1f} "
              f"{row['frames']:9.0f} {row['fps']:9.0f} {row['learning_fps']:9.0f}")

    def ratio(a: str, b: str, key: str) -> float | None:
        if a in table and b in table and table[b][key]:
            return table[a][key] / table[b][key]
        return None

    print("\nratios (same run; the throughput issue's targets):")
    for label, value, target in [
        ("a3c-1 frames/s / sb3-a2c frames/s", ratio("a3c-1", "sb3-a2c", "fps"), ">= 1.0"),
        ("  the same while learning", ratio("a3c-1", "sb3-a2c", "learning_fps"), ""),
        ("a3c-2 frames/s / a3c-1 frames/s", ratio("a3c-2", "a3c-1", "fps"), ">= 1.8"),
        ("  the same while learning", ratio("a3c-2", "a3c-1", "learning_fps"), ""),
        ("a3c-2 frames / a3c-1 frames", ratio("a3c-2", "a3c-1", "frames"), "<= 1.0"),
        ("a3c-2 time / sb3-a2c time", ratio("a3c-2", "sb3-a2c", "seconds"), "<= 0.5"),
        ("a3c-2 time / torchrl-a2c time", ratio("a3c-2", "torchrl-a2c", "seconds"), ""),
        ("a3c-2 frames / sb3-a2c frames", ratio("a3c-2", "sb3-a2c", "frames"), ""),
    ]:
        if value is not None:
            print(f"  {label:34s} {value:6.2f}   {('target ' + target) if target else ''}")


if __name__ == "__main__":
    main()
