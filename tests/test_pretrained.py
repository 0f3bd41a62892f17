"""The shipped pretrained roundabout model loads safely and drives better than trivial drivers."""

from __future__ import annotations

import math

import torch
from traffic_helpers import constant_driver, random_driver

from microtraffic import recipes
from microtraffic.a3c import load_checkpoint
from microtraffic.agents import IDMParams, IDMPolicy
from microtraffic.cli import main
from microtraffic.eval import traffic_metrics
from microtraffic.pretrained import pretrained_path


def test_pretrained_model_is_small_plain_data():
    path = pretrained_path()
    assert path.stat().st_size < 1_000_000
    data = load_checkpoint(path)  # weights_only: no code runs
    assert data["meta"]["env"]["name"] == "roundabout"
    assert data["optimizers"] == {}


def _env(data, seed=11, num_envs=8):
    spec = {**data["meta"]["env"],
            "kwargs": {**data["meta"]["env"]["kwargs"], "num_envs": num_envs, "seed": seed}}
    return recipes.env_factory({"env": spec})()


def _measure(data, make_policy, steps=400):
    """Traffic metrics of the policy ``make_policy(env)`` on a fresh, equally seeded env."""
    env = _env(data)
    policy = make_policy(env)
    torch.manual_seed(0)  # the style transform draws its generator's seed from it
    return traffic_metrics(env, policy, steps=steps)["car"]


def test_pretrained_drivers_mostly_arrive():
    """More of them arrive than under any constant action or random actions, with few crashes
    (within a stated bound of IDM's) and more arrivals than IDM."""
    data = load_checkpoint(pretrained_path())
    learned = _measure(data, lambda env: recipes.load_policy(data, env).module)
    n_actions = _env(data).full_action_spec["car", "action"].space.n
    assert n_actions == 3  # brake, keep, accelerate
    trivial = {f"always action {a}": _measure(data, lambda env, a=a: constant_driver(a))
               for a in range(n_actions)}
    trivial["uniform random"] = _measure(data, lambda env: random_driver(n_actions))
    idm = _measure(data, lambda env: IDMPolicy(env.base_env,
                                                IDMParams.from_style(aggressiveness=0.5)))
    assert learned.ended > 300 and all(m.ended > 30 for m in trivial.values())
    best = max(trivial, key=lambda k: trivial[k].positive_ratio)
    report = {"learned": learned.to_dict(), "best trivial": (best, trivial[best].to_dict()),
              "idm": idm.to_dict()}
    assert learned.positive_ratio >= POSITIVE, report
    assert learned.positive_ratio >= trivial[best].positive_ratio + MARGIN, report
    assert learned.crash_ratio <= MAX_CRASH, report
    assert learned.crash_ratio <= idm.crash_ratio + CRASH_OVER_IDM, report
    # and it moves more vehicles through the roundabout than IDM does
    assert learned.arrived > idm.arrived, report


# Measured on 8 roundabouts x 400 decisions (the recipe's env: 8 layouts drawn with the seed),
# seeds 0-4 and 11 (the mode of the policy): learned positive 1.000, no crash (0 of 424-463
# ended at every seed); the best constant action 0.746-0.854 positive with 15-25 % crashes;
# IDM 0.993-1.000 positive, 0 crashes, 281-311 arrived. The smallest gap between the learned
# and the best constant action: 0.146 (seed 3). The models shipped before: 1.000 and no crash,
# 406-427 ended (crash 1, with the needed braking); 0.990-1.000 positive and 0-0.98 % crashes
# (without it, lr 0.001). The bounds stay where the first of them put them.
POSITIVE = 0.98
MARGIN = 0.08
MAX_CRASH = 0.015
CRASH_OVER_IDM = 0.015


def _parse_metrics(line: str) -> dict[str, float]:
    """``"car: ended 120, arrived 119, ..., positive_ratio 0.992, ..."`` -> a dict."""
    group, _, rest = line.partition(": ")
    assert group == "car", line
    return {k: float(v) for k, v in (item.split(" ") for item in rest.split(", "))}


def test_cli_evaluates_the_pretrained_model(capsys):
    seed, steps, num_envs = 5, 120, 4
    assert main(["evaluate", "--pretrained", "--steps", str(steps), "--num-envs", str(num_envs),
                 "--seed", str(seed)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("car: ")]
    assert len(lines) == 1, lines
    printed = _parse_metrics(lines[0])

    def direct(seed: int) -> dict[str, float]:
        # what ``cmd_evaluate`` does: global seed, env, env seed, nets, then the mode's metrics
        data = load_checkpoint(pretrained_path())
        torch.manual_seed(seed)
        spec = {**data["meta"]["env"],
                "kwargs": {**data["meta"]["env"]["kwargs"], "num_envs": num_envs}}
        env = recipes.env_factory({"env": spec})()
        env.set_seed(seed)
        policy = recipes.load_policy(data, env).module
        out = traffic_metrics(env, policy, steps)["car"].to_dict()
        return {k: v for k, v in out.items() if not isinstance(v, list)}  # not printed

    expected = direct(seed)
    assert set(printed) == set(expected)
    assert expected["ended"] > 10
    for key, value in expected.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(printed[key]), key
        else:  # printed with three decimals (a half-way value rounds either way)
            assert abs(printed[key] - value) <= 5e-4 + 1e-9, (key, printed[key], value)
    # the figures depend on the seed, so the match above is not a coincidence of seeds
    other = direct(seed + 1)
    assert (other["ended"], other["arrived"]) != (expected["ended"], expected["arrived"])
