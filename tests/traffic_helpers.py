"""Picklable traffic env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

from torchrl.envs import EnvBase

from microtraffic.envs import make_with_transforms


def styled_roundabout(num_envs: int = 8, seed: int | None = None) -> EnvBase:
    return make_with_transforms("roundabout", transforms=[("style", {})], num_envs=num_envs,
                                typologies={"car": 8}, seed=seed)
