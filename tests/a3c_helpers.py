"""Picklable env and nets factories for the A3C tests (spawned workers import them by name)."""

from __future__ import annotations

import os
import signal

from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.modules.distributions import OneHotCategorical

from microtraffic.envs import make


def cartpole(num_envs: int = 4) -> EnvBase:
    return make("gym", id="CartPole-v1", num_envs=num_envs)


class _KillAfter(Transform):
    """Kills its own process (as an OOM killer would) after ``steps`` steps."""

    def __init__(self, steps: int, raise_instead: bool = False) -> None:
        super().__init__()
        self.left = steps
        self.raise_instead = raise_instead

    def _step(self, tensordict, next_tensordict):
        self.left -= 1
        if self.left <= 0:
            if self.raise_instead:
                raise RuntimeError("simulated failure inside the env")
            os.kill(os.getpid(), signal.SIGKILL)
        return next_tensordict


def dying_cartpole(steps: int = 30) -> EnvBase:
    return TransformedEnv(cartpole(), _KillAfter(steps))


def raising_cartpole(steps: int = 30) -> EnvBase:
    return TransformedEnv(cartpole(), _KillAfter(steps, raise_instead=True))


def shared_trunk_nets(env: EnvBase):
    """Actor and critic on one trunk (the pitfall: both gradients must reach it)."""
    trunk = TensorDictModule(nn.Sequential(nn.Linear(4, 16), nn.Tanh()),
                             in_keys=["observation"], out_keys=["hidden"])
    head = TensorDictModule(nn.Linear(16, 2), in_keys=["hidden"], out_keys=["logits"])
    from tensordict.nn import TensorDictSequential

    actor = ProbabilisticActor(TensorDictSequential(trunk, head), in_keys=["logits"],
                               out_keys=["action"], distribution_class=OneHotCategorical,
                               return_log_prob=True)
    critic = TensorDictSequential(trunk, ValueOperator(nn.Linear(16, 1), in_keys=["hidden"]))
    return actor, critic
