"""Passive agents (the thesis's Fig. 2.5, grey robots): background vehicles driven by a frozen
learned policy. They act in the world like any driver but are no agents of the env: nobody
sees their transitions, so they send no updates.

A :class:`LearnedDriver` is built from a checkpoint (a path, or ``"pretrained"`` for the
shipped roundabout model) and a fixed driving style. Each step it reads the background
vehicles' feature observations (those it was trained on: with the needed braking behind the
leader if its env had ``leader_braking``), appends their style as the style transform would,
and takes the mode of the frozen policy.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor

from microtraffic.sim.features import LEADER_BRAKE

__all__ = ["LearnedDriver", "DEFAULT_PASSIVE_STYLE"]

DEFAULT_PASSIVE_STYLE = {"aggressiveness": 0.5, "target_speed": 6.5}  # mid-range of training


class LearnedDriver:
    """A frozen learned policy driving ``n`` background slots (see the module docstring)."""

    def __init__(self, checkpoint: str | os.PathLike[str], *,
                 style: Mapping[str, float] | None = None) -> None:
        from microtraffic import recipes
        from microtraffic.a3c.checkpoint import load_checkpoint
        from microtraffic.transforms.style import STYLE_KEYS

        if str(checkpoint) == "pretrained":
            from microtraffic.pretrained import pretrained_path

            checkpoint = pretrained_path()
        data = load_checkpoint(checkpoint)
        spec = recipes.env_spec_of(data, num_envs=1)
        if spec["kwargs"].get("obs_mode", "features") != "features":
            raise ValueError(f"background_policy {str(checkpoint)!r} was trained in "
                             f"{spec['kwargs']['obs_mode']!r} mode; a passive driver reads "
                             "feature observations")
        styled = [kw for name, kw in spec["transforms"] if name == "style"]
        self.style = {**DEFAULT_PASSIVE_STYLE, **(style or {})}
        unknown = sorted(set(self.style) - set(STYLE_KEYS))
        if unknown:
            raise ValueError(f"background_style keys {unknown}; expected some of "
                             f"{list(STYLE_KEYS)}")
        self.speed_scale = float(styled[0].get("speed_scale", 10.0)) if styled else None
        # the features it was trained on, whatever the env it drives in observes itself
        self.leader_braking = bool(spec["kwargs"].get("leader_braking", False))
        self.leader_brake = float(spec["kwargs"].get("leader_brake", LEADER_BRAKE))
        policy = recipes.load_policy(data, **{"num_envs": 1})
        if len(policy.actors) != 1:
            raise ValueError(f"background_policy {str(checkpoint)!r} has groups "
                             f"{sorted(policy.actors)}; a passive driver needs one")
        (self.group, self.actor), = policy.actors.items()
        spec_obs = policy.env.observation_spec[self.group, "observation"]
        self.slots, self.width = int(spec_obs.shape[-2]), int(spec_obs.shape[-1])
        self.actions = torch.tensor(policy.env.base_env.typologies[self.group].actions,
                                    dtype=torch.float32)
        for p in self.actor.parameters():
            p.requires_grad_(False)
        self.source = str(checkpoint)

    def observation(self, features: Tensor, active: Tensor) -> Tensor:
        """The policy's input ``[E, n, F + style]`` for background features ``[E, n, F]``."""
        if self.speed_scale is None:
            return features
        style = torch.tensor([self.style["aggressiveness"],
                              self.style["target_speed"] / self.speed_scale],
                             dtype=features.dtype, device=features.device)
        cols = style.expand(*features.shape[:-1], 2) * active[..., None]
        return torch.cat([features, cols], -1)

    def accelerations(self, features: Tensor, active: Tensor) -> Tensor:
        """Accelerations ``[E, n]`` (m/s^2) the frozen policy's mode asks for."""
        obs = self.observation(features, active)
        if obs.shape[-1] != self.width:
            raise ValueError(f"background_policy {self.source!r} reads observations of width "
                             f"{self.width}, the env gives {obs.shape[-1]} (other neighbours or "
                             "style?)")
        E, n = obs.shape[:2]
        pad = (-n) % self.slots  # the policy's nets take a multiple of its slot count
        if pad:
            obs = torch.cat([obs, obs.new_zeros(E, pad, obs.shape[-1])], 1)
        chunks = obs.reshape(E * (obs.shape[1] // self.slots), self.slots, -1)
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = TensorDict({(self.group, "observation"): chunks}, batch_size=chunks.shape[:1])
            action = self.actor(td).get((self.group, "action"))
        index = action.reshape(E, -1)[:, :n].long()
        return self.actions.to(obs.device)[index]

    def __repr__(self) -> str:
        return f"LearnedDriver({self.source!r}, style={self.style})"


def resolve(policy: Any, style: Mapping[str, float] | None) -> LearnedDriver | None:
    """``TrafficEnv(background_policy=..., background_style=...)``'s driver, or None for IDM."""
    if policy is None:
        if style:
            raise ValueError("background_style needs background_policy (IDM background "
                             "drivers take background_driver=IDMParams(...))")
        return None
    if isinstance(policy, LearnedDriver):
        return policy
    return LearnedDriver(policy, style=style)
