"""Episode returns of a policy on a (batched) single-agent TorchRL env."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type


@dataclass
class ReturnStats:
    """Mean and spread of the returns of ``n`` episodes."""

    returns: list[float]

    @property
    def n(self) -> int:
        return len(self.returns)

    @property
    def mean(self) -> float:
        return float(sum(self.returns) / self.n) if self.n else math.nan

    @property
    def std(self) -> float:
        return float(torch.tensor(self.returns).std(unbiased=False)) if self.n else math.nan

    def __str__(self) -> str:
        lo, hi = (min(self.returns), max(self.returns)) if self.n else (math.nan, math.nan)
        return (f"return {self.mean:.2f} +/- {self.std:.2f} over {self.n} episodes "
                f"(min {lo:.2f}, max {hi:.2f})")


def evaluate_returns(env: EnvBase, policy: TensorDictModuleBase, episodes: int = 20, *,
                     deterministic: bool = True, max_steps: int = 100_000) -> ReturnStats:
    """Run ``episodes`` whole episodes, spread evenly over the env's lanes.

    Every lane plays the same number of episodes and only those count, so short episodes are
    not over-represented (a lane that simply finishes first would bias a batched evaluation).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r}; expected a positive integer")
    env = TransformedEnv(env, RewardSum())
    lanes = max(1, env.batch_size.numel())
    quota = torch.full((lanes,), episodes // lanes, dtype=torch.long)
    quota[: episodes % lanes] += 1
    counted = torch.zeros(lanes, dtype=torch.long)
    returns: list[float] = []
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        td = env.reset()
        for _ in range(max_steps):
            td, td_next = env.step_and_maybe_reset(policy(td))
            done = td["next", "done"].reshape(lanes)
            if done.any():
                ep = td["next", "episode_reward"].reshape(lanes)
                for lane in done.nonzero().flatten().tolist():
                    if counted[lane] < quota[lane]:
                        counted[lane] += 1
                        returns.append(float(ep[lane]))
            if bool((counted >= quota).all()):
                return ReturnStats(returns)
            td = td_next
    raise RuntimeError(f"evaluation did not finish {episodes} episodes in {max_steps} steps")
