"""The shipped pretrained roundabout model loads safely and drives safely."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential

from microtraffic import recipes
from microtraffic.a3c import load_checkpoint
from microtraffic.cli import _load_actors, main
from microtraffic.eval import traffic_metrics
from microtraffic.pretrained import pretrained_path


def test_pretrained_model_is_small_plain_data():
    path = pretrained_path()
    assert path.stat().st_size < 1_000_000
    data = load_checkpoint(path)  # weights_only: no code runs
    assert data["meta"]["env"]["name"] == "roundabout"
    assert data["optimizers"] == {}


def test_pretrained_drivers_mostly_arrive():
    data = load_checkpoint(pretrained_path())
    spec = {**data["meta"]["env"], "kwargs": {**data["meta"]["env"]["kwargs"], "num_envs": 8,
                                              "seed": 11}}
    env = recipes.env_factory({"env": spec})()
    actors = _load_actors(data, env)
    torch.manual_seed(0)
    m = traffic_metrics(env, TensorDictSequential(*actors.values()), steps=400)["car"]
    assert m.ended > 50
    assert m.positive_ratio >= POSITIVE, m.to_dict()


def test_cli_evaluates_the_pretrained_model(capsys):
    assert main(["evaluate", "--pretrained", "--steps", "100", "--num-envs", "4"]) == 0
    assert "positive_ratio" in capsys.readouterr().out


POSITIVE = 0.97  # the shipped model: 0.996-1.0 on seeds 11-13 (docs/pretrained.md)
