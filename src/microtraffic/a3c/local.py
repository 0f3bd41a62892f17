"""The local backend, parent side: worker processes on this machine, global state in shared
memory.

The parent spawns ``num_workers`` processes of :func:`microtraffic.a3c.worker.run_worker`
(through :mod:`microtraffic._lifeline`, which binds them to the parent), hands them the global
nets, the shared optimisers, the counters, a stop event, a message queue and the update lock
(:class:`~microtraffic.a3c.messages.Shared`), and reads their messages. The orchestrator
(:class:`~microtraffic.a3c.trainer.A3C`) drives any backend through the same methods.
"""

from __future__ import annotations

import contextlib
import os
import queue as queue_mod
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import torch.multiprocessing as mp

from microtraffic import _lifeline
from microtraffic.a3c.messages import Message, Shared

if TYPE_CHECKING:
    from microtraffic.a3c.trainer import A3C

__all__ = ["LocalBackend", "JOIN_TIMEOUT"]

JOIN_TIMEOUT = 10.0  # seconds the workers get to finish their segment once told to stop


class LocalBackend:
    """Worker processes with shared-memory global nets (see the module docstring)."""

    def __init__(self, trainer: A3C) -> None:
        cfg = trainer.config
        ctx = mp.get_context("spawn")
        self.shared = Shared(
            global_nets=trainer.global_nets,
            optimizers=trainer.optimizers,
            frames=ctx.Value("q", trainer.frames),
            updates=ctx.Value("q", trainer.updates),
            stop=ctx.Event(),
            queue=ctx.Queue(),
            lock=ctx.Lock() if cfg.lock_updates else None,
        )
        self.procs = [
            ctx.Process(target=_lifeline.run_worker, name=f"a3c-worker-{r}", daemon=True,
                        args=(r, trainer.env_factory, trainer.nets_factory, cfg, self.shared))
            for r in range(cfg.num_workers)
        ]

    def start(self) -> None:
        os.environ[_lifeline.PARENT_ENV] = str(os.getpid())  # the workers' parent
        for p in self.procs:
            p.start()

    def receive(self, timeout: float) -> Message | None:
        try:
            return self.shared.queue.get(timeout=timeout)
        except (queue_mod.Empty, EOFError, OSError):
            return None

    def counters(self) -> tuple[int, int]:
        """Frames and updates so far."""
        return int(self.shared.frames.value), int(self.shared.updates.value)

    def request_stop(self) -> None:
        self.shared.stop.set()

    @contextlib.contextmanager
    def snapshot(self) -> Iterator[None]:
        """The global nets and optimisers stand still (the update lock is held) inside."""
        lock = self.shared.lock
        if lock is None:  # lock-free (Hogwild!) steps: the snapshot is approximate
            yield
            return
        with lock:
            yield

    def silent_deaths(self, finished: set[int], receive: Any) -> list[str]:
        """Workers that exited without their final message (killed, or crashed hard)."""
        errors = []
        for rank, p in enumerate(self.procs):
            if rank in finished or p.exitcode is None:
                continue
            deadline = time.monotonic() + 0.5  # its last message may still be in the pipe
            while rank not in finished and time.monotonic() < deadline:
                receive(self.receive(0.05))
            if rank not in finished:
                code = p.exitcode
                errors.append(f"worker {p.name} died with exit code {code}"
                              + (f" (signal {-code})" if code < 0 else ""))
        return errors

    def shutdown(self, receive: Any) -> None:
        """Let the workers finish (reading their last messages, so none blocks on a full
        pipe), then terminate and kill what is left."""
        deadline = time.monotonic() + JOIN_TIMEOUT
        while time.monotonic() < deadline and any(p.is_alive() for p in self.procs):
            receive(self.receive(0.05))
        for p in self.procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=2)
            if p.is_alive():
                p.kill()
            if p.pid is not None:
                p.join()
        while (msg := self.receive(0.05)) is not None:  # sent just before exiting
            receive(msg)
