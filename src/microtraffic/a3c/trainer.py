"""The A3C orchestrator: global nets, shared optimisers, worker processes, budget, logs.

The parent process builds the global nets once (seeded, from the same factories the workers
use), moves them and the optimiser statistics to shared memory, spawns ``num_workers``
processes of :func:`~microtraffic.a3c.worker.run_worker`, and then only watches: it stops the
run when the budget is spent or a stop signal arrives, logs through a TorchRL logger, shows
progress, writes checkpoints, and turns a worker failure into a :class:`WorkerError` carrying
the worker's traceback (after saving the global nets, which are never poisoned: non-finite
updates are not applied).
"""

from __future__ import annotations

import contextlib
import copy
import math
import pickle
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase

from microtraffic.a3c.averaging import WeightAverage
from microtraffic.a3c.checkpoint import load_checkpoint, load_nets, save_checkpoint
from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.local import JOIN_TIMEOUT, LocalBackend
from microtraffic.a3c.messages import Failed, Finished, Message, Progress
from microtraffic.a3c.progress import make_progress
from microtraffic.a3c.sync import SINGLE, ActorCritic, as_learner_nets
from microtraffic.optim import make_shared_optimizer

__all__ = ["A3C", "TrainResult", "WorkerError", "LOGGERS", "STOP_SIGNALS"]

LOGGERS = ("csv", "tensorboard", "wandb")
_LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}
STOP_SIGNALS = tuple(getattr(signal, s) for s in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, s))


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
    stop_signal: int | None = None  # the signal that stopped the run (SIGINT, SIGTERM, ...)
    checkpoint: Path | None = None
    worker_updates: dict[int, int] = field(default_factory=dict)
    worker_spans: dict[int, tuple[float, float]] = field(default_factory=dict)
    bad_updates: dict[str, int] = field(default_factory=dict)  # skipped non-finite, per group
    solved_at: tuple[int, float] | None = None  # (frames, seconds) when target_return was met
    averaged_samples: int = 0  # weights in the final mean (average_last); 0: the last push's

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


def _check_logger(logger: str | None) -> None:
    if logger is None:
        return
    if logger not in LOGGERS:
        raise ValueError(f"unknown logger {logger!r}; expected one of {list(LOGGERS)} or None")
    package = _LOGGER_PACKAGES.get(logger)
    if package is not None:
        import importlib.util

        if importlib.util.find_spec(package) is None:
            raise ValueError(f"logger {logger!r} needs the {package!r} package: "
                             f"pip install 'microtraffic[{logger}]'")


class _StopSignals:
    """SIGINT, SIGTERM and SIGHUP ask the run to stop (workers finish their segment, then a
    checkpoint) instead of killing it; a second signal changes nothing, so it cannot lose the
    checkpoint. Installed only from the main thread (Python's rule for signal handlers)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.received is None:
            self.received = signum
            sys.stderr.write(f"\n{name}: stopping after the current segment, then saving\n")
        else:
            sys.stderr.write(f"\n{name}: already stopping; the checkpoint is being written\n")

    def __enter__(self) -> _StopSignals:
        self.install()
        return self

    def install(self) -> None:
        """(Re)install the handlers: a library started in between may have replaced them
        (``ray.init`` installs its own SIGTERM handler, which aborts the process)."""
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                old = signal.signal(sig, self._handle)
                self._old.setdefault(sig, old)

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


@dataclass
class _Watch:
    """What the parent learns from the workers' messages during one run."""

    return_window: int
    window: deque[float] = field(init=False)  # every group's latest episodes
    windows: dict[str, deque[float]] = field(default_factory=dict)  # per group
    losses: dict[int, dict[str, float]] = field(default_factory=dict)  # latest, per worker
    worker_updates: dict[int, int] = field(default_factory=dict)
    worker_spans: dict[int, tuple[float, float]] = field(default_factory=dict)
    bad_updates: dict[str, int] = field(default_factory=dict)
    episodes: int = 0
    finished: set[int] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.window = deque(maxlen=self.return_window)

    def receive(self, msg: Message | None) -> None:
        if msg is None:
            return
        progress = msg if isinstance(msg, Progress) else msg.progress
        rank = progress.rank
        for group, rets in progress.returns.items():
            self.window.extend(rets)
            self.windows.setdefault(group, deque(maxlen=self.return_window)).extend(rets)
            self.episodes += len(rets)
        self.worker_updates[rank] = self.worker_updates.get(rank, 0) + progress.updates
        for group, n in progress.bad_updates.items():
            self.bad_updates[group] = self.bad_updates.get(group, 0) + n
        if progress.losses:
            self.losses[rank] = progress.losses
        if progress.first_update is not None and progress.last_update is not None:
            self.worker_spans[rank] = (progress.first_update, progress.last_update)
        if isinstance(msg, Finished):
            self.finished.add(rank)
        elif isinstance(msg, Failed):
            self.finished.add(rank)
            self.errors.append(f"worker {rank} raised:\n{msg.traceback}")

    def recent(self) -> float:
        return sum(self.window) / len(self.window) if self.window else math.nan


