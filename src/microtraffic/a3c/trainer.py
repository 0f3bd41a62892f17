"""The A3C orchestrator: global nets, shared optimisers, worker processes, budget, logs.

The parent process builds the global nets once (from the same factories the workers use),
moves them and the optimiser statistics to shared memory, spawns ``num_workers`` processes of
:func:`~microtraffic.a3c.worker.run_worker`, and then only watches: it stops the run when the
budget is spent, logs through a TorchRL logger, draws a progress bar, writes checkpoints, and
turns a worker crash into a :class:`WorkerError` carrying the worker's traceback.
"""

from __future__ import annotations

import math
import pickle
import queue as queue_mod
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing as mp
from torchrl.envs import EnvBase

from microtraffic.a3c.checkpoint import load_checkpoint, save_checkpoint
from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.sync import ActorCritic
from microtraffic.a3c.worker import Shared, as_learner_nets, run_worker
from microtraffic.optim import make_shared_optimizer

__all__ = ["A3C", "TrainResult", "WorkerError"]

_JOIN_TIMEOUT = 10.0


class WorkerError(RuntimeError):
    """A worker process raised or died; the message carries its traceback or exit code."""


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reports."""

    frames: int
    updates: int
    episodes: int
    seconds: float
    returns: list[float] = field(default_factory=list)
    group_returns: dict[str, list[float]] = field(default_factory=dict)
    interrupted: bool = False
    checkpoint: Path | None = None
    worker_updates: dict[int, int] = field(default_factory=dict)
    worker_spans: dict[int, tuple[float, float]] = field(default_factory=dict)
    solved_at: tuple[int, float] | None = None  # (frames, seconds) when target_return was met

    @property
    def recent_return(self) -> float:
        """Mean return of the last episodes seen (``nan`` if none ended)."""
        return float(sum(self.returns) / len(self.returns)) if self.returns else math.nan


def _check_picklable(name: str, obj: Any) -> None:
    try:
        pickle.dumps(obj)
    except Exception as err:
        raise ValueError(
            f"{name} {obj!r} cannot be pickled ({type(err).__name__}: {err}); worker processes "
            "are spawned, so pass a module-level function or a functools.partial of one"
        ) from err


class A3C:
    """Asynchronous advantage actor-critic over any TorchRL env.

    Args:
        env_factory: picklable callable returning a (possibly batched) TorchRL ``EnvBase``.
        nets_factory: picklable callable ``env -> (actor, critic)``, or ``env -> {group:
            (actor, critic)}`` for a multi-agent env (one global net per group).
        config: hyper-parameters and budget.
        output_dir: where logs and checkpoints go (``None``: no files).
        meta: plain data stored in checkpoints (e.g. how to rebuild env and nets).
        logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"`` or ``None``.
        progress: draw a progress bar.
    """

    def __init__(
        self,
        env_factory: Callable[[], EnvBase],
        nets_factory: Callable[[EnvBase], Any],
        config: A3CConfig,
        *,
        output_dir: str | Path | None = None,
        meta: dict[str, Any] | None = None,
        logger: str | None = "csv",
        progress: bool = True,
    ) -> None:
        config.validate()
        _check_picklable("env_factory", env_factory)
        _check_picklable("nets_factory", nets_factory)
        self.env_factory = env_factory
        self.nets_factory = nets_factory
        self.config = config
        self.output_dir = Path(output_dir) if output_dir is not None else None
        self.meta = dict(meta or {})
        self.logger_type = logger
        self.progress = progress
        self.frames = 0
        self.updates = 0
        self.episodes = 0
        self.elapsed = 0.0
        env = env_factory()
        try:
            nets = as_learner_nets(nets_factory(env))
        finally:
            env.close()
        self.global_nets = {k: ActorCritic(a, c) for k, (a, c) in nets.items()}
        for net in self.global_nets.values():
            net.share_memory()
        self.optimizers = {
            k: make_shared_optimizer(config.optimizer, net.parameters(), config.lr,
                                     **config.optimizer_kwargs)
            for k, net in self.global_nets.items()
        }

    # -- checkpoints -------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.output_dir is None else self.output_dir / "checkpoint.pt"

    def state_dict(self) -> dict[str, Any]:
        return {
            "nets": {k: net.state_dict() for k, net in self.global_nets.items()},
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "counters": {"frames": self.frames, "updates": self.updates,
                         "episodes": self.episodes, "elapsed": self.elapsed},
            "config": self.config.to_dict(),
            "meta": self.meta,
        }

    def save(self, path: str | Path | None = None) -> Path:
        """Write an atomic checkpoint (default: ``output_dir/checkpoint.pt``)."""
        target = Path(path) if path is not None else self.checkpoint_path
        if target is None:
            raise ValueError("no checkpoint path: pass one or set output_dir")
        return save_checkpoint(target, self.state_dict())

    def load(self, path: str | Path) -> None:
        """Restore nets, optimiser statistics and counters, to resume a run."""
        data = load_checkpoint(path)
        if set(data["nets"]) != set(self.global_nets):
            raise ValueError(
                f"checkpoint holds nets for {sorted(data['nets'])}, this run has "
                f"{sorted(self.global_nets)}"
            )
        for k, net in self.global_nets.items():
            net.load_state_dict(data["nets"][k])
            self.optimizers[k].load_state_dict(data["optimizers"][k])
        c = data["counters"]
        self.frames, self.updates = int(c["frames"]), int(c["updates"])
        self.episodes, self.elapsed = int(c["episodes"]), float(c["elapsed"])
        self.meta = {**data.get("meta", {}), **self.meta}

    # -- the run -----------------------------------------------------------------------
    def train(self) -> TrainResult:
        """Run the workers until the budget is spent; Ctrl-C stops cleanly with a checkpoint."""
        cfg = self.config
        ctx = mp.get_context("spawn")
        shared = Shared(
            global_nets=self.global_nets,
            optimizers=self.optimizers,
            frames=ctx.Value("q", self.frames),
            updates=ctx.Value("q", self.updates),
            stop=ctx.Event(),
            queue=ctx.Queue(),
            lock=ctx.Lock() if cfg.lock_updates else None,
        )
        logger = self._make_logger()
        bar = self._make_bar()
        window: deque[float] = deque(maxlen=cfg.return_window)  # every group's episodes
        windows: dict[str, deque[float]] = {}  # per group
        losses: dict[int, dict[str, float]] = {}  # latest loss terms of each worker
        worker_updates = {r: 0 for r in range(cfg.num_workers)}
        worker_spans: dict[int, tuple[float, float]] = {}
        procs = [
            ctx.Process(target=run_worker, name=f"a3c-worker-{r}", daemon=True,
                        args=(r, self.env_factory, self.nets_factory, cfg, shared))
            for r in range(cfg.num_workers)
        ]
        start = time.monotonic()
        start_elapsed, start_frames = self.elapsed, self.frames
        last_log = last_ckpt = start
        finished: set[int] = set()
        interrupted = False
        error: str | None = None
        solved_at: tuple[int, float] | None = None
        try:
            for p in procs:
                p.start()
            while len(finished) < len(procs):
                try:
                    kind, rank, payload = shared.queue.get(timeout=0.1)
                except queue_mod.Empty:
                    kind = None
                if kind == "error":
                    error = f"worker {rank} raised:\n{payload}"
                    break
                if kind in ("stats", "done"):
                    for key, rets in payload["returns"].items():
                        window.extend(rets)
                        windows.setdefault(key, deque(maxlen=cfg.return_window)).extend(rets)
                        self.episodes += len(rets)
                    worker_updates[rank] += payload["updates"]
                    if payload["losses"]:
                        losses[rank] = payload["losses"]
                    first, last = payload["span"]
                    if first is not None:
                        worker_spans[rank] = (worker_spans.get(rank, (first,))[0], last)
                    if kind == "done":
                        finished.add(rank)
                dead = [p for r, p in enumerate(procs)
                        if r not in finished and p.exitcode is not None]
                if dead and error is None:
                    error = self._drain_error(shared) or (
                        f"worker {dead[0].name} died with exit code {dead[0].exitcode}"
                        + (f" (signal {-dead[0].exitcode})" if dead[0].exitcode < 0 else "")
                    )
                    break
                now = time.monotonic()
                self.frames = shared.frames.value
                self.updates = shared.updates.value
                self.elapsed = start_elapsed + now - start
                if (cfg.total_frames is not None and self.frames >= cfg.total_frames) or (
                    cfg.max_seconds is not None and now - start >= cfg.max_seconds
                ):
                    shared.stop.set()
                fps = (self.frames - start_frames) / max(now - start, 1e-9)
                recent = sum(window) / len(window) if window else math.nan
                if (solved_at is None and cfg.target_return is not None
                        and len(window) == window.maxlen and recent >= cfg.target_return):
                    solved_at = (self.frames, self.elapsed)
                    shared.stop.set()
                if bar is not None:
                    bar.n = self.frames
                    bar.set_postfix(fps=f"{fps:,.0f}", ret=f"{recent:.1f}", refresh=False)
                    bar.refresh()
                if logger is not None and now - last_log >= cfg.log_interval:
                    last_log = now
                    self._log(logger, fps, window, windows, losses)
                if (cfg.checkpoint_interval is not None and self.checkpoint_path is not None
                        and now - last_ckpt >= cfg.checkpoint_interval):
                    last_ckpt = now
                    self.save()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            shared.stop.set()
            self._shutdown(procs)
            if bar is not None:
                bar.close()
        self.frames = shared.frames.value
        self.updates = shared.updates.value
        self.elapsed = start_elapsed + time.monotonic() - start
        if error is not None:
            raise WorkerError(error)
        if logger is not None:
            fps = (self.frames - start_frames) / max(self.elapsed - start_elapsed, 1e-9)
            self._log(logger, fps, window, windows, losses)
        ckpt = self.save() if self.checkpoint_path is not None else None
        return TrainResult(self.frames, self.updates, self.episodes, self.elapsed,
                           list(window), {k: list(w) for k, w in windows.items()}, interrupted,
                           ckpt, worker_updates, worker_spans, solved_at)

    def _log(self, logger: Any, fps: float, window: deque[float],
             windows: dict[str, deque[float]], losses: dict[int, dict[str, float]]) -> None:
        step = self.frames
        logger.log_scalar("frames_per_second", fps, step=step)
        logger.log_scalar("updates", self.updates, step=step)
        if window:
            logger.log_scalar("episode_return", sum(window) / len(window), step=step)
        for key, w in windows.items():
            if key and w:
                logger.log_scalar(f"episode_return/{key}", sum(w) / len(w), step=step)
        for name in sorted({k for d in losses.values() for k in d}):
            vals = [d[name] for d in losses.values() if name in d]
            logger.log_scalar(name, sum(vals) / len(vals), step=step)

    @staticmethod
    def _drain_error(shared: Shared) -> str | None:
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            try:
                kind, rank, payload = shared.queue.get(timeout=0.05)
            except queue_mod.Empty:
                continue
            if kind == "error":
                return f"worker {rank} raised:\n{payload}"
        return None

    @staticmethod
    def _shutdown(procs: list[Any]) -> None:
        deadline = time.monotonic() + _JOIN_TIMEOUT
        for p in procs:
            if p.pid is not None:
                p.join(timeout=max(0.0, deadline - time.monotonic()))
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=2)
            if p.is_alive():
                p.kill()
                p.join()

    def _make_logger(self) -> Any:
        if self.logger_type is None or self.output_dir is None:
            return None
        from torchrl.record.loggers import get_logger

        return get_logger(self.logger_type, logger_name=str(self.output_dir / "logs"),
                          experiment_name="a3c")

    def _make_bar(self) -> Any:
        if not self.progress:
            return None
        from tqdm.auto import tqdm

        return tqdm(total=self.config.total_frames, unit="frame", dynamic_ncols=True,
                    initial=self.frames)


def default_threads() -> None:
    """Keep the parent light: it only watches, the workers compute."""
    torch.set_num_threads(1)
