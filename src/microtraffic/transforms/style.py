"""Driving-style conditioning (thesis Section 3.4): one shared policy, many personalities.

Each vehicle draws its style when it spawns and keeps it for its whole life. The style is
appended to that agent's numeric observation, so a parameter-shared policy can tell a hurried
driver from a careful one, and it sets the per-vehicle weights and target speed with which the
env combines its named reward terms (:mod:`microtraffic.envs.reward`), so each driver is
rewarded for its own personality:

    reward = w_goal * goal + w_crash * crash
             + (1 - aggressiveness) * (w_danger * danger + w_yield * yield_violation
                                       + w_short_gap * short_gap)
             + w_indecision * indecision + w_speed * speed + aggressiveness * w_slow * slow
             + w_tailgate * tailgate + w_rear_ended * rear_ended

where the env's ``speed`` term, ``-min(|v - v_target| / v_target, 1)``, and its ``slow`` term
(the same, counted only below the target) are measured against the vehicle's own
``target_speed``: with ``w_slow > 0`` a hurried driver loses more by waiting than a calm one,
while speeding costs both the same. The transform writes ``(group, "reward_weights", term)`` and
``(group, "target_speed")`` ``[E, n, 1]`` into every output; TorchRL carries them to the next
step's input, where the env reads them: the reward is still built once, by the env.

``aggressiveness`` is drawn in [0, 1] and ``target_speed`` in [4.5, 8.5] m/s by default
(uniformly; ranges configurable); ``draws`` may draw a key from the arcsine distribution
instead (Beta(1/2, 1/2) over its range: twice the vehicles near each end, and 1.5x the
variance, for a dial learnt from the contrast between styles); ``fixed`` pins values for
evaluation sweeps. The observation
gains ``aggressiveness`` and ``target_speed / speed_scale``; ``(group, "style", key)`` holds the
raw values ``[E, n, 1]`` for metrics.

New style dimensions arrive as new transforms, not env edits (subclasses of
:class:`~microtraffic.transforms.per_vehicle.PerVehicleTransform`): this one only reads
``(group, "is_init")`` and ``(group, "mask")``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from microtraffic import plugins
from microtraffic._tensordicts import built_td
from microtraffic.transforms.per_vehicle import PerVehicleTransform

__all__ = ["DrivingStyle", "STYLE_KEYS", "DEFAULT_RANGES", "DEFAULT_WEIGHTS", "make_style"]

STYLE_KEYS: tuple[str, ...] = ("aggressiveness", "target_speed")
DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "aggressiveness": (0.0, 1.0),
    "target_speed": (4.5, 8.5),
}
# how a style key may be drawn over its range
DRAWS: tuple[str, ...] = ("uniform", "arcsine")
# Chosen on the roundabout with the main job's recipe (its env uses danger_time=4.0;
# docs/pretrained.md), 8-minute runs: danger 1.0 kept crashes as rare as 0.2 did (under 1 %) and
# made drivers accept longer gaps; danger 3.0 widened the gaps further (6.6 s calm, 6.1 s
# aggressive) but tripled crashes (2-3 %). Earlier, a stronger speed weight (0.05) or yield
# weight (0.3) made drivers crash more often.
DEFAULT_WEIGHTS: dict[str, float] = {
    "goal": 1.0,
    "crash": 1.0,
    "danger": 1.0,
    "yield_violation": 0.1,
    "indecision": 0.01,
    "speed": 0.02,
    "slow": 0.0,
    "tailgate": 0.0,
    "short_gap": 0.0,
    "rear_ended": 0.0,
}
# the terms whose weight falls as aggressiveness rises, and those whose weight rises with it
CAUTION_TERMS = ("danger", "yield_violation", "short_gap")
HURRY_TERMS = ("slow",)


def _check_key(key: str, what: str) -> None:
    if key not in STYLE_KEYS:
        raise ValueError(f"unknown style key {key!r} in {what}; expected one of {list(STYLE_KEYS)}")


class DrivingStyle(PerVehicleTransform):
    """Sample a style per vehicle at spawn, show it to the policy, price it in the reward.

    Args:
        groups: agent groups to condition (default: every group the env rewards with named
            ``reward_terms``).
        ranges: ``{style key: (low, high)}`` to draw from; ``low < high``.
        draws: ``{style key: "uniform" | "arcsine"}``, how a key is drawn over its range
            (default uniform). The arcsine law puts more drivers at the dial's ends, whose
            rewards differ most (docs/pretrained.md's ladder: no steeper dial at the demo's
            budget; off in the shipped recipe).
        fixed: ``{style key: value}`` to pin (evaluation); overrides ``ranges``.
        weights: the style's reward-term weights (see the module docstring), overriding
            :data:`DEFAULT_WEIGHTS`; unknown names are errors.
        speed_scale: divides ``target_speed`` in the observation.
        seed: seed of the style generator; ``None`` draws one from torch's global RNG at the
            first reset (so each seeded A3C worker gets its own reproducible stream).
    """

    group_entries = ("is_init", "mask", "reward_terms")

    def __init__(
        self,
        groups: Sequence[str] | None = None,
        *,
        ranges: Mapping[str, Sequence[float]] | None = None,
        draws: Mapping[str, str] | None = None,
        fixed: Mapping[str, float] | None = None,
        weights: Mapping[str, float] | None = None,
        speed_scale: float = 10.0,
        observation_key: str = "observation",
        seed: int | None = None,
    ) -> None:
        super().__init__(groups, seed=seed, observation_key=observation_key)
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
        self.draws = {key: "uniform" for key in STYLE_KEYS}
        for key, law in (draws or {}).items():
            _check_key(key, "draws")
            if law not in DRAWS:
                raise ValueError(f"style draw {key}={law!r}; expected one of {list(DRAWS)}")
            self.draws[key] = law
        self.fixed = {}
        for key, value in (fixed or {}).items():
            _check_key(key, "fixed")
            self.fixed[key] = float(value)
        low = self.fixed.get("target_speed", self.ranges["target_speed"][0])
        if low <= 0:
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

    def sample(self, shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        cols = []
        for key in STYLE_KEYS:
            if key in self.fixed:
                cols.append(torch.full(shape, self.fixed[key]))
            else:
                lo, hi = self.ranges[key]
                u = torch.rand(shape, generator=generator)
                if self.draws[key] == "arcsine":  # the inverse of its CDF, 2/pi asin(sqrt x)
                    u = torch.sin(u * (torch.pi / 2)).square()
                cols.append(lo + (hi - lo) * u)
        return torch.stack(cols, -1)

    def write(self, td: TensorDictBase, group: str, values: torch.Tensor) -> None:
        # the outputs hold views of ``values``: the base rebinds its values at every refresh
        # and never changes them in place
        shown = torch.stack([values[..., 0], values[..., 1] / self.speed_scale], -1)
        self.append_observation(td, group, shown)
        shape, device = values.shape[:-1], values.device
        aggr, target = values[..., 0:1], values[..., 1:2]
        calm = 1.0 - aggr
        weights = {term: calm * w if term in CAUTION_TERMS
                   else aggr * w if term in HURRY_TERMS else torch.full_like(aggr, w)
                   for term, w in self.weights.items()}
        sub = td.get(group)
        sub.set("style", built_td(dict(zip(STYLE_KEYS, (aggr, target))), shape, device))
        sub.set("reward_weights", built_td(weights, shape, device))
        sub.set("target_speed", target)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        def per_key(keys: tuple[str, ...]) -> Callable[[torch.Size, Any], Composite]:
            def spec(shape: torch.Size, device: Any) -> Composite:
                return Composite({k: Unbounded((*shape, 1), device=device) for k in keys},
                                 shape=shape, device=device)
            return spec

        return self.widen_specs(observation_spec, len(STYLE_KEYS), {
            "style": per_key(STYLE_KEYS),
            "reward_weights": per_key(tuple(self.weights)),
            "target_speed": lambda shape, device: Unbounded((*shape, 1), device=device),
        })

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(groups={self._groups}, ranges={self.ranges}, "
                f"draws={self.draws}, fixed={self.fixed})")


def make_style(**kwargs: Any) -> DrivingStyle:
    """Entry point of the built-in ``style`` transform plugin."""
    return DrivingStyle(**kwargs)


make_style.accepted_kwargs = plugins.forwarded_kwargs(make_style, DrivingStyle)  # type: ignore[attr-defined]
