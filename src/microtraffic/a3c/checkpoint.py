"""Atomic A3C checkpoints that load with ``torch.load(weights_only=True)``.

A checkpoint holds plain data only: the global nets' and shared optimisers' state dicts, the
counters, the config as a dict, and free-form ``meta`` (e.g. the env name and kwargs the CLI
needs to rebuild the run). No pickled objects, so loading one runs no code.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from microtraffic.atomic import atomic_open

FORMAT = "microtraffic.a3c/1"

__all__ = ["save_checkpoint", "load_checkpoint", "export_policy", "FORMAT"]


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically: a temp file in the same folder, then rename."""
    with atomic_open(path) as f:
        torch.save({"format": FORMAT, **payload}, f)
    return Path(path)


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, unpickling no objects."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {str(path)!r}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{str(path)!r} is not a loadable microtraffic checkpoint: {err}") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{str(path)!r} has format {found!r}; expected {FORMAT!r}")
    return data


def export_policy(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> Path:
    """A small copy of a checkpoint for inference: nets, counters, config and meta, without
    the optimiser statistics (which triple the size and only matter to resume training)."""
    data = load_checkpoint(source)
    data.pop("format")
    data["optimizers"] = {}
    return save_checkpoint(target, data)