class A3C:
    """Asynchronous advantage actor-critic over any TorchRL env.

    Args:
        env_factory: picklable callable returning a (possibly batched) TorchRL ``EnvBase``.
        nets_factory: picklable callable ``env -> (actor, critic)``, or ``env -> {group:
            (actor, critic)}`` for a multi-agent env (one global net per group).
        config: hyper-parameters and budget; ``config.seed`` also fixes the initial weights.
        output_dir: where logs and checkpoints go (``None``: no files).
        meta: plain data stored in checkpoints (e.g. how to rebuild env and nets).
        logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"`` or ``None``.
        progress: show progress (a bar on a terminal, plain periodic lines otherwise).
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
        _check_logger(logger)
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
        # the initial weights come from the seed, not from whatever the caller's RNG holds,
        # and the caller's RNG is left as it was
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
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
        self._backend: Any = None  # the running backend, while training
        self.averaged_samples = 0  # weights in the last run's mean (average_last)

    # -- nets --------------------------------------------------------------------------
    @property
    def actor(self) -> Any:
        """The global actor of a single-agent run (for a multi-agent one, see :attr:`actors`)."""
        if set(self.global_nets) != {SINGLE}:
            raise AttributeError(f"this run has one actor per group {sorted(self.global_nets)}: "
                                 "use .actors[group]")
        return self.global_nets[SINGLE].actor

    @property
    def actors(self) -> dict[str, Any]:
        """The global actors by group (a single-agent run's under ``""``)."""
        return {k: net.actor for k, net in self.global_nets.items()}

    # -- checkpoints -------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.output_dir is None else self.output_dir / "checkpoint.pt"

    def state_dict(self) -> dict[str, Any]:
        """A snapshot of nets, optimiser statistics and counters, taken at one instant.

        While training with ``lock_updates`` (the default) it is taken under the update lock,
        so the counters and the optimisers' step counts agree; lock-free (Hogwild!) runs can
        differ by the updates in flight. On the Ray backend the parameter server's state is
        fetched first (the server applies one push at a time).
        """
        backend = self._backend
        with backend.snapshot() if backend is not None else contextlib.nullcontext():
            if backend is not None:
                self.frames, self.updates = backend.counters()
            return copy.deepcopy({
                "nets": {k: net.state_dict() for k, net in self.global_nets.items()},
                "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
                "counters": {"frames": self.frames, "updates": self.updates,
                             "episodes": self.episodes, "elapsed": self.elapsed,
                             "averaged_samples": self.averaged_samples},
                "config": self.config.to_dict(),
                "meta": self.meta,
            })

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
            load_nets(net, data["nets"][k], f"{path}: nets of {k or 'the policy'!r}")
            try:
                self.optimizers[k].load_state_dict(data["optimizers"][k])
            except (KeyError, ValueError, RuntimeError) as err:
                raise ValueError(f"{path}: the optimiser state of {k or 'the policy'!r} does "
                                 f"not fit ({type(err).__name__}: {err})") from None
        c = data["counters"]
        self.frames, self.updates = int(c["frames"]), int(c["updates"])
        self.episodes, self.elapsed = int(c["episodes"]), float(c["elapsed"])
        self.averaged_samples = int(c.get("averaged_samples", 0))  # older files: not averaged
        self.meta = {**data.get("meta", {}), **self.meta}

    def _check_output_dir(self) -> None:
        """Fail before any worker starts, not after the budget is spent."""
        out = self.output_dir
        if out is None:
            return
        if out.exists() and not out.is_dir():
            raise ValueError(f"output folder {str(out)!r} exists and is not a folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
                pass
        except OSError as err:
            raise ValueError(f"output folder {str(out)!r} is not writable: "
                             f"{err.strerror or err}") from None

    # -- the run -----------------------------------------------------------------------
    def _make_backend(self) -> Any:
        if self.config.backend == "ray":
            from microtraffic.a3c.ray_backend import RayBackend

            return RayBackend(self)
        return LocalBackend(self)

    def train(self) -> TrainResult:
        """Run the workers until the budget is spent.

        SIGINT (Ctrl-C), SIGTERM and SIGHUP stop the run cleanly with a checkpoint; the result
        says which signal (``stop_signal``). A worker failure raises :class:`WorkerError`
        after the global nets are saved.
        """
        cfg = self.config
        self._check_output_dir()
        watch = _Watch(cfg.return_window)
        backend = self._make_backend()
        logger = self._make_logger()
        progress = make_progress(self.progress, cfg.total_frames, self.frames)
        start = time.monotonic()
        start_elapsed, start_frames = self.elapsed, self.frames
        solved_at: tuple[int, float] | None = None
        average = (None if cfg.average_last is None
                   else WeightAverage(self.global_nets, cfg.average_last))
        self.averaged_samples = 0  # the checkpoints written while it runs hold raw weights
        self._backend = backend
        with _StopSignals() as signals:
            try:
                backend.start()
                signals.install()
                solved_at = self._watch(backend, watch, signals, logger, progress,
                                        start, start_elapsed, start_frames, average)
            finally:
                backend.request_stop()
                backend.shutdown(watch.receive)
                progress.close()
                with backend.snapshot():
                    self.frames, self.updates = backend.counters()
                    if average is not None:
                        spent = cfg.budget_spent(self.frames, time.monotonic() - start)
                        if spent >= average.start:  # the last push belongs to the mean
                            average.sample(self.global_nets, spent)
                        self.averaged_samples = average.samples
                        average.apply(self.global_nets)
                self.episodes += watch.episodes
                self.elapsed = start_elapsed + time.monotonic() - start
                watch.errors += getattr(backend, "errors", [])
                self._backend = None
            ckpt, save_error = None, None
            if self.checkpoint_path is not None:
                try:
                    ckpt = self.save()
                except (OSError, ValueError) as err:
                    if not watch.errors:
                        raise
                    save_error = err
        if watch.errors:
            where = (f"\nthe global nets were saved to {ckpt}" if ckpt is not None else
                     f"\nthe checkpoint could not be written: {save_error}" if save_error else "")
            raise WorkerError("\n".join(watch.errors) + where)
        if logger is not None:
            fps = (self.frames - start_frames) / max(self.elapsed - start_elapsed, 1e-9)
            self._log(logger, fps, watch)
        return TrainResult(
            frames=self.frames, updates=self.updates, episodes=self.episodes,
            seconds=self.elapsed, returns=list(watch.window),
            group_returns={k: list(w) for k, w in watch.windows.items()},
            interrupted=signals.received is not None, stop_signal=signals.received,
            checkpoint=ckpt, worker_updates=watch.worker_updates,
            worker_spans=watch.worker_spans, bad_updates=watch.bad_updates,
            solved_at=solved_at, averaged_samples=self.averaged_samples,
        )

    def _watch(self, backend: Any, watch: _Watch, signals: _StopSignals, logger: Any,
               progress: Any, start: float, start_elapsed: float, start_frames: int,
               average: WeightAverage | None = None) -> tuple[int, float] | None:
        """Read messages until every worker has finished, and stop them when it is time
        (sampling the weights' mean on the way, with ``average_last``)."""
        cfg = self.config
        last_log = last_ckpt = start
        stopped_at: float | None = None
        solved_at: tuple[int, float] | None = None
        while len(watch.finished) < cfg.num_workers:
            watch.receive(backend.receive(0.1))
            if not watch.errors:
                watch.errors += backend.silent_deaths(watch.finished, watch.receive)
            if watch.errors:
                return solved_at
            now = time.monotonic()
            self.frames, self.updates = backend.counters()
            self.elapsed = start_elapsed + now - start
            recent = watch.recent()
            if (solved_at is None and cfg.target_return is not None
                    and len(watch.window) == watch.window.maxlen and recent >= cfg.target_return):
                solved_at = (self.frames, self.elapsed)
            budget_spent = (
                (cfg.total_frames is not None and self.frames >= cfg.total_frames)
                or (cfg.max_seconds is not None and now - start >= cfg.max_seconds))
            if stopped_at is None and (budget_spent or solved_at is not None
                                       or signals.received is not None):
                backend.request_stop()
                stopped_at = now
            if stopped_at is not None and now - stopped_at > JOIN_TIMEOUT:
                return solved_at  # a worker stuck in its env: the shutdown ends it
            if average is not None and stopped_at is None:
                spent = cfg.budget_spent(self.frames, now - start)
                if average.due(spent):
                    with backend.snapshot():
                        average.sample(self.global_nets, spent)
            fps = (self.frames - start_frames) / max(now - start, 1e-9)
            progress.update(self.frames, fps=fps, ret=recent,
                            bad=sum(watch.bad_updates.values()))
            if logger is not None and now - last_log >= cfg.log_interval:
                last_log = now
                self._log(logger, fps, watch)
            if (cfg.checkpoint_interval is not None and self.checkpoint_path is not None
                    and now - last_ckpt >= cfg.checkpoint_interval):
                last_ckpt = now
                self.save()
        return solved_at

    def _log(self, logger: Any, fps: float, watch: _Watch) -> None:
        step = self.frames
        logger.log_scalar("frames_per_second", fps, step=step)
        logger.log_scalar("updates", self.updates, step=step)
        logger.log_scalar("bad_updates", sum(watch.bad_updates.values()), step=step)
        if watch.window:
            logger.log_scalar("episode_return", watch.recent(), step=step)
        for key, w in watch.windows.items():
            if key and w:
                logger.log_scalar(f"episode_return/{key}", sum(w) / len(w), step=step)
        for name in sorted({k for d in watch.losses.values() for k in d}):
            vals = [d[name] for d in watch.losses.values() if name in d]
            logger.log_scalar(name, sum(vals) / len(vals), step=step)

    def _make_logger(self) -> Any:
        if self.logger_type is None or self.output_dir is None:
            return None
        from torchrl.record.loggers import get_logger

        return get_logger(self.logger_type, logger_name=str(self.output_dir / "logs"),
                          experiment_name="a3c")
