"""Learning: A3C solves CartPole-v1 (mean return >= 475 over 20 episodes) on a CI budget."""

from __future__ import annotations

import functools

import pytest

from microtraffic.a3c import A3C, A3CConfig
from microtraffic.envs import make
from microtraffic.eval import evaluate_returns
from microtraffic.nets import mlp_actor_critic

# One worker with a frame budget repeats a run bit for bit, so the outcome is the seed's, not
# the scheduler's: two workers' interleaved updates made the same seed evaluate at 500 in one CI
# run and at 186 in another (benchmarks/a3c_cartpole.py: two workers' frames to solve range
# 66k-488k over seeds). 150k frames take about 40 s; seeds 0-5 all evaluated at 500 when this
# budget was chosen. The threshold is the usual "solved" bar.
FRAMES = 150_000


@pytest.mark.slow
def test_a3c_solves_cartpole(test_seed):
    env_factory = functools.partial(make, "gym", id="CartPole-v1", num_envs=8)
    config = A3CConfig(num_workers=1, n_steps=5, lr=1e-3, total_frames=FRAMES, seed=test_seed)
    trainer = A3C(env_factory, mlp_actor_critic, config, progress=False)
    result = trainer.train()
    assert result.frames >= FRAMES
    stats = evaluate_returns(make("gym", id="CartPole-v1", num_envs=4, seed=123 + test_seed),
                             trainer.actor, episodes=20)
    assert stats.n == 20
    assert stats.mean >= 475, str(stats)
