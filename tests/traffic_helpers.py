"""Picklable traffic env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase

from microtraffic import recipes
from microtraffic.envs import make_with_transforms
from microtraffic.sim import World
from microtraffic.sim.network import Network
from microtraffic.sim.vehicle import VehicleParams


def styled_roundabout(num_envs: int = 8, seed: int | None = None,
                      fixed: Mapping[str, float] | None = None,
                      weights: Mapping[str, float] | None = None) -> EnvBase:
    """The main job's roundabout (the shipped ``roundabout`` recipe), ``num_envs`` lanes;
    ``fixed`` pins style values (as a sweep does), ``weights`` replaces the style's reward
    weights that the recipe sets."""
    spec = recipes.load_recipe("roundabout")["env"]

    def style(kw: dict) -> dict:
        return {**kw, **({"fixed": dict(fixed)} if fixed else {}),
                **({"weights": dict(weights)} if weights is not None else {})}

    transforms = [(name, style(kw) if name == "style" else kw) for name, kw in spec["transforms"]]
    return make_with_transforms(spec["name"], transforms=transforms,
                                **{**spec["kwargs"], "num_envs": num_envs, "seed": seed})


def empty_world(net: Network, n: int = 2) -> World:
    """One world of ``n`` car slots on ``net``, empty and without demand: place cars by hand."""
    w = World(net, [VehicleParams()] * n, 1, dt=0.2, density=0.0,
              generator=torch.Generator().manual_seed(0))
    w.reset(torch.zeros(1, dtype=torch.bool))
    return w


def merge_conflict(net: Network) -> tuple[int, int, int]:
    """(a, b, k): an entering route ``a`` that merges into ring route ``b`` at conflict ``k``."""
    return next((a, b, k) for a, b, k in net.c_valid.nonzero().tolist()
                if net.c_yield[a, b, k] and net.c_merge[a, b, k])


def place(w: World, slot: int, route: int, s: float, v: float) -> None:
    """Put a car in ``slot`` of world 0 at arc position ``s`` of ``route``, at speed ``v``."""
    w.active[0, slot] = True
    w.route[0, slot] = route
    w.s[0, slot], w.v[0, slot] = s, v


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
