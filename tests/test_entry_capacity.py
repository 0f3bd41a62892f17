"""Entry capacity from a demand ramp: the saturated entry lets fewer in as the ring fills."""

from __future__ import annotations

import math

import pytest

from microtraffic import recipes
from microtraffic.cli import main
from microtraffic.eval.capacity import capacity_env, entry_capacity, hcm_capacity


def test_hcm_curve():
    assert hcm_capacity(0.0) == 1130.0
    assert hcm_capacity(1000.0) == pytest.approx(1130.0 * 0.36788, rel=1e-4)


def test_the_saturated_entry_yields_to_a_growing_circulating_flow():
    spec = {"name": "roundabout", "kwargs": recipes.load_recipe("roundabout")["env"]["kwargs"],
            "transforms": [["style", {}]]}
    env = capacity_env(spec, 300.0, 2, 0)
    w = env.base_env.world
    assert w.n_entries == 4 and w.N == 40 and w.net.num_parts == 1  # not the training draw
    env.close()
    rows = entry_capacity(spec, None, [0.0, 700.0], seconds=100.0, warmup=60.0, num_envs=4)
    free, busy = rows
    assert free["circulating"] == 0.0 and free["capacity"] > 500.0
    assert busy["circulating"] > 200.0
    assert busy["capacity"] < free["capacity"] - 100.0
    assert busy["hcm"] == pytest.approx(hcm_capacity(busy["circulating"]))
    assert free["crash_ratio"] == 0.0 and busy["crash_ratio"] == 0.0  # the IDM baseline
    assert math.isnan(busy["rear_end_share"])  # no crash, so no share of rear-end ones


def test_capacity_needs_a_sweep_report(capsys):
    assert main(["evaluate", "--pretrained", "--capacity", "--steps", "5"]) == 2
    assert "--capacity measures the built-in roundabout's entries" in capsys.readouterr().err


def test_learned_drivers_fill_the_forty_slots_of_the_capacity_env():
    from microtraffic.a3c import load_checkpoint
    from microtraffic.pretrained import pretrained_path

    data = load_checkpoint(pretrained_path())
    (row,) = entry_capacity(recipes.env_spec_of(data), data, [0.0], seconds=60.0, warmup=30.0,
                            num_envs=2)
    assert row["capacity"] > 300.0 and row["circulating"] == 0.0
