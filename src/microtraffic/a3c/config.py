"""The options of an A3C run, validated before any process starts."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from microtraffic.objectives.a3c_loss import CRITIC_COEFF, ENTROPY_COEFF, check_loss_options
from microtraffic.optim import OPTIMIZERS

UPDATE_MODES = ("n_steps", "episode")
LR_SCHEDULES = ("constant", "linear")
BACKENDS = ("local", "ray")
# A3CConfig.paper(): Algorithm 4 to the letter, plus the A3C paper's shared RMSprop
PAPER_PRESET: dict[str, Any] = dict(reduction="sum", critic_coeff=1.0, entropy_coeff=0.0,
                                    max_grad_norm=None, optimizer="rmsprop", lr=7e-4)


@dataclass
class A3CConfig:
    """Hyper-parameters and budget of an A3C run.

    ``update="n_steps"`` is Algorithm 4: push every ``n_steps`` steps. ``update="episode"`` is
    the authors' Delayed A3C: a worker accumulates its gradients segment after segment and pushes
    them once every lane of its env has ended an episode (for a single lane: once per episode).
    The budget is ``total_frames`` and/or ``max_seconds``; at least one must be set.
    ``lr_schedule="linear"`` anneals the learning rate from ``lr`` to 0 over the budget, as the
    A3C paper does (:meth:`lr_at`); ``"constant"`` keeps ``lr``.
    ``average_last`` averages the global weights over that last share of the budget
    (:mod:`~microtraffic.a3c.averaging`): the run ends with their mean instead of its last
    push, a steadier policy; ``None`` (the default) keeps the last weights.
    ``entropy_coeff_end`` anneals the entropy bonus's weight linearly from ``entropy_coeff``
    to it over the same budget (:meth:`entropy_coeff_at`): explore widely early, sharpen the
    policy late; ``None`` (the default) keeps ``entropy_coeff``.
    ``gae_lambda`` replaces Algorithm 4's n-step returns by GAE(lambda) advantages within each
    segment (TorchRL's ``GAE`` estimator, still bootstrapped from ``V`` at the segment's end;
    lambda 1 gives Algorithm 4's advantages again); ``None`` (the default) is Algorithm 4.
    ``normalize_advantage`` standardises each segment's advantages over its valid entries
    (``A3CLoss``); off in Algorithm 4.
    ``target_return`` stops the run early once the mean return of the last ``return_window``
    training episodes reaches it ("solved").

    An update whose loss or gradient is not finite is never applied (it is counted and
    logged); ``max_bad_updates`` such updates of one group in a row stop the run with an error.
    ``seed`` fixes the global nets' initial weights and every worker's RNGs and env seeds:
    with one worker, two runs with the same seed and frame budget end bit-identical; with
    several, the order in which their updates interleave is the only difference.

    ``backend="local"`` runs the workers as processes on this machine with the global state in
    shared memory; ``"ray"`` runs them as Ray actors with the global nets on a parameter-server
    actor (``ray_address``: ``None`` starts a local Ray instance, ``"auto"`` or
    ``"HOST:PORT"`` joins a running cluster; docs/distributed.md).
    """

    num_workers: int = 2
    n_steps: int = 5
    gamma: float = 0.99
    gae_lambda: float | None = None
    normalize_advantage: bool = False
    lr: float = 1e-3
    lr_schedule: Literal["constant", "linear"] = "constant"
    optimizer: str = "adam"
    optimizer_kwargs: dict[str, Any] = field(default_factory=dict)
    max_grad_norm: float | None = 0.5
    entropy_coeff: float = ENTROPY_COEFF
    entropy_coeff_end: float | None = None
    average_last: float | None = None
    critic_coeff: float = CRITIC_COEFF
    loss_critic_type: str = "l2"
    reduction: str = "mean"
    update: Literal["n_steps", "episode"] = "n_steps"
    total_frames: int | None = None
    max_seconds: float | None = None
    seed: int = 0
    lock_updates: bool = True
    log_interval: float = 2.0
    checkpoint_interval: float | None = 60.0
    return_window: int = 20
    target_return: float | None = None
    max_bad_updates: int = 10
    backend: Literal["local", "ray"] = "local"
    ray_address: str | None = None

    def validate(self) -> A3CConfig:
        """Raise ``ValueError`` naming the first bad option; return ``self``."""
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(isinstance(self.num_workers, int) and self.num_workers > 0,
             f"num_workers={self.num_workers!r}; expected a positive integer")
        need(isinstance(self.n_steps, int) and self.n_steps > 0,
             f"n_steps={self.n_steps!r}; expected a positive integer")
        need(0.0 <= self.gamma <= 1.0, f"gamma={self.gamma!r}; expected a value in [0, 1]")
        need(self.gae_lambda is None or (not isinstance(self.gae_lambda, bool)
                                         and 0.0 <= self.gae_lambda <= 1.0),
             f"gae_lambda={self.gae_lambda!r}; expected a value in [0, 1] or None (n-step "
             "returns)")
        need(isinstance(self.normalize_advantage, bool),
             f"normalize_advantage={self.normalize_advantage!r}; expected true or false")
        need(self.lr > 0, f"lr={self.lr!r}; expected a positive learning rate")
        need(self.lr_schedule in LR_SCHEDULES,
             f"lr_schedule={self.lr_schedule!r}; expected one of {list(LR_SCHEDULES)}")
        need(self.optimizer in OPTIMIZERS,
             f"unknown optimiser {self.optimizer!r}; expected one of {sorted(OPTIMIZERS)}")
        need(self.max_grad_norm is None or self.max_grad_norm > 0,
             f"max_grad_norm={self.max_grad_norm!r}; expected a positive number or None")
        check_loss_options(entropy_coeff=self.entropy_coeff, critic_coeff=self.critic_coeff,
                           loss_critic_type=self.loss_critic_type, reduction=self.reduction)
        need(self.entropy_coeff_end is None or (not isinstance(self.entropy_coeff_end, bool)
                                                and self.entropy_coeff_end >= 0),
             f"entropy_coeff_end={self.entropy_coeff_end!r}; expected a weight >= 0 or None "
             "(constant)")
        need(self.entropy_coeff_end is None or self.entropy_coeff > 0,
             f"entropy_coeff_end={self.entropy_coeff_end!r} anneals the entropy bonus, but "
             f"entropy_coeff={self.entropy_coeff!r} turns it off; expected entropy_coeff > 0")
        need(self.average_last is None or (not isinstance(self.average_last, bool)
                                           and isinstance(self.average_last, (int, float))
                                           and 0.0 < self.average_last <= 1.0),
             f"average_last={self.average_last!r}; expected a share of the budget in (0, 1] "
             "or None (the last weights)")
        need(self.update in UPDATE_MODES,
             f"update={self.update!r}; expected one of {list(UPDATE_MODES)}")
        need(self.total_frames is not None or self.max_seconds is not None,
             "no budget: set total_frames and/or max_seconds")
        need(self.total_frames is None or self.total_frames > 0,
             f"total_frames={self.total_frames!r}; expected a positive integer or None")
        need(self.max_seconds is None or self.max_seconds > 0,
             f"max_seconds={self.max_seconds!r}; expected a positive number or None")
        need(self.return_window > 0, f"return_window={self.return_window!r}; expected > 0")
        need(self.checkpoint_interval is None or self.checkpoint_interval > 0,
             f"checkpoint_interval={self.checkpoint_interval!r}; expected seconds > 0 or None")
        need(self.log_interval > 0, f"log_interval={self.log_interval!r}; expected seconds > 0")
        need(isinstance(self.max_bad_updates, int) and self.max_bad_updates > 0,
             f"max_bad_updates={self.max_bad_updates!r}; expected a positive integer")
        need(isinstance(self.seed, int), f"seed={self.seed!r}; expected an integer")
        need(self.backend in BACKENDS,
             f"backend={self.backend!r}; expected one of {list(BACKENDS)}")
        need(self.ray_address is None or self.backend == "ray",
             f"ray_address={self.ray_address!r} needs backend='ray'")
        return self

    def budget_spent(self, frames: int, seconds: float) -> float:
        """The share of the budget spent once the run has counted ``frames`` (its total, a
        resumed run's included) and run for ``seconds``: whichever of the frame and time
        budgets is the nearer to its end, at most 1."""
        spent = 0.0
        if self.total_frames is not None:
            spent = max(spent, frames / self.total_frames)
        if self.max_seconds is not None:
            spent = max(spent, seconds / self.max_seconds)
        return min(1.0, spent)

    def lr_at(self, frames: int, seconds: float) -> float:
        """The learning rate at that point of the budget (:meth:`budget_spent`): ``lr``, or
        with ``lr_schedule="linear"`` ``lr`` times the share of the budget left."""
        if self.lr_schedule == "constant":
            return self.lr
        return self.lr * (1.0 - self.budget_spent(frames, seconds))

    def entropy_coeff_at(self, frames: int, seconds: float) -> float:
        """The entropy bonus's weight at that point of the budget: ``entropy_coeff``, or
        with ``entropy_coeff_end`` the straight line between the two."""
        if self.entropy_coeff_end is None:
            return self.entropy_coeff
        spent = self.budget_spent(frames, seconds)
        return self.entropy_coeff + (self.entropy_coeff_end - self.entropy_coeff) * spent

    @classmethod
    def paper(cls, **overrides: Any) -> A3CConfig:
        """Algorithm 4 to the letter: the losses of a segment summed (its gradient
        accumulation, lines 21-22), both weighted 1, no entropy bonus, no gradient clipping,
        and the A3C paper's shared RMSprop (decay 0.99). ``overrides`` set anything else
        (budget, workers, n_steps, lr, ...)."""
        return cls(**(PAPER_PRESET | overrides))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form, safe for ``torch.load(weights_only=True)``."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> A3CConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown A3C option(s) {unknown}; expected some of {sorted(names)}")
        return cls(**data)
