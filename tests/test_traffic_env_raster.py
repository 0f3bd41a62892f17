"""Raster observations and top-view rendering."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from microtraffic import envs
from microtraffic.envs.traffic import make_roundabout


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_check_env_specs_raster(scenario):
    env = envs.make(scenario, num_envs=2, typologies={"car": 4}, obs_mode="raster", seed=0,
                    raster_frames=2)
    check_env_specs(env)
    td = env.reset()
    assert td["car", "pixels"].shape == (2, 4, 3 + 2, 84, 84)
    assert td["car", "pixels"].dtype == torch.uint8  # 0/1 layers, a quarter of float32's size
    assert td["car", "observation"].shape == (2, 4, 4)


def place(env, s_ego, s_other, v_other):
    w = env.world
    w.active[:] = False
    w.ending[:] = False
    w.active[0, :2] = True
    w.route[0, :2] = 0
    w.s[0, 0], w.v[0, 0] = s_ego, 0.0
    w.s[0, 1], w.v[0, 1] = s_other, v_other
    w.age[0, :2] = 1
    w.interaction = w._interact()
    env.raster.reset()


def centroid(layer):
    rows, cols = torch.nonzero(layer > 0.5, as_tuple=True)
    return rows.float().mean().item(), cols.float().mean().item(), len(rows)


def test_raster_shows_obstacles_where_the_geometry_puts_them():
    env = make_roundabout(num_envs=1, typologies={"car": 2}, obs_mode="raster", density=0.0,
                          seed=0, raster_frames=2)
    env.reset()
    place(env, 20.0, 30.0, 5.0)  # both on the straight part of arm 0, 10 m apart
    px = env.raster.render(slice(0, 2), advance=False)[0, 0]  # ego = slot 0
    res = env.raster.res
    row, col, n = centroid(px[3])
    # the other car's centre is 10 m ahead (row 0 is ahead), in the same lane (centre column)
    assert row == pytest.approx(42 - 10.0 / res, abs=1.0)
    assert col == pytest.approx(42, abs=1.0)
    assert n == pytest.approx(4.5 * 1.8 / res**2, rel=0.4)
    # static layers: the ego stands on its own path; far to the side is off the road
    assert px[0, 42, 42] == 1 and px[1, 42, 42] == 1
    assert px[0, 42, 42 - int(10 / res)] == 0
    # the opposite lane (3.5 m to the left, right-hand traffic) is navigable but not own path
    left = 42 - round(3.5 / res)
    assert px[0, 42, left] == 1 and px[1, 42, left] == 0
    # no obstacle at the ego's own position
    assert px[3, 38:46, 38:46].sum() == 0
    # after one step the newest frame shows the other car further ahead than the previous one
    td = env._last.clone()
    td.set(("car", "action"), torch.tensor([[1, 1]]))
    out = env.step(td)["next", "car", "pixels"][0, 0]
    row_now, _, _ = centroid(out[3])
    row_prev, _, _ = centroid(out[4])
    moved = 5.0 * env.dt / res
    assert row_prev - row_now == pytest.approx(moved, abs=0.8)


def test_empty_slots_have_blank_rasters():
    env = make_roundabout(num_envs=2, typologies={"car": 6}, obs_mode="raster", seed=1)
    td = env.reset()
    empty = ~td["car", "mask"]
    assert empty.any()
    assert td["car", "pixels"][empty].abs().sum() == 0
    assert td["car", "pixels"][~empty][:, 0].sum() > 0


def test_top_view_render_and_gif(tmp_path):
    from microtraffic.agents import IDMPolicy
    from microtraffic.eval.render import record_episode, render_top_view

    env = make_roundabout(num_envs=2, seed=0, density=0.5)
    env.rollout(30, IDMPolicy(env), break_when_any_done=False)
    img = env.render(size=128)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    blue = (img[..., 2] > 200) & (img[..., 0] < 100)
    assert blue.sum() > 0  # cars are drawn in the typology colour
    styled = render_top_view(env, 0, 128, style=torch.ones(8))
    red = (styled[..., 0] > 200) & (styled[..., 2] < 100)
    assert red.sum() > 0 and ((styled[..., 2] > 200) & (styled[..., 0] < 100)).sum() == 0
    path = record_episode(env, tmp_path / "ep.gif", steps=5, policy=IDMPolicy(env), size=96)
    assert path.exists() and path.stat().st_size > 1000
    with pytest.raises(ValueError, match="unsupported video format"):
        record_episode(env, tmp_path / "ep.webm", steps=1)


_MEMORY_PROBE = """
import json, sys, torch
torch.set_num_threads(1)
def vm(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
from microtraffic import envs
E = 256
imported = vm("VmRSS")
env = envs.make("roundabout", num_envs=E, typologies={"car": 8}, obs_mode="raster", seed=0)
built, build_peak = vm("VmRSS"), vm("VmHWM")
td = env.reset()
for _ in range(5):
    _, td = env.step_and_maybe_reset(env.rand_action(td))
obs = td["car", "pixels"][0].numel()
print(json.dumps({"build": (build_peak - imported) / E / obs,
                  "step": (vm("VmHWM") - built) / E / obs}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_raster_env_peak_memory_per_env_stays_near_the_step_s_two_observations():
    """The throughput issue's bound: a raster env's peak memory per env at most 2.5 of one
    step's observation (TorchRL's step holds the root's and the next one's; measured 2.23 at
    256 roundabouts). Building it once cost 22 observations per env (a ``Bounded`` spec's
    full-size low/high, cast while the ``Composite`` was built; now 1.5, most of it the
    layout's precomputed static layers), stepping it 2.7."""
    out = subprocess.run([sys.executable, "-c", _MEMORY_PROBE], capture_output=True,
                         text=True, check=True)
    per_env = json.loads(out.stdout.strip().splitlines()[-1])
    assert per_env["build"] < 4.0, per_env
    assert per_env["step"] <= 2.5, per_env


def test_raster_env_turns_on_pytorch_huge_pages_unless_the_user_chose():
    probe = ("import os, sys; from microtraffic import envs; "
             "envs.make('roundabout', num_envs=1, obs_mode=sys.argv[1]); "
             "print(os.environ.get('THP_MEM_ALLOC_ENABLE'))")
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}

    def run(mode: str) -> str:
        return subprocess.run([sys.executable, "-c", probe, mode], env=env,
                              capture_output=True, text=True, check=True).stdout.strip()

    assert run("raster") == "1"
    assert run("features") == "None"  # features mode is left as PyTorch ships
    env["THP_MEM_ALLOC_ENABLE"] = "0"
    assert run("raster") == "0"
