"""One A3C actor-learner process (Algorithm 4, lines 5-26; Algorithm 5 per typology).

A worker owns its environment (a batched TorchRL env: every lane is an environment instance),
local copies of the nets, a TorchRL ``Collector`` running the local policy, and one
:class:`~microtraffic.objectives.A3CLoss` per agent group. :func:`_loop` is the algorithm's
skeleton; counting, messages and stopping live in the helpers below it.
"""

from __future__ import annotations

import os
import random
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.objectives import ValueEstimators

from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.episodes import EpisodeReturns, LaneEpisodeEnds
from microtraffic.a3c.links import GlobalLink, SharedMemoryLink
from microtraffic.a3c.messages import Failed, Finished, ProgressTally, Shared
from microtraffic.a3c.sync import ActorCritic, as_learner_nets
from microtraffic.objectives import A3CLoss

EnvFactory = Callable[[], EnvBase]
NetsFactory = Callable[[EnvBase], Any]

class NonFiniteUpdates(RuntimeError):
    """A group's updates were non-finite ``max_bad_updates`` times in a row."""


def make_loss(config: A3CConfig, actor: TensorDictModule, critic: TensorDictModule,
              group: str) -> A3CLoss:
    loss = A3CLoss(actor, critic, entropy_coeff=config.entropy_coeff,
                   critic_coeff=config.critic_coeff, loss_critic_type=config.loss_critic_type,
                   reduction=config.reduction, group=group or None,
                   normalize_advantage=config.normalize_advantage)
    # n-step returns: with TD(1) the loss evaluates the critic on the segment's states and on
    # the next states it bootstraps from alone (A3CLoss._td1_returns); GAE on every next state
    if config.gae_lambda is None:
        loss.make_value_estimator(ValueEstimators.TD1, gamma=config.gamma)
    else:
        loss.make_value_estimator(ValueEstimators.GAE, gamma=config.gamma,
                                  lmbda=config.gae_lambda)
    return loss


@dataclass
class _Learner:
    """One group's local nets and loss, and its non-finite bookkeeping."""

    name: str
    local: ActorCritic
    loss: A3CLoss
    bad_terms: set[str] = field(default_factory=set)  # non-finite loss terms since the push
    bad_in_a_row: int = 0

    def __post_init__(self) -> None:
        self.params = list(self.local.parameters())

    def accumulate(self, segment: TensorDictBase) -> dict[str, float]:
        """Lines 18-23: n-step returns, both losses, and their gradients added to ``.grad``."""
        out = self.loss(segment)
        A3CLoss.total(out).backward()
        values = {k: float(v.detach()) for k, v in out.items()}
        self.bad_terms |= {k for k, v in values.items()
                           if k.startswith("loss_") and not np.isfinite(v)}
        return values

    def ready_to_push(self, max_grad_norm: float | None) -> str | None:
        """Clip the accumulated gradient; ``None`` if it may be pushed, else what is wrong."""
        grads = [p.grad for p in self.params if p.grad is not None]
        if max_grad_norm is not None:
            norm = torch.nn.utils.clip_grad_norm_(self.params, max_grad_norm)
        else:
            norm = torch.nn.utils.get_total_norm(grads) if grads else torch.zeros(())
        if self.bad_terms:
            return "loss term " + ", ".join(sorted(self.bad_terms))
        if not bool(torch.isfinite(norm)):
            return "gradient"
        return None

    def reset_segment(self) -> None:
        """Drop the local gradients (line 9); the caller re-copies the global weights."""
        self.local.zero_grad(set_to_none=True)
        self.bad_terms.clear()


def run_worker(rank: int, env_factory: EnvFactory, nets_factory: NetsFactory,
               config: A3CConfig, shared: Shared) -> None:
    """The local backend's process entry point: run segments until the budget is spent or the
    parent says stop. Exactly one final message reaches the parent: :class:`Finished` or
    :class:`Failed`."""
    stop_here = _install_worker_signals(shared.parent_pid)
    run_segments(rank, env_factory, nets_factory, config, SharedMemoryLink(shared), stop_here)


def run_segments(rank: int, env_factory: EnvFactory, nets_factory: NetsFactory,
                 config: A3CConfig, link: GlobalLink,
                 stop_here: Callable[[], bool] = lambda: False) -> None:
    """The worker on any backend: :func:`_loop` with its final message sent through ``link``."""
    torch.set_num_threads(1)  # one core per worker, or they fight for the cores
    tally = ProgressTally(rank, config.log_interval / 2)
    try:
        _loop(rank, env_factory, nets_factory, config, link, tally, stop_here)
    except BaseException:
        link.send(Failed(tally.flush(), traceback.format_exc()))
        raise SystemExit(1) from None
    link.send(Finished(tally.flush()))


