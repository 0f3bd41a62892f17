"""Default actor-critic networks built from TorchRL modules.

:func:`mlp_actor_critic` reads an env's specs and returns a TorchRL ``ProbabilisticActor`` and a
``ValueOperator`` over its ``observation``: a categorical policy for discrete actions, a tanh-normal
one for bounded continuous actions. It is the picklable ``nets_factory`` the CLI uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import OneHotCategorical

from microtraffic.categorical_actor import CategoricalActor
from microtraffic.film import FiLMMLP
from microtraffic.shared_mlp import SharedMultiAgentMLP

__all__ = [
    "ACTIVATIONS",
    "agent_groups",
    "mlp_actor_critic",
    "multiagent_mlp_actor_critic",
    "raster_actor_critic",
    "traffic_actor_critic",
]

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def _activation(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}"
        ) from None


def _actor(make_body: Callable[[int], nn.Module], obs_key: NestedKey, action_key: NestedKey,
           action_spec: TensorSpec, batch_dims: int, prefix: tuple[str, ...] = ()
           ) -> ProbabilisticActor:
    """A TorchRL ``ProbabilisticActor`` over ``make_body(n_outputs)``: categorical logits for
    discrete actions (a :class:`~microtraffic.categorical_actor.CategoricalActor`, whose
    forward is cheaper), a tanh-normal ``(loc, scale)`` for bounded continuous ones (its bounds
    without the env's batch dims, so they broadcast over a ``[batch, time]`` segment)."""
    key = lambda name: (*prefix, name) if prefix else name  # noqa: E731
    if isinstance(action_spec, (Categorical, OneHot)):
        return CategoricalActor(
            TensorDictModule(make_body(action_spec.space.n), in_keys=[obs_key],
                             out_keys=[key("logits")]),
            in_keys={"logits": key("logits")},
            out_keys=[action_key],
            spec=action_spec,
            distribution_class=OneHotCategorical if isinstance(action_spec, OneHot)
            else torch.distributions.Categorical,
            return_log_prob=True,
        )
    if isinstance(action_spec, Bounded):
        body = nn.Sequential(make_body(2 * action_spec.shape[-1]), NormalParamExtractor())
        return ProbabilisticActor(
            TensorDictModule(body, in_keys=[obs_key], out_keys=[key("loc"), key("scale")]),
            in_keys={"loc": key("loc"), "scale": key("scale")},
            out_keys=[action_key],
            spec=action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_spec.space.low[(0,) * batch_dims],
                                 "high": action_spec.space.high[(0,) * batch_dims]},
            return_log_prob=True,
        )
    raise TypeError(
        f"action spec {type(action_spec).__name__} at {action_key!r} is not supported; "
        "expected Categorical, OneHot or Bounded"
    )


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
    actor = _actor(lambda n: MLP(out_features=n, num_cells=hidden, activation_class=act),
                   observation_key, env.action_key, env.full_action_spec[env.action_key],
                   len(env.batch_size))
    critic = ValueOperator(
        MLP(out_features=1, num_cells=hidden, activation_class=act), in_keys=[observation_key]
    )
    # materialise the lazy layers so the nets can be shared before any forward pass
    td = env.fake_tensordict()
    actor(td)
    critic(td)
    return actor, critic


def _multiagent_mlp(*, share_params: bool, **kwargs: Any) -> MultiAgentMLP:
    """A decentralised ``MultiAgentMLP``; with shared parameters the one that binds its
    weights once, not on every call (:mod:`microtraffic.shared_mlp`)."""
    cls = SharedMultiAgentMLP if share_params else MultiAgentMLP
    return cls(centralized=False, share_params=share_params, **kwargs)


def agent_groups(env: EnvBase) -> list[str]:
    """The env's agent groups: TorchRL's ``group_map`` if it has one, else the top-level
    entries of its action spec that hold an ``action`` (one group per typology)."""
    group_map = getattr(env, "group_map", None)
    if group_map:
        return list(group_map)
    spec = env.full_action_spec
    return [k for k in spec.keys() if isinstance(spec[k], Composite) and "action" in spec[k].keys()]


