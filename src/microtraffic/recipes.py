"""Plain-data recipes for an env and its nets, so a checkpoint can rebuild the run it saved.

A recipe is a dict such as ``{"env": {"name": "roundabout", "kwargs": {...}, "transforms":
[["style", {...}]]}, "nets": {"factory": "auto", "hidden": [64, 64], "share_params": true}}``.
It is stored in the checkpoint's ``meta`` and turned back into picklable factories here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

from torchrl.envs import EnvBase

from microtraffic import envs, nets

NETS_FACTORIES = ("auto", "mlp", "multiagent-mlp", "raster")


def env_factory(recipe: Mapping[str, Any]) -> Callable[[], EnvBase]:
    spec = recipe["env"]
    return functools.partial(envs.make_with_transforms, spec["name"],
                             transforms=[tuple(t) for t in spec.get("transforms", [])],
                             **spec["kwargs"])


def is_multiagent(env: EnvBase) -> bool:
    return "reward" not in env.reward_keys


def _auto(env: EnvBase, hidden: tuple[int, ...], activation: str, share_params: bool) -> Any:
    if is_multiagent(env):
        return nets.traffic_actor_critic(env, share_params=share_params, hidden=hidden)
    return nets.mlp_actor_critic(env, hidden=hidden, activation=activation)


def nets_factory(recipe: Mapping[str, Any]) -> Callable[[EnvBase], Any]:
    spec = recipe["nets"]
    name = spec.get("factory", "auto")
    hidden = tuple(spec.get("hidden", (64, 64)))
    activation = spec.get("activation", "tanh")
    share = bool(spec.get("share_params", True))
    if name == "auto":
        return functools.partial(_auto, hidden=hidden, activation=activation, share_params=share)
    if name == "mlp":
        return functools.partial(nets.mlp_actor_critic, hidden=hidden, activation=activation)
    if name == "multiagent-mlp":
        return functools.partial(nets.multiagent_mlp_actor_critic, hidden=hidden,
                                 activation=activation, share_params=share)
    if name == "raster":
        return functools.partial(nets.raster_actor_critic, share_params=share)
    raise ValueError(f"unknown nets factory {name!r}; expected one of {list(NETS_FACTORIES)}")
