"""Pairwise relations between vehicles, batched over ``[E, N, N]`` (and ``K`` conflicts).

One pass gives everything the drivers, the reward terms and the feature observation need:
the leader on the own route (through the route position map) and, for every conflict point
shared with another vehicle's route, where both vehicles stand relative to its zone and when
the other one is expected there. Rows ``i`` are the ego vehicle, columns ``j`` the other one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from microtraffic.sim.network import Network


@dataclass
class Interaction:
    """Relations at one instant (see the module docstring); distances in m, times in s."""

    leader_gap: Tensor  # [E, N] bumper-to-bumper gap to the leader, inf if none
    leader_speed: Tensor  # [E, N]
    leader: Tensor  # [E, N] long, slot of the leader (or the ego slot itself if none)
    valid: Tensor  # [E, N, N, K] a conflict exists between both (alive) vehicles
    yields: Tensor  # [E, N, N, K] ego gives way at this conflict
    ego_before: Tensor  # [E, N, N, K] ego front has not passed its stop line
    ego_occ: Tensor  # [E, N, N, K] ego is inside the conflict zone
    d_stop: Tensor  # [E, N, N, K] ego distance to its stop line
    d_point: Tensor  # [E, N, N, K] ego distance to the conflict point
    other_coming: Tensor  # [E, N, N, K] the other has not left the zone yet
    other_occ: Tensor  # [E, N, N, K] the other is inside the zone
    other_before: Tensor  # [E, N, N, K] the other has not reached its stop line
    other_d_stop: Tensor  # [E, N, N, K]
    other_d_point: Tensor  # [E, N, N, K]
    other_time: Tensor  # [E, N, N, K] expected time until the other reaches the zone (0 inside)


def _zone(
    s: Tensor, length: Tensor, c_in: Tensor, c_point: Tensor, c_out: Tensor, merge: Tensor
) -> tuple[Tensor, Tensor]:
    """(inside the zone, not yet out of it) for a front position ``s``."""
    not_out = torch.where(merge, s <= c_point, s - length < c_out)
    inside = (s > c_in) & not_out
    return inside, not_out


def interact(
    net: Network,
    route: Tensor,
    s: Tensor,
    v: Tensor,
    length: Tensor,
    alive: Tensor,
    arrival_accel: float = 1.0,
) -> Interaction:
    """Relations between all vehicles; ``route, s, v, alive`` are ``[E, N]``, ``length`` ``[N]``."""
    E, N = route.shape
    R, S = net.num_routes, net.num_samples
    K = net.c_valid.shape[-1]
    length_e = length.expand(E, N)
    ri = route[:, :, None]
    rj = route[:, None, :]
    pair = ri * R + rj  # [E, N, N]
    mirror = rj * R + ri
    other = alive[:, None, :] & alive[:, :, None]
    other &= ~torch.eye(N, dtype=torch.bool, device=route.device)

    # --- leader through the route map: front and rear of j expressed on i's route
    # (the rear matters just after a diverge, when j's front has left i's route already)
    smap = net.smap.reshape(-1)
    base = pair * S
    gap = torch.full(pair.shape, torch.inf, device=route.device)
    si_ = s[:, :, None]
    for frac in (1.0, 0.0):
        pos = s - length_e * (1.0 - frac)
        idx = (pos * (1.0 / net.ds)).round().long().clamp(0, S - 1)
        on_i = torch.take(smap, base + idx[:, None, :])  # NaN where not on i's route
        ok = other & (on_i > si_)  # NaN compares False
        g = on_i - (length_e * frac)[:, None, :] - si_
        gap = torch.where(ok, torch.minimum(gap, g), gap)
    leader_gap, leader = gap.min(-1)
    leader_speed = torch.gather(v, 1, leader)
    leader = torch.where(torch.isinf(leader_gap), torch.arange(N, device=route.device), leader)
    leader_speed = torch.where(torch.isinf(leader_gap), v, leader_speed)

    # --- conflicts
    fpack, bpack = net.conflict_pack()  # [3, R * R, K] floats (c_in, point, c_out), bools
    ego_t = fpack.index_select(1, pair.reshape(-1)).view(3, E, N, N, K)
    oth_t = fpack.index_select(1, mirror.reshape(-1)).view(3, E, N, N, K)
    ego_b = bpack.index_select(1, pair.reshape(-1)).view(3, E, N, N, K)
    valid = ego_b[0] & other[..., None]
    yields, merge = ego_b[1], ego_b[2]
    c_in, c_pt, c_out = ego_t[0], ego_t[1], ego_t[2]
    o_in, o_pt, o_out = oth_t[0], oth_t[1], oth_t[2]
    si = s[:, :, None, None]
    sj = s[:, None, :, None]
    li = length_e[:, :, None, None]
    lj = length_e[:, None, :, None]
    ego_occ, _ = _zone(si, li, c_in, c_pt, c_out, merge)
    other_occ, other_not_out = _zone(sj, lj, o_in, o_pt, o_out, merge)
    ego_before = si <= c_in
    other_before = sj <= o_in
    o_d_stop = o_in - sj
    vj = v[:, None, :, None]
    dist = o_d_stop.clamp_min(0.0)
    a = arrival_accel
    t_arr = (torch.sqrt(vj * vj + 2 * a * dist) - vj) / a
    other_time = torch.where(other_occ, torch.zeros_like(t_arr), t_arr)
    return Interaction(
        leader_gap=leader_gap,
        leader_speed=leader_speed,
        leader=leader,
        valid=valid,
        yields=yields & valid,
        ego_before=ego_before & valid,
        ego_occ=ego_occ & valid,
        d_stop=c_in - si,
        d_point=c_pt - si,
        other_coming=other_not_out & valid,
        other_occ=other_occ & valid,
        other_before=other_before & valid,
        other_d_stop=o_d_stop,
        other_d_point=o_pt - sj,
        other_time=other_time,
    )
