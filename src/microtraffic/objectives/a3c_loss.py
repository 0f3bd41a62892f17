"""The A3C loss of Algorithm 4 (thesis, ch. 2.6), as a TorchRL ``LossModule``.

Read it against Algorithm 4 of the reference:

* line 18   ``R = 0 if s_t is terminal else V(s_t)``     -> the TD(1) estimator bootstraps the last
  step of the segment from ``V(s_{t})`` and cuts the recursion at a termination; a truncation
  bootstraps from ``V(s_next)`` (``done`` but not ``terminated``). Those are the only next
  states whose value the recursion reads, so :meth:`A3CLoss._td1_returns` evaluates the critic
  on them alone (TorchRL's estimator evaluates it on every next state);
* line 20   ``R = r_i + gamma * R``, backwards over the segment  -> ``value_target`` (TorchRL's
  ``TD1Estimator.value_estimate``);
* line 21   ``dtheta_pi += grad log pi(a_i|s_i) (R - V(s_i))``    -> ``loss_objective`` (negated,
  since optimisers descend) with the advantage ``R - V(s_i)`` held constant;
* line 22   ``dtheta_v += grad (R - V(s_i))^2``  -> ``loss_critic`` (squared error,
  ``loss_critic_type="l2"``, times ``critic_coeff``), on the same ``V(s_i)`` whose detached
  copy is line 21's baseline: the critic runs once over the states (``A2CLoss`` runs it again
  for its loss);
* lines 24-25 (pushing into the global nets) live in :mod:`microtraffic.a3c`, not here.

With ``reduction="sum"``, ``critic_coeff=1`` and ``entropy_coeff=0`` (``A3CConfig.paper()``)
the two losses equal the sums of lines 21-22 exactly; ``reduction="mean"`` divides by the
number of valid entries.

What :class:`torchrl.objectives.A2CLoss` lacks and this class adds: TD(1) and a squared-error
critic as defaults, a per-agent validity mask (an empty vehicle slot contributes nothing, not
even to the denominator of the mean), team-level ``done``/``terminated`` flags broadcast to
the agent dimension of a group (VMAS and similar envs emit one flag per environment), a
trunk common to actor and critic run once per segment, and advantages standardised over a
segment's valid entries (``normalize_advantage``, as TorchRL's PPO losses offer and
``A2CLoss`` does not; its ``advantage_norm`` divides by a running scale of the returns
instead). ``A2CLoss`` calls the actor and the
critic as whole networks, so a shared trunk (the paper's raster network) would run four times
(values of the states and next states, the critic's loss, the actor's log-probabilities);
TorchRL's remedy is to give the loss only the heads, as done here when actor and critic begin
with the same module (``ActorValueOperator.get_policy_operator()`` / ``get_value_operator()``).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.modules.tensordict_module.probabilistic import SafeProbabilisticTensorDictSequential
from torchrl.objectives import A2CLoss
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import TD1Estimator

__all__ = ["A3CLoss", "split_common", "check_loss_options", "ENTROPY_COEFF", "CRITIC_COEFF",
           "REDUCTIONS", "CRITIC_LOSSES"]

# The defaults, defined once (A3CConfig and the CLI read them from here). Algorithm 4 weighs
# the two losses equally and has no entropy term: A3CConfig.paper() is that; these are the
# practical defaults of A3C implementations (the A3C paper's entropy weight, a halved critic).
ENTROPY_COEFF = 0.01
CRITIC_COEFF = 0.5
REDUCTIONS = ("mean", "sum")
CRITIC_LOSSES = ("l1", "l2", "smooth_l1")
# loss key -> entry name inside a group
_GROUP_KEYS = {
    "action": "action", "reward": "reward", "done": "done", "terminated": "terminated",
    "value": "state_value", "advantage": "advantage", "value_target": "value_target",
    "sample_log_prob": "action_log_prob",
}


def check_loss_options(*, entropy_coeff: float, critic_coeff: float, loss_critic_type: str,
                       reduction: str) -> None:
    """Raise ``ValueError`` naming the first bad loss option (the one place that checks them)."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction={reduction!r}; expected one of {list(REDUCTIONS)}")
    if loss_critic_type not in CRITIC_LOSSES:
        raise ValueError(
            f"loss_critic_type={loss_critic_type!r}; expected one of {list(CRITIC_LOSSES)}")
    if not entropy_coeff >= 0:
        raise ValueError(f"entropy_coeff={entropy_coeff!r}; expected >= 0")
    if not critic_coeff >= 0:
        raise ValueError(f"critic_coeff={critic_coeff!r}; expected >= 0")


