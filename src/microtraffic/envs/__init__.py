"""TorchRL environments, resolved by name through the ``microtraffic.envs`` plugin group."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torchrl.envs import EnvBase

from microtraffic import plugins


def make(name: str, **kwargs: Any) -> EnvBase:
    """Build the environment registered as ``name``, passing ``kwargs`` to its factory.

    A keyword argument the factory does not take is a ``ValueError`` listing the accepted ones
    (see :func:`microtraffic.plugins.build`).

    >>> env = make("gym", id="CartPole-v1", num_envs=4)  # doctest: +SKIP
    """
    return plugins.build(plugins.ENVS, name, kwargs, returns=EnvBase)


def make_with_transforms(
    name: str,
    transforms: Sequence[tuple[str, Mapping[str, Any]]] | None = None,
    **kwargs: Any,
) -> EnvBase:
    """``make(name, **kwargs)`` wrapped in the named transform plugins, in order.

    Everything is plain data (names and kwargs), so a ``functools.partial`` of this function is
    a picklable env factory for A3C workers and can be stored in a checkpoint.
    """
    from torchrl.envs import Compose, TransformedEnv

    from microtraffic import transforms as registry

    env = make(name, **kwargs)
    if not transforms:
        return env
    built = [registry.make(tname, **dict(tkwargs)) for tname, tkwargs in transforms]
    return TransformedEnv(env, built[0] if len(built) == 1 else Compose(*built))


def available() -> list[str]:
    """Names of the installed environment plugins."""
    return plugins.names(plugins.ENVS)


__all__ = ["make", "make_with_transforms", "available"]


def make_pettingzoo(name: str, **kwargs: Any) -> Any:
    """A PettingZoo ``ParallelEnv`` face of a microtraffic scenario (e.g. ``"roundabout"``)."""
    from microtraffic.envs.pettingzoo_face import make_pettingzoo as _make

    return _make(name, **kwargs)


__all__ += ["make_pettingzoo"]
