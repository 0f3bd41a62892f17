"""Traffic metrics of a policy in a traffic env: how vehicles end, how fast, how they merge.

Per agent group, over a fixed number of world steps: the positive-ending ratio (arrived /
ended), crash and timeout ratios, mean speed over the vehicle-steps on the road, mean travel
time of the vehicles that arrived, the accepted gap at the conflict-zone entry (mean and
histogram: a style shows in the short gaps, which the mean hides), the throughput in
vehicles per minute and environment, and the mean return of the vehicles that ended (the
reward the policy was trained on, e.g. the style reward). On microtraffic's own
simulator also the surrogate safety measures of :mod:`microtraffic.eval.safety` (PET at
merges and crossings, minimum time-to-collision per vehicle) and the crashed vehicles by type
(:mod:`microtraffic.eval.crashes`: rear-end, at a conflict zone, other), NaN or 0 elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from microtraffic.a3c.episodes import EpisodeReturns
from microtraffic.eval.crashes import CrashRecorder
from microtraffic.eval.safety import BIN as GAP_BIN
from microtraffic.eval.safety import HORIZON, SafetyMeasures, SafetyRecorder
from microtraffic.sim.world import World

GAP_BINS = round(HORIZON / GAP_BIN)  # the accepted-gap histogram's bins (the PET's)


@dataclass
class TrafficMetrics:
    """What :func:`traffic_metrics` measures for one group."""

    ended: int
    arrived: int
    crashed: int
    timed_out: int
    vehicle_steps: int
    mean_speed: float
    mean_travel_time: float
    mean_entry_gap: float
    throughput_per_min: float
    mean_return: float = math.nan
    pet_events: int = 0
    pet_below_1_5s: float = math.nan  # share of passages with a PET under 1.5 s
    median_pet: float = math.nan
    ttc_vehicles: int = 0
    ttc_below_1_5s: float = math.nan  # share of vehicles whose minimum TTC was under 1.5 s
    median_min_ttc: float = math.nan
    pet_histogram: list[int] = field(default_factory=list)  # per 0.5 s, 0-10 s
    min_ttc_histogram: list[int] = field(default_factory=list)
    # crashed vehicles by type (they sum to ``crashed`` on microtraffic's simulator, 0 elsewhere)
    crashed_rear_end: int = 0
    crashed_at_conflict: int = 0
    crashed_other: int = 0
    crashed_in_junction: int = 0  # inside a junction in the step before (the rest: outside)
    # accepted gaps per 0.5 s from 0 s (the last bin holds 9.5 s and longer), as the PET's
    entry_gap_histogram: list[int] = field(default_factory=list)

    @property
    def positive_ratio(self) -> float:
        return self.arrived / self.ended if self.ended else math.nan

    @property
    def crash_ratio(self) -> float:
        return self.crashed / self.ended if self.ended else math.nan

    @property
    def timeout_ratio(self) -> float:
        return self.timed_out / self.ended if self.ended else math.nan

    @property
    def rear_end_share(self) -> float:
        """Share of the crashed vehicles that crashed rear-end (NaN without crashes)."""
        return self.crashed_rear_end / self.crashed if self.crashed else math.nan

    def entry_gap_share_below(self, seconds: float) -> float:
        """Share of the accepted gaps shorter than ``seconds``: :func:`gap_share_below`."""
        return gap_share_below(self.entry_gap_histogram, seconds)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "positive_ratio": self.positive_ratio,
                "crash_ratio": self.crash_ratio, "timeout_ratio": self.timeout_ratio,
                "rear_end_share": self.rear_end_share}


def gap_share_below(histogram: Sequence[int], seconds: float) -> float:
    """Share of the gaps counted in ``histogram`` (``TrafficMetrics.entry_gap_histogram``, as
    in metrics.json) that are shorter than ``seconds``, a multiple of the 0.5 s bins below the
    last; NaN without gaps. Where the style's ``danger`` price acts (shorter than the env's
    ``danger_time``), which the mean gap, weighed by the long gaps of a quiet ring, hides."""
    bins = seconds / GAP_BIN
    if not (0 < bins < GAP_BINS and abs(bins - round(bins)) < 1e-9):
        raise ValueError(f"seconds={seconds!r}; expected a multiple of {GAP_BIN} s in "
                         f"(0, {GAP_BIN * GAP_BINS:g})")
    total = sum(histogram)
    return sum(histogram[:round(bins)]) / total if total else math.nan


class _Tally:
    def __init__(self, group: str) -> None:
        self.ended = self.arrived = self.crashed = self.timed_out = 0
        self.steps = 0
        self.speed = 0.0
        self.travel: list[torch.Tensor] = []
        self.gaps: list[torch.Tensor] = []
        self.returns = EpisodeReturns((group, "reward"))
        self.ended_returns: list[float] = []

    def add(self, td: Any, group: str) -> None:
        nxt, acted = td["next", group], td[group, "mask"]
        self.ended_returns += self.returns.update(td.unsqueeze(-1))  # a one-step segment
        info = nxt["info"]
        done = nxt["done"].squeeze(-1)
        self.ended += int(done.sum())
        self.arrived += int(info["arrived"].squeeze(-1)[done].sum())
        self.crashed += int(info["crashed"].squeeze(-1)[done].sum())
        self.timed_out += int(info["timed_out"].squeeze(-1)[done].sum())
        self.steps += int(acted.sum())
        self.speed += float(info["speed"].squeeze(-1)[acted].sum())
        arrived = info["arrived"].squeeze(-1) & done
        self.travel.append(info["travel_time"].squeeze(-1)[arrived])
        gap = info["entry_gap"].squeeze(-1)
        self.gaps.append(gap[~torch.isnan(gap)])

    def result(self, minutes: float, safety: dict[str, Any] | None = None) -> TrafficMetrics:
        travel = torch.cat(self.travel) if self.travel else torch.zeros(0)
        gaps = torch.cat(self.gaps) if self.gaps else torch.zeros(0)
        return TrafficMetrics(
            **(safety or {}),
            ended=self.ended, arrived=self.arrived, crashed=self.crashed,
            timed_out=self.timed_out, vehicle_steps=self.steps,
            mean_speed=self.speed / self.steps if self.steps else math.nan,
            mean_travel_time=float(travel.mean()) if travel.numel() else math.nan,
            mean_entry_gap=float(gaps.mean()) if gaps.numel() else math.nan,
            entry_gap_histogram=SafetyMeasures.histogram(gaps),
            throughput_per_min=self.arrived / minutes if minutes else math.nan,
            mean_return=(sum(self.ended_returns) / len(self.ended_returns)
                         if self.ended_returns else math.nan),
        )


def traffic_metrics(env: EnvBase, policy: TensorDictModuleBase, steps: int = 1000, *,
                    deterministic: bool = True, groups: list[str] | None = None
                    ) -> dict[str, TrafficMetrics]:
    """Run ``policy`` for ``steps`` world steps on every lane and measure each group.

    The policy takes the mode of its action distribution by default (the driver as deployed:
    exploration noise is a training device); ``deterministic=False`` samples, as in training.
    """
    if steps < 1:
        raise ValueError(f"steps={steps!r}; expected a positive integer")
    from microtraffic.nets import agent_groups

    groups = groups or agent_groups(env)
    dt = float(getattr(env, "dt", None) or env.base_env.dt)
    lanes = max(1, env.batch_size.numel())
    tallies = {g: _Tally(g) for g in groups}
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    base = getattr(env, "base_env", env)
    recorders: tuple[SafetyRecorder, CrashRecorder] | None = None  # microtraffic's own world
    with torch.no_grad(), set_exploration_type(mode):
        td = env.reset()
        if isinstance(getattr(base, "world", None), World):
            recorders = SafetyRecorder(base.world), CrashRecorder(base.world)
        for _ in range(steps):
            td, td_next = env.step_and_maybe_reset(policy(td))
            for recorder in recorders or ():
                recorder.observe()
            for g in groups:
                tallies[g].add(td, g)
            td = td_next
    minutes = steps * dt / 60.0 * lanes
    out = {}
    for g, t in tallies.items():
        safety = None
        if recorders is not None and g in getattr(base, "group_slices", {}):
            sl = base.group_slices[g]
            safety = {k: v for r in recorders for k, v in r.result(sl).summary().items()}
        out[g] = t.result(minutes, safety)
    return out
