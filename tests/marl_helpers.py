"""Picklable multi-agent env factories for the tests (spawned workers import them by name)."""

from __future__ import annotations

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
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


class LeavingAgents(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` whose agents leave mid-episode, one at a time.

    Agent ``agent_i`` walks a corridor of length ``i + 2`` (action 1 steps forward, 0 stays);
    it pays ``-0.1`` per step and earns ``+1`` and leaves (``terminated``) at its exit, so the
    agents with short corridors are gone while the others still act. The episode is truncated
    after ``max_cycles`` steps. Its observation is ``[position / length, time / max_cycles]``.
    """

    metadata = {"name": "leaving_agents_v0"}

    def __init__(self, n_agents: int = 3, max_cycles: int = 12) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.length = {a: i + 2 for i, a in enumerate(self.possible_agents)}
        self.max_cycles = max_cycles
        self._obs_space = gymnasium.spaces.Box(0.0, 1.0, (2,), dtype=np.float32)
        self._act_space = gymnasium.spaces.Discrete(2)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self._pos: dict[str, int] = {}
        self._t = 0

    def observation_space(self, agent: str):
        return self._obs_space

    def action_space(self, agent: str):
        return self._act_space

    def _obs(self, agent: str):
        return np.array([self._pos[agent] / self.length[agent], self._t / self.max_cycles],
                              dtype=np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.agents = list(self.possible_agents)
        self._pos = dict.fromkeys(self.agents, 0)
        self._t = 0
        return {a: self._obs(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict):
        self._t += 1
        obs, rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:  # actions of agents that left are ignored
            self._pos[a] = min(self._pos[a] + int(actions[a]), self.length[a])
            term[a] = self._pos[a] == self.length[a]
            trunc[a] = not term[a] and self._t >= self.max_cycles
            rew[a] = 1.0 if term[a] else -0.1
            obs[a], info[a] = self._obs(a), {}
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, info

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass

    def state(self):
        raise NotImplementedError


def leaving_agents() -> EnvBase:
    """:class:`LeavingAgents` through the ``pettingzoo`` plugin (``use_mask=True``).

    TorchRL ends a parallel env's episode as soon as any agent is done (``done_on_any``), so an
    agent that left would never be seen masked; here the episode runs on until every agent has
    left, as a traffic lane does, and the ones that left stay in the data with ``mask`` False.
    """
    return make("pettingzoo", env=LeavingAgents, done_on_any=False)
