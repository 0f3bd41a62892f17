"""Moving weights and gradients between a worker's local nets and the global ones.

TorchRL's collectors broadcast weights from a trainer to workers but have no gradient push, so
this part of A3C (Algorithm 4, lines 7-8 and 24-25) is written here. Both directions work on
``nn.Module.parameters()``, which lists a parameter shared by actor and critic (a common trunk)
once: the trunk's gradient is the sum of the policy and the value gradients, and the global
trunk receives both (a per-net push would let the second overwrite the first).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

__all__ = ["ActorCritic", "SINGLE", "WeightCopier", "as_learner_nets", "push_gradients"]

SINGLE = ""  # learner key of a single-agent env (no group)


class ActorCritic(nn.Module):
    """An actor and a critic held together, so shared parameters are counted once."""

    def __init__(self, actor: TensorDictModule, critic: TensorDictModule) -> None:
        super().__init__()
        self.actor = actor
        self.critic = critic

    @property
    def policy(self) -> TensorDictModule | TensorDictSequential:
        return self.actor


class WeightCopier:
    """Copies global weights into a local module in place (Algorithm 4, lines 7-8).

    ``.data`` views are copied, so the copy is invisible to autograd and the collector's
    policy, which holds the same local parameters, acts with the new weights at once.
    """

    def __init__(self, source: nn.Module, target: nn.Module) -> None:
        self._source = TensorDict.from_module(source).data
        self._target = TensorDict.from_module(target).data
        if set(self._source.keys(True, True)) != set(self._target.keys(True, True)):
            raise ValueError("local and global nets differ in structure")

    def __call__(self) -> None:
        self._target.update_(self._source)


def push_gradients(local: nn.Module, global_: nn.Module) -> None:
    """Hand the local gradients to the global parameters (Algorithm 4, lines 24-25).

    The global ``.grad`` tensors are per-process attributes (only ``.data`` is in shared
    memory), so aliasing the local gradient is safe and copies nothing.
    """
    for lp, gp in zip(local.parameters(), global_.parameters(), strict=True):
        gp.grad = lp.grad  # None stays None: the optimiser skips a parameter with no gradient


def as_learner_nets(nets: Any) -> dict[str, tuple[TensorDictModule, TensorDictModule]]:
    """Normalise a nets factory's result: ``(actor, critic)`` or ``{group: (actor, critic)}``."""
    if isinstance(nets, Mapping):
        out = dict(nets)
    elif isinstance(nets, tuple) and len(nets) == 2:
        out = {SINGLE: nets}
    else:
        raise TypeError(
            f"nets_factory returned {type(nets).__name__}; expected (actor, critic) or a "
            "mapping {group: (actor, critic)}"
        )
    for key, pair in out.items():
        if not (isinstance(pair, tuple) and len(pair) == 2
                and all(isinstance(m, nn.Module) for m in pair)):
            raise TypeError(f"nets for {key or 'the env'!r} must be an (actor, critic) pair")
    return out
