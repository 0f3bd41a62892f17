"""A TorchRL ``ProbabilisticActor`` for categorical actions whose forward is a few tensor ops.

Why: the collector calls the policy once per env step, and TorchRL's generic forward (tensordict's
dispatch wrappers, building a ``torch.distributions`` object, resolving the interaction type,
the log-probability through the distribution) costs more than the network itself on the
small batches an A3C worker steps (``benchmarks/policy_forward.py``). TorchRL has no lighter
categorical actor, so :class:`CategoricalActor` writes by hand only that forward: the logits,
a sample (``InteractionType.RANDOM``) or the mode (any deterministic type), and its
log-probability, under the same keys and with the same random draw (``torch.multinomial`` on
the softmax, as ``torch.distributions.Categorical.sample``) as the stock path.

Everything else is TorchRL's: ``get_dist`` (what the loss calls), specs, ``state_dict`` (the
same parameter names, so checkpoints load either way). Any call the fast path does not cover
(an output tensordict, keyword inputs, a generator, several samples, ``safe=True``) goes to
``ProbabilisticActor.forward``.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.nn.probabilistic import interaction_type
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import OneHotCategorical

__all__ = ["CategoricalActor"]

_DETERMINISTIC = (InteractionType.MODE, InteractionType.DETERMINISTIC)


class CategoricalActor(ProbabilisticActor):
    """``ProbabilisticActor(TensorDictModule(net, [obs], [logits]), distribution_class=
    Categorical or OneHotCategorical, return_log_prob=True)`` with a fast forward.

    Built exactly as that ``ProbabilisticActor`` (same arguments); raises ``TypeError`` for a
    distribution other than ``torch.distributions.Categorical`` or TorchRL's
    ``OneHotCategorical``, or a first module that is not a one-input, one-output
    ``TensorDictModule``.
    """

    def __init__(self, module: TensorDictModule, *args: Any, **kwargs: Any) -> None:
        super().__init__(module, *args, **kwargs)
        dist_module = self.module[-1]
        dist_class = dist_module.distribution_class
        if dist_class not in (torch.distributions.Categorical, OneHotCategorical):
            raise TypeError(
                f"CategoricalActor needs distribution_class torch.distributions.Categorical or "
                f"torchrl's OneHotCategorical, got {dist_class!r}; use ProbabilisticActor"
            )
        if (len(self.module) != 2 or type(module) is not TensorDictModule
                or len(module.in_keys) != 1 or len(module.out_keys) != 1):
            raise TypeError(
                "CategoricalActor needs one TensorDictModule with one in_key and one out_key "
                f"(the logits) before the distribution, got {module!r}; use ProbabilisticActor"
            )
        self._one_hot = dist_class is OneHotCategorical

    def _fast(self) -> bool:
        dist_module = self.module[-1]
        return (self.inplace in (None, True)
                and not self._select_before_return and not self.return_composite
                and dist_module.return_log_prob and dist_module.num_samples is None
                and dist_module._generator is None and dist_module._generator_key is None
                and not dist_module.distribution_kwargs and not getattr(dist_module, "safe", False))

    def forward(self, *args: Any, **kwargs: Any) -> TensorDictBase:
        if len(args) != 1 or kwargs or not isinstance(args[0], TensorDictBase) or not self._fast():
            return super().forward(*args, **kwargs)
        dist_module = self.module[-1]
        mode = interaction_type() or dist_module.default_interaction_type
        if mode is not InteractionType.RANDOM and mode not in _DETERMINISTIC:
            return super().forward(*args)  # MEAN, MEDIAN: TorchRL's answer for a categorical
        tensordict, logits_module = args[0], self.module[0]
        logits = logits_module.module(tensordict.get(logits_module.in_keys[0]))
        tensordict.set(logits_module.out_keys[0], logits)
        # as torch.distributions.Categorical: normalised logits, probabilities their softmax
        log_probs = logits - logits.logsumexp(-1, keepdim=True)
        if mode is InteractionType.RANDOM:
            n = logits.shape[-1]
            flat = torch.multinomial(F.softmax(log_probs, -1).reshape(-1, n), 1, True)
            index = flat.reshape(logits.shape[:-1])
        else:
            index = log_probs.argmax(-1)
        action = F.one_hot(index, logits.shape[-1]) if self._one_hot else index
        tensordict.set(dist_module.dist_sample_keys[0], action)
        tensordict.set(dist_module.log_prob_key, log_probs.gather(-1, index[..., None])[..., 0])
        return tensordict
