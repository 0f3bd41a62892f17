"""microtraffic: asynchronous advantage actor-critic and multi-agent traffic on TorchRL."""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
