"""Roundabout drivers with multi-agent A3C: nets, learning, the CLI's sweep report."""

from __future__ import annotations

import functools
import json

import pytest
import torch
from traffic_helpers import constant_driver, styled_roundabout

from microtraffic.a3c import A3C, A3CConfig, load_checkpoint
from microtraffic.cli import main
from microtraffic.envs import make
from microtraffic.eval import traffic_metrics
from microtraffic.eval.sweep import check_sweep
from microtraffic.nets import raster_actor_critic, traffic_actor_critic
from microtraffic.objectives import split_common


def test_raster_net_is_the_papers():
    env = make("roundabout", num_envs=2, typologies={"car": 3}, obs_mode="raster", seed=0)
    actor, critic = raster_actor_critic(env)["car"]
    convs = [m for m in actor.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (16, (8, 8), (4, 4)), (32, (4, 4), (2, 2))]
    linears = [m.out_features for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    assert linears == [256, 20, 20, 10, 3]
    shared = {id(p) for p in actor.parameters()} & {id(p) for p in critic.parameters()}
    assert len(shared) == len(list(actor.module[0].parameters()))  # one trunk
    assert split_common(actor, critic)[0] is actor.module[0]  # which A3CLoss runs once
    td = env.reset()
    actor(td)
    critic(td)
    assert td["car", "logits"].shape == (2, 3, 3)
    assert td["car", "state_value"].shape == (2, 3, 1)


def _drive(policy, fixed=None, seed=7):
    """The mode of ``policy`` on 8 seeded roundabouts, 300 decisions (a fresh env per call, so
    every driver meets the same arrivals and styles)."""
    torch.manual_seed(seed)
    env = styled_roundabout(num_envs=8, seed=seed, fixed=fixed, weights=WEIGHTS)
    return traffic_metrics(env, policy, steps=300)["car"]


def _speed_response(actor) -> tuple[float, float, int]:
    """Mean speed at target speeds 4.5 and 8.5 m/s (every other style drawn as in training),
    and the fewest vehicles that ended in either run."""
    slow, fast = (_drive(actor, {"target_speed": v}) for v in (4.5, 8.5))
    return slow.mean_speed, fast.mean_speed, min(slow.ended, fast.ended)


# The main job's recipe (64 lanes, learning rate 0.002) on one worker for 300k frames, with a
# crash priced at 1 (the style's default), where these bounds were measured. One worker with a
# frame budget repeats a run bit for bit, so the outcome of a seed is fixed; two asynchronous
# workers interleave their updates differently on every run, and with them this test once
# failed in three runs of one seed. At this budget a run learns to follow its target speed,
# which no constant driver can do, while driving about as safely as the safest constant
# driver (here "keep speed": 0.844 positive-ending, 15.6 % crashes). It does not yet yield
# better than that: it takes minutes (the shipped model's test). Seeds 0-9
# (MICROTRAFFIC_TEST_SEED), training about 62 s each on an idle core: speed gain 0.59-1.37
# m/s (chance -1.61-0.26), positive-ending 0.832-0.903 (-0.013..+0.059 against the safest
# constant driver), crashes 9.7-16.8 %, so a safety margin of 0.03 passes all ten with room.
# At 200k frames seed 3 gained 0.26 m/s only; at 16 lanes and 100-150k frames seeds 1, 2 and
# 6 missed a bound. The recipe's crash price of 5 learns caution before speed, so the bounds
# stay on the weights they were measured with.
FRAMES = 300_000
SAFETY_MARGIN = 0.03
WEIGHTS = {"crash": 1.0}


@pytest.mark.slow
def test_a_short_roundabout_run_learns_what_no_constant_driver_can(test_seed):
    constants = {a: _drive(constant_driver(a)) for a in range(3)}
    safest = max(constants.values(), key=lambda m: m.positive_ratio)
    config = A3CConfig(num_workers=1, n_steps=10, lr=2e-3, gamma=0.98, total_frames=FRAMES,
                       seed=test_seed, checkpoint_interval=None)
    env_factory = functools.partial(styled_roundabout, 64, weights=WEIGHTS)
    trainer = A3C(env_factory, traffic_actor_critic, config, progress=False, logger=None)
    actor = trainer.actors["car"]
    before = _speed_response(actor)  # the untrained policy: chance
    trainer.train()
    learned, after = _drive(actor), _speed_response(actor)
    report = {"learned": learned.to_dict(), "safest constant": safest.to_dict(),
              "speed at 4.5 / 8.5 before": before, "after": after}
    print(json.dumps(report))  # the figures behind the thresholds, with -s
    gain, chance = after[1] - after[0], before[1] - before[0]
    assert min(learned.ended, after[2]) > 100
    assert gain >= 0.4 and gain >= chance + 0.3, report  # a constant driver: + 0
    # and about as safe as the safest constant driver
    assert learned.positive_ratio >= safest.positive_ratio - SAFETY_MARGIN, report
    assert learned.crash_ratio <= safest.crash_ratio + SAFETY_MARGIN, report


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
