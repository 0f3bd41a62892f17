"""The reward of the traffic envs, in one place: named terms, combined with weights.

The simulator reports events (:class:`~microtraffic.sim.world.StepOutput`); here they become
signed terms, so the reward is a weighted sum with non-negative weights:

* ``goal``: +1 on arrival;
* ``crash``: -1 on a crash;
* ``danger``: -1 for crossing a give-way line while a priority vehicle is less than the env's
  ``danger_time`` s away;
* ``yield_violation``: -1 per step inside a zone where the vehicle should give way while a
  priority vehicle would need to brake harder than ``violation_brake`` m/s^2 to stop before it;
* ``indecision``: -1 per step standing still with the way clear;
* ``speed``: ``-min(|v - v_target| / v_target, 1)`` for a vehicle that drove in the step, with
  ``v_target`` its target speed (the typology's cruise speed unless a style sets it);
* ``slow``: ``-min(max(v_target - v, 0) / v_target, 1)``, the same measure counted only below the
  target: a weight on it makes lost time cost more than speeding (neutral weight 0; the driving
  style raises it with aggressiveness).
* ``tailgate``: ``-min(max(b - b_c, 0) / b_c, 1)`` for a vehicle that drove in the step, where
  ``b`` is the braking it would need to stop behind its leader should the leader brake
  (:func:`~microtraffic.sim.features.braking_to_leader`) and ``b_c`` IDM's comfortable
  deceleration, 2 m/s^2: following closer than a comfortable stop allows costs before the
  rear-end crash does, which is otherwise the only signal (neutral weight 0).
* ``short_gap``: ``-max(1 - g / danger_time, 0)`` for crossing a give-way line with the nearest
  priority vehicle ``g`` s away (the accepted gap), 0 without one: the ``danger`` event graded,
  so that a longer gap always costs less, not only one past ``danger_time`` (neutral weight 0).
* ``rear_ended``: +1 for a crashed vehicle that its follower ran into from behind while it was
  outside a junction (queued at its give-way line, on the ring, on its exit; the world's
  ``StepOutput.rear_ended``): the ``crash`` term fires for both vehicles of a collision, and
  a weight equal to ``crash``'s takes its price off the one that could not have avoided it, so
  that waiting in a queue is not taught as dangerous (neutral weight 0; docs/pretrained.md's
  ladder: no fewer crashes at the demo's budget).

:func:`combine` is the only place where terms and weights meet. Weights are the env's
(``reward_weights``, default :data:`NEUTRAL_WEIGHTS`), or per vehicle where an input carries
them (``(group, "reward_weights", term)``, as the driving style writes them): a style changes
the weights and the target speed it feeds in, never the sum.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from microtraffic.sim.world import StepOutput

__all__ = ["REWARD_TERMS", "NEUTRAL_WEIGHTS", "MIN_TARGET_SPEED", "COMFORT_BRAKE", "reward_terms",
           "combine"]

REWARD_TERMS: tuple[str, ...] = ("goal", "crash", "danger", "yield_violation", "indecision",
                                 "speed", "slow", "tailgate", "short_gap", "rear_ended")
NEUTRAL_WEIGHTS: dict[str, float] = {
    "goal": 1.0,
    "crash": 1.0,
    "danger": 0.2,
    "yield_violation": 0.05,
    "indecision": 0.01,
    "speed": 0.01,
    "slow": 0.0,
    "tailgate": 0.0,
    "short_gap": 0.0,
    "rear_ended": 0.0,
}
MIN_TARGET_SPEED = 0.1  # m/s: floor of the target speed in the speed term's denominator
COMFORT_BRAKE = 2.0  # m/s^2: IDM's comfortable deceleration (agents.IDMParams.comfort_brake)


def reward_terms(out: StepOutput, speed: Tensor, target_speed: Tensor,
                 needed_braking: Tensor | None = None,
                 danger_time: float | None = None) -> dict[str, Tensor]:
    """The signed terms ``[E, N]`` of a step (see the module docstring); ``needed_braking``
    (m/s^2, ``[E, N]``) is the braking behind the leader after the step, ``None`` for an env
    that does not measure it (its ``tailgate`` term is then 0); ``danger_time`` (s) the env's,
    which grades ``short_gap`` (``None``: that term is 0)."""
    target = target_speed.clamp_min(MIN_TARGET_SPEED)
    off_target = -((speed - target).abs() / target).clamp_max(1.0)
    below_target = -((target - speed).clamp_min(0.0) / target).clamp_max(1.0)
    zeros = torch.zeros_like(off_target)
    tailgate = zeros if needed_braking is None else torch.where(
        out.acted, -((needed_braking - COMFORT_BRAKE).clamp_min(0.0) / COMFORT_BRAKE)
        .clamp_max(1.0), zeros)
    short_gap = zeros if danger_time is None else torch.where(
        out.acted & ~out.entry_gap.isnan(), -(1.0 - out.entry_gap / danger_time).clamp_min(0.0),
        zeros)
    return {
        "goal": out.arrived.float(),
        "crash": -out.crashed.float(),
        "danger": -out.danger.float(),
        "yield_violation": -out.yield_violation.float(),
        "indecision": -out.standing.float(),
        "speed": torch.where(out.acted, off_target, zeros),
        "slow": torch.where(out.acted, below_target, zeros),
        "tailgate": tailgate,
        "short_gap": short_gap,
        "rear_ended": zeros if out.rear_ended is None else out.rear_ended.float(),
    }


def combine(terms: Mapping[str, Tensor], weights: Mapping[str, float | Tensor]) -> Tensor:
    """The reward: the weighted sum of the terms (weights are numbers or per-vehicle tensors)."""
    return sum(weights[t] * terms[t] for t in REWARD_TERMS)  # type: ignore[return-value]
