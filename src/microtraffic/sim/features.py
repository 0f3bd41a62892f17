"""Compact feature observation, for fast CPU training.

Per vehicle, ``8 + 7 * k`` floats (``9 + 7 * k`` with ``leader_braking``), each roughly in
[-1, 1]:

* own: speed / ``v_ref``, last acceleration / 3, distance to the next conflict point / ``d_ref``
  (1 if none), whether it gives way there, gap to the leader / ``d_ref`` (1 if none), leader
  speed / ``v_ref``, distance to goal / 100, elapsed time / time limit, and with
  ``leader_braking`` the braking it needs to stop behind its leader should the leader brake at
  ``leader_brake`` (default ``LEADER_BRAKE``), / 3 (in [0, 1], 0 without a leader);
* the ``k`` nearest vehicles (by their distance to the shared conflict point) on routes that
  conflict with the own route ahead: present flag, their distance to that point / ``d_ref``,
  their speed / ``v_ref``, whether the own vehicle gives way to them there, the own distance to
  that point / ``d_ref``, and both expected times to reach it at the current speeds / ``t_ref``.

The two times make right of way a linear question for the policy (does the other one arrive
about when I do?); without them, a learned driver had to divide distances by speeds and kept
merging into priority vehicles that arrived at the same moment. The needed braking does the
same for the leader: ``v^2 / (2 (gap + v_l^2 / (2 b_l)))`` is a ratio of squares that the policy
otherwise has to learn, and most crashes of learned drivers were rear-end ones, into a queue
at a give-way line. It is an option, off by default so that checkpoints from before it (36
features) still fit their envs; the roundabout recipe and the shipped model have it on
(docs/pretrained.md's ladder has what it changed).
"""

from __future__ import annotations

import torch
from torch import Tensor

from microtraffic.sim.world import World

OWN_FEATURES = 8
PER_NEIGHBOUR = 7
# the vehicle's own state, shared by both observation modes (the raster's numeric vector is
# exactly these, in this order)
OWN_STATE = ("speed", "accel", "remaining", "age")
V_REF = 10.0  # m/s
A_REF = 3.0  # m/s^2
REMAINING_REF = 100.0  # m
LEADER_BRAKE = 2.0  # m/s^2: the leader's assumed braking (the built-in car's hardest action;
# an env whose action set brakes harder says so with its ``leader_brake``)
MIN_STOP_ROOM = 0.5  # m: the room to stop in is at least this (needed braking stays finite)


def own_state(world: World, v_ref: float = V_REF) -> dict[str, Tensor]:
    """Speed / ``v_ref``, realised acceleration / 3, distance to the goal / 100 (in [-1, 2]) and
    elapsed time / time limit, each ``[E, N]``: one definition for both observation modes."""
    return {
        "speed": world.v / v_ref,
        "accel": world.accel / A_REF,
        "remaining": (world.remaining() / REMAINING_REF).clamp(-1.0, 2.0),
        "age": world.age.float() / world.max_vehicle_steps,
    }


def numeric(world: World) -> Tensor:
    """The raster mode's numeric observation ``[E, N, len(OWN_STATE)]`` (zeros for empty
    slots)."""
    state = own_state(world)
    out = torch.stack([state[k] for k in OWN_STATE], -1)
    return torch.where(world.active[..., None], out, torch.zeros_like(out))


def braking_to_leader(v: Tensor, leader_gap: Tensor, leader_speed: Tensor,
                      leader_brake: float = LEADER_BRAKE) -> Tensor:
    """The constant deceleration (m/s^2) that stops a vehicle at speed ``v`` behind a leader
    ``leader_gap`` m ahead which brakes at ``leader_brake`` from ``leader_speed``; 0 without a
    leader (infinite gap)."""
    room = leader_gap + leader_speed.square() / (2 * leader_brake)
    needed = v.square() / (2 * room.clamp_min(MIN_STOP_ROOM))
    return torch.where(torch.isinf(leader_gap), torch.zeros_like(needed), needed)


def num_features(k: int, leader_braking: bool = False) -> int:
    """Length of the feature vector with ``k`` neighbours."""
    return OWN_FEATURES + int(leader_braking) + PER_NEIGHBOUR * k


