"""Quick checks of the package's three plugins, imported directly (no registry involved)."""

from __future__ import annotations

import pytest
import torch
from microtraffic_heavy_vehicles import (
    TRUCK,
    ComfortTransform,
    make_t_junction,
    t_junction,
    t_junction_network,
)
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from microtraffic.agents import CAR


def test_truck_is_a_slower_longer_vehicle_with_feasible_actions():
    p, c = TRUCK.params, CAR.params
    assert p.length > 2 * c.length and p.width > c.width
    assert p.max_speed < c.max_speed and p.max_accel < c.max_accel and p.max_brake < c.max_brake
    assert all(-p.max_brake <= a <= p.max_accel for a in TRUCK.actions)
    assert TRUCK.colour != CAR.colour


def test_t_junction_routes_and_priorities():
    net = t_junction()
    assert net.num_routes == 6  # 3 arms x 2 destinations, no U-turns
    assert all(lanes[0][2] != lanes[-1][3] for lanes in net.route_lanes)
    stem = [r for r, lanes in enumerate(net.route_lanes) if lanes[0] == "in1"]
    assert bool(net.c_yield[stem].any())  # stem traffic gives way somewhere
    through = net.route_lanes.index(["in0", "c02", "out2"])
    assert not bool(net.c_yield[through].any())  # the major road's straight route never does
    with pytest.raises(ValueError, match="stem_angle must be in"):
        t_junction_network(stem_angle=30.0)


def test_t_junction_env_passes_check_env_specs():
    env = make_t_junction(num_envs=2, typologies={"car": 2, TRUCK: 1}, seed=0)
    check_env_specs(env)
    assert env.groups == ["car", "truck"]


def test_comfort_penalty_is_the_documented_formula():
    """Same seed and actions with and without the transform: same world, and the rewards
    differ by exactly w * min((dv / dt / accel_scale)^2, 1) for the vehicles that acted."""
    kw = dict(num_envs=4, typologies={"car": 3}, seed=3, density=1.0)
    base = make_t_junction(**kw)
    comfy = TransformedEnv(make_t_junction(**kw), ComfortTransform(fixed=0.04, accel_scale=1.5))
    td_b, td_c = base.reset(), comfy.reset()
    assert td_c["car", "observation"].shape[-1] == td_b["car", "observation"].shape[-1] + 1
    gen = torch.Generator().manual_seed(0)
    penalised = 0
    for _ in range(40):
        action = torch.randint(0, 3, (4, 3), generator=gen)
        td_b["car", "action"] = action
        td_c["car", "action"] = action.clone()
        out_b, out_c = base.step(td_b), comfy.step(td_c)
        v0, v1 = td_b["car", "info", "speed"], out_b["next", "car", "info", "speed"]
        acted = td_b["car", "mask"][..., None]
        expected = torch.where(acted, 0.04 * (((v1 - v0) / base.dt / 1.5) ** 2).clamp(max=1.0),
                               torch.zeros_like(v0))
        diff = out_b["next", "car", "reward"] - out_c["next", "car", "reward"]
        torch.testing.assert_close(diff, expected)
        penalised += int((expected > 0).sum())
        td_b, td_c = base.step_mdp(out_b), comfy.step_mdp(out_c)
    assert penalised > 10  # the check saw real accelerations
    check_env_specs(comfy)


def test_comfort_rejects_bad_ranges():
    with pytest.raises(ValueError, match=r"weight_range=\(0.1, 0.1\)"):
        ComfortTransform(weight_range=(0.1, 0.1))
    with pytest.raises(ValueError, match="accel_scale"):
        ComfortTransform(accel_scale=0.0)


def test_comfort_weight_is_drawn_at_spawn_and_kept_for_life():
    env = TransformedEnv(make_t_junction(num_envs=4, typologies={"car": 3}, seed=5, density=1.0),
                         ComfortTransform(seed=0))
    td, steps = env.reset(), []
    for _ in range(150):  # full throttle: vehicles end soon and their slots refill
        td["car", "action"] = torch.full((4, 3), 2)
        out, td = env.step_and_maybe_reset(td)  # as a collector steps it
        steps.append(out["next"])
    run = torch.stack(steps, 1)
    w = run["car", "comfort_weight"]  # [E, T, n, 1]
    spawned = run["car", "is_init"][:, 1:]
    changed = w[:, 1:] != w[:, :-1]
    assert int(spawned.sum()) > 10
    assert bool((changed <= spawned).all())  # a weight changes only when a vehicle spawns
    assert bool(changed[spawned].float().mean() > 0.9)  # and a new vehicle draws a new one
    shown = run["car", "observation"][..., -1:]
    present = (run["car", "mask"] | run["car", "done"].squeeze(-1))[..., None]  # a vehicle is there
    torch.testing.assert_close(shown, torch.where(present, w / 0.05, torch.zeros_like(w)))
