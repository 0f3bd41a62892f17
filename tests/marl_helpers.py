"""Picklable multi-agent env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

from torchrl.envs import EnvBase

from microtraffic.envs import make


def two_typologies(num_envs: int = 8) -> EnvBase:
    """VMAS navigation with each of its two agents in a group of its own: two typologies."""
    return make("vmas", scenario="navigation", num_envs=num_envs, n_agents=2, max_steps=50,
                group_map="one_group_per_agent")


def navigation(num_envs: int = 32) -> EnvBase:
    return make("vmas", scenario="navigation", num_envs=num_envs, n_agents=2, max_steps=100)


def spread() -> EnvBase:
    return make("pettingzoo", env="mpe2.simple_spread_v3:parallel_env", N=2, max_cycles=25)
