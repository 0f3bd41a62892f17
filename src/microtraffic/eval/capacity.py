"""Roundabout entry capacity against the circulating flow, from a demand ramp.

Traffic engineers rate a roundabout by how many vehicles an entry lets in per hour for a given
flow on the ring in front of it; HCM 2010 gives the single-lane curve
``c = 1130 exp(-0.001 v_c)`` veh/h. Here one entry of a four-arm roundabout (ring radius
15 m, 100 m arms so queues have room) is saturated (infinite demand, vehicles wait off the map
for their turn), and the other entries' demand steps up a ramp; after a warm-up, the entry's
capacity is the rate of its vehicles crossing their give-way line and the circulating flow
the rate of ring vehicles passing its merge point. The learned drivers (every vehicle,
parameter sharing) and the IDM baseline run the same worlds. Slots are plenty (40), so the
slot pool does not bind, vehicles enter at 3 m/s, so arrivals can feed a queue faster than
the entry discharges it, and they have 240 s before they time out (a learned driver sees its
elapsed share of that limit); everything else is the trained env's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from microtraffic.eval.crashes import CrashRecorder

HCM_INTERCEPT = 1130.0  # veh/h: HCM 2010 single-lane roundabout entry capacity at v_c = 0
HCM_SLOPE = 1.0e-3  # h/veh
SECONDS_PER_HOUR = 3600.0
LAYOUT = {"arms": 4, "radius": 15.0, "arm_length": 100.0}
SLOTS = 40
SPAWN_SPEED = 3.0  # m/s
MAX_VEHICLE_SECONDS = 240.0  # a queue's last vehicle must not time out before it enters
LEVELS = (0.0, 200.0, 400.0, 600.0, 800.0)  # veh/h at every other entry


def hcm_capacity(v_c: float) -> float:
    """HCM 2010's single-lane roundabout entry capacity (veh/h) at circulating flow ``v_c``."""
    return HCM_INTERCEPT * math.exp(-HCM_SLOPE * v_c)


def priority_points(net: Any, route: int) -> dict[int, float]:
    """For every route that ``route`` gives way to: where on it their conflict point is."""
    out = {}
    for b in range(net.num_routes):
        for k in net.c_valid[route, b].nonzero()[:, 0].tolist():
            if bool(net.c_yield[route, b, k]):
                out[b] = float(net.c_point[b, route, k])
    return out


def capacity_env(env_spec: Mapping[str, Any], demand: float, num_envs: int, seed: int):
    """The trained env (its kwargs and transforms) on the capacity layout, entry 0 saturated
    and ``demand`` veh/h at the others."""
    from microtraffic.envs import make_with_transforms

    kwargs = {k: v for k, v in env_spec["kwargs"].items()
              if k not in ("draw", "layouts", "layout_seed", "density", "demand", "angles")}
    group = next(iter(kwargs.get("typologies") or {"car": 8}))
    arms = int(LAYOUT["arms"])
    kwargs.update(LAYOUT, typologies={group: SLOTS}, num_envs=num_envs, seed=seed,
                  demand=(math.inf,) + (float(demand),) * (arms - 1), spawn_speed=SPAWN_SPEED,
                  max_vehicle_steps=round(MAX_VEHICLE_SECONDS / float(kwargs.get("dt", 0.2))))
    return make_with_transforms(env_spec["name"], transforms=env_spec.get("transforms"),
                                **kwargs)


def entry_capacity(
    env_spec: Mapping[str, Any],
    checkpoint: Mapping[str, Any] | None,
    levels: Sequence[float] = LEVELS,
    *,
    seconds: float = 300.0,
    warmup: float = 60.0,
    num_envs: int = 8,
    seed: int = 0,
) -> list[dict[str, float]]:
    """One row per demand level: the saturated entry's capacity and the circulating flow
    (veh/h), crashes (and the share of them that were rear-end) and timeouts, and HCM 2010's
    capacity at that circulating flow. The
    learned drivers are ``checkpoint``'s (a loaded checkpoint), its nets built for the
    capacity env's 40 slots (:func:`~microtraffic.recipes.load_policy`); None runs the IDM
    baseline (:class:`~microtraffic.agents.IDMPolicy`)."""
    if seconds <= 0 or warmup < 0:
        raise ValueError(f"expected seconds > 0 and warmup >= 0, got {seconds!r}, {warmup!r}")
    rows = []
    for q in levels:
        torch.manual_seed(seed)
        env = capacity_env(env_spec, q, num_envs, seed)
        try:
            actors = None
            if checkpoint is not None:
                from microtraffic import recipes

                actors = list(recipes.load_policy(checkpoint, env).actors.values())
            rows.append({"demand": float(q), **_run(env, actors, seconds, warmup)})
        finally:
            env.close()
    return rows


def _run(env: Any, actors: Sequence[TensorDictModuleBase] | None, seconds: float,
         warmup: float) -> dict[str, float]:
    base = env.base_env
    w, net = base.world, base.world.net
    if actors is None:
        from microtraffic.agents import IDMParams, IDMPolicy

        policy: TensorDictModuleBase = IDMPolicy(base, IDMParams())
    else:
        policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
    line = torch.full((net.num_routes,), math.inf)
    for r, s_line in net.yield_lines():
        line[r] = s_line
    ours = next(r for r in range(net.num_routes) if int(net.entry[r]) == 0)
    point = torch.full((net.num_routes,), math.inf)  # the subject entry's merge point on the ring
    for b, pos in priority_points(net, ours).items():
        point[b] = pos
    line, point = line.to(w.device), point.to(w.device)
    entry0 = net.entry.to(w.device) == 0
    dt = w.dt
    steps, first = round((warmup + seconds) / dt), round(warmup / dt)
    entered = passed = crashed = timed_out = ended = 0
    crashes = None
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for step in range(steps):
            if step == first:  # the measurement starts: crashes are classified from here
                crashes = CrashRecorder(w)
            s_prev, route = w.s.clone(), w.route.clone()
            td, td_next = env.step_and_maybe_reset(policy(td))
            if crashes is not None:  # past the warm-up
                crashes.observe()
                acted = w.active & (w.s > s_prev)
                ln, pt = line[route], point[route]
                entered += int((acted & entry0[route] & (s_prev <= ln) & (w.s > ln)).sum())
                passed += int((acted & (s_prev < pt) & (w.s >= pt)).sum())
                info = td["next"]
                for g in base.groups:
                    done = info[g, "done"].squeeze(-1)
                    ended += int(done.sum())
                    crashed += int(info[g, "info", "crashed"].squeeze(-1)[done].sum())
                    timed_out += int(info[g, "info", "timed_out"].squeeze(-1)[done].sum())
            td = td_next
    hours = base.num_envs * seconds / SECONDS_PER_HOUR
    v_c = passed / hours
    return {"capacity": entered / hours, "circulating": v_c, "hcm": hcm_capacity(v_c),
            "crash_ratio": crashed / ended if ended else math.nan,
            "timeout_ratio": timed_out / ended if ended else math.nan,
            "rear_end_share": (crashes.result().rear_end / crashed
                               if crashes is not None and crashed else math.nan)}