def multiagent_mlp_actor_critic(
    env: EnvBase,
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
    share_params: bool = True,
    observation_key: str = "observation",
    style_film: bool = False,
) -> dict[str, tuple[ProbabilisticActor, ValueOperator]]:
    """One actor and one critic per agent group (= typology), each a ``MultiAgentMLP``.

    ``share_params=True`` (default) is the thesis's parameter sharing (Fig. 2.5c): one set of
    weights serves every agent of a group. ``False`` gives each agent its own parameters.
    Critics are decentralised: each agent's value sees only its own observation, as each A3C
    agent's does. ``style_film=True`` builds shared :class:`~microtraffic.film.FiLMMLP` nets
    instead, whose hidden layers the driving style (the observation's last two entries, as
    the ``style`` transform appends them) scales and shifts.
    """
    act = _activation(activation)
    hidden = tuple(int(h) for h in hidden)
    nets: dict[str, tuple[ProbabilisticActor, ValueOperator]] = {}
    groups = agent_groups(env)
    if not groups:
        raise ValueError("multiagent_mlp_actor_critic needs a multi-agent env with agent groups")
    if style_film and not share_params:
        raise ValueError("style_film=True needs share_params=True (one net for every agent)")
    for group in groups:
        obs_key = (group, observation_key)
        obs_spec = env.observation_spec[obs_key]
        n_agents, n_in = obs_spec.shape[-2], obs_spec.shape[-1]
        action_key = (group, "action")
        action_spec = env.full_action_spec[action_key]
        if style_film and "style" not in env.observation_spec[group].keys():
            raise ValueError(f"style_film=True needs the style transform on the env: group "
                             f"{group!r} has no style in its observation")

        def mlp(n_out: int, n_in: int = n_in, n_agents: int = n_agents) -> nn.Module:
            if style_film:
                return FiLMMLP(n_in, n_out, hidden, act, n_condition=2)
            return _multiagent_mlp(n_agent_inputs=n_in, n_agent_outputs=n_out,
                                   n_agents=n_agents, share_params=share_params,
                                   num_cells=hidden, activation_class=act)

        actor = _actor(mlp, obs_key, action_key, action_spec, len(env.batch_size),
                       prefix=(group,))
        critic = TensorDictModule(mlp(1), in_keys=[obs_key], out_keys=[(group, "state_value")])
        nets[group] = (actor, critic)
    td = env.fake_tensordict()
    for actor, critic in nets.values():
        actor(td)
        critic(td)
    return nets


