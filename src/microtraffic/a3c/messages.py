"""The worker-parent protocol, typed: what the parent shares, and what a worker tells it.

:class:`Shared` is everything the parent hands every worker (global nets, shared optimisers,
counters, the stop event, the message queue, the update lock). A worker sends
:class:`Progress` every few seconds and exactly one final message: either
:class:`Finished` (its loop ended because the budget was spent or the parent said stop) or
:class:`Failed` (it raised; the traceback travels with it). The parent never infers success
from silence or from a process that merely exited. The messages hold plain data only, so they
can cross any transport (a ``multiprocessing`` queue today).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["Shared", "Progress", "Finished", "Failed", "Message", "ProgressTally"]


@dataclass
class Shared:
    """What the parent shares with every worker (all of it picklable under ``spawn``)."""

    global_nets: dict[str, torch.nn.Module]  # ActorCritic per group
    optimizers: dict[str, torch.optim.Optimizer]
    frames: Any  # mp.Value("q")
    updates: Any  # mp.Value("q"): pushes applied, counted with the optimiser steps
    stop: Any  # mp.Event
    queue: Any  # mp.Queue of microtraffic.a3c.messages
    lock: Any  # mp.Lock, or None for lock-free (Hogwild!) steps
    parent_pid: int = field(default_factory=os.getpid)


@dataclass
class Progress:
    """A worker's tallies since its previous message."""

    rank: int
    returns: dict[str, list[float]] = field(default_factory=dict)  # per group, ended episodes
    updates: int = 0  # pushes applied to the global nets
    bad_updates: dict[str, int] = field(default_factory=dict)  # per group, skipped (non-finite)
    losses: dict[str, float] = field(default_factory=dict)  # latest loss terms
    first_update: float | None = None  # time.monotonic(), comparable across processes
    last_update: float | None = None
    note: str | None = None  # a line for the person watching (e.g. where a worker started)


@dataclass
class Finished:
    """The worker's loop ended normally; ``progress`` holds its last tallies."""

    progress: Progress

    @property
    def rank(self) -> int:
        return self.progress.rank


@dataclass
class Failed:
    """The worker raised; ``progress`` holds what it counted before."""

    progress: Progress
    traceback: str

    @property
    def rank(self) -> int:
        return self.progress.rank


Message = Progress | Finished | Failed


class ProgressTally:
    """The worker side: counts between messages and builds them."""

    def __init__(self, rank: int, interval: float) -> None:
        self.rank = rank
        self.interval = interval
        self._last_sent = time.monotonic()
        self._current = Progress(rank)
        self._first_update: float | None = None

    def add_returns(self, group: str, returns: list[float]) -> None:
        if returns:
            self._current.returns.setdefault(group, []).extend(returns)

    def add_losses(self, losses: dict[str, float]) -> None:
        self._current.losses.update(losses)

    def add_bad_update(self, group: str) -> None:
        bad = self._current.bad_updates
        bad[group] = bad.get(group, 0) + 1

    def add_update(self) -> None:
        now = time.monotonic()
        self._current.updates += 1
        self._current.last_update = now
        if self._first_update is None:
            self._first_update = now

    def due(self) -> bool:
        return time.monotonic() - self._last_sent >= self.interval

    def flush(self) -> Progress:
        """The tallies since the last flush, as a message; counting starts afresh."""
        out = self._current
        out.first_update = self._first_update
        self._current = Progress(self.rank, losses=dict(out.losses))
        self._current.last_update = out.last_update
        self._last_sent = time.monotonic()
        return out
