"""Picklable traffic env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase

from microtraffic import recipes
from microtraffic.envs import make_with_transforms


def styled_roundabout(num_envs: int = 8, seed: int | None = None,
                      fixed: Mapping[str, float] | None = None) -> EnvBase:
    """The main job's roundabout (the shipped ``roundabout`` recipe), ``num_envs`` lanes;
    ``fixed`` pins style values (as a sweep does)."""
    spec = recipes.load_recipe("roundabout")["env"]
    transforms = [(name, {**kw, "fixed": dict(fixed)} if name == "style" and fixed else kw)
                  for name, kw in spec["transforms"]]
    return make_with_transforms(spec["name"], transforms=transforms,
                                **{**spec["kwargs"], "num_envs": num_envs, "seed": seed})


class _Always(nn.Module):
    def __init__(self, action: int) -> None:
        super().__init__()
        self.action = action

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.full(observation.shape[:-1], self.action, dtype=torch.long)


class _Uniform(nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.randint(0, self.n, observation.shape[:-1])


def constant_driver(action: int, group: str = "car") -> TensorDictModule:
    """Every vehicle of ``group`` takes the same discrete action (0 brake, 1 keep, 2 speed up)."""
    return TensorDictModule(_Always(action), in_keys=[(group, "observation")],
                            out_keys=[(group, "action")])


def random_driver(n_actions: int = 3, group: str = "car") -> TensorDictModule:
    """Every vehicle of ``group`` draws its discrete action uniformly (torch's global RNG)."""
    return TensorDictModule(_Uniform(n_actions), in_keys=[(group, "observation")],
                            out_keys=[(group, "action")])
