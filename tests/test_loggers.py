"""The optional TensorBoard logger, through the ``tensorboard`` extra: a short A3C run writes
event files whose scalars read back with TensorBoard's own reader."""

from __future__ import annotations

import functools
import math

import pytest
from a3c_helpers import cartpole

from microtraffic.a3c import A3C, A3CConfig
from microtraffic.nets import mlp_actor_critic

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def test_tensorboard_logger_writes_the_training_scalars(tmp_path):
    config = A3CConfig(num_workers=1, n_steps=5, total_frames=3_000, log_interval=0.2, seed=0,
                       checkpoint_interval=None)
    nets = functools.partial(mlp_actor_critic, hidden=(16, 16))
    trainer = A3C(functools.partial(cartpole, 4), nets, config, output_dir=tmp_path,
                  logger="tensorboard", progress=False)
    result = trainer.train()
    assert result.frames >= 3_000
    events = list((tmp_path / "logs").rglob("events.out.tfevents.*"))
    assert events, sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    scalars: dict[str, list] = {}
    for path in events:
        acc = event_accumulator.EventAccumulator(str(path.parent))
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            scalars.setdefault(tag, []).extend(acc.Scalars(tag))
    assert {"episode_return", "loss_critic", "loss_objective", "frames_per_second"} <= set(scalars)
    returns = [e.value for e in scalars["episode_return"]]
    # a CartPole episode lasts at least 8 steps (reward 1 per step), never more than 500
    assert returns and all(8 <= r <= 500 for r in returns)
    assert all(math.isfinite(e.value) and e.value >= 0 for e in scalars["loss_critic"])
    steps = [e.step for e in scalars["frames_per_second"]]
    # logged against the frame count, the last time near the end of the run
    assert steps == sorted(steps) and 0.5 * result.frames <= steps[-1] <= result.frames
