"""Picklable env and nets factories for the A3C tests (spawned workers import them by name)."""

from __future__ import annotations

import math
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


class _Fault(Transform):
    """Injects one fault into the env it wraps, counted in steps of that env (per process):
    ``kill`` (SIGKILL itself, as an OOM killer would), ``raise``, or ``reward`` (the reward
    becomes ``value`` from step ``after`` on, for ``lasting`` steps)."""

    def __init__(self, kind: str, after: int, value: float = math.nan,
                 lasting: int | None = None) -> None:
        super().__init__()
        self.kind, self.after, self.value, self.lasting = kind, after, value, lasting
        self.steps = 0

    def _step(self, tensordict, next_tensordict):
        self.steps += 1
        if self.steps < self.after:
            return next_tensordict
        if self.kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if self.kind == "raise":
            raise RuntimeError("simulated failure inside the env")
        if self.lasting is None or self.steps < self.after + self.lasting:
            next_tensordict.set("reward", next_tensordict.get("reward").fill_(self.value))
        return next_tensordict


def dying_cartpole(steps: int = 30) -> EnvBase:
    return TransformedEnv(cartpole(), _Fault("kill", steps))


def raising_cartpole(steps: int = 30) -> EnvBase:
    return TransformedEnv(cartpole(), _Fault("raise", steps))


class _KillOnce(Transform):
    """SIGKILLs its process after ``after`` steps unless ``marker`` exists (it creates it
    first), so exactly one process of a run dies, and its restarted successor runs on."""

    def __init__(self, marker: str, after: int) -> None:
        super().__init__()
        self.marker, self.after, self.steps = marker, after, 0

    def _step(self, tensordict, next_tensordict):
        self.steps += 1
        if self.steps >= self.after and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)
        return next_tensordict


def dying_once_cartpole(marker: str, after: int = 30) -> EnvBase:
    return TransformedEnv(cartpole(), _KillOnce(marker, after))


def poisoned_cartpole(after: int = 50, value: float = math.nan,
                      lasting: int | None = None) -> EnvBase:
    """CartPole whose reward turns ``value`` (NaN, inf, 1e30) after ``after`` steps."""
    return TransformedEnv(cartpole(), _Fault("reward", after, value, lasting))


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
