"""TorchRL face: specs, agent life cycle (mask, is_init, done), seeding, bad input."""

from __future__ import annotations

import re

import pytest
import torch
from torchrl.envs.utils import check_env_specs
from traffic_helpers import random_driver

from microtraffic import envs, plugins
from microtraffic.agents import CAR, IDMParams, IDMPolicy, Typology, idm_accel
from microtraffic.envs.reward import NEUTRAL_WEIGHTS, REWARD_TERMS
from microtraffic.envs.traffic import TrafficEnv, make_roundabout
from microtraffic.sim import VehicleParams
from microtraffic.sim.features import OWN_FEATURES, num_features


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
@pytest.mark.parametrize("action_mode", ["discrete", "continuous"])
def test_check_env_specs_features(scenario, action_mode):
    env = envs.make(scenario, num_envs=3, typologies={"car": 6}, action_mode=action_mode, seed=0)
    check_env_specs(env)
    td = env.reset()
    n_features = env.observation_spec["car", "observation"].shape[-1]
    assert td["car", "observation"].shape == (3, 6, n_features)
    assert td["done"].shape == (3, 1)


def test_single_env_keeps_the_batch_dimension():
    env = envs.make("roundabout", num_envs=1, seed=0)
    td = env.rollout(3, break_when_any_done=False)
    assert td.batch_size == (1, 3)
    assert td["next", "car", "reward"].shape == (1, 3, 8, 1)
    assert td["next", "car", "mask"].shape == (1, 3, 8)


def _assert_well_formed(td, where="root"):
    """Every entry's leading dims are its tensordict's batch size, on its device (what the env
    builds without TensorDict's own checks)."""
    for key in td.keys():
        value = td.get(key)
        assert value.shape[: td.batch_dims] == td.batch_size, (where, key, value.shape)
        assert value.device == td.device, (where, key, value.device)
        if hasattr(value, "batch_size"):
            _assert_well_formed(value, f"{where}/{key}")


def test_outputs_are_well_formed_tensordicts():
    bus = Typology("bus", VehicleParams(length=10.0, width=2.5, max_speed=10.0, cruise_speed=6.0),
                   (-1.5, 0.0, 0.5), (230, 160, 30))
    env = make_roundabout(num_envs=3, seed=0, typologies={CAR: 5, bus: 2})  # two groups
    td = env.reset()
    _assert_well_formed(td)
    for _ in range(30):
        full, td = env.step_and_maybe_reset(env.rand_action(td))
        _assert_well_formed(full)
    # the reward terms, speeds and rewards are zero exactly where no vehicle was
    present = full["next", "car", "mask"] | full["next", "car", "done"].squeeze(-1)
    for key in (("reward",), ("info", "speed"), *(("reward_terms", t) for t in REWARD_TERMS)):
        value = full.get(("next", "car", *key)).squeeze(-1)
        assert (value[~present] == 0).all(), key


def lifecycle_rollout(steps=400, **kw):
    env = envs.make("roundabout", num_envs=6, seed=1, density=0.5, **kw)
    td = env.rollout(steps, IDMPolicy(env), break_when_any_done=False)
    return env, td