def _loop(rank: int, env_factory: EnvFactory, nets_factory: NetsFactory, config: A3CConfig,
          link: GlobalLink, tally: ProgressTally, stop_here: Callable[[], bool]) -> None:
    seed_everything(config.seed + 7919 * (rank + 1))
    env = env_factory()
    env.set_seed(config.seed + 1000 * (rank + 1))
    learners = _learners(env, nets_factory, config)
    returns = {key: EpisodeReturns(lr.loss.tensor_keys.reward) for key, lr in learners.items()}
    lane_ends = LaneEpisodeEnds(env.batch_size, list(returns.values()))
    actors = [lr.local.actor for lr in learners.values()]
    policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
    lanes = max(1, env.batch_size.numel())
    # the segment is consumed (loss, backward) before the next one is collected, so the
    # collector may refill one preallocated tensordict in place; A3C needs no trajectory ids.
    # Both devices named: unnamed, the collector casts every step's whole tensordict (a copy
    # of every entry) even when they are the same, and given the nets' own device it runs the
    # local policy itself, never a copy moved elsewhere (which the pulls would not update).
    nets_device = learners[next(iter(learners))].params[0].device
    collector = Collector(env, policy, frames_per_batch=config.n_steps * lanes, total_frames=-1,
                          policy_device=nets_device, storing_device=nets_device,
                          env_device=env.device, trust_policy=True,
                          auto_register_policy_transforms=False, use_buffers=True,
                          return_same_td=True, track_traj_ids=False)
    try:
        link.attach(learners)
        for learner in learners.values():
            link.pull(learner)  # lines 7-8: start from the global weights
        started = time.monotonic()  # the clock of a time budget's schedules
        frames = link.count_frames(0)  # a resumed run's total: where its schedules stand
        tell_progress = _progress_hook(env)
        if tell_progress is not None:
            tell_progress(config.budget_spent(frames, 0.0))
        for segment in collector:  # lines 13-17: n steps on every lane, with the local policy
            if config.entropy_coeff_end is not None:
                _set_entropy_coeff(learners, config.entropy_coeff_at(
                    frames, time.monotonic() - started))
            for key, learner in learners.items():
                losses = learner.accumulate(segment)  # lines 18-23
                tally.add_losses({f"{key}/{k}" if key else k: v for k, v in losses.items()})
            for key, tracker in returns.items():
                tally.add_returns(key, tracker.update(segment))
            frames = link.count_frames(segment.numel())
            if tell_progress is not None:  # before the next segment is collected
                tell_progress(config.budget_spent(frames, time.monotonic() - started))
            # lines 24-25 (every segment; Delayed A3C: once every lane has ended an episode)
            if config.update == "n_steps" or lane_ends.all_ended(segment):
                lr = config.lr_at(frames, time.monotonic() - started)
                _push(learners, config, link, tally, lr)
            if tally.due():
                link.send(tally.flush())
            if (link.stopping() or stop_here()
                    or (config.total_frames is not None and frames >= config.total_frames)):
                break
    finally:
        collector.shutdown()


def _learners(env: EnvBase, nets_factory: NetsFactory, config: A3CConfig) -> dict[str, _Learner]:
    return {key: _Learner(key, ActorCritic(actor, critic), make_loss(config, actor, critic, key))
            for key, (actor, critic) in as_learner_nets(nets_factory(env)).items()}


def _progress_hook(env: EnvBase) -> Callable[[float], None] | None:
    """The env's ``set_training_progress(spent)``, if it has one: a curriculum's hook (e.g.
    ``TrafficEnv``'s ``demand_curriculum``), told the share of the budget spent before every
    segment. TorchRL has no curriculum protocol; a ``TransformedEnv`` finds its base env's."""
    hook = getattr(env, "set_training_progress", None)
    return hook if callable(hook) else None


def _set_entropy_coeff(learners: dict[str, _Learner], coeff: float) -> None:
    """The annealed entropy weight of this segment's losses (TorchRL's losses update a
    schedulable coefficient's buffer in place on assignment)."""
    for learner in learners.values():
        learner.loss.entropy_coeff = coeff


def _push(learners: dict[str, _Learner], config: A3CConfig, link: GlobalLink,
          tally: ProgressTally, lr: float) -> None:
    """Lines 24-25: each group's local gradient into its global nets, one optimiser step each,
    then lines 7-8 of the next segment. A non-finite gradient is never pushed."""
    ready = []
    for learner in learners.values():
        problem = learner.ready_to_push(config.max_grad_norm)
        if problem is None:
            learner.bad_in_a_row = 0
            ready.append(learner)
            continue
        learner.bad_in_a_row += 1
        tally.add_bad_update(learner.name)
        if learner.bad_in_a_row >= config.max_bad_updates:
            group = f"group {learner.name!r}" if learner.name else "the policy"
            raise NonFiniteUpdates(
                f"{group}: {learner.bad_in_a_row} updates in a row had a non-finite {problem} "
                f"(max_bad_updates={config.max_bad_updates}); none of them was applied, the "
                "global weights are unchanged. Check the env's rewards and observations."
            )
    if ready:
        link.push(ready, lr)
        tally.add_update()
    for learner in learners.values():
        learner.reset_segment()
        link.pull(learner)


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and ``random`` in this process (envs may draw from any of them)."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _install_worker_signals(parent_pid: int) -> Callable[[], bool]:
    """Ctrl-C goes to the parent, which tells the workers; SIGTERM/SIGHUP to a worker end its
    loop cleanly; a worker whose parent dies is killed with it (Linux: ``PR_SET_PDEATHSIG``, set
    by :mod:`microtraffic._lifeline` at start-up) or stops at the end of its segment (the
    parent pid changes). Returns "should I stop?"."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    asked: list[int] = []

    def ask_stop(signum: int, frame: Any) -> None:
        asked.append(signum)

    signal.signal(signal.SIGTERM, ask_stop)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, ask_stop)
    # microtraffic._lifeline bound the process to its parent when it started (Linux)
    return lambda: bool(asked) or os.getppid() != parent_pid
