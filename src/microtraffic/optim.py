"""Optimisers whose statistics live in shared memory, as A3C's shared RMSProp.

Every worker process holds the same optimiser object (pickled to it through
``torch.multiprocessing``, which passes shared tensors by handle): the moment estimates and
the step counters are one set of tensors updated lock-free by all workers (Hogwild!-style, as
in the A3C paper). PyTorch creates optimiser state lazily at the first ``step``, per process,
which would silently give every worker private statistics; these classes create it eagerly and
move it to shared memory instead. Only that is hand-written: the update rule is PyTorch's.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch

__all__ = ["SharedAdam", "SharedRMSprop", "make_shared_optimizer", "set_lr", "OPTIMIZERS"]


def _share_state(optimizer: torch.optim.Optimizer, init: dict[str, Any]) -> None:
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            for name, make in init.items():
                state[name] = make(p, group).share_memory_()


class _SharedState:
    """Keeps the state shared after ``load_state_dict`` (a resumed run's statistics)."""

    def share_memory(self: Any) -> None:
        for state in self.state.values():
            for name, value in state.items():
                if isinstance(value, torch.Tensor):
                    state[name] = value.share_memory_()

    def load_state_dict(self: Any, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)  # type: ignore[misc]
        self.share_memory()


class SharedAdam(_SharedState, torch.optim.Adam):
    """``torch.optim.Adam`` with its moments and step counts in shared memory."""

    def __init__(self, params: Iterable[torch.nn.Parameter] | Any, lr: float = 1e-3,
                 **kwargs: Any) -> None:
        kwargs.setdefault("foreach", False)  # per-tensor kernels keep in-place shared updates
        super().__init__(params, lr=lr, **kwargs)
        init = {
            "step": lambda p, g: torch.zeros((), dtype=torch.float32),
            "exp_avg": lambda p, g: torch.zeros_like(p, memory_format=torch.preserve_format),
            "exp_avg_sq": lambda p, g: torch.zeros_like(p, memory_format=torch.preserve_format),
        }
        if any(g["amsgrad"] for g in self.param_groups):
            init["max_exp_avg_sq"] = lambda p, g: torch.zeros_like(p)
        _share_state(self, init)


class SharedRMSprop(_SharedState, torch.optim.RMSprop):
    """``torch.optim.RMSprop`` with its statistics in shared memory (A3C's shared RMSProp).

    Defaults follow the A3C paper: ``alpha=0.99``, ``eps=0.1`` is theirs for Atari; we keep
    PyTorch's ``eps=1e-8`` unless told otherwise.
    """

    def __init__(self, params: Iterable[torch.nn.Parameter] | Any, lr: float = 7e-4,
                 alpha: float = 0.99, **kwargs: Any) -> None:
        kwargs.setdefault("foreach", False)
        super().__init__(params, lr=lr, alpha=alpha, **kwargs)
        init = {
            "step": lambda p, g: torch.zeros((), dtype=torch.float32),
            "square_avg": lambda p, g: torch.zeros_like(p, memory_format=torch.preserve_format),
        }
        if any(g["momentum"] > 0 for g in self.param_groups):
            init["momentum_buffer"] = lambda p, g: torch.zeros_like(p)
        if any(g["centered"] for g in self.param_groups):
            init["grad_avg"] = lambda p, g: torch.zeros_like(p)
        _share_state(self, init)


OPTIMIZERS: dict[str, type[torch.optim.Optimizer]] = {
    "adam": SharedAdam,
    "rmsprop": SharedRMSprop,
}


def make_shared_optimizer(name: str, params: Iterable[torch.nn.Parameter], lr: float,
                          **kwargs: Any) -> torch.optim.Optimizer:
    """Build a shared optimiser by name (``"adam"`` or ``"rmsprop"``)."""
    try:
        cls = OPTIMIZERS[name]
    except KeyError:
        raise ValueError(
            f"unknown optimiser {name!r}; expected one of {sorted(OPTIMIZERS)}"
        ) from None
    return cls(params, lr=lr, **kwargs)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set every parameter group's learning rate. A worker's copy of a shared optimiser keeps
    its own ``param_groups`` (only the statistics are shared), so the rate of a step is set by
    whoever takes it, just before (``A3CConfig.lr_at``); torch's schedulers count their own
    steps, and no single process sees all of an asynchronous run's steps."""
    for group in optimizer.param_groups:
        group["lr"] = lr