def test_masks_is_init_and_refills_stay_consistent_over_long_runs():
    env, td = lifecycle_rollout()
    root, nxt = td["car"], td["next", "car"]
    mask = root["mask"]
    n_mask, n_done, n_init = nxt["mask"], nxt["done"][..., 0], nxt["is_init"][..., 0]
    # a valid transition is a vehicle's: it either goes on (valid next) or ends in it (done);
    # no valid transition leads into an empty slot without an end (a phantom transition)
    assert (n_mask[mask & ~n_done]).all()
    # the validity ends with the vehicle: the root step after its end is masked (the world
    # refills a slot two steps after its vehicle ended at the earliest)
    assert not n_mask[n_done].any()
    assert not (n_init & n_done).any()
    # a new vehicle only appears in a slot that was empty, and is valid at once
    assert not (n_init & mask).any()
    assert (n_mask[n_init]).all()
    # done only for a vehicle that drove in the transition, and slots refill
    assert not (n_done & ~mask).any()
    assert int(n_done.sum()) > 20 and int(n_init.sum()) > 20
    # consecutive steps chain: root at t + 1 is next at t
    assert torch.equal(nxt["mask"][:, :-1], root["mask"][:, 1:])
    # empty slots (no vehicle, none ending) are zeros with no reward
    empty = ~n_mask & ~n_done
    assert nxt["observation"][empty].abs().sum() == 0
    assert nxt["reward"][empty].abs().sum() == 0
    # the reward is the documented neutral combination of the terms
    combo = sum(NEUTRAL_WEIGHTS[t] * nxt["reward_terms", t] for t in REWARD_TERMS)
    torch.testing.assert_close(nxt["reward"], combo)
    # diagnostics: travel time exactly at the end of a life, arrived vehicles got the goal term
    tt = nxt["info", "travel_time"][..., 0]
    assert torch.isfinite(tt[n_done]).all() and torch.isnan(tt[~n_done]).all()
    arrived = nxt["info", "arrived"][..., 0]
    assert (nxt["reward_terms", "goal"][..., 0][arrived] == 1).all()
    assert int(arrived.sum()) > 0
    assert (td["next", "done"] == False).all()  # noqa: E712 -- the world runs on
    gap = nxt["info", "entry_gap"]
    assert torch.isfinite(gap).any() and (gap[torch.isfinite(gap)] >= 0).all()


def test_same_seed_same_trajectories():
    def run(seed):
        env = envs.make("roundabout", num_envs=2, seed=seed, density=0.4)
        return env.rollout(80, IDMPolicy(env), break_when_any_done=False)

    a, b, c = run(11), run(11), run(12)
    assert torch.equal(a["next", "car", "observation"], b["next", "car", "observation"])
    assert not torch.equal(a["next", "car", "observation"], c["next", "car", "observation"])
    env = envs.make("roundabout", num_envs=2, seed=0, density=0.4)
    env.set_seed(11)
    d = env.rollout(80, IDMPolicy(env), break_when_any_done=False)
    assert torch.equal(a["next", "car", "observation"], d["next", "car", "observation"])


def test_random_actions_with_a_collector():
    from torchrl.collectors import Collector

    env = envs.make("roundabout", num_envs=4, seed=0)
    collector = Collector(env, None, frames_per_batch=40, total_frames=80)
    batches = [b for b in collector]
    collector.shutdown()
    assert len(batches) == 2
    assert batches[0]["next", "car", "reward"].shape[-2:] == (8, 1)


def test_background_traffic_is_driven_by_idm_and_not_exposed():
    # a background driver other than the default, so the env must use the one it was given
    driver = IDMParams.from_style(aggressiveness=0.8)
    env = envs.make("roundabout", num_envs=4, typologies={"car": 3}, background={"car": 5},
                    background_driver=driver, seed=2, density=0.6)
    assert env.action_spec["car", "action"].shape == (4, 3)  # background slots not exposed
    w = env.world
    assert w.N == 8
    bg = slice(3, w.N)

    def applied(params):
        """IDM's acceleration in the current state as the world applies it: within the
        vehicle's limits and keeping its speed in [0, max_speed]."""
        a = idm_accel(w.interaction, w.v, w.target_speed, w.length, params)
        a = torch.minimum(torch.maximum(a, -w.max_brake), w.max_accel)
        v = torch.minimum((w.v + a * w.dt).clamp_min(0.0), w.max_speed)
        return ((v - w.v) / w.dt)[:, bg]

    td = env.reset()
    wanted, wanted_default, got = [], [], []
    for _ in range(200):
        td["car", "action"] = torch.full((4, 3), 2)  # learners always accelerate
        moving = (w.active & ~w.ending)[:, bg]
        wanted.append(applied(driver)[moving])
        wanted_default.append(applied(IDMParams())[moving])
        _, td = env.step_and_maybe_reset(td)
        got.append(w.accel[:, bg][moving])
    wanted, wanted_default, got = torch.cat(wanted), torch.cat(wanted_default), torch.cat(got)
    # measured: 3250 vehicle-steps, 184 below -1 m/s^2, 782 above 0.5 m/s^2, and the default
    # driver's accelerations off by up to 6.6 m/s^2 (0.45 on average)
    assert got.numel() > 2000
    torch.testing.assert_close(got, wanted, atol=1e-5, rtol=0)
    # not a constant: background cars brake and accelerate, unlike the learners here
    assert (got < -1.0).sum() > 50 and (got > 0.5).sum() > 50
    # and the given driver, not the default one
    assert (wanted_default - got).abs().max() > 1.0