class _AsFloat(nn.Module):
    """The raster's uint8 0/1 layers as float for the convolutions (as Atari pipelines keep
    frames in uint8 and convert them in the network)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float()


class _Concat(nn.Module):
    """Concatenate features along the last dimension (the raster and numeric branches)."""

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        return torch.cat(xs, -1)


def raster_actor_critic(
    env: EnvBase,
    share_params: bool = True,
    pixels_key: str = "pixels",
    observation_key: str = "observation",
) -> dict[str, tuple[TensorDictModule, TensorDictModule]]:
    """The network of the authors' AAMAS 2019 paper, per agent group, from TorchRL modules.

    Raster branch: conv 16@8x8 stride 4 -> conv 32@4x4 stride 2 -> FC 256 (``MultiAgentConvNet``
    + ``MultiAgentMLP``); numeric branch: FC 20 -> FC 20; both concatenated, then FC 10 -> the
    action logits (actor) and FC 10 -> the state value (critic). The two branches form a trunk
    shared by actor and critic, as the paper's single network with two heads (TorchRL's
    ``ActorValueOperator``; the actor and critic returned are its policy and value operators).
    """
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import ActorValueOperator, MultiAgentConvNet

    nets: dict[str, tuple[TensorDictModule, TensorDictModule]] = {}
    for group in agent_groups(env):
        spec = env.observation_spec[group]
        if pixels_key not in spec.keys():
            raise ValueError(
                f"group {group!r} has no {pixels_key!r} observation; build the env with "
                "obs_mode='raster' or use multiagent_mlp_actor_critic"
            )
        n_agents, channels, h, w = spec[pixels_key].shape[-4:]
        n_num = spec[observation_key].shape[-1]
        action_spec = env.full_action_spec[group, "action"]
        if not isinstance(action_spec, (Categorical, OneHot)):
            raise TypeError("raster_actor_critic expects discrete actions")

        def ma_mlp(n_in: int, n_out: int, cells: Sequence[int] = (),
                   n_agents: int = n_agents) -> MultiAgentMLP:
            return _multiagent_mlp(n_agent_inputs=n_in, n_agent_outputs=n_out,
                                   n_agents=n_agents, share_params=share_params,
                                   num_cells=list(cells), activation_class=nn.ReLU)

        conv = MultiAgentConvNet(n_agents=n_agents, centralized=False, share_params=share_params,
                                 in_features=channels, num_cells=[16, 32], kernel_sizes=[8, 4],
                                 strides=[4, 2], activation_class=nn.ReLU)
        with torch.no_grad():
            n_conv = conv(torch.zeros(1, n_agents, channels, h, w)).shape[-1]
        k = lambda name, g=group: (g, name)  # noqa: E731
        trunk = TensorDictSequential(
            TensorDictModule(nn.Sequential(_AsFloat(), conv, ma_mlp(n_conv, 256), nn.ReLU()),
                             in_keys=[k(pixels_key)], out_keys=[k("raster_features")]),
            TensorDictModule(nn.Sequential(ma_mlp(n_num, 20, (20,)), nn.ReLU()),
                             in_keys=[k(observation_key)], out_keys=[k("numeric_features")]),
            TensorDictModule(_Concat(), in_keys=[k("raster_features"), k("numeric_features")],
                             out_keys=[k("features")]),
        )
        policy_head = ProbabilisticActor(
            TensorDictModule(ma_mlp(256 + 20, action_spec.space.n, (10,)),
                             in_keys=[k("features")], out_keys=[k("logits")]),
            in_keys={"logits": k("logits")},
            out_keys=[k("action")],
            spec=action_spec,
            distribution_class=OneHotCategorical if isinstance(action_spec, OneHot)
            else torch.distributions.Categorical,
            return_log_prob=True,
        )
        value_head = TensorDictModule(ma_mlp(256 + 20, 1, (10,)), in_keys=[k("features")],
                                      out_keys=[k("state_value")])
        # TorchRL's operator for a common trunk with two heads: the actor and the critic it
        # hands out both begin with the same trunk, which A3CLoss then runs once per segment
        both = ActorValueOperator(trunk, policy_head, value_head)
        actor, critic = both.get_policy_operator(), both.get_value_operator()
        nets[group] = (actor, critic)
    return nets


def traffic_actor_critic(
    env: EnvBase,
    share_params: bool = True,
    hidden: Sequence[int] = (64, 64),
    style_film: bool = False,
) -> dict[str, tuple[TensorDictModule, TensorDictModule]]:
    """The default nets of a traffic env: the paper's raster net in raster mode, else an MLP
    (``style_film``: the style-modulated one, :func:`multiagent_mlp_actor_critic`)."""
    groups = agent_groups(env)
    if groups and "pixels" in env.observation_spec[groups[0]].keys():
        if style_film:
            raise ValueError("style_film=True is for the features-mode MLP, not the raster net")
        return raster_actor_critic(env, share_params=share_params)
    return multiagent_mlp_actor_critic(env, hidden=hidden, share_params=share_params,
                                       style_film=style_film)
