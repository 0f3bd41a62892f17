"""A parameter-shared TorchRL ``MultiAgentMLP`` whose forward calls its one net directly.

Why: with ``share_params=True`` TorchRL's ``MultiAgentMLP`` keeps the weights in a
``TensorDictParams`` and, on every call, binds them into a parameter-less copy of the net with
``to_module`` and unbinds them after. On the small batches an A3C worker steps that binding
costs more than the net's three linear layers (about 0.12 ms of 0.23 ms per call at 8 agents,
``benchmarks/policy_forward.py``), and the policy and the critic pay it on every call, in
collection and in the loss. TorchRL has no option that binds once (``use_td_params=False``
registers the weights a second time under the copy, so ``state_dict`` would change), so
:class:`SharedMultiAgentMLP` writes by hand only that: the copy's attributes *are* the
``TensorDictParams``' parameters, set once, not registered a second time.

Everything else is TorchRL's: construction, ``state_dict`` names (``params.0.weight``, ...;
checkpoints load either way), the parameters an optimiser sees, the input checks. The binding
is checked on every call (one identity test per weight): after anything that replaced the
weights (``.to()``, ``load_state_dict(assign=True)``, a functional call swapping them in with
``to_module``) the net is bound again to the current ones, so it always computes with what
``self.params`` holds.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torchrl.modules import MultiAgentMLP

__all__ = ["SharedMultiAgentMLP"]


class SharedMultiAgentMLP(MultiAgentMLP):
    """``MultiAgentMLP(..., share_params=True, centralized=False)`` with a fast forward.

    Built exactly as that ``MultiAgentMLP`` (same keyword arguments); raises ``ValueError`` for
    ``share_params=False``, ``centralized=True`` or lazy layers (``n_agent_inputs=None``),
    which keep TorchRL's class.
    """

    def __init__(self, **kwargs: Any) -> None:
        if not kwargs.get("share_params", False):
            raise ValueError(
                f"SharedMultiAgentMLP needs share_params=True, got "
                f"{kwargs.get('share_params')!r}; use torchrl.modules.MultiAgentMLP")
        if kwargs.get("centralized", kwargs.get("centralised")):
            raise ValueError("SharedMultiAgentMLP needs centralized=False, got True; use "
                             "torchrl.modules.MultiAgentMLP")
        if kwargs.get("n_agent_inputs") is None:
            raise ValueError("SharedMultiAgentMLP needs n_agent_inputs, got None (lazy layers); "
                             "use torchrl.modules.MultiAgentMLP")
        super().__init__(**kwargs)
        self._slots: tuple[tuple[tuple[str, ...], nn.Module, str], ...] = tuple(
            (key, self._empty_net.get_submodule(".".join(key[:-1])), key[-1])
            for key in self.params.keys(include_nested=True, leaves_only=True)
        )
        self._bind()

    def _bind(self) -> None:
        # plain attributes, as TorchRL's own binding sets them: nn.Module looks an instance's
        # __dict__ up first, and nothing is registered twice (state_dict, parameters())
        for key, module, name in self._slots:
            module.__dict__[name] = self.params.get(key)

    def _bound(self) -> bool:
        return all(module.__dict__.get(name) is self.params.get(key)
                   for key, module, name in self._slots)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != 1:
            return super().forward(*inputs)
        if not self._bound():
            self._bind()
        x = inputs[0]
        agent_dim = self.agent_dim if self.agent_dim >= 0 else x.ndim + self.agent_dim
        output = self._empty_net(self._pre_forward_check(x))
        if output.shape[agent_dim] != self.n_agents:
            raise ValueError(
                f"Multi-agent network expected output with shape[{agent_dim}]={self.n_agents}"
                f" but got {output.shape}")
        return output
