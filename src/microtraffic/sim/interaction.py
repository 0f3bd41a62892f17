"""Pairwise relations between vehicles, batched over ``[E, N, N]`` (and ``K`` conflicts).

One pass gives everything the drivers, the world's events and the feature observation need:
the leader on the own route (through the route position map) and, for every conflict point
shared with another vehicle's route, where both vehicles stand relative to its zone and when
the other one is expected there. Rows ``i`` are the ego vehicle, columns ``j`` the other one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from microtraffic.sim.network import STOP_MARGIN, Network

MIN_ARRIVAL_SPEED = 0.5  # m/s: floor of the speed an arrival is expected at


@dataclass
class Interaction:
    """Relations at one instant (see the module docstring); distances in m, times in s."""

    in_junction: Tensor  # [E, N] past the first give-way line of a junction, not yet out
    other_in_junction: Tensor  # [E, N, N, K] the other one is inside a junction (and valid)
    leader_gap: Tensor  # [E, N] bumper-to-bumper gap to the leader, inf if none
    leader_speed: Tensor  # [E, N]
    leader: Tensor  # [E, N] long, slot of the leader (or the ego slot itself if none)
    valid: Tensor  # [E, N, N, K] a conflict exists between both (alive) vehicles
    yields: Tensor  # [E, N, N, K] ego gives way at this conflict
    ego_before: Tensor  # [E, N, N, K] ego front has not passed its stop line
    ego_occ: Tensor  # [E, N, N, K] ego is inside the conflict zone (past its line + margin)
    d_stop: Tensor  # [E, N, N, K] ego distance to its stop line
    d_point: Tensor  # [E, N, N, K] ego distance to the conflict point
    d_exit: Tensor  # [E, N, N, K] ego front's distance to where the ego has left the zone
    other_coming: Tensor  # [E, N, N, K] the other has not left the zone yet
    other_occ: Tensor  # [E, N, N, K] the other is inside the zone
    other_before: Tensor  # [E, N, N, K] the other is not inside: before its line + margin
    other_d_stop: Tensor  # [E, N, N, K]
    other_d_point: Tensor  # [E, N, N, K]
    other_time: Tensor  # [E, N, N, K] expected time until the other reaches the zone (0 inside)


_OTHER_SLOT: dict[tuple[int, torch.device], Tensor] = {}


def _other_slot(n: int, device: torch.device) -> Tensor:
    """``[n, n]`` True off the diagonal (a vehicle is no relation of itself), made once."""
    key = (n, device)
    if key not in _OTHER_SLOT:
        _OTHER_SLOT[key] = ~torch.eye(n, dtype=torch.bool, device=device)
    return _OTHER_SLOT[key]


def interact(
    net: Network,
    route: Tensor,
    s: Tensor,
    v: Tensor,
    length: Tensor,
    alive: Tensor,
    arrival_accel: float = 1.0,
    arrival_speed: Tensor | None = None,
    *,
    conflicts: tuple[Tensor, Tensor] | None = None,
    pair_offset: Tensor | None = None,
    junctions: tuple[Tensor, Tensor] | None = None,
    size_of: Tensor | None = None,
) -> Interaction:
    """Relations between all vehicles; ``route, s, v, alive`` are ``[E, N]``, ``length`` ``[N]``.

    ``other_time`` assumes the other vehicle speeds up at ``arrival_accel`` m/s^2 towards the
    zone up to ``arrival_speed`` ``[E, N]`` (its expected speed, e.g. its target; unbounded if
    None), so a slow one is not taken for a far one, nor a cruising one for a near one.
    ``conflicts`` are packed tables per pair of vehicle sizes
    (:meth:`~microtraffic.sim.network.ConflictTables.pack`) and ``pair_offset`` ``[N, N]`` the
    offset of each slot pair's sizes in them; without them, the network's own tables.
    ``junctions`` are the ``[C, R, M]`` spans of
    :meth:`~microtraffic.sim.network.ConflictTables.junctions` and ``size_of`` ``[N]`` each
    slot's size class, for ``in_junction`` (all False without them).
    """
    E, N = route.shape
    R, S = net.num_routes, net.num_samples
    length_e = length.expand(E, N)
    ri = route[:, :, None]
    rj = route[:, None, :]
    pair = ri * R + rj  # [E, N, N]
    mirror = rj * R + ri
    other = alive[:, None, :] & alive[:, :, None] & _other_slot(N, route.device)

    # --- conflicts: stop line, point and exit (front positions) on both routes
    if conflicts is None:  # the compiled zones, with each slot's length as its size class
        sizes = sorted(set(length.tolist()))
        conflicts = net.conflict_tables(sizes).pack()
        cls = torch.tensor([sizes.index(x) for x in length.tolist()], device=route.device)
        pair_offset = (cls[:, None] * len(sizes) + cls[None, :]) * (R * R)
    fpack, bpack = conflicts  # [3, C * C * R * R, K] floats and bools
    K = fpack.shape[-1]
    c_pair = (pair + pair_offset).reshape(-1)
    c_mirror = (mirror + pair_offset.T).reshape(-1)
    ego_t = fpack.index_select(1, c_pair).view(3, E, N, N, K)
    oth_t = fpack.index_select(1, c_mirror).view(3, E, N, N, K)
    ego_b = bpack.index_select(1, c_pair).view(3, E, N, N, K)
    valid = ego_b[0] & other[..., None]
    _, yields, diverge = ego_b.unbind(0)
    c_in, c_pt, c_exit = ego_t.unbind(0)
    o_in, o_pt, o_exit = oth_t.unbind(0)
    si = s[:, :, None, None]
    sj = s[:, None, :, None]
    lj = length_e[:, None, :, None]
    # --- leader through the route map: front and rear of j expressed on i's route
    # (the rear matters just after a diverge, when j's front has left i's route already)
    # both bumpers in one pass: [2, E, N, N], front first
    smap = net.smap.reshape(-1)
    si_ = s[:, :, None]
    pos = torch.stack([s, s - length_e])
    idx = (pos * (1.0 / net.ds)).round().long().clamp(0, S - 1)
    on_i = torch.take(smap, pair * S + idx[:, :, None, :])  # NaN where not on i's route
    ok = other & (on_i > si_)  # NaN compares False
    g = on_i - torch.stack([length_e, torch.zeros_like(length_e)])[:, :, None, :] - si_
    g = torch.where(ok, g, torch.inf)
    gap = torch.minimum(g[0], g[1])
    # through a diverge's shared space, the one behind follows the one ahead as if their
    # routes were still one (the leader map loses it when the centrelines part)
    d_pt, o_d_pt = c_pt - si, o_pt - sj
    behind = diverge & valid & (o_d_pt < d_pt) & (sj < o_exit)
    g_div = torch.where(behind, d_pt - o_d_pt - lj, torch.inf).amin(-1)
    gap = torch.minimum(gap, g_div)
    leader_gap, leader = gap.min(-1)
    leader_speed = torch.gather(v, 1, leader)
    none_ahead = torch.isinf(leader_gap)
    leader = torch.where(none_ahead, torch.arange(N, device=route.device), leader)
    leader_speed = torch.where(none_ahead, v, leader_speed)

    # a vehicle up to STOP_MARGIN over its stop line has crept, not entered: first contact
    # with the other's swept path is at least that far beyond the line
    ego_before = si <= c_in
    ego_occ = (si > c_in + STOP_MARGIN) & (si < c_exit)
    # nobody waits for a vehicle ahead or behind in a diverge's shared space: it is followed
    o_line = o_in + STOP_MARGIN
    waited_for = ~diverge
    other_before = (sj <= o_line) & waited_for
    other_not_out = sj < o_exit
    other_occ = (sj > o_line) & other_not_out & waited_for
    o_d_stop = o_in - sj
    # arrival: speeding up at ``arrival_accel`` to the expected speed, then keeping it
    a = arrival_accel
    vj = v[:, None, :, None]
    dist = o_d_stop.clamp_min(0.0)
    if arrival_speed is None:
        t_arr = (torch.sqrt(vj * vj + (2 * a) * dist) - vj) * (1.0 / a)
    else:
        vc = torch.maximum(v, arrival_speed).clamp_min(MIN_ARRIVAL_SPEED)
        d_acc = ((vc * vc - v * v) * (0.5 / a))[:, None, :, None]
        t_acc = (torch.sqrt(vj * vj + (2 * a) * torch.minimum(dist, d_acc)) - vj) * (1.0 / a)
        t_arr = t_acc + (dist - d_acc).clamp_min(0.0) / vc[:, None, :, None]
    other_time = torch.where(other_occ, 0.0, t_arr)
    if junctions is None:
        in_junction = torch.zeros_like(alive)
    else:
        idx = size_of * R + route  # [E, N]
        lo = junctions[0].flatten(0, 1)[idx]  # [E, N, M]
        hi = junctions[1].flatten(0, 1)[idx]
        in_junction = ((s[..., None] > lo) & (s[..., None] < hi)).any(-1) & alive
    return Interaction(
        in_junction=in_junction,
        other_in_junction=in_junction[:, None, :, None] & valid,
        leader_gap=leader_gap,
        leader_speed=leader_speed,
        leader=leader,
        valid=valid,
        yields=yields & valid,
        ego_before=ego_before & valid,
        ego_occ=ego_occ & valid,
        d_stop=c_in - si,
        d_point=d_pt,
        d_exit=c_exit - si,
        other_coming=other_not_out & valid,
        other_occ=other_occ & valid,
        other_before=other_before & valid,
        other_d_stop=o_d_stop,
        other_d_point=o_pt - sj,
        other_time=other_time,
    )
