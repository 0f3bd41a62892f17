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
        self.mask_key: NestedKey | None = (*group, "mask") if group else None
        self._acc: torch.Tensor | None = None

    def _valid(self, batch: TensorDictBase, like: torch.Tensor) -> torch.Tensor | None:
        """The group's validity mask shaped like the reward, if it has one."""
        mask = batch.get(self.mask_key, None) if self.mask_key is not None else None
        if mask is None:
            return None
        return mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim))).expand(like.shape)

    def done(self, batch: TensorDictBase) -> torch.Tensor:
        """Where an agent's episode ends in this batch, shaped like the reward: its done flag
        (its group's, or the team-level one broadcast) on a valid transition. An agent that has
        left (TorchRL's PettingZoo wrapper keeps it done while it is gone) ends nothing."""
        reward = batch.get(("next", self.reward_key))
        done = batch.get(("next", self.done_key), None)
        if done is None:
            done = batch.get(("next", "done"))
        while done.ndim < reward.ndim:
            done = done.unsqueeze(-2)
        done = done.expand(reward.shape)
        valid = self._valid(batch, reward)
        return done if valid is None else done & valid

    def update(self, batch: TensorDictBase) -> list[float]:
        """Add the batch's rewards; return the returns of the episodes that ended in it.

        Where the group has a validity ``mask``, only valid transitions count.
        """
        tdim = batch.ndim - 1
        reward = batch.get(("next", self.reward_key))
        valid = self._valid(batch, reward)
        if valid is not None:
            reward = torch.where(valid, reward, torch.zeros_like(reward))
        reward = reward.movedim(tdim, 0)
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


class LaneEpisodeEnds:
    """Delayed A3C's push rule: has every lane ended an episode since the last push?

    A lane (one environment instance of a batched env) ends an episode when any of its agents'
    episodes ends. :meth:`all_ended` records a segment's ends and, once every lane has ended
    at least one episode, answers ``True`` and starts counting afresh. With a single lane this
    is "push once per episode", the authors' D-A3C.
    """

    def __init__(self, batch_size: torch.Size, trackers: list[EpisodeReturns]) -> None:
        self._dims = len(batch_size)
        self._trackers = trackers
        self._ended = torch.zeros(batch_size, dtype=torch.bool)

    def all_ended(self, segment: TensorDictBase) -> bool:
        for tracker in self._trackers:
            self._ended |= tracker.done(segment).flatten(self._dims).any(-1)
        if bool(self._ended.all()):
            self._ended.zero_()
            return True
        return False