def test_two_typologies_become_two_groups():
    bus = Typology("bus", VehicleParams(length=10.0, width=2.5, max_speed=10.0, cruise_speed=6.0),
                   (-1.5, 0.0, 0.5), (230, 160, 30))
    env = TrafficEnv(envs.traffic._cached_roundabout(3, 15.0, 40.0, 3.5, None), num_envs=2,
                     typologies={CAR: 4, bus: 2}, seed=0)
    assert env.groups == ["car", "bus"]
    assert env.group_map == {"car": ["car_0", "car_1", "car_2", "car_3"],
                             "bus": ["bus_0", "bus_1"]}
    for g, agents in env.group_map.items():  # one name per slot along the agent dimension
        assert env.full_observation_spec[g].shape == (2, len(agents))
    check_env_specs(env)
    assert env.action_spec["bus", "action"].space.n == 3


def test_reward_terms_follow_the_world_events():
    # random drivers: the IDM baseline keeps its gaps, so its danger events (nearly) never fire
    env = envs.make("roundabout", num_envs=6, seed=1, density=0.5)
    torch.manual_seed(0)
    td = env.rollout(300, random_driver(), break_when_any_done=False)
    acted, nxt = td["car", "mask"][..., None], td["next", "car"]
    info, terms = nxt["info"], nxt["reward_terms"]
    assert torch.equal(terms["goal"] == 1, info["arrived"])
    assert torch.equal(terms["crash"] == -1, info["crashed"])
    for t in ("goal", "crash", "danger", "yield_violation", "indecision", "speed"):
        assert (terms[t][~acted] == 0).all(), t  # nobody drove there
    assert (terms["speed"] <= 0).all() and (terms["speed"] >= -1).all()
    assert (terms["danger"] < 0).any() and (terms["crash"] < 0).any()  # events did fire


def test_per_vehicle_reward_weights_in_the_input_set_the_reward():
    env = envs.make("roundabout", num_envs=2, seed=4)
    td = env.reset()
    td.set(("car", "action"), torch.full((2, 8), 2, dtype=torch.long))
    w = torch.rand(2, 8, 1, generator=torch.Generator().manual_seed(0))
    td.set(("car", "reward_weights", "speed"), w)
    out = env.step(td.clone())["next", "car"]
    terms = out["reward_terms"]
    expected = sum(NEUTRAL_WEIGHTS[t] * terms[t] for t in REWARD_TERMS if t != "speed")
    torch.testing.assert_close(out["reward"], expected + w * terms["speed"])
    td.set(("car", "reward_weights", "fun"), w)
    with pytest.raises(ValueError, match="'fun'\\): unknown reward term"):
        env.step(td.clone())


def test_per_agent_target_speed_changes_the_speed_term():
    env = envs.make("roundabout", num_envs=2, seed=4)
    td = env.reset()
    td.set(("car", "action"), torch.ones(2, 8, dtype=torch.long))
    td.set(("car", "target_speed"), torch.full((2, 8), 5.0))
    out = env.step(td.clone())["next", "car"]
    m = out["mask"]
    v = out["info", "speed"][m]
    expected = -((v - 5.0).abs() / 5.0).clamp_max(1.0)
    torch.testing.assert_close(out["reward_terms", "speed"][m], expected)


