"""Intelligent Driver Model with gap acceptance at give-way lines, batched over vehicles.

Car following is the IDM of Treiber et al. (2000). At a give-way line the driver accepts a
priority vehicle's gap when that vehicle is expected at the conflict zone later than the
critical gap ``t_critical``; a driver closely following a vehicle that is itself going through
(time headway below ``t_followup``) needs only the follow-up headway ``t_followup``. A rejected
gap, or any vehicle inside the conflict zone, turns the stop line into a standing obstacle.
:meth:`IDMParams.from_style` maps a driving style (aggressiveness, target speed) onto the
parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from microtraffic.sim.interaction import Interaction

COURTESY_BRAKE = 1.0  # m/s^2 a priority vehicle may be asked to brake for one clearing a junction
COURTESY_MARGIN = 2.0  # m of that stop's room to spare


@dataclass(frozen=True)
class IDMParams:
    """IDM and gap-acceptance parameters (SI units). ``target_speed`` None means the
    vehicle's cruise speed."""

    target_speed: float | None = None
    time_headway: float = 1.5
    min_gap: float = 2.0
    accel: float = 1.0
    comfort_brake: float = 2.0
    exponent: float = 4.0
    t_critical: float = 4.0
    t_followup: float = 2.5
    stop_gap: float = 0.5
    block_length: float = 12.0
    waiting_speed: float = 0.2
    exit_speed: float = 3.0
    overshoot: float = 1.0

    def __post_init__(self) -> None:
        for name in ("time_headway", "accel", "comfort_brake", "exponent", "t_critical",
                     "t_followup"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IDMParams.{name} must be > 0, got {getattr(self, name)!r}")
        if self.min_gap < 0 or self.stop_gap < 0:
            raise ValueError("IDMParams.min_gap and stop_gap must be >= 0")

    @classmethod
    def from_style(cls, aggressiveness: float = 0.0, target_speed: float | None = None,
                   **overrides: float) -> IDMParams:
        """Parameters of a style: ``aggressiveness`` 0 is a calm driver, 1 an aggressive one
        (shorter headways and gaps, harder acceleration); values outside [0, 1] extrapolate
        but stay physical."""
        a = float(aggressiveness)
        kw = dict(
            target_speed=target_speed,
            time_headway=max(0.5, 1.5 - 0.8 * a),
            min_gap=max(0.5, 2.0 - 1.2 * a),
            accel=max(0.3, 1.0 + 1.0 * a),
            comfort_brake=max(1.0, 2.0 + 1.0 * a),
            t_critical=max(1.0, 4.0 - 2.0 * a),
            t_followup=max(0.8, 2.5 - 1.2 * a),
        )
        kw.update(overrides)
        return cls(**kw)


def _free_and_follow(v, v0, gap, dv, p: IDMParams, s0):
    brake = 2 * (p.accel * p.comfort_brake) ** 0.5
    s_star = s0 + torch.clamp(v * p.time_headway + v * dv / brake, min=0.0)
    free = 1.0 - (v / v0.clamp_min(0.1)) ** p.exponent
    inter = (s_star / gap.clamp_min(0.1)) ** 2
    return p.accel * (free - torch.where(torch.isinf(gap), 0.0, inter))


def _gentle_stop(d_stop: Tensor, v: Tensor) -> Tensor:
    """Whether a vehicle ``d_stop`` m before its stop line at ``v`` m/s can still stop there
    braking at most ``COURTESY_BRAKE`` (one test for every driver, so that a vehicle clearing a
    junction and the priority vehicle it makes wait agree)."""
    return d_stop > v * v / (2 * COURTESY_BRAKE) + COURTESY_MARGIN


def idm_accel(
    inter: Interaction,
    v: Tensor,
    target_speed: Tensor,
    length: Tensor,
    params: IDMParams = IDMParams(),
) -> Tensor:
    """Desired acceleration ``[E, N]`` (unclipped) from the relations of the current state;
    ``length`` ``[N]`` is each slot's vehicle length."""
    v0 = target_speed if params.target_speed is None else torch.full_like(v, params.target_speed)
    dv = v - inter.leader_speed
    a_follow = _free_and_follow(v, v0, inter.leader_gap, dv, params, params.min_gap)
    # gap acceptance: critical gap, or the follow-up headway right behind a leader
    headway = inter.leader_gap / v.clamp_min(0.5)
    t_gap = torch.where(headway < params.t_followup, params.t_followup, params.t_critical)
    # never accept a gap shorter than the time needed to clear the conflict point (+1 s)
    vi = v[:, :, None, None]
    d_clear = torch.maximum(inter.d_point + length[None, :, None, None] + 2.0, inter.d_exit)
    d_clear = d_clear.clamp_min(0.0)
    t_clear = (torch.sqrt(vi * vi + 2 * params.accel * d_clear) - vi) / params.accel
    t_need = torch.maximum(t_gap[:, :, None, None], t_clear + 0.5)
    vj = v[:, None, :, None]
    # past the point where a comfortable stop is possible, a driver goes on if it still clears
    # the zone in time, instead of braking into it
    committed = inter.d_stop < vi * vi / (2 * params.comfort_brake) + 0.5
    goes_on = committed & (inter.other_time > t_clear + 0.5)
    at_line = inter.yields & inter.other_coming & (inter.other_time < t_need) & ~goes_on
    # a driver who has entered the junction clears it: it waits at a further line only for a
    # priority vehicle that could not stop gently before its own line and would arrive before
    # the zone is clear (a vehicle can appear at the end of a short arm at any moment; stopping
    # inside the junction would block the stream already crossed). ``_gentle_stop`` is the same
    # test the priority vehicle makes below, so both agree on who goes.
    inside = (inter.yields & inter.other_coming & ~_gentle_stop(inter.other_d_stop, vj)
              & (inter.other_time < t_clear + 1.0))
    reject = torch.where(inter.in_junction[:, :, None, None], inside, at_line)
    # the stop lines within ``block_length`` of the first one ahead form one junction: enter
    # only when all of them are free, so that nobody waits inside it (no gridlock)
    # a slow vehicle that crept a little over its line still counts as waiting there
    crept = (inter.d_stop > -params.overshoot) & (vi < 2.0) & inter.valid
    ahead = inter.ego_before | crept
    first = torch.where(ahead, inter.d_stop, torch.inf).amin((-1, -2))
    in_block = ahead & (inter.d_stop <= first[:, :, None, None] + params.block_length)
    # another vehicle that can no longer stop before its own line will enter: treat it as
    # already inside (a priority vehicle does not start in front of it); so is a vehicle that
    # clears the junction towards this conflict, if this one can stop gently for it
    unstoppable = inter.other_before & (inter.other_d_stop < vj * vj / (2 * params.comfort_brake))
    unstoppable &= vj > 0.5
    clearing = (inter.other_in_junction & inter.other_before & ~inter.yields
                & (inter.other_d_stop < params.block_length) & _gentle_stop(inter.d_stop, vi))
    hold = (in_block & (inter.other_occ | unstoppable | clearing)).flatten(2).any(-1)
    # ... and only when the road beyond it is free (a slow leader would leave us in the zone)
    far = torch.where(in_block, inter.d_point, -torch.inf).amax((-1, -2))
    exit_free = inter.leader_gap > far + length + params.min_gap
    hold |= torch.isfinite(far) & ~exit_free & (inter.leader_speed < params.exit_speed)
    rejected = in_block & reject
    # a priority vehicle standing before its line is not waited for when it is held up itself
    # (it will not start while this one crosses): without that, two drivers could wait for
    # each other; with it only for the held-up ones, a lower-priority driver does not take
    # every gap that a standing priority driver was about to take
    blocked_alone = hold | rejected.flatten(2).any(-1)
    held_up = inter.other_before & (vj < params.waiting_speed) & blocked_alone[:, None, :, None]
    blocked = hold | (rejected & ~held_up).flatten(2).any(-1)
    d = torch.where(blocked, first, torch.inf)
    a_stop = _free_and_follow(v, v0, d, v, params, params.stop_gap)
    return torch.minimum(a_follow, a_stop)


def discretise(accel: Tensor, values: Tensor, tolerance: float = 0.25) -> Tensor:
    """Index of the largest action not above ``accel + tolerance`` (the smallest action if
    none is), so a discrete IDM driver never accelerates harder than the model asks."""
    ok = values[None, :] <= accel.reshape(-1, 1) + tolerance
    score = torch.where(ok, values[None, :], -torch.inf)
    best = score.argmax(-1)
    best = torch.where(ok.any(-1), best, values.argmin().expand_as(best))
    return best.reshape(accel.shape)


class IDMPolicy(TensorDictModuleBase):
    """IDM + gap acceptance as a policy for every learning agent of a traffic env.

    It reads the env's current world state (a privileged baseline, not an observation-based
    policy) and writes ``(group, "action")`` for every group: the nearest feasible discrete
    action, or the clipped acceleration in continuous mode. Works with ``env.rollout`` and
    TorchRL collectors that step this same env object.
    """

    def __init__(self, env, params: IDMParams | None = None, tolerance: float = 0.25) -> None:
        super().__init__()
        self.env = env
        self.params = params or IDMParams()
        self.tolerance = tolerance
        self.in_keys = []
        self.out_keys = [(g, "action") for g in env.groups]

    def _group_params(self, values: Tensor) -> IDMParams:
        """Plan braking within what the action set can deliver (e.g. a bus braking at most
        1.5 m/s^2 must plan gentler stops than the model's default)."""
        params = self.params
        strongest = -float(values.min())
        if 0 < strongest < params.comfort_brake:
            params = replace(params, comfort_brake=0.8 * strongest)
        # and judge gaps by the acceleration it can actually reach (a truck: 0.6 m/s^2)
        fastest = float(values.max())
        if 0 < fastest < params.accel:
            params = replace(params, accel=fastest)
        return params

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        env, w = self.env, self.env.world
        cache: dict[IDMParams, Tensor] = {}
        for g in env.groups:
            sl = env.group_slices[g]
            values = env.action_values[g]
            params = self._group_params(values)
            if params not in cache:
                cache[params] = idm_accel(w.interaction, w.v, w.target_speed, w.length, params)
            a = cache[params][:, sl]
            if env.action_mode == "discrete":
                act = discretise(a, values, self.tolerance)
            else:
                act = a.clamp(values.min(), values.max())[..., None]
            tensordict.set((g, "action"), act.reshape(tensordict.batch_size + act.shape[1:]))
        return tensordict
