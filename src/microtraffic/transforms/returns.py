"""Per-vehicle episode returns, the TorchRL way: ``(group, "episode_reward")`` per slot.

TorchRL's :class:`~torchrl.envs.transforms.RewardSum` restarts its sums on ``_reset`` signals.
A traffic world never resets when a vehicle ends (its root ``done`` stays False and the env's
``maybe_reset`` skips resets), so ``RewardSum(reset_keys=[(group, "_reset")])`` adds up every
vehicle that ever used a slot. :class:`VehicleReturns` keeps one sum per *vehicle* instead:

* a vehicle's sum starts at 0 when it spawns (``(group, "is_init")``) and grows by its reward
  in every step it acts (``(group, "mask")`` set in the step's input);
* in the output of the step where the vehicle ends (``(group, "done")``) it holds the
  vehicle's whole return, so ``next[group, "episode_reward"][next[group, "done"]]`` lists
  the returns of the vehicles that ended, as TorchRL's loggers and tutorials read them;
* an empty slot reads 0.

Like ``RewardSum`` it is stateless: the running sums travel in the tensordict (TorchRL's
``step_mdp`` carries them to the next step), so collectors, batched envs and segment
boundaries need nothing special. Put it after the transforms that change the reward (the
``style`` transform), so that it sums the reward the agents are trained on.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import Transform

from microtraffic import plugins

__all__ = ["VehicleReturns", "make_vehicle_returns"]


class VehicleReturns(Transform):
    """Writes ``(group, out_key)`` ``[*batch, n, 1]``: each vehicle's reward summed over its life.

    Args:
        groups: agent groups to track; default: every group of the parent env that has a
            ``reward``, a ``mask`` and an ``is_init`` entry.
        in_key: the reward entry inside a group (default ``"reward"``).
        out_key: the sum entry inside a group (default ``"episode_reward"``, RewardSum's name).
    """

    def __init__(self, groups: Sequence[str] | None = None, *, in_key: str = "reward",
                 out_key: str = "episode_reward") -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._groups = list(groups) if groups is not None else None
        self.reward_name = in_key
        self.sum_name = out_key

    # -- groups ------------------------------------------------------------------------
    @property
    def groups(self) -> list[str]:
        if self._groups is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError("VehicleReturns needs groups= or a parent env")
            base = parent.base_env
            obs, rew = base.full_observation_spec, base.full_reward_spec
            self._groups = [
                g for g in rew.keys()
                if isinstance(rew[g], Composite) and self.reward_name in rew[g].keys()
                and g in obs.keys() and {"mask", "is_init"} <= set(obs[g].keys())
            ]
            if not self._groups:
                raise ValueError("VehicleReturns: the env has no agent group with a reward, "
                                 "a mask and an is_init entry")
        return self._groups

    # -- specs -------------------------------------------------------------------------
    def _sum_spec(self, group: str) -> TensorSpec:
        reward = self.parent.full_reward_spec[group, self.reward_name]
        return Unbounded(reward.shape, dtype=reward.dtype, device=reward.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for g in self.groups:
            observation_spec[g, self.sum_name] = self._sum_spec(g)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # as RewardSum: the running sum is also state, carried into the next step's input
        state = input_spec["full_state_spec"]
        if state is None:
            state = Composite(shape=input_spec.shape, device=input_spec.device)
        for g in self.groups:
            if g not in state.keys():  # the group's shape [*batch, n], as RewardSum does
                state[g] = self.parent.full_reward_spec[g].empty()
            state[g, self.sum_name] = self._sum_spec(g)
        input_spec["full_state_spec"] = state
        return input_spec

    # -- Transform hooks ---------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        # every vehicle in a reset world is new; for a partial reset, TorchRL keeps the other
        # worlds' entries itself (EnvBase._update_during_reset)
        for g in self.groups:
            like = tensordict_reset.get((g, "is_init"))
            spec = self._sum_spec(g)
            tensordict_reset.set((g, self.sum_name),
                                 torch.zeros(like.shape, dtype=spec.dtype, device=like.device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        for g in self.groups:
            reward = next_tensordict.get((g, self.reward_name))
            acted = tensordict.get((g, "mask"), None)
            if acted is None:
                raise KeyError(f"VehicleReturns needs ({g!r}, 'mask') in the step's input: it "
                               "tells which vehicles acted")
            acted = acted.reshape(reward.shape)
            prev = tensordict.get((g, self.sum_name), None)
            if prev is None:
                prev = torch.zeros_like(reward)
            # a vehicle that spawned in the previous output starts from 0, even in a slot whose
            # previous vehicle ended in that same step (its return was shown there)
            fresh = tensordict.get((g, "is_init"), None)
            if fresh is not None:
                prev = torch.where(fresh.reshape(reward.shape), torch.zeros_like(prev), prev)
            value = torch.where(acted, prev + reward, torch.zeros_like(reward))
            next_tensordict.set((g, self.sum_name), value)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("VehicleReturns sums over a vehicle's steps: use it inside a "
                           "TransformedEnv")


def make_vehicle_returns(**kwargs: Any) -> VehicleReturns:
    """Entry point of the built-in ``vehicle_returns`` transform plugin."""
    return VehicleReturns(**kwargs)


make_vehicle_returns.accepted_kwargs = plugins.forwarded_kwargs(  # type: ignore[attr-defined]
    make_vehicle_returns, VehicleReturns)
