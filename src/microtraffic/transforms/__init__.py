"""TorchRL transforms, resolved by name through the ``microtraffic.transforms`` plugin group."""

from __future__ import annotations

from typing import Any

from torchrl.envs import Transform

from microtraffic import plugins
from microtraffic.transforms.returns import VehicleReturns


def make(name: str, **kwargs: Any) -> Transform:
    """Build the transform registered as ``name``, passing ``kwargs`` to its factory.

    A keyword argument the factory does not take is a ``ValueError`` listing the accepted ones
    (see :func:`microtraffic.plugins.build`).
    """
    return plugins.build(plugins.TRANSFORMS, name, kwargs, returns=Transform)


def available() -> list[str]:
    """Names of the installed transform plugins."""
    return plugins.names(plugins.TRANSFORMS)


__all__ = ["make", "available", "VehicleReturns"]
