"""Driving-style conditioning (thesis Section 3.4): one shared policy, many personalities.

Each vehicle draws its style when it spawns and keeps it for its whole life. The style is
appended to that agent's numeric observation, so a parameter-shared policy can tell a hurried
driver from a careful one, and it sets the weights with which the env's named reward terms
are combined, so each driver is rewarded for its own personality:

    reward = w_goal * goal + w_crash * crash
             + (1 - aggressiveness) * (w_danger * danger + w_yield * yield_violation)
             + w_indecision * indecision
             + w_speed * speed_vs_target

    speed_vs_target = -min(|v - target_speed| / target_speed, 1)   (0 for an empty slot)

``aggressiveness`` is drawn in [0, 1] and ``target_speed`` in [4.5, 8.5] m/s by default
(uniformly; ranges configurable); ``fixed`` pins values for evaluation sweeps. The observation
gains ``aggressiveness`` and ``target_speed / speed_scale``; ``(group, "style", key)`` holds the
raw values ``[E, n, 1]`` for metrics. The env's own ``speed`` term (judged against its default
cruise speed) is replaced by ``speed_vs_target``.

New style dimensions arrive as new transforms, not env edits: this one only reads
``(group, "reward_terms")``, ``(group, "info", "speed")``, ``(group, "is_init")`` and
``(group, "mask")``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["DrivingStyle", "STYLE_KEYS", "DEFAULT_RANGES", "DEFAULT_WEIGHTS", "make_style"]

STYLE_KEYS: tuple[str, ...] = ("aggressiveness", "target_speed")
DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "aggressiveness": (0.0, 1.0),
    "target_speed": (4.5, 8.5),
}
# Chosen on the roundabout: a stronger speed weight (0.05) or yield weight (0.3) made drivers
# crash more often (about 24 % against about 12-20 % after the same training).
DEFAULT_WEIGHTS: dict[str, float] = {
    "goal": 1.0,
    "crash": 1.0,
    "danger": 0.2,
    "yield_violation": 0.1,
    "indecision": 0.01,
    "speed": 0.02,
}


def _check_key(key: str, what: str) -> None:
    if key not in STYLE_KEYS:
        raise ValueError(f"unknown style key {key!r} in {what}; expected one of {list(STYLE_KEYS)}")


class DrivingStyle(Transform):
    """Sample a style per vehicle at spawn, show it to the policy, price it in the reward.

    Args:
        groups: agent groups to condition (default: every group with ``reward_terms``).
        ranges: ``{style key: (low, high)}`` to draw from uniformly; ``low < high``.
        fixed: ``{style key: value}`` to pin (evaluation); overrides ``ranges``.
        weights: reward-term weights (see the module docstring); unknown names are errors.
        speed_scale: divides ``target_speed`` in the observation.
        seed: seed of the style generator; ``None`` draws one from torch's global RNG at
            the first reset (so each seeded A3C worker gets its own reproducible stream).
    """

    def __init__(
        self,
        groups: Sequence[str] | None = None,
        *,
        ranges: Mapping[str, Sequence[float]] | None = None,
        fixed: Mapping[str, float] | None = None,
        weights: Mapping[str, float] | None = None,
        speed_scale: float = 10.0,
        observation_key: str = "observation",
        seed: int | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.ranges = dict(DEFAULT_RANGES)
        for key, rng in (ranges or {}).items():
            _check_key(key, "ranges")
            if len(rng) != 2:
                raise ValueError(f"style range {key}={rng!r}; expected (low, high)")
            lo, hi = float(rng[0]), float(rng[1])
            if not lo < hi:
                raise ValueError(
                    f"style range {key}=({lo}, {hi}) is empty or inverted; expected low < high "
                    "(use fixed= to pin a single value)"
                )
            self.ranges[key] = (lo, hi)
        self.fixed = {}
        for key, value in (fixed or {}).items():
            _check_key(key, "fixed")
            self.fixed[key] = float(value)
        for key, (lo, _) in self.ranges.items():
            low = self.fixed.get(key, lo)
            if key == "target_speed" and low <= 0:
                raise ValueError(f"target_speed must be positive, got {low}")
        self.weights = dict(DEFAULT_WEIGHTS)
        for term, w in (weights or {}).items():
            if term not in DEFAULT_WEIGHTS:
                raise ValueError(
                    f"unknown reward term {term!r}; expected one of {list(DEFAULT_WEIGHTS)}"
                )
            self.weights[term] = float(w)
        if speed_scale <= 0:
            raise ValueError(f"speed_scale={speed_scale!r}; expected a positive number")
        self.speed_scale = float(speed_scale)
        self.observation_key = observation_key
        self._groups = list(groups) if groups is not None else None
        self._seed = seed
        self._gen: torch.Generator | None = None
        self._style: dict[str, torch.Tensor] = {}  # group -> [*batch, n, len(STYLE_KEYS)]

    # -- which groups ------------------------------------------------------------------
    @property
    def groups(self) -> list[str]:
        if self._groups is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError("DrivingStyle needs groups= or a parent env to find them")
            spec = parent.base_env.full_observation_spec
            self._groups = [g for g in spec.keys()
                            if isinstance(spec[g], Composite) and "reward_terms" in spec[g].keys()]
            if not self._groups:
                raise ValueError("the env has no group with (group, 'reward_terms') to condition")
        return self._groups

    # -- sampling ----------------------------------------------------------------------
    def _generator(self) -> torch.Generator:
        if self._gen is None:
            seed = self._seed
            if seed is None:
                seed = int(torch.randint(2**62, ()).item())
            self._gen = torch.Generator().manual_seed(seed)
        return self._gen

    def _sample(self, shape: torch.Size, device: torch.device) -> torch.Tensor:
        cols = []
        for key in STYLE_KEYS:
            if key in self.fixed:
                col = torch.full(shape, self.fixed[key])
            else:
                lo, hi = self.ranges[key]
                col = lo + (hi - lo) * torch.rand(shape, generator=self._generator())
            cols.append(col)
        return torch.stack(cols, -1).to(device)

    def _refresh(self, td: TensorDictBase, group: str, where: torch.Tensor | None) -> None:
        """Draw a new style for the slots where a vehicle has just spawned."""
        is_init = td.get((group, "is_init")).squeeze(-1)
        if where is not None:  # only the lanes being reset
            is_init = is_init & where.reshape(*td.batch_size, *([1] * (is_init.ndim - td.ndim)))
        old = self._style.get(group)
        if old is None or old.shape[:-1] != is_init.shape:
            old = self._sample(is_init.shape, is_init.device)
        new = self._sample(is_init.shape, is_init.device)
        self._style[group] = torch.where(is_init[..., None], new, old)

    def _write(self, td: TensorDictBase, group: str) -> None:
        style = self._style[group]
        mask = td.get((group, "mask"))[..., None]
        shown = torch.stack([style[..., 0], style[..., 1] / self.speed_scale], -1)
        shown = torch.where(mask, shown, torch.zeros_like(shown))
        obs = td.get((group, self.observation_key))
        td.set((group, self.observation_key), torch.cat([obs, shown.to(obs.dtype)], -1))
        for i, key in enumerate(STYLE_KEYS):
            td.set((group, "style", key), style[..., i : i + 1].clone())

    def reward(self, td: TensorDictBase, group: str) -> torch.Tensor:
        """The documented style-weighted reward of ``group`` for a step's output ``td``."""
        terms = td.get((group, "reward_terms"))
        style = self._style[group]
        aggr, target = style[..., 0:1], style[..., 1:2]
        speed = td.get((group, "info", "speed"))
        valid = td.get((group, "mask"))[..., None]
        speed_vs_target = -((speed - target).abs() / target).clamp(max=1.0)
        speed_vs_target = torch.where(valid, speed_vs_target, torch.zeros_like(speed))
        w = self.weights
        return (w["goal"] * terms["goal"] + w["crash"] * terms["crash"]
                + (1.0 - aggr) * (w["danger"] * terms["danger"]
                                  + w["yield_violation"] * terms["yield_violation"])
                + w["indecision"] * terms["indecision"] + w["speed"] * speed_vs_target)

    # -- Transform hooks ---------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        lanes = None if tensordict is None else tensordict.get("_reset", None)
        for group in self.groups:
            if lanes is None or group not in self._style:
                # a fresh world: every vehicle in it is new
                shape = tensordict_reset.get((group, "mask")).shape
                self._style[group] = self._sample(shape, tensordict_reset.device or "cpu")
            else:
                self._refresh(tensordict_reset, group, lanes)
            self._write(tensordict_reset, group)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        for group in self.groups:
            # the reward of this step belongs to the vehicle that acted, with its old style
            next_tensordict.set((group, "reward"), self.reward(next_tensordict, group))
            self._refresh(next_tensordict, group, None)
            self._write(next_tensordict, group)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("DrivingStyle keeps per-vehicle state: use it inside a TransformedEnv")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for group in self.groups:
            obs = observation_spec[group, self.observation_key]
            shape = (*obs.shape[:-1], obs.shape[-1] + len(STYLE_KEYS))
            observation_spec[group, self.observation_key] = Unbounded(
                shape, dtype=obs.dtype, device=obs.device)
            g = observation_spec[group]
            observation_spec[group, "style"] = Composite(
                {k: Unbounded((*g.shape, 1), device=obs.device) for k in STYLE_KEYS},
                shape=g.shape, device=obs.device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(groups={self._groups}, ranges={self.ranges}, "
                f"fixed={self.fixed})")


def make_style(**kwargs: Any) -> DrivingStyle:
    """Entry point of the built-in ``style`` transform plugin."""
    return DrivingStyle(**kwargs)