def _time_to(dist: Tensor, speed: Tensor, t_ref: float) -> Tensor:
    """Time to cover ``dist`` at ``speed`` (at least 1 m/s), / ``t_ref``, in [-1, 1]."""
    return (dist / speed.clamp_min(1.0) / t_ref).clamp(-1.0, 1.0)


def features(world: World, k: int = 4, v_ref: float = V_REF, d_ref: float = 50.0,
             t_ref: float = 10.0, leader_braking: bool = False,
             needed_braking: Tensor | None = None, leader_brake: float = LEADER_BRAKE) -> Tensor:
    """Feature observation ``[E, N, num_features(k, leader_braking)]`` (zeros for empty
    slots); ``needed_braking`` is :func:`braking_to_leader` of this world (with the leader's
    braking ``leader_brake``) where the caller has it already (the env's reward reads it too),
    else it is computed here."""
    it = world.interaction
    E, N = world.E, world.N
    # next conflict point ahead on the own route (static: from the route's own table)
    cpos, cyield = world.net.route_conflicts()
    d_route = cpos[world.route] - world.s[..., None]  # [E, N, M]
    ahead_r = d_route > -0.5
    d_route = torch.where(ahead_r, d_route, torch.inf)
    d_next, m_next = d_route.min(-1)
    yield_next = torch.gather(cyield[world.route], -1, m_next[..., None])[..., 0]
    yield_next &= torch.isfinite(d_next)
    # per other vehicle j, the nearest shared conflict point ahead
    ahead = it.valid & (it.d_point > -0.5)
    d_pt = torch.where(ahead, it.d_point, torch.inf)
    d_next_k = d_pt[..., 0] if d_pt.shape[-1] == 1 else d_pt.amin(-1)  # [E, N, N]
    state = own_state(world, v_ref)
    own = [
        state["speed"],
        state["accel"],
        torch.where(torch.isinf(d_next), 1.0, (d_next / d_ref).clamp(-1.0, 1.0)),
        yield_next.float(),
        torch.where(torch.isinf(it.leader_gap), 1.0, (it.leader_gap / d_ref).clamp(-1.0, 1.0)),
        it.leader_speed / v_ref,
        state["remaining"],
        state["age"],
    ]
    if leader_braking:
        needed = (braking_to_leader(world.v, it.leader_gap, it.leader_speed, leader_brake)
                  if needed_braking is None else needed_braking)
        own.append((needed / A_REF).clamp(0.0, 1.0))
    # neighbours: for each j, the conflict with the smallest own distance
    if d_pt.shape[-1] == 1:

        def pick(t: Tensor) -> Tensor:
            return t[..., 0]

    else:
        kk = d_pt.argmin(-1, keepdim=True)  # [E, N, N, 1]

        def pick(t: Tensor) -> Tensor:
            return torch.gather(t, -1, kk).squeeze(-1)

    has = torch.isfinite(d_next_k) & pick(it.other_coming)
    o_dist = pick(it.other_d_point)
    key = torch.where(has, o_dist.abs(), torch.inf)
    n_take = min(k, N)
    best, j = key.topk(n_take, dim=-1, largest=False)
    present = torch.isfinite(best)
    # all per-pair columns at once, then one gather of the chosen neighbours
    v_other = world.v[:, None, :].expand(E, N, N)
    pair = torch.stack(
        [
            torch.ones_like(o_dist),
            (o_dist / d_ref).clamp(-1.0, 1.0),
            v_other / v_ref,
            pick(it.yields).float(),
            (d_next_k / d_ref).clamp(-1.0, 1.0),
            _time_to(o_dist, v_other, t_ref),
            _time_to(d_next_k, world.v[:, :, None], t_ref),
        ],
        -1,
    )  # [E, N, N, PER_NEIGHBOUR]
    neigh = torch.gather(pair, 2, j[..., None].expand(E, N, n_take, PER_NEIGHBOUR))
    neigh = neigh * present[..., None]
    if n_take < k:
        neigh = torch.cat([neigh, neigh.new_zeros(E, N, k - n_take, PER_NEIGHBOUR)], 2)
    out = torch.cat([torch.stack(own, -1), neigh.reshape(E, N, -1)], -1)
    return torch.where(world.active[..., None], out, torch.zeros_like(out))
