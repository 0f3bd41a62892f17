"""Base of transforms that give every vehicle values drawn when it spawns and kept for its life.

TorchRL transforms see one step at a time; a driving style, a comfort weight or any other
per-vehicle trait must instead survive from a vehicle's spawn (``(group, "is_init")``) to its
end while its slot is refilled by other vehicles. This base keeps that state, redraws it exactly
at spawns (and for the lanes of a partial reset), and hands the subclass three hooks:

* :meth:`sample` — fresh values ``[*shape, k]`` for new vehicles;
* :meth:`write` — put the values where the policy and metrics see them, typically through
  :meth:`append_observation` (zeroed for empty slots), with :meth:`widen_specs` to match;
* :meth:`reward` — the reward of a step, computed with the values of the vehicles that acted.

A plugin adds a new trait by subclassing it (see the ``comfort`` transform of
``microtraffic-heavy-vehicles``), without touching the env.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import Transform

__all__ = ["PerVehicleTransform"]


class PerVehicleTransform(Transform):
    """Per-vehicle values, drawn at spawn, kept for the vehicle's life (see the module doc).

    Args:
        groups: agent groups to condition; default: every group of the parent env whose
            observation spec holds all of :attr:`group_entries`.
        seed: seed of the value generator; ``None`` draws one from torch's global RNG at the
            first reset, so each seeded A3C worker gets its own reproducible stream.
    """

    #: entries (relative to a group) a group needs to be conditioned automatically
    group_entries: tuple[NestedKey, ...] = ("is_init", "mask")

    def __init__(self, groups: Sequence[str] | None = None, *, seed: int | None = None,
                 observation_key: str = "observation") -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.observation_key = observation_key
        self._groups = list(groups) if groups is not None else None
        self._seed = seed
        self._gen: torch.Generator | None = None
        self._values: dict[str, torch.Tensor] = {}  # group -> [*batch, n, k]

    # -- hooks for subclasses ----------------------------------------------------------
    def sample(self, shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        """Values ``[*shape, k]`` for vehicles that have just spawned."""
        raise NotImplementedError

    def write(self, td: TensorDictBase, group: str, values: torch.Tensor) -> None:
        """Show ``values`` ``[*batch, n, k]`` in ``td`` (an env output)."""
        raise NotImplementedError

    def reward(self, td: TensorDictBase, next_td: TensorDictBase, group: str,
               values: torch.Tensor) -> torch.Tensor | None:
        """The group's reward for the step ``td -> next_td``; ``None`` leaves it unchanged."""
        return None

    # -- helpers for subclasses --------------------------------------------------------
    def append_observation(self, td: TensorDictBase, group: str, shown: torch.Tensor) -> None:
        """Append ``shown`` ``[*batch, n, m]`` to the group's observation, zeros for empty slots
        (a vehicle that ends in this step still shows its values: a truncated one's last
        observation is what its value is bootstrapped from)."""
        present = td.get((group, "mask"))
        done = td.get((group, "done"), None)
        if done is not None:
            present = present | done.squeeze(-1)
        shown = torch.where(present[..., None], shown, torch.zeros_like(shown))
        obs = td.get((group, self.observation_key))
        td.set((group, self.observation_key), torch.cat([obs, shown.to(obs.dtype)], -1))

    def widen_specs(self, observation_spec: Composite, columns: int,
                    entries: dict[NestedKey, Callable[[torch.Size, Any], TensorSpec]]
                    ) -> Composite:
        """Specs to match :meth:`append_observation` (``columns`` more) and the added
        ``entries`` (relative key -> ``spec(group_shape, device)``) for every group."""
        for group in self.groups:
            obs = observation_spec[group, self.observation_key]
            observation_spec[group, self.observation_key] = Unbounded(
                (*obs.shape[:-1], obs.shape[-1] + columns), dtype=obs.dtype, device=obs.device)
            shape = observation_spec[group].shape
            for key, make in entries.items():
                rel = (key,) if isinstance(key, str) else tuple(key)
                observation_spec[(group, *rel)] = make(shape, obs.device)
        return observation_spec

    # -- state -------------------------------------------------------------------------
    @property
    def groups(self) -> list[str]:
        if self._groups is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError(f"{type(self).__name__} needs groups= or a parent env")
            spec = parent.base_env.full_observation_spec
            keys = set(spec.keys(True))
            self._groups = [
                g for g in spec.keys()
                if isinstance(spec[g], Composite)
                and all((g, *((e,) if isinstance(e, str) else e)) in keys
                        for e in self.group_entries)
            ]
            if not self._groups:
                raise ValueError(
                    f"{type(self).__name__}: the env has no agent group with the entries "
                    f"{list(self.group_entries)}")
        return self._groups

    def values(self, group: str) -> torch.Tensor:
        """The current values of ``group``'s slots ``[*batch, n, k]``."""
        return self._values[group]

    def _generator(self) -> torch.Generator:
        if self._gen is None:
            seed = self._seed if self._seed is not None else int(torch.randint(2**62, ()).item())
            self._gen = torch.Generator().manual_seed(seed)
        return self._gen

    def _draw(self, shape: torch.Size, device: torch.device | str) -> torch.Tensor:
        return self.sample(shape, self._generator()).to(device)

    def _refresh(self, td: TensorDictBase, group: str, lanes: torch.Tensor | None) -> None:
        """Draw new values for the slots where a vehicle has just spawned."""
        is_init = td.get((group, "is_init")).squeeze(-1)
        if lanes is not None:  # only the lanes being reset
            is_init = is_init & lanes.reshape(*td.batch_size, *([1] * (is_init.ndim - td.ndim)))
        old = self._values.get(group)
        if old is None or old.shape[:-1] != is_init.shape:
            old = self._draw(is_init.shape, is_init.device)
        self._values[group] = torch.where(is_init[..., None],
                                          self._draw(is_init.shape, is_init.device), old)

    # -- Transform hooks ---------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        lanes = None if tensordict is None else tensordict.get("_reset", None)
        for group in self.groups:
            if lanes is None or group not in self._values:
                # a fresh world: every vehicle in it is new
                shape = tensordict_reset.get((group, "mask")).shape
                self._values[group] = self._draw(shape, tensordict_reset.device or "cpu")
            else:
                self._refresh(tensordict_reset, group, lanes)
            self.write(tensordict_reset, group, self._values[group])
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        for group in self.groups:
            # the reward of this step belongs to the vehicles that acted, with their old values
            reward = self.reward(tensordict, next_tensordict, group, self._values[group])
            if reward is not None:
                next_tensordict.set((group, "reward"), reward)
            self._refresh(next_tensordict, group, None)
            self.write(next_tensordict, group, self._values[group])
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            f"{type(self).__name__} keeps per-vehicle state: use it inside a TransformedEnv")
