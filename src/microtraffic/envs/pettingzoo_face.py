"""PettingZoo ``ParallelEnv`` face of a traffic scenario (one world, ``num_envs=1``).

PettingZoo agents are vehicles, not slots: every vehicle gets a fresh name ``<typology>_<k>``
when it spawns and leaves ``agents`` after its last step (PettingZoo forbids reviving an agent),
so ``possible_agents`` lists as many names per typology as its slots can host within the
episode of ``max_steps`` world steps (a slot hosts at most one vehicle every two steps). At the
horizon every live vehicle is truncated.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from microtraffic import envs as _envs
from microtraffic.envs.traffic import TrafficEnv


class TrafficParallelEnv(ParallelEnv):
    """Parallel PettingZoo API over a :class:`~microtraffic.envs.traffic.TrafficEnv`."""

    metadata = {"name": "microtraffic_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, env: TrafficEnv, max_steps: int = 500, render_mode: str | None = None):
        if env.num_envs != 1:
            raise ValueError(f"the PettingZoo face runs one world, got num_envs={env.num_envs}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
        self.env = env
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self._slots: list[tuple[str, int]] = []  # (group, index in group) per learner slot
        names: list[str] = []
        for g in env.groups:
            sl = env.group_slices[g]
            n = sl.stop - sl.start
            self._slots += [(g, i) for i in range(n)]
            names += [f"{g}_{k}" for k in range(n * (self.max_steps // 2 + 1))]
        self.possible_agents = names
        self.agents: list[str] = []
        self._slot_agent: list[str | None] = [None] * len(self._slots)
        self._counter = dict.fromkeys(env.groups, 0)
        self._td = None
        self._t = 0
        self._idle = {
            g: int(torch.tensor(env.typologies[g].actions).abs().argmin()) for g in env.groups
        }

    # ------------------------------------------------------------------ spaces
    @functools.cache  # noqa: B019 -- PettingZoo wants the same object back
    def observation_space(self, agent: str) -> spaces.Space:
        g = self._group_of(agent)
        spec = self.env.observation_spec[g]
        vec = spaces.Box(-np.inf, np.inf, shape=tuple(spec["observation"].shape[-1:]),
                         dtype=np.float32)
        if "pixels" in spec.keys():
            pix = spaces.Box(0.0, 1.0, shape=tuple(spec["pixels"].shape[-3:]), dtype=np.float32)
            return spaces.Dict({"observation": vec, "pixels": pix})
        return vec

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        g = self._group_of(agent)
        acts = self.env.typologies[g].actions
        if self.env.action_mode == "discrete":
            return spaces.Discrete(len(acts))
        return spaces.Box(min(acts), max(acts), shape=(1,), dtype=np.float32)

    def _group_of(self, agent: str) -> str:
        g, _, k = agent.rpartition("_")
        if g not in self.env.groups or not k.isdigit():
            raise KeyError(f"unknown agent {agent!r}")
        return g

    # ------------------------------------------------------------------ helpers
    def _obs(self, td, slot: int) -> Any:
        g, i = self._slots[slot]
        vec = td[g, "observation"][0, i].cpu().numpy()
        if "pixels" in td[g].keys():
            return {"observation": vec, "pixels": td[g, "pixels"][0, i].cpu().numpy()}
        return vec

    def _info(self, td, slot: int) -> dict[str, float]:
        g, i = self._slots[slot]
        info = td[g, "info"]
        return {k: float(info[k][0, i, 0]) for k in info.keys()}

    def _flat(self, td, key) -> torch.Tensor:
        return torch.cat([td[g, key][0].reshape(-1) for g in self.env.groups])

    def _name_new(self, td) -> list[int]:
        new = self._flat(td, "is_init").nonzero().flatten().tolist()
        for slot in new:
            g, _ = self._slots[slot]
            self._slot_agent[slot] = f"{g}_{self._counter[g]}"
            self._counter[g] += 1
        return new

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.env.set_seed(seed)
        td = self.env.reset()
        self._t = 0
        self._counter = dict.fromkeys(self.env.groups, 0)
        self._slot_agent = [None] * len(self._slots)
        new = self._name_new(td)
        self.agents = [self._slot_agent[s] for s in new]
        self._td = td
        obs = {self._slot_agent[s]: self._obs(td, s) for s in new}
        infos = {self._slot_agent[s]: self._info(td, s) for s in new}
        return obs, infos

    def step(self, actions: dict[str, Any]):
        env = self.env
        td = self._td.clone()
        by_name = {name: s for s, name in enumerate(self._slot_agent) if name is not None}
        for g in env.groups:
            n = env.group_slices[g].stop - env.group_slices[g].start
            if env.action_mode == "discrete":
                a = torch.full((1, n), self._idle[g], dtype=torch.long)
            else:
                a = torch.zeros(1, n, 1)
            td.set((g, "action"), a)
        for name, act in actions.items():
            if name not in by_name:
                continue  # actions for agents that are gone are ignored
            g, i = self._slots[by_name[name]]
            value = torch.as_tensor(np.asarray(act))
            td[g, "action"][0, i] = value.reshape(td[g, "action"][0, i].shape)
        out = env.step(td)["next"]
        self._t += 1
        horizon = self._t >= self.max_steps
        obs, rew, term, trunc, infos = {}, {}, {}, {}, {}
        live = []
        done_flat = self._flat(out, "done")
        term_flat = self._flat(out, "terminated")
        rew_flat = self._flat(out, "reward")
        for slot, name in enumerate(self._slot_agent):
            if name is None or name not in self.agents:
                continue
            obs[name] = self._obs(out, slot)
            rew[name] = float(rew_flat[slot])
            term[name] = bool(term_flat[slot])
            trunc[name] = bool(done_flat[slot] and not term_flat[slot]) or (
                horizon and not bool(done_flat[slot])
            )
            infos[name] = self._info(out, slot)
            if term[name] or trunc[name]:
                self._slot_agent[slot] = None
            else:
                live.append(name)
        if not horizon:
            for slot in self._name_new(out):
                name = self._slot_agent[slot]
                obs[name] = self._obs(out, slot)
                rew[name], term[name], trunc[name] = 0.0, False, False
                infos[name] = self._info(out, slot)
                live.append(name)
        self.agents = live
        # what TorchRL's rollout would carry to the next step
        self._td = out.exclude(*[(g, "reward") for g in env.groups])
        return obs, rew, term, trunc, infos

    def render(self):
        if self.render_mode is None:
            return None
        return self.env.render()

    def close(self) -> None:
        pass

    def state(self) -> np.ndarray:
        """Global state: every slot's route, arc position and speed."""
        w = self.env.world
        return torch.stack([w.route[0].float(), w.s[0], w.v[0]], -1).cpu().numpy()


def make_pettingzoo(
    name: str, max_steps: int = 500, render_mode: str | None = None, **kwargs: Any
) -> TrafficParallelEnv:
    """PettingZoo face of the registered scenario ``name`` (e.g. ``"roundabout"``)."""
    if kwargs.setdefault("num_envs", 1) != 1:
        raise ValueError(f"the PettingZoo face runs one world, got num_envs={kwargs['num_envs']}")
    env = _envs.make(name, **kwargs)
    if not isinstance(env, TrafficEnv):
        raise TypeError(f"scenario {name!r} is not a microtraffic traffic env")
    return TrafficParallelEnv(env, max_steps=max_steps, render_mode=render_mode)


__all__ = ["TrafficParallelEnv", "make_pettingzoo"]
