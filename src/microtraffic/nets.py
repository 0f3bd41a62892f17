"""Default actor-critic networks built from TorchRL modules.

:func:`mlp_actor_critic` reads an env's specs and returns a TorchRL ``ProbabilisticActor`` and a
``ValueOperator`` over its ``observation``: a categorical policy for discrete actions, a tanh-normal
one for bounded continuous actions. It is the picklable ``nets_factory`` the CLI uses.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import OneHotCategorical

__all__ = ["mlp_actor_critic", "multiagent_mlp_actor_critic", "ACTIVATIONS"]

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def _activation(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}"
        ) from None


def mlp_actor_critic(
    env: EnvBase,
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
    observation_key: str = "observation",
) -> tuple[ProbabilisticActor, ValueOperator]:
    """Separate MLP actor and critic for a single-agent env with a flat observation."""
    obs_spec = env.observation_spec[observation_key]
    if len(obs_spec.shape) - len(env.batch_size) != 1:
        raise ValueError(
            f"observation {observation_key!r} has shape {tuple(obs_spec.shape)}; mlp_actor_critic "
            "expects a flat vector per environment"
        )
    act = _activation(activation)
    hidden = tuple(int(h) for h in hidden)
    action_spec = env.full_action_spec[env.action_key]
    if isinstance(action_spec, (Categorical, OneHot)):
        n = action_spec.space.n
        body = MLP(out_features=n, num_cells=hidden, activation_class=act)
        actor = ProbabilisticActor(
            TensorDictModule(body, in_keys=[observation_key], out_keys=["logits"]),
            in_keys=["logits"],
            out_keys=[env.action_key],
            spec=action_spec,
            distribution_class=OneHotCategorical if isinstance(action_spec, OneHot)
            else torch.distributions.Categorical,
            return_log_prob=True,
        )
    elif isinstance(action_spec, Bounded):
        dim = action_spec.shape[-1]
        body = nn.Sequential(
            MLP(out_features=2 * dim, num_cells=hidden, activation_class=act),
            NormalParamExtractor(),
        )
        actor = ProbabilisticActor(
            TensorDictModule(body, in_keys=[observation_key], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            out_keys=[env.action_key],
            spec=action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
            return_log_prob=True,
        )
    else:
        raise TypeError(
            f"action spec {type(action_spec).__name__} is not supported by mlp_actor_critic; "
            "expected Categorical, OneHot or Bounded"
        )
    critic = ValueOperator(
        MLP(out_features=1, num_cells=hidden, activation_class=act), in_keys=[observation_key]
    )
    # materialise the lazy layers so the nets can be shared before any forward pass
    td = env.fake_tensordict()
    actor(td)
    critic(td)
    return actor, critic


def multiagent_mlp_actor_critic(
    env: EnvBase,
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
    share_params: bool = True,
    observation_key: str = "observation",
) -> dict[str, tuple[ProbabilisticActor, ValueOperator]]:
    """One actor and one critic per agent group (= typology), each a ``MultiAgentMLP``.

    ``share_params=True`` (default) is the thesis's parameter sharing (Fig. 2.5c): one set of
    weights serves every agent of a group. ``False`` gives each agent its own parameters.
    Critics are decentralised: each agent's value sees only its own observation, as each A3C
    agent's does.
    """
    from torchrl.modules import MultiAgentMLP

    act = _activation(activation)
    hidden = tuple(int(h) for h in hidden)
    nets: dict[str, tuple[ProbabilisticActor, ValueOperator]] = {}
    groups = getattr(env, "group_map", None)
    if not groups:
        raise ValueError("multiagent_mlp_actor_critic needs a multi-agent env with a group_map")
    for group in groups:
        obs_key = (group, observation_key)
        obs_spec = env.observation_spec[obs_key]
        n_agents, n_in = obs_spec.shape[-2], obs_spec.shape[-1]
        action_key = (group, "action")
        action_spec = env.full_action_spec[action_key]

        def mlp(n_out: int, n_in: int = n_in, n_agents: int = n_agents) -> MultiAgentMLP:
            return MultiAgentMLP(n_agent_inputs=n_in, n_agent_outputs=n_out, n_agents=n_agents,
                                 centralized=False, share_params=share_params,
                                 num_cells=hidden, activation_class=act)

        if isinstance(action_spec, (Categorical, OneHot)):
            actor = ProbabilisticActor(
                TensorDictModule(mlp(action_spec.space.n), in_keys=[obs_key],
                                 out_keys=[(group, "logits")]),
                in_keys={"logits": (group, "logits")},
                out_keys=[action_key],
                spec=action_spec,
                distribution_class=OneHotCategorical if isinstance(action_spec, OneHot)
                else torch.distributions.Categorical,
                return_log_prob=True,
            )
        elif isinstance(action_spec, Bounded):
            dim = action_spec.shape[-1]
            actor = ProbabilisticActor(
                TensorDictModule(nn.Sequential(mlp(2 * dim), NormalParamExtractor()),
                                 in_keys=[obs_key], out_keys=[(group, "loc"), (group, "scale")]),
                in_keys={"loc": (group, "loc"), "scale": (group, "scale")},
                out_keys=[action_key],
                spec=action_spec,
                distribution_class=TanhNormal,
                distribution_kwargs={"low": action_spec.space.low,
                                     "high": action_spec.space.high},
                return_log_prob=True,
            )
        else:
            raise TypeError(
                f"action spec {type(action_spec).__name__} of group {group!r} is not supported; "
                "expected Categorical, OneHot or Bounded"
            )
        critic = TensorDictModule(mlp(1), in_keys=[obs_key], out_keys=[(group, "state_value")])
        nets[group] = (actor, critic)
    td = env.fake_tensordict()
    for actor, critic in nets.values():
        actor(td)
        critic(td)
    return nets