def test_slow_term_counts_only_the_shortfall_below_the_target_speed():
    env = envs.make("roundabout", num_envs=2, seed=4)
    td = env.reset()
    td.set(("car", "action"), torch.ones(2, 8, dtype=torch.long))
    target = torch.tensor([0.5, 20.0]).repeat(2, 4)[..., None]  # below, above every speed
    td.set(("car", "target_speed"), target)
    out = env.step(td.clone())["next", "car"]
    m = out["mask"]
    v, tgt = out["info", "speed"][m], target[m]
    slow, speed = out["reward_terms", "slow"][m], out["reward_terms", "speed"][m]
    torch.testing.assert_close(slow, -((tgt - v).clamp_min(0) / tgt).clamp_max(1.0))
    fast = v > tgt
    assert fast.any() and (~fast).any()  # both sides of the target were exercised
    assert (slow[fast] == 0).all() and (speed[fast] < 0).all()
    torch.testing.assert_close(slow[~fast], speed[~fast])
    assert (out["reward_terms", "slow"][~m] == 0).all()  # empty slots earn nothing
    assert NEUTRAL_WEIGHTS["slow"] == 0  # priced only where a style or the env's weights say


def test_leader_braking_adds_one_feature_and_is_refused_without_features():
    env = envs.make("roundabout", num_envs=2, seed=0, leader_braking=True)
    check_env_specs(env)
    td = env.rollout(150, break_when_any_done=False)  # 30 s: queues and followers form
    obs = td["car", "observation"]
    assert obs.shape[-1] == num_features(4, leader_braking=True) == num_features(4) + 1
    needed = obs[..., OWN_FEATURES]
    assert ((needed >= 0) & (needed <= 1)).all() and needed.max() > 0
    with pytest.raises(ValueError, match="leader_braking=True is a feature; obs_mode='raster'"):
        envs.make("roundabout", obs_mode="raster", leader_braking=True)


def test_leader_brake_sets_the_leaders_braking_of_the_needed_braking():
    """``leader_brake`` is the leader's braking that the feature (and the tailgate term) assume:
    the same random drive, with a harder-braking leader, needs at least as much braking, more
    behind a moving leader; a rate that is no braking is refused, naming the value."""
    def drive(**kw):
        env = envs.make("roundabout", num_envs=2, seed=0, leader_braking=True,
                        reward_weights={"tailgate": 1.0}, **kw)
        torch.manual_seed(0)
        return env.rollout(100, break_when_any_done=False)["next", "car"]

    soft, hard = drive(), drive(leader_brake=4.0)
    torch.testing.assert_close(soft["info", "speed"], hard["info", "speed"])  # the same drive
    f2, f4 = (td["observation"][..., OWN_FEATURES] for td in (soft, hard))
    assert (f4 >= f2).all() and (f4 > f2).any()
    t2, t4 = (td["reward_terms", "tailgate"] for td in (soft, hard))
    assert (t4 <= t2).all() and (t4 < t2).any()
    for bad in (0, -2.0, float("inf"), True, "4"):
        with pytest.raises(ValueError, match=f"leader_brake must be a braking rate > 0 in "
                                             f"m/s\\^2, got {re.escape(repr(bad))}"):
            envs.make("roundabout", leader_brake=bad)


