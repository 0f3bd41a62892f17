"""One A3C actor-learner process (Algorithm 4, lines 6-26; Algorithm 5 per typology).

A worker owns its environment (a batched TorchRL env: every lane is an environment instance),
local copies of the nets, a TorchRL ``Collector`` running the local policy, and one
:class:`~microtraffic.objectives.A3CLoss` per agent group. Per segment it copies global ->
local, collects ``n_steps`` steps on every lane, backpropagates locally, hands the gradients to
the global parameters and steps the shared optimiser.
"""

from __future__ import annotations

import signal
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.episodes import EpisodeReturns
from microtraffic.a3c.sync import ActorCritic, WeightCopier, push_gradients
from microtraffic.objectives import A3CLoss

EnvFactory = Callable[[], EnvBase]
NetsFactory = Callable[[EnvBase], Any]

SINGLE = ""  # learner key of a single-agent env (no group)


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


def make_loss(config: A3CConfig, actor: TensorDictModule, critic: TensorDictModule,
              group: str) -> A3CLoss:
    return A3CLoss(
        actor,
        critic,
        entropy_coeff=config.entropy_coeff,
        critic_coeff=config.critic_coeff,
        loss_critic_type=config.loss_critic_type,
        gamma=config.gamma,
        group=group or None,
    )


@dataclass
class Shared:
    """What the parent shares with every worker (all of it picklable under ``spawn``)."""

    global_nets: dict[str, ActorCritic]
    optimizers: dict[str, torch.optim.Optimizer]
    frames: Any  # mp.Value("q")
    updates: Any  # mp.Value("q")
    stop: Any  # mp.Event
    queue: Any  # mp.Queue
    lock: Any  # mp.Lock, or None for lock-free (Hogwild!) steps


@dataclass
class _Learner:
    local: ActorCritic
    global_: ActorCritic
    optimizer: torch.optim.Optimizer
    loss: A3CLoss
    copy: WeightCopier

    def __post_init__(self) -> None:
        self.params = list(self.local.parameters())


class _Stats:
    """Per-worker tallies, sent to the parent every ``interval`` seconds."""

    def __init__(self, interval: float) -> None:
        self.interval = interval
        self.last = time.monotonic()
        self.returns: dict[str, list[float]] = {}
        self.updates = 0
        self.losses: dict[str, float] = {}
        self.first_update: float | None = None  # monotonic clock: comparable across processes
        self.last_update: float | None = None

    def due(self) -> bool:
        return time.monotonic() - self.last >= self.interval

    def flush(self) -> dict[str, Any]:
        msg = {"returns": self.returns, "updates": self.updates, "losses": dict(self.losses),
               "span": (self.first_update, self.last_update)}
        self.returns, self.updates, self.last = {}, 0, time.monotonic()
        return msg


def run_worker(rank: int, env_factory: EnvFactory, nets_factory: NetsFactory,
               config: A3CConfig, shared: Shared) -> None:
    """Process entry point: run segments until the budget is spent or the parent says stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and tells us
    torch.set_num_threads(1)  # one core per worker, or they fight for the cores
    try:
        _loop(rank, env_factory, nets_factory, config, shared)
    except BaseException:
        shared.queue.put(("error", rank, traceback.format_exc()))
        raise SystemExit(1) from None


def _loop(rank: int, env_factory: EnvFactory, nets_factory: NetsFactory,
          config: A3CConfig, shared: Shared) -> None:
    torch.manual_seed(config.seed + 7919 * (rank + 1))
    env = env_factory()
    env.set_seed(config.seed + 1000 * (rank + 1))
    learners: dict[str, _Learner] = {}
    for key, (actor, critic) in as_learner_nets(nets_factory(env)).items():
        local = ActorCritic(actor, critic)
        global_ = shared.global_nets[key]
        loss = make_loss(config, actor, critic, key)
        learners[key] = _Learner(local, global_, shared.optimizers[key], loss,
                                 WeightCopier(global_, local))
    for learner in learners.values():
        learner.copy()  # lines 7-8: start from the global weights
    trackers = {key: EpisodeReturns(lr.loss.tensor_keys.reward) for key, lr in learners.items()}
    actors = [lr.local.actor for lr in learners.values()]
    policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
    lanes = max(1, env.batch_size.numel())
    collector = Collector(env, policy, frames_per_batch=config.n_steps * lanes, total_frames=-1,
                          trust_policy=True,
                          auto_register_policy_transforms=False)
    stats = _Stats(config.log_interval / 2)
    ended = torch.zeros(env.batch_size, dtype=torch.bool)  # lanes done since the last push
    try:
        for batch in collector:
            for key, learner in learners.items():
                out = learner.loss(batch)
                A3CLoss.total(out).backward()  # lines 19-23: accumulate over the segment
                prefix = f"{key}/" if key else ""
                stats.losses.update({prefix + k: v.item() for k, v in out.items()})
            for key, tracker in trackers.items():
                stats.returns.setdefault(key, []).extend(tracker.update(batch))
            with shared.frames.get_lock():
                shared.frames.value += batch.numel()
                frames = shared.frames.value
            push = config.update == "n_steps"
            if not push:
                for tracker in trackers.values():  # a lane ends when any of its agents does
                    ended |= tracker.done(batch).flatten(len(env.batch_size)).any(-1)
                push = bool(ended.all())
            if push:
                for learner in learners.values():
                    _push(learner, config, shared.lock)
                ended.zero_()
                stats.updates += 1
                stats.last_update = time.monotonic()
                if stats.first_update is None:
                    stats.first_update = stats.last_update
                with shared.updates.get_lock():
                    shared.updates.value += 1
            if stats.due():
                shared.queue.put(("stats", rank, stats.flush()))
            if shared.stop.is_set() or (
                config.total_frames is not None and frames >= config.total_frames
            ):
                break
    finally:
        shared.queue.put(("done", rank, stats.flush()))
        collector.shutdown()


def _push(learner: _Learner, config: A3CConfig, lock: Any) -> None:
    """Lines 24-25: update the global nets with the local gradients, then re-copy them."""
    if config.max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(learner.params, config.max_grad_norm)
    push_gradients(learner.local, learner.global_)
    if lock is None:
        learner.optimizer.step()
    else:
        with lock:
            learner.optimizer.step()
    learner.local.zero_grad(set_to_none=True)
    learner.copy()  # lines 7-8 of the next segment
