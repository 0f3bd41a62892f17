"""Built-in env plugins ``vmas`` and ``pettingzoo``: other multi-agent libraries through TorchRL.

Both are thin: TorchRL's ``VmasEnv``, ``PettingZooEnv`` and ``PettingZooWrapper`` do the work;
these functions only give them registry names and picklable arguments, so the A3C workers can
build them in their own processes.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from torchrl.envs import EnvBase
from torchrl.envs.utils import MarlGroupMapType

_GROUP_MAPS = {
    "all_in_one_group": MarlGroupMapType.ALL_IN_ONE_GROUP,
    "one_group_per_agent": MarlGroupMapType.ONE_GROUP_PER_AGENT,
}


def _group_map(group_map: str | dict[str, list[str]] | None) -> Any:
    if group_map is None or isinstance(group_map, dict):
        return group_map
    try:
        return _GROUP_MAPS[group_map]
    except KeyError:
        raise ValueError(
            f"group_map={group_map!r}; expected a dict or one of {sorted(_GROUP_MAPS)}"
        ) from None


def make_vmas_env(
    scenario: str,
    num_envs: int = 32,
    *,
    continuous_actions: bool = False,
    max_steps: int | None = 100,
    group_map: str | dict[str, list[str]] | None = None,
    seed: int | None = None,
    device: str = "cpu",
    **kwargs: Any,
) -> EnvBase:
    """A VMAS scenario as TorchRL's ``VmasEnv`` (agents grouped by name prefix by default).

    Discrete actions by default: A3C's categorical policy is the thesis's setting. Extra
    ``kwargs`` go to the scenario (e.g. ``n_agents=3``).
    """
    from torchrl.envs import VmasEnv

    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r}; expected a positive integer")
    return VmasEnv(scenario, num_envs=num_envs, continuous_actions=continuous_actions,
                   max_steps=max_steps, group_map=_group_map(group_map), seed=seed,
                   device=device, **kwargs)


def _resolve(env: str | Callable[..., Any]) -> Callable[..., Any]:
    if callable(env):
        return env
    module, sep, attr = env.partition(":")
    if not sep:
        raise ValueError(f"env={env!r}; expected 'package.module:callable'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"env={env!r} cannot be imported: {err}") from err


def make_pettingzoo_env(
    task: str | None = None,
    *,
    env: str | Callable[..., Any] | None = None,
    use_mask: bool = True,
    done_on_any: bool | None = None,
    group_map: str | dict[str, list[str]] | None = None,
    seed: int | None = None,
    device: str = "cpu",
    **kwargs: Any,
) -> EnvBase:
    """A PettingZoo ``ParallelEnv`` as a TorchRL env.

    Either ``task`` (a PettingZoo task name such as ``"multiwalker_v9"``, built by TorchRL's
    ``PettingZooEnv``; it may need that family's extras) or ``env`` (``"module:callable"`` or a
    callable returning a ``ParallelEnv``, called with ``kwargs``). ``use_mask`` (default on)
    adds TorchRL's per-agent ``mask``, so agents that leave contribute nothing to the loss.
    ``done_on_any`` is TorchRL's: whether the episode ends when any agent is done (``None``:
    TorchRL's default, which ends it at the first agent that leaves; pass ``False`` to let the
    others go on until all are done).
    """
    from torchrl.envs import PettingZooEnv, PettingZooWrapper

    if (task is None) == (env is None):
        raise ValueError("pass exactly one of task= (a PettingZoo task name) or env=")
    if task is not None:
        return PettingZooEnv(task=task, parallel=True, use_mask=use_mask,
                             done_on_any=done_on_any, group_map=_group_map(group_map),
                             seed=seed, device=device, **kwargs)
    parallel_env = _resolve(env)(**kwargs)
    return PettingZooWrapper(env=parallel_env, use_mask=use_mask, done_on_any=done_on_any,
                             group_map=_group_map(group_map), seed=seed, device=device)