def test_tailgate_term_prices_following_closer_than_a_comfortable_stop():
    """The term reads the braking needed behind the leader after the step (the feature of
    ``leader_braking``, / 3) past IDM's comfortable 2 m/s^2; a weight prices it in the reward."""
    env = envs.make("roundabout", num_envs=2, seed=0, leader_braking=True,
                    reward_weights={"tailgate": 0.5})
    rollout = env.rollout(150, break_when_any_done=False)  # random actions: close following
    acted, td = rollout["car", "mask"], rollout["next", "car"]
    feature = td["observation"][..., OWN_FEATURES]  # of the vehicle that acted, unless respawned
    fresh = td["is_init"].squeeze(-1)
    m = acted & ~fresh & (feature < 1)  # the feature is clipped at 3 m/s^2
    tailgate = td["reward_terms", "tailgate"].squeeze(-1)
    torch.testing.assert_close(tailgate[m], -((3 * feature[m] - 2) / 2).clamp(0, 1))
    assert (tailgate[m] < 0).any() and (tailgate[m] == 0).any()  # both sides were exercised
    assert (tailgate[acted & ~fresh & (feature >= 1)] < 0).all()
    assert (tailgate[~acted] == 0).all()  # empty slots pay nothing
    terms = td["reward_terms"]
    weights = {**NEUTRAL_WEIGHTS, "tailgate": 0.5}
    torch.testing.assert_close(td["reward"], sum(weights[t] * terms[t] for t in REWARD_TERMS))
    assert NEUTRAL_WEIGHTS["tailgate"] == 0  # priced only where a style or the env's weights say


def test_short_gap_term_grades_the_accepted_gap_over_the_danger_time():
    """``short_gap`` is ``-(1 - gap / danger_time)`` at a crossing with a priority vehicle
    nearer than ``danger_time`` s, 0 at a longer gap, without one and for empty slots: the
    ``danger`` event graded, fired on the same crossings."""
    env = envs.make("roundabout", num_envs=6, seed=1, density=0.5, danger_time=6.0,
                    reward_weights={"short_gap": 0.7})
    torch.manual_seed(0)
    rollout = env.rollout(300, random_driver(), break_when_any_done=False)
    acted, td = rollout["car", "mask"][..., None], rollout["next", "car"]
    gap, terms = td["info", "entry_gap"], td["reward_terms"]
    short = terms["short_gap"]
    crossed = ~gap.isnan()
    torch.testing.assert_close(short[crossed], -(1 - gap[crossed] / 6.0).clamp_min(0))
    assert (short[~crossed] == 0).all() and (short[~acted] == 0).all() and (short >= -1).all()
    assert torch.equal(short < 0, terms["danger"] < 0)  # both fire on gaps under 6 s
    assert (short < -0.5).any() and ((short > -0.5) & (short < 0)).any()  # graded, not binary
    weights = {**NEUTRAL_WEIGHTS, "short_gap": 0.7}
    torch.testing.assert_close(td["reward"], sum(weights[t] * terms[t] for t in REWARD_TERMS))
    assert NEUTRAL_WEIGHTS["short_gap"] == 0  # priced only where a style or the env's weights say


