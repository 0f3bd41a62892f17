"""How a worker reaches the global parameters: one interface, one class per backend.

The worker loop (:func:`microtraffic.a3c.worker._loop`) is the same on every backend; only the
link differs. Lines 7-8 of Algorithm 4 are :meth:`GlobalLink.pull` (global -> local weights),
lines 24-25 are :meth:`GlobalLink.push` (local gradients -> one optimiser step of the global
parameters). :class:`SharedMemoryLink` is the local backend's: the global nets and optimiser
statistics live in shared memory, pushes are serialised by a lock. The Ray backend's
parameter-server link is in :mod:`microtraffic.a3c.ray_backend`.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Protocol

from microtraffic.a3c.messages import Message, Shared
from microtraffic.a3c.sync import WeightCopier, push_gradients
from microtraffic.optim import set_lr

if TYPE_CHECKING:
    from microtraffic.a3c.worker import _Learner

__all__ = ["GlobalLink", "SharedMemoryLink"]


class GlobalLink(Protocol):
    """A worker's view of the global parameters, counters and the parent."""

    def attach(self, learners: dict[str, _Learner]) -> None:
        """Get ready to move the learners' weights and gradients (before the first pull)."""

    def pull(self, learner: _Learner) -> None:
        """Copy the global weights of ``learner``'s group into its local nets (lines 7-8)."""

    def push(self, ready: list[_Learner], lr: float) -> None:
        """Apply each learner's local gradient to its group's global parameters with one step
        of that group's optimiser at learning rate ``lr``, and count one update (lines
        24-25)."""

    def count_frames(self, n: int) -> int:
        """Add ``n`` frames to the run's total; return the total."""

    def send(self, message: Message) -> None:
        """Tell the parent (progress, or the final message)."""

    def stopping(self) -> bool:
        """Whether the parent asked the workers to stop."""


class SharedMemoryLink:
    """The local backend: global nets and optimisers in shared memory, a lock around pushes."""

    def __init__(self, shared: Shared) -> None:
        self.shared = shared
        self._copy: dict[str, WeightCopier] = {}

    def attach(self, learners: dict[str, _Learner]) -> None:
        self._copy = {key: WeightCopier(self.shared.global_nets[key], learner.local)
                      for key, learner in learners.items()}

    def pull(self, learner: _Learner) -> None:
        self._copy[learner.name]()

    def push(self, ready: list[_Learner], lr: float) -> None:
        shared = self.shared
        # the counter moves with the optimiser steps, so a checkpoint taken under the lock sees
        # both at the same instant
        with shared.lock if shared.lock is not None else contextlib.nullcontext():
            for learner in ready:
                push_gradients(learner.local, shared.global_nets[learner.name])
                set_lr(shared.optimizers[learner.name], lr)
                shared.optimizers[learner.name].step()
            with shared.updates.get_lock():
                shared.updates.value += 1

    def count_frames(self, n: int) -> int:
        with self.shared.frames.get_lock():
            self.shared.frames.value += n
            return int(self.shared.frames.value)

    def send(self, message: Message) -> None:
        self.shared.queue.put(message)

    def stopping(self) -> bool:
        return bool(self.shared.stop.is_set())

