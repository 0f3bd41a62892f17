"""PettingZoo ``ParallelEnv`` face of a traffic scenario (one world, ``num_envs=1``).

Two ways to name agents (``agent_mode``):

* ``"vehicles"`` (default, a strict ``ParallelEnv``): agents are vehicles. Every vehicle gets a
  fresh name ``<typology>_<k>`` when it spawns and leaves ``agents`` after its last step
  (PettingZoo forbids reviving an agent), so ``possible_agents`` lists as many names per
  typology as its slots can host within the ``max_steps`` world steps of an episode (a slot
  hosts at most one vehicle every two steps). ``reset`` answers a lookup of any possible agent
  with its empty value (zeros, the empty info), while its keys stay the live agents: TorchRL's
  ``PettingZooWrapper`` reads one observation and one info per possible agent at reset.
* ``"slots"`` (for vector-env tools such as SuperSuit and Stable-Baselines3): agents are the
  fixed slots ``<typology>_<i>``, always all present. An empty slot observes zeros and earns 0;
  when a slot's vehicle ends, the slot is terminated or truncated in that step (a per-slot
  done) and stays on, empty, until the next vehicle spawns there: a vector env's episode
  boundary, which a strict ``ParallelEnv`` would not allow (its agents are never revived).

In both modes every live vehicle (every slot) is truncated at the horizon, and ``agents`` is
empty after it. Infos have one fixed set of keys with finite values, so two runs with the same
seed compare equal and TorchRL can build a spec from them: ``speed`` (m/s), ``arrived``,
``crashed``, ``timed_out``, ``travel_time`` (s on the road so far: the trip time at a vehicle's
last step), ``entry_gap`` (s to the nearest priority vehicle when crossing a give-way line in
this step, ``inf`` when no gap was measured); slots add ``present`` and ``spawned``.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable, Iterable
from typing import Any, Literal

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDictBase

from microtraffic import envs as _envs
from microtraffic.envs.traffic import INFO_FLAGS, TrafficEnv

AGENT_MODES = ("vehicles", "slots")
AgentMode = Literal["vehicles", "slots"]


class AgentDict(dict):
    """A dict of the live agents that answers a lookup of another possible agent with that
    agent's empty value (``dict.__missing__``): its keys, iteration and ``in`` stay the live
    agents (PettingZoo's contract), while TorchRL's wrapper, which indexes every possible agent
    at reset, gets zeros for the vehicles not yet on the road."""

    def __init__(self, data: dict[str, Any], possible: Iterable[str],
                 empty: Callable[[str], Any]) -> None:
        super().__init__(data)
        self._possible = frozenset(possible)
        self._empty = empty

    def __missing__(self, key: str) -> Any:
        if key in self._possible:
            return self._empty(key)
        raise KeyError(key)

    def __deepcopy__(self, memo: dict[int, Any]) -> AgentDict:
        # the values are copied; the fallback is shared (it would drag the env along)
        return AgentDict({k: copy.deepcopy(v, memo) for k, v in self.items()}, self._possible,
                         self._empty)


class TrafficParallelEnv(ParallelEnv):
    """Parallel PettingZoo API over a :class:`~microtraffic.envs.traffic.TrafficEnv`."""

    metadata = {"name": "microtraffic_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, env: TrafficEnv, max_steps: int = 500, render_mode: str | None = None,
                 agent_mode: AgentMode = "vehicles") -> None:
        if env.num_envs != 1:
            raise ValueError(f"the PettingZoo face runs one world, got num_envs={env.num_envs}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if agent_mode not in AGENT_MODES:
            raise ValueError(f"unknown agent_mode {agent_mode!r}; expected one of "
                             f"{list(AGENT_MODES)}")
        self.env = env
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.agent_mode = agent_mode
        self._slots: list[tuple[str, int]] = []  # (group, index in group) per learner slot
        self._world_slot: list[int] = []  # index of each learner slot in the world
        names: list[str] = []
        for g in env.groups:
            sl = env.group_slices[g]
            n = sl.stop - sl.start
            self._slots += [(g, i) for i in range(n)]
            self._world_slot += list(range(sl.start, sl.stop))
            per_slot = 1 if agent_mode == "slots" else self.max_steps // 2 + 1
            names += [f"{g}_{k}" for k in range(n * per_slot)]
        self.possible_agents = names
        self.agents: list[str] = []
        self._slot_agent: list[str | None] = [None] * len(self._slots)
        self._counter = dict.fromkeys(env.groups, 0)
        self._td: TensorDictBase | None = None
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
            dtype = torch.empty((), dtype=spec["pixels"].dtype).numpy().dtype
            pix = spaces.Box(0, 1, shape=tuple(spec["pixels"].shape[-3:]), dtype=dtype)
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
    def _arrays(self, td: TensorDictBase) -> dict[str, np.ndarray]:
        """One numpy array per entry over all learner slots (groups concatenated), read once
        per step rather than one tensor lookup per agent and key."""
        groups = self.env.groups

        def cat(key: tuple[str, ...], rows: bool = False) -> np.ndarray:
            parts = [td.get((g, *key))[0] for g in groups]
            parts = [p.reshape(p.shape[0], -1) if rows else p.reshape(-1) for p in parts]
            return torch.cat(parts).cpu().numpy()

        out = {k: cat((k,)) for k in ("done", "terminated", "truncated", "mask", "is_init")}
        out["reward"] = cat(("reward",)) if ("reward" in td[groups[0]].keys()) else None
        out["observation"] = cat(("observation",), rows=True)
        if "pixels" in td[groups[0]].keys():
            out["pixels"] = torch.cat([td.get((g, "pixels"))[0] for g in groups]).cpu().numpy()
        for k in (*INFO_FLAGS, "speed", "entry_gap"):
            out[k] = cat(("info", k))
        out["present"] = out["mask"] | out["done"]
        age = self.env.world.age[0, self._world_slot].cpu().numpy()
        out["travel_time"] = np.where(out["present"], age * self.env.dt, 0.0)
        return out

    def _obs(self, a: dict[str, np.ndarray], slot: int) -> Any:
        vec = a["observation"][slot].copy()
        if "pixels" in a:
            return {"observation": vec, "pixels": a["pixels"][slot].copy()}
        return vec

    def _info(self, a: dict[str, np.ndarray], slot: int) -> dict[str, Any]:
        gap = float(a["entry_gap"][slot])
        info: dict[str, Any] = {
            "speed": float(a["speed"][slot]),
            **{k: bool(a[k][slot]) for k in INFO_FLAGS},
            "travel_time": float(a["travel_time"][slot]),
            "entry_gap": gap if math.isfinite(gap) else math.inf,
        }
        if self.agent_mode == "slots":
            info["present"] = bool(a["present"][slot])
            info["spawned"] = bool(a["is_init"][slot])
        return info

    def _empty_observation(self, agent: str) -> Any:
        """Zeros shaped like ``agent``'s observation (made on lookup: only TorchRL's wrapper
        asks, once per possible agent at reset)."""
        space = self.observation_space(agent)
        if isinstance(space, spaces.Dict):
            return {k: np.zeros(s.shape, s.dtype) for k, s in space.spaces.items()}
        return np.zeros(space.shape, space.dtype)

    def _empty_info(self, agent: str) -> dict[str, Any]:
        return {"speed": 0.0, **dict.fromkeys(INFO_FLAGS, False), "travel_time": 0.0,
                "entry_gap": math.inf}

    def _name_new(self, a: dict[str, np.ndarray]) -> list[int]:
        new = np.flatnonzero(a["is_init"]).tolist()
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
        a = self._arrays(td)
        self._t = 0
        self._td = td
        if self.agent_mode == "slots":
            self.agents = list(self.possible_agents)
            self._slot_agent = list(self.possible_agents)
            obs = {name: self._obs(a, s) for s, name in enumerate(self.possible_agents)}
            infos = {name: self._info(a, s) for s, name in enumerate(self.possible_agents)}
            return obs, infos
        self._counter = dict.fromkeys(self.env.groups, 0)
        self._slot_agent = [None] * len(self._slots)
        new = self._name_new(a)
        self.agents = [self._slot_agent[s] for s in new]
        obs = AgentDict({self._slot_agent[s]: self._obs(a, s) for s in new},
                        self.possible_agents, self._empty_observation)
        infos = AgentDict({self._slot_agent[s]: self._info(a, s) for s in new},
                          self.possible_agents, self._empty_info)
        return obs, infos

    def _actions(self, actions: dict[str, Any]) -> TensorDictBase:
        """The last output with every slot's action: the given ones, idle for the others."""
        env = self.env
        td = self._td.copy()  # shallow: only the action entries are new
        for g in env.groups:
            td.set(g, td.get(g).copy())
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
        return td

    def step(self, actions: dict[str, Any]):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        out = self.env.step(self._actions(actions))["next"]
        self._t += 1
        horizon = self._t >= self.max_steps
        a = self._arrays(out)
        # what TorchRL's rollout would carry to the next step
        self._td = out.exclude(*[(g, "reward") for g in self.env.groups])
        if self.agent_mode == "slots":
            return self._step_slots(a, horizon)
        obs, rew, term, trunc, infos = {}, {}, {}, {}, {}
        live = []
        for slot, name in enumerate(self._slot_agent):
            if name is None or name not in self.agents:
                continue
            obs[name] = self._obs(a, slot)
            rew[name] = float(a["reward"][slot])
            term[name] = bool(a["terminated"][slot])
            trunc[name] = bool(a["truncated"][slot]) or (horizon and not term[name])
            infos[name] = self._info(a, slot)
            if term[name] or trunc[name]:
                self._slot_agent[slot] = None
            else:
                live.append(name)
        if not horizon:
            for slot in self._name_new(a):
                name = self._slot_agent[slot]
                obs[name] = self._obs(a, slot)
                rew[name], term[name], trunc[name] = 0.0, False, False
                infos[name] = self._info(a, slot)
                live.append(name)
        self.agents = live
        return obs, rew, term, trunc, infos

    def _step_slots(self, a: dict[str, np.ndarray], horizon: bool):
        """Every slot reports every step; its done marks the end of the vehicle in it."""
        names = self.possible_agents
        obs = {name: self._obs(a, s) for s, name in enumerate(names)}
        rew = {name: float(a["reward"][s]) for s, name in enumerate(names)}
        term = {name: bool(a["terminated"][s]) for s, name in enumerate(names)}
        trunc = {name: bool(a["truncated"][s]) or (horizon and not term[name])
                 for s, name in enumerate(names)}
        infos = {name: self._info(a, s) for s, name in enumerate(names)}
        self.agents = [] if horizon else list(names)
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
    name: str, max_steps: int = 500, render_mode: str | None = None,
    agent_mode: AgentMode = "vehicles", **kwargs: Any
) -> TrafficParallelEnv:
    """PettingZoo face of the registered scenario ``name`` (e.g. ``"roundabout"``); agents are
    vehicles (``agent_mode="vehicles"``) or fixed slots (``"slots"``, for vector-env tools)."""
    if kwargs.setdefault("num_envs", 1) != 1:
        raise ValueError(f"the PettingZoo face runs one world, got num_envs={kwargs['num_envs']}")
    env = _envs.make(name, **kwargs)
    if not isinstance(env, TrafficEnv):
        raise TypeError(f"scenario {name!r} is not a microtraffic traffic env")
    return TrafficParallelEnv(env, max_steps=max_steps, render_mode=render_mode,
                              agent_mode=agent_mode)


__all__ = ["AGENT_MODES", "AgentDict", "TrafficParallelEnv", "make_pettingzoo"]