# where _td1_entries leaves V(s_i) with its gradient for loss_critic (private to this module)
_GRADED_VALUE = "_a3c_graded_state_value"

_Parts = tuple[TensorDictModuleBase, TensorDictModuleBase, TensorDictModuleBase]


def split_common(actor: TensorDictModuleBase, critic: TensorDictModuleBase) -> _Parts | None:
    """``(common trunk, actor head, critic head)`` when actor and critic are sequences that
    begin with the same module, else ``None``. The heads hold the same modules (and so the same
    parameters) as the whole networks."""
    # the actor must stay a probabilistic sequence: the loss needs its distribution
    if not (isinstance(actor, SafeProbabilisticTensorDictSequential)
            and isinstance(critic, TensorDictSequential)):
        return None
    if len(actor.module) < 3 or len(critic.module) < 2 or actor.module[0] is not critic.module[0]:
        return None
    actor_head = SafeProbabilisticTensorDictSequential(*actor.module[1:])
    rest = list(critic.module[1:])
    critic_head = rest[0] if len(rest) == 1 else TensorDictSequential(*rest)
    return actor.module[0], actor_head, critic_head


class A3CLoss(A2CLoss):
    """Advantage actor-critic loss over one n-step segment, as Algorithm 4 accumulates it.

    Args:
        actor_network: a probabilistic actor (e.g. ``ProbabilisticActor``) writing a distribution
            over the action.
        critic_network: a state-value module writing ``state_value``.
        entropy_coeff: weight of the entropy bonus (the A3C paper uses 0.01). ``0`` disables it.
        critic_coeff: weight of the critic loss. Algorithm 4 weighs both losses equally: ``1``.
        loss_critic_type: ``"l2"`` (squared error, Algorithm 4 line 22), ``"l1"`` or
            ``"smooth_l1"``.
        reduction: ``"mean"`` over valid entries, or ``"sum"`` (Algorithm 4's accumulation).
        group: an agent group of a multi-agent env (e.g. ``"car"``): every key (action, reward,
            done, terminated, value, advantage, ...) is looked up under it, and ``mask_key``
            defaults to ``(group, "mask")``.
        mask_key: key of a boolean validity mask, e.g. ``("car", "mask")``; masked entries
            contribute nothing. ``None`` uses TorchRL's automatic masks only.
        share_common: when actor and critic begin with the same module (:func:`split_common`),
            run it once per segment with gradients and once on the next states without, and
            give ``A2CLoss`` only the heads. The losses and gradients are the same; ``False``
            (or an ``advantage_norm``) runs the whole networks, as ``A2CLoss`` does.
        normalize_advantage: standardise line 21's advantages over the segment's valid entries
            (mean 0, standard deviation 1; masked entries count in neither), so that the
            policy's step no longer scales with the reward's units. Off in Algorithm 4.
        **kwargs: forwarded to :class:`~torchrl.objectives.A2CLoss` (``separate_losses``,
            ``functional``, ``clip_value``, ``advantage_norm``, ...).

    As with TorchRL's losses, the discount belongs to the value estimator, built lazily (TD(1)
    with TorchRL's default discount unless told otherwise), so keys may be set after
    construction::

        loss = A3CLoss(actor, critic, mask_key=("car", "mask"))
        loss.set_keys(reward=("car", "reward"), done=("car", "done"),
                      terminated=("car", "terminated"), value=("car", "state_value"),
                      advantage=("car", "advantage"), value_target=("car", "value_target"),
                      action=("car", "action"), sample_log_prob=("car", "action_log_prob"))
        loss.make_value_estimator(ValueEstimators.TD1, gamma=0.98)

    ``A3CLoss(actor, critic, group="car")`` is shorthand for the first two statements.
    """

    default_value_estimator = ValueEstimators.TD1

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        *,
        entropy_coeff: float = ENTROPY_COEFF,
        critic_coeff: float = CRITIC_COEFF,
        loss_critic_type: str = "l2",
        reduction: str = "mean",
        group: str | None = None,
        mask_key: NestedKey | None = None,
        share_common: bool = True,
        normalize_advantage: bool = False,
        **kwargs: Any,
    ) -> None:
        check_loss_options(entropy_coeff=entropy_coeff, critic_coeff=critic_coeff,
                           loss_critic_type=loss_critic_type, reduction=reduction)
        kwargs.setdefault("functional", False)
        if normalize_advantage and kwargs.get("advantage_norm") is not None:
            raise ValueError("normalize_advantage=True and an advantage_norm both rescale the "
                             "advantage; expected one of them")
        # advantage_norm updates its statistics only where A2CLoss estimates the advantage
        # itself, so with it the whole networks run
        share_common = share_common and kwargs.get("advantage_norm") is None
        parts = split_common(actor_network, critic_network) if share_common else None
        common = None
        if parts is not None:
            common, actor_network, critic_network = parts
        super().__init__(
            actor_network,
            critic_network,
            entropy_bonus=entropy_coeff > 0,
            entropy_coeff=entropy_coeff,
            critic_coeff=critic_coeff,
            loss_critic_type=loss_critic_type,
            reduction=reduction,
            **kwargs,
        )
        if group is not None:
            self.set_keys(**{key: (group, entry) for key, entry in _GROUP_KEYS.items()})
            if mask_key is None:
                mask_key = (group, "mask")
        if mask_key is not None:
            self.loss_mask_key = mask_key
        self.common = common
        self.normalize_advantage = bool(normalize_advantage)

    def _broadcast_done(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Copy team-level done flags to a group's per-agent keys when only the former exist."""
        reward = tensordict.get(("next", self.tensor_keys.reward), None)
        for name in ("done", "terminated"):
            key = getattr(self.tensor_keys, name)
            if not isinstance(key, tuple) or len(key) < 2:
                continue  # not a group key: nothing to broadcast
            if ("next", *key) in tensordict.keys(True):
                continue
            team = tensordict.get(("next", key[-1]), None)
            if team is None or reward is None:
                continue
            while team.ndim < reward.ndim:
                team = team.unsqueeze(-2)
            tensordict.set(("next", *key), team.expand(reward.shape).clone())
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # type: ignore[override]
        """Compute ``loss_objective``, ``loss_critic``, ``loss_entropy`` and ``entropy``."""
        tensordict = self._broadcast_done(tensordict.copy())
        keys = self.tensor_keys
        given = keys.advantage in tensordict.keys(True)
        if not given and type(self.value_estimator) is TD1Estimator \
                and not self.value_estimator.shifted:
            return super().forward(self._standardised(self._td1_entries(tensordict)))
        if self.common is not None:
            self.common(tensordict)  # with gradients: both heads' losses reach it, one backward
            if not given:
                with torch.no_grad():  # the next states' features, for V(s') in the targets
                    self.common(tensordict.get("next"))
        if not given and (self.common is not None or self.normalize_advantage):
            # the advantage is a constant of the policy gradient (line 21): estimated on
            # detached features (TorchRL's estimators keep the gradient of their inputs), or it
            # would reach the trunk through them
            estimated = self.value_estimator(tensordict.detach())
            for key in (keys.advantage, keys.value_target, keys.value):
                tensordict.set(key, estimated.get(key))
        return super().forward(self._standardised(tensordict))

    def _standardised(self, tensordict: TensorDictBase) -> TensorDictBase:
        """With ``normalize_advantage``, the advantages standardised over the valid entries
        (the loss's masks, as its reduction reads them); the input itself otherwise."""
        if not self.normalize_advantage:
            return tensordict
        key = self.tensor_keys.advantage
        advantage = tensordict.get(key)
        valid = torch.ones_like(advantage, dtype=torch.bool)
        for mask_key in self._loss_mask_keys():
            mask = tensordict.get(mask_key, None)
            if mask is not None:
                valid = valid & self._expand_loss_mask(mask, advantage)
        counted = advantage[valid]
        if counted.numel() > 1:  # as TorchRL's PPO losses: no spread to divide by otherwise
            tensordict.set(key, (advantage - counted.mean()) / (counted.std() + 1e-8))
        return tensordict

    def _td1_returns(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Lines 18-20: the n-step returns ``R``, with the critic evaluated on the only next
        states the recursion reads, those at the segment's end and after a truncation (the rows
        of ``[*batch, time]`` where any agent's recursion bootstraps). The recursion itself is
        TorchRL's ``TD1Estimator``."""
        keys = self.tensor_keys
        estimator = self.value_estimator
        critic = self.critic_network
        first = self.common if self.common is not None else critic  # what a next state feeds
        with torch.no_grad():  # the targets are constants of the losses
            time_dim = estimator._get_time_dim(None, tensordict)
            done = tensordict.get(("next", estimator.tensor_keys.done))
            terminated = tensordict.get(("next", estimator.tensor_keys.terminated), done)
            rows = (done & ~terminated).reshape(*tensordict.batch_size, -1).any(-1)
            rows.select(time_dim, -1).fill_(True)
            bootstrap = tensordict.get("next").select(*first.in_keys)[rows]
            if self.common is not None:
                self.common(bootstrap)
            bootstrap_value = critic(bootstrap).get(keys.value)
            reward = tensordict.get(("next", estimator.tensor_keys.reward))
            next_value = bootstrap_value.new_zeros(reward.shape)
            next_value[rows] = bootstrap_value
            return estimator.value_estimate(tensordict, next_value=next_value, time_dim=time_dim)

    def _td1_entries(self, tensordict: TensorDictBase) -> TensorDictBase:
        """What ``A2CLoss`` reads for lines 21-22: the returns, and ``V(s_i)`` run once, with
        gradients, since line 22 differentiates it and its detached copy is line 21's baseline
        (``A2CLoss`` would run the critic again for its loss)."""
        keys = self.tensor_keys
        target = self._td1_returns(tensordict)
        if self.common is not None:
            self.common(tensordict)  # with gradients: both heads' losses reach it, one backward
        critic = self.critic_network
        reuse = not (self.clip_value or self.functional)  # else A2CLoss's own loss_critic
        with torch.set_grad_enabled(reuse and torch.is_grad_enabled()):
            graded = critic(tensordict.select(*critic.in_keys)).get(keys.value)
        value = graded.detach()
        tensordict.set(keys.value, value)
        tensordict.set(keys.advantage, target - value)
        tensordict.set(keys.value_target, target)
        if reuse:
            tensordict.set(_GRADED_VALUE, graded)
        return tensordict

    def loss_critic(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, Any]:
        """Line 22 on the values :meth:`_td1_entries` computed with gradients; ``A2CLoss``'s
        own (another critic forward) where they are absent or values are clipped."""
        graded = tensordict.get(_GRADED_VALUE, None)
        if graded is None:
            return super().loss_critic(tensordict)
        target = tensordict.get(self.tensor_keys.value_target)
        loss = distance_loss(target, graded, loss_function=self.loss_critic_type)
        return (loss if self.critic_coeff is None else self.critic_coeff * loss), None

    @staticmethod
    def total(losses: TensorDictBase) -> torch.Tensor:
        """Sum of the ``loss_*`` entries: the scalar to backpropagate."""
        return sum(v for k, v in losses.items() if k.startswith("loss_"))
