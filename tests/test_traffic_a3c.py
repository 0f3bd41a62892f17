"""Roundabout drivers with multi-agent A3C: nets, learning, the CLI's sweep report."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict.nn import TensorDictSequential
from traffic_helpers import styled_roundabout

from microtraffic.a3c import A3C, A3CConfig, load_checkpoint
from microtraffic.cli import main
from microtraffic.envs import make
from microtraffic.eval import traffic_metrics
from microtraffic.eval.sweep import check_sweep
from microtraffic.nets import raster_actor_critic, traffic_actor_critic


def test_raster_net_is_the_papers():
    env = make("roundabout", num_envs=2, typologies={"car": 3}, obs_mode="raster", seed=0)
    actor, critic = raster_actor_critic(env)["car"]
    convs = [m for m in actor.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (16, (8, 8), (4, 4)), (32, (4, 4), (2, 2))]
    linears = [m.out_features for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    assert linears == [256, 20, 20, 10, 3]
    shared = {id(p) for p in actor.parameters()} & {id(p) for p in critic.parameters()}
    assert len(shared) == len(list(actor.module[0].module[0].parameters()))  # one trunk
    td = env.reset()
    actor(td)
    critic(td)
    assert td["car", "logits"].shape == (2, 3, 3)
    assert td["car", "state_value"].shape == (2, 3, 1)


def _positive_ratio(actors, seed=7):
    # sampled actions: the mode of an untrained policy is an arbitrary constant action (always
    # brake, always accelerate), sampling it is the chance baseline
    torch.manual_seed(seed)
    env = styled_roundabout(num_envs=8, seed=seed)
    m = traffic_metrics(env, TensorDictSequential(*actors), steps=400, deterministic=False)["car"]
    assert m.ended > 50
    return m.positive_ratio


@pytest.mark.slow
def test_short_roundabout_run_beats_the_untrained_policy():
    # seeds 0-2: untrained 0.01-0.04, trained 0.70-0.75
    config = A3CConfig(num_workers=2, n_steps=10, lr=1e-3, gamma=0.98, total_frames=24_000,
                       seed=0)
    trainer = A3C(styled_roundabout, traffic_actor_critic, config, progress=False)
    untrained = _positive_ratio([n.actor for n in trainer.global_nets.values()])
    trainer.train()
    trained = _positive_ratio([n.actor for n in trainer.global_nets.values()])
    assert trained >= untrained + 0.3, (untrained, trained)


def test_cli_trains_and_writes_a_sweep_report(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "roundabout", "num_envs=4", "typologies={'car': 4}", "--style",
                 "--style-weight", "danger=2.5", "--workers", "2", "--n-steps", "5",
                 "--frames", "1500", "--out", str(run), "--no-progress"]) == 0
    ckpt = run / "checkpoint.pt"
    meta = load_checkpoint(ckpt)["meta"]
    assert meta["env"]["transforms"] == [["style", {"ranges": {}, "weights": {"danger": 2.5}}]]
    report = tmp_path / "report"
    assert main(["evaluate", str(ckpt), "--sweep", "aggressiveness=0,1", "--steps", "60",
                 "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert "aggressiveness" in out and "learned" in out and "idm" in out
    data = json.loads((report / "metrics.json").read_text())
    rows = data["sweeps"]["aggressiveness"]["learned"]
    assert [r["value"] for r in rows] == [0.0, 1.0]
    assert {"positive_ratio", "crash_ratio", "mean_speed", "throughput_per_min"} <= set(rows[0])
    assert (report / "sweep_aggressiveness.png").stat().st_size > 1000
    assert (report / "episode.gif").stat().st_size > 1000

    assert main(["evaluate", str(ckpt), "--sweep", "patience=0,1"]) == 2
    assert "trained with styles ['aggressiveness', 'target_speed'], not 'patience'" in (
        capsys.readouterr().err)


def test_cli_refuses_an_unknown_style_weight(capsys):
    assert main(["train", "roundabout", "num_envs=1", "--style-weight", "fun=1.0",
                 "--frames", "100", "--no-progress"]) == 2
    assert "unknown reward term 'fun'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "roundabout", "--style-weight", "danger"])
    assert "expected TERM=WEIGHT" in capsys.readouterr().err


def test_sweep_refuses_an_untrained_style():
    plain = {"name": "roundabout", "kwargs": {}, "transforms": []}
    with pytest.raises(ValueError, match="trained without the style transform"):
        check_sweep(plain, "aggressiveness")
    pinned = {**plain, "transforms": [("style", {"fixed": {"target_speed": 6.0}})]}
    with pytest.raises(ValueError, match="not 'target_speed'"):
        check_sweep(pinned, "target_speed")
    check_sweep(pinned, "aggressiveness")
