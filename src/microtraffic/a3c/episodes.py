"""Per-agent episode returns, tracked across segments inside a worker.

TorchRL's ``RewardSum`` resets its sums on the env's ``_reset`` signals, which suits envs that
reset whole lanes; in a traffic world that runs on, a vehicle's episode ends (its ``done``)
while the lane goes on and the slot is refilled without a reset. This small tracker sums each
agent's reward over the steps of the collected segments and emits the sum when that agent's
done flag (its group's, or the team-level one broadcast) is set, for single- and multi-agent
envs alike.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


class EpisodeReturns:
    """Running returns for one reward key; call :meth:`update` with every collected batch."""

    def __init__(self, reward_key: NestedKey) -> None:
        self.reward_key = reward_key
        group = reward_key[:-1] if isinstance(reward_key, tuple) else ()
        self.done_key: NestedKey = (*group, "done") if group else "done"
        self._acc: torch.Tensor | None = None

    def done(self, batch: TensorDictBase) -> torch.Tensor:
        """The done flags of this reward's agents, shaped like the reward."""
        reward = batch.get(("next", self.reward_key))
        done = batch.get(("next", self.done_key), None)
        if done is None:
            done = batch.get(("next", "done"))
        while done.ndim < reward.ndim:
            done = done.unsqueeze(-2)
        return done.expand(reward.shape)

    def update(self, batch: TensorDictBase) -> list[float]:
        """Add the batch's rewards; return the returns of the episodes that ended in it."""
        tdim = batch.ndim - 1
        reward = batch.get(("next", self.reward_key)).movedim(tdim, 0)
        done = self.done(batch).movedim(tdim, 0)
        if self._acc is None or self._acc.shape != reward.shape[1:]:
            self._acc = torch.zeros_like(reward[0])
        ended: list[torch.Tensor] = []
        for r, d in zip(reward, done):
            self._acc += r
            if d.any():
                ended.append(self._acc[d])
                self._acc = self._acc.masked_fill(d, 0.0)
        return torch.cat(ended).tolist() if ended else []
