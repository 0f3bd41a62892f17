"""TorchRL transforms, resolved by name through the ``microtraffic.transforms`` plugin group."""

from __future__ import annotations

from typing import Any

from torchrl.envs import Transform

from microtraffic import plugins


def make(name: str, **kwargs: Any) -> Transform:
    """Build the transform registered as ``name``, passing ``kwargs`` to its factory."""
    factory = plugins.load(plugins.TRANSFORMS, name)
    transform = factory(**kwargs)
    if not isinstance(transform, Transform):
        raise TypeError(
            f"transform plugin {name!r} returned {type(transform).__name__}, "
            "expected a torchrl Transform"
        )
    return transform


def available() -> list[str]:
    """Names of the installed transform plugins."""
    return plugins.names(plugins.TRANSFORMS)


__all__ = ["make", "available"]
