"""Comfort conditioning: a per-vehicle dislike of harsh acceleration, drawn when it spawns.

Heavy vehicles (and their loads) suffer from harsh acceleration and braking. This transform
gives each vehicle a comfort weight ``w`` when it spawns (``is_init``), keeps it for the
vehicle's whole life, shows it to the policy and subtracts a comfort penalty from its reward:

    a        = (v_next - v) / dt                        realised acceleration in the step (m/s^2)
    penalty  = w * min((a / accel_scale)^2, 1)          0 for a slot that held no vehicle
    reward  <- reward - penalty

``w`` is drawn uniformly in ``weight_range`` (default ``(0, 0.05)``: at most five speed-term
steps' worth per step, small next to the goal's +1); ``fixed=`` pins it for evaluation. The
realised acceleration is used, not the commanded one, so braking at a standstill costs nothing.

The observation gains one column, ``w / weight_range[1]`` (0 for an empty slot, in [0, 1]
otherwise), and ``(group, "comfort_weight")`` ``[E, n, 1]`` holds the raw weight.

It subtracts its penalty from the env's ``(group, "reward")``, so it composes with the built-in
``style`` transform in either order (the style only feeds weights and a target speed to the
env, which builds the reward):
``make_with_transforms("roundabout", [("style", {}), ("comfort", {})])``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from microtraffic.transforms.per_vehicle import PerVehicleTransform

__all__ = ["ComfortTransform", "make_comfort"]


class ComfortTransform(PerVehicleTransform):
    """Per-vehicle comfort weight drawn at spawn, shown to the policy, priced in the reward.

    Built on the core's :class:`~microtraffic.transforms.per_vehicle.PerVehicleTransform`,
    which keeps the weight from a vehicle's spawn to its end.

    Args:
        groups: agent groups to condition (default: every group with ``(group, "info",
            "speed")`` and ``(group, "mask")``).
        weight_range: ``(low, high)`` to draw the weight from uniformly; ``0 <= low < high``.
        fixed: a weight to pin for every vehicle (evaluation); overrides ``weight_range``.
        accel_scale: acceleration (m/s^2) whose square costs the full weight; larger ones are
            capped there.
        dt: the env's step (s); default: the parent env's ``dt``.
        observation_key: the per-agent observation entry to extend.
        seed: seed of the weight generator; ``None`` draws one from torch's global RNG at the
            first reset (so each seeded A3C worker gets its own reproducible stream).
    """

    group_entries = ("is_init", "mask", ("info", "speed"))

    def __init__(
        self,
        groups: Sequence[str] | None = None,
        *,
        weight_range: Sequence[float] = (0.0, 0.05),
        fixed: float | None = None,
        accel_scale: float = 2.0,
        dt: float | None = None,
        observation_key: str = "observation",
        seed: int | None = None,
    ) -> None:
        super().__init__(groups, seed=seed, observation_key=observation_key)
        if len(weight_range) != 2:
            raise ValueError(f"weight_range={weight_range!r}; expected (low, high)")
        low, high = float(weight_range[0]), float(weight_range[1])
        if not 0.0 <= low < high:
            raise ValueError(
                f"weight_range=({low}, {high}); expected 0 <= low < high "
                "(use fixed= to pin a single value)"
            )
        if fixed is not None and not float(fixed) >= 0.0:
            raise ValueError(f"fixed={fixed!r}; expected a weight >= 0")
        if not accel_scale > 0:
            raise ValueError(f"accel_scale={accel_scale!r}; expected a positive acceleration")
        if dt is not None and not dt > 0:
            raise ValueError(f"dt={dt!r}; expected a positive step length in seconds")
        self.weight_range = (low, high)
        self.fixed = None if fixed is None else float(fixed)
        self.accel_scale = float(accel_scale)
        self._dt = None if dt is None else float(dt)

    @property
    def dt(self) -> float:
        if self._dt is None:
            parent = self.parent
            dt = getattr(parent.base_env, "dt", None) if parent is not None else None
            if not isinstance(dt, (int, float)) or not dt > 0:
                raise ValueError("ComfortTransform needs dt= (the env has no positive .dt)")
            self._dt = float(dt)
        return self._dt

    def sample(self, shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        if self.fixed is not None:
            return torch.full((*shape, 1), self.fixed)
        low, high = self.weight_range
        return low + (high - low) * torch.rand((*shape, 1), generator=generator)

    def write(self, td: TensorDictBase, group: str, values: torch.Tensor) -> None:
        self.append_observation(td, group, values / self.weight_range[1])
        td.set((group, "comfort_weight"), values.clone())

    def penalty(self, td: TensorDictBase, next_td: TensorDictBase, group: str) -> torch.Tensor:
        """The documented comfort penalty ``[E, n, 1]`` of ``group`` for the step td -> next_td
        (with the weights of the vehicles that acted in it)."""
        acted = td.get((group, "mask"))[..., None]
        v0 = td.get((group, "info", "speed"))
        v1 = next_td.get((group, "info", "speed"))
        accel = (v1 - v0) / self.dt
        cost = self.values(group) * ((accel / self.accel_scale) ** 2).clamp(max=1.0)
        return torch.where(acted, cost, torch.zeros_like(cost))

    def reward(self, td: TensorDictBase, next_td: TensorDictBase, group: str,
               values: torch.Tensor) -> torch.Tensor:
        reward = next_td.get((group, "reward"))
        return reward - self.penalty(td, next_td, group).to(reward.dtype)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self.widen_specs(observation_spec, 1, {
            "comfort_weight": lambda shape, device: Unbounded((*shape, 1), device=device)})

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(groups={self._groups}, weight_range={self.weight_range}, "
                f"fixed={self.fixed}, accel_scale={self.accel_scale})")


def make_comfort(**kwargs: Any) -> ComfortTransform:
    """Entry point of the ``comfort`` transform plugin."""
    return ComfortTransform(**kwargs)
