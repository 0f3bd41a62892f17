"""Picklable traffic env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

from torchrl.envs import EnvBase

from microtraffic.envs import make_with_transforms


def styled_roundabout(num_envs: int = 8, seed: int | None = None) -> EnvBase:
    """The main job's roundabout (the Makefile's ROUNDABOUT recipe), ``num_envs`` lanes."""
    return make_with_transforms("roundabout", transforms=[("style", {})], num_envs=num_envs,
                                typologies={"car": 8}, dt=0.4, max_vehicle_steps=150,
                                danger_time=4.0, seed=seed)
