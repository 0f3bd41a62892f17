"""The driving-style transform: resampled at spawns, fixed for a life, in specs and reward."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from microtraffic import transforms
from microtraffic.envs import make
from microtraffic.transforms.style import DEFAULT_WEIGHTS, DrivingStyle


def _env(**style):
    # the recipe's danger time: the danger and short-gap terms fire in a short rollout
    base = make("roundabout", num_envs=3, typologies={"car": 6}, seed=0, danger_time=4.0)
    return TransformedEnv(base, transforms.make("style", seed=1, **style))


@pytest.fixture(scope="module")
def rollout():
    # the slow and short-gap terms priced, so their formula is checked
    env = _env(weights={"slow": 0.05, "short_gap": 0.3})
    torch.manual_seed(0)
    return env, env.rollout(250, break_when_any_done=False)


def test_registered_and_specs_pass():
    env = _env()
    assert isinstance(env.transform, DrivingStyle)
    check_env_specs(env)
    base_f = env.base_env.observation_spec["car", "observation"].shape[-1]
    assert env.observation_spec["car", "observation"].shape[-1] == base_f + 2


def test_resampled_exactly_at_spawns_and_fixed_for_a_life(rollout):
    _, r = rollout
    init = r["next", "car", "is_init"].squeeze(-1)
    assert init.sum() > 10  # vehicles did spawn during the rollout
    for key in ("aggressiveness", "target_speed"):
        before = r["car", "style", key].squeeze(-1)
        after = r["next", "car", "style", key].squeeze(-1)
        changed = before != after
        assert torch.equal(changed, init)  # a new draw at each spawn, and only then
    a = r["car", "style", "aggressiveness"]
    v = r["car", "style", "target_speed"]
    assert a.min() >= 0 and a.max() <= 1 and v.min() >= 4.5 and v.max() <= 8.5
    assert a.std() > 0.1  # drawn, not constant


def test_style_is_appended_to_the_observation(rollout):
    _, r = rollout
    obs = r["car", "observation"]
    # shown wherever a vehicle is: valid slots, and vehicles in their last step (done)
    mask = r["car", "mask"] | r["car", "done"].squeeze(-1)
    shown = obs[..., -2:]
    a = r["car", "style", "aggressiveness"].squeeze(-1)
    v = r["car", "style", "target_speed"].squeeze(-1)
    torch.testing.assert_close(shown[..., 0][mask], a[mask])
    torch.testing.assert_close(shown[..., 1][mask], v[mask] / 10.0)
    assert (shown[~mask] == 0).all()


def test_reward_is_the_documented_formula(rollout):
    _, r = rollout
    nxt = r["next", "car"]
    t = nxt["reward_terms"]
    a = r["car", "style", "aggressiveness"]  # the style the acting vehicle had
    v_star = r["car", "style", "target_speed"]
    acted = r["car", "mask"][..., None]  # the vehicles that drove in the step
    speed = -((nxt["info", "speed"] - v_star).abs() / v_star).clamp(max=1.0)
    speed = torch.where(acted, speed, torch.zeros_like(speed))
    slow = -((v_star - nxt["info", "speed"]).clamp(min=0) / v_star).clamp(max=1.0)
    slow = torch.where(acted, slow, torch.zeros_like(slow))
    w = {**DEFAULT_WEIGHTS, "slow": 0.05, "short_gap": 0.3}
    expected = (w["goal"] * t["goal"] + w["crash"] * t["crash"]
                + (1 - a) * (w["danger"] * t["danger"]
                             + w["yield_violation"] * t["yield_violation"]
                             + w["short_gap"] * t["short_gap"])
                + w["indecision"] * t["indecision"] + w["speed"] * speed
                + a * w["slow"] * slow)
    torch.testing.assert_close(t["slow"], slow)
    assert (slow < 0).any() and (t["short_gap"] < 0).any()  # both terms were exercised
    torch.testing.assert_close(nxt["reward"], expected)
    assert (nxt["reward"][~acted] == 0).all()
    assert t["crash"].abs().sum() > 0  # the rollout did exercise a crash term


def test_fixed_values_pin_the_style():
    env = _env(fixed={"aggressiveness": 0.75, "target_speed": 6.0})
    r = env.rollout(60, break_when_any_done=False)
    mask = r["car", "mask"]
    assert (r["car", "style", "aggressiveness"].squeeze(-1)[mask] == 0.75).all()
    assert (r["car", "style", "target_speed"].squeeze(-1)[mask] == 6.0).all()


@pytest.mark.parametrize("kwargs,pattern", [
    ({"ranges": {"aggressiveness": (1.0, 0.0)}},
     r"aggressiveness=\(1.0, 0.0\) is empty or inverted"),
    ({"ranges": {"target_speed": (5.0, 5.0)}}, r"target_speed=\(5.0, 5.0\) is empty or inverted"),
    ({"ranges": {"patience": (0.0, 1.0)}}, r"unknown style key 'patience'"),
    ({"fixed": {"mood": 1.0}}, r"unknown style key 'mood'"),
    ({"weights": {"comfort": 1.0}}, r"unknown reward term 'comfort'"),
    ({"fixed": {"target_speed": 0.0}}, r"target_speed must be positive"),
    ({"draws": {"aggressiveness": "beta"}},
     r"style draw aggressiveness='beta'; expected one of \['uniform', 'arcsine'\]"),
    ({"draws": {"mood": "arcsine"}}, r"unknown style key 'mood' in draws"),
])
def test_bad_style_input(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        DrivingStyle(**kwargs)


def test_arcsine_draw_puts_more_drivers_at_the_ends_of_its_range():
    gen = torch.Generator().manual_seed(0)
    style = DrivingStyle(draws={"aggressiveness": "arcsine"}, ranges={"target_speed": (4.0, 8.0)})
    values = style.sample(torch.Size([20000]), gen)
    aggr, speed = values[:, 0], values[:, 1]
    assert aggr.min() >= 0.0 and aggr.max() <= 1.0
    # Beta(1/2, 1/2): P(a < 0.1) = 2/pi asin(sqrt(0.1)) = 0.205 (uniform: 0.1), variance 1/8
    near_ends = ((aggr < 0.1) | (aggr > 0.9)).float().mean()
    assert abs(float(near_ends) - 0.41) < 0.02
    assert abs(float(aggr.var()) - 1 / 8) < 0.005
    assert abs(float(aggr.mean()) - 0.5) < 0.01
    # the other key keeps its uniform draw over its own range
    assert abs(float(((speed < 4.4) | (speed > 7.6)).float().mean()) - 0.2) < 0.02
    # the default draw is uniform, bit for bit what it was
    plain = DrivingStyle().sample(torch.Size([5]), torch.Generator().manual_seed(3))
    u = torch.rand(torch.Size([5]), generator=torch.Generator().manual_seed(3))
    assert torch.equal(plain[:, 0], u)


def test_earlier_outputs_keep_their_values_as_vehicles_respawn():
    # the outputs hold views of the transform's values: a later draw must never change them
    env = _env()
    td = env.reset()
    first, td = env.step_and_maybe_reset(env.rand_action(td))
    kept = first.clone()
    spawned = 0
    for _ in range(60):
        out, td = env.step_and_maybe_reset(env.rand_action(td))
        spawned += int(out["next", "car", "is_init"].sum())
    assert spawned > 5  # slots were redrawn meanwhile
    for key in (("car", "style"), ("car", "reward_weights"), ("car", "target_speed"),
                ("next", "car", "style"), ("next", "car", "observation")):
        assert (first.get(key) == kept.get(key)).all(), key