def test_world_horizon_truncates_the_root():
    env = envs.make("roundabout", num_envs=2, seed=0, max_steps=5)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    m = td["next", "car", "mask"][:, -1]
    assert td["next", "car", "truncated"][:, -1][m].all()
    # stepping on restarts the worlds: a fresh population, no done left over
    env = envs.make("roundabout", num_envs=2, seed=0, max_steps=3)
    td = env.reset()
    for _ in range(3):
        _, td = env.step_and_maybe_reset(env.rand_action(td))
    assert not td["done"].any() and not td["car", "done"].any()
    assert (env.world.steps == 0).all() and td["car", "is_init"].any()


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda: envs.make("nowhere"), plugins.UnknownPluginError, "nowhere.*roundabout"),
        (lambda: make_roundabout(typologies={"tram": 2}), ValueError, "typology 'tram'.*car"),
        (lambda: make_roundabout(obs_mode="lidar"), ValueError, "obs_mode 'lidar'.*features"),
        (lambda: make_roundabout(action_mode="jerk"), ValueError, "action_mode 'jerk'"),
        (lambda: make_roundabout(radius=0), ValueError, "radius must be > 0"),
        (lambda: make_roundabout(arms=1), ValueError, "arms must be an integer >= 2, got 1"),
        (lambda: make_roundabout(typologies={"car": 400}), ValueError, "400 vehicle slots"),
        (lambda: make_roundabout(typologies={"car": 0}), ValueError, "must be an integer >= 1"),
        (lambda: make_roundabout(actions=(-20.0, 0.0)), ValueError, "outside the vehicle limits"),
        (lambda: make_roundabout(reward_weights={"fun": 1.0}), ValueError, "unknown reward term"),
        (lambda: make_roundabout(num_envs=0), ValueError, "num_envs"),
        (lambda: make_roundabout(danger_time=0.0), ValueError, "danger_time must be > 0"),
        (lambda: make_roundabout(violation_brake=-1), ValueError, "violation_brake must be > 0"),
        (lambda: make_roundabout(demand_curriculum=(1.5, 0.5)), ValueError,
         r"demand_curriculum=\(1.5, 0.5\): expected a start scale in \[0, 1\]"),
        (lambda: make_roundabout(demand_curriculum=(0.5, 0.0)), ValueError, r"in \(0, 1\]"),
        (lambda: make_roundabout(demand_curriculum=0.5), ValueError, "two numbers, got 0.5"),
    ],
)
def test_bad_input_fails_with_a_clear_message(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_custom_action_set():
    env = make_roundabout(num_envs=2, actions=(-3.0, -1.0, 0.0, 0.5, 1.5), seed=0)
    assert env.action_spec["car", "action"].space.n == 5
    check_env_specs(env)


def test_reward_thresholds_reach_the_world():
    env = make_roundabout(num_envs=1, danger_time=4.0, violation_brake=2.5)
    assert env.world.danger_time == 4.0 and env.world.violation_brake == 2.5
    env = make_roundabout(num_envs=2, spawn_ahead=12.0, seed=0)
    assert env.world.config.spawn_ahead == 12.0
    assert float(env.world._ahead_room.max()) == 12.0  # the built-in 40 m arms have room


def test_world_rules_come_as_world_or_as_its_fields_not_both():
    from microtraffic.sim import WorldConfig

    env = TrafficEnv(envs.traffic._cached_roundabout(3, 15.0, 40.0, 3.5, None), num_envs=1,
                     dt=0.4, danger_time=3.0)
    assert (env.world.dt, env.world.danger_time) == (0.4, 3.0)
    with pytest.raises(TypeError, match=r"TrafficEnv.__init__\(\) got an unexpected keyword "
                                        r"argument 'dtt'"):
        make_roundabout(dtt=0.4)
    with pytest.raises(ValueError, match=r"pass world= or the world options \['dt'\]"):
        make_roundabout(world=WorldConfig(dt=0.4), dt=0.2)


def _arrivals(env, steps=150):
    td = env.reset()
    for _ in range(steps):
        td = env.rand_step(td)["next"]
    return int(env.world.arrivals.sum())


def test_a_demand_curriculum_scales_arrivals_along_the_training_budget():
    def env():
        return make_roundabout(num_envs=32, demand_curriculum=(0.25, 0.5), seed=0)

    full = env()  # outside training the env runs at its full demand
    assert full.world.demand_scale == 1.0
    start = env()
    start.set_training_progress(0.0)
    assert start.world.demand_scale == 0.25
    # Poisson arrivals over 32 roundabouts x 150 steps: about 800 at full demand
    n_full, n_start = _arrivals(full), _arrivals(start)
    assert n_full > 600 and 0.18 < n_start / n_full < 0.32
    for spent, scale in ((0.25, 0.625), (0.5, 1.0), (0.9, 1.0), (-1.0, 0.25)):
        start.set_training_progress(spent)
        assert start.world.demand_scale == pytest.approx(scale)
    plain = make_roundabout(num_envs=2, seed=0)  # no curriculum: progress changes nothing
    plain.set_training_progress(0.0)
    assert plain.world.demand_scale == 1.0
    with pytest.raises(ValueError, match="demand scale must be a number >= 0, got -0.5"):
        plain.world.set_demand_scale(-0.5)
