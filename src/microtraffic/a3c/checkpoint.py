"""Atomic A3C checkpoints that load with ``torch.load(weights_only=True)``.

A checkpoint holds plain data only: the global nets' and shared optimisers' state dicts, the
counters, the config as a dict, and free-form ``meta`` (e.g. the env name and kwargs the CLI
needs to rebuild the run). No pickled objects, so loading one runs no code. A checkpoint's
weights are always finite: :func:`save_checkpoint` refuses to write non-finite ones and
:func:`load_checkpoint` refuses to read them.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from microtraffic.atomic import atomic_open

FORMAT = "microtraffic.a3c/1"
REQUIRED = {"nets": dict, "optimizers": dict, "counters": dict, "config": dict, "meta": dict}
COUNTERS = ("frames", "updates", "episodes", "elapsed")

__all__ = ["save_checkpoint", "load_checkpoint", "load_nets", "export_policy",
           "non_finite_weights", "FORMAT"]


def non_finite_weights(nets: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """``"group: parameter"`` for every state-dict entry holding a NaN or an infinity."""
    return [f"{group or 'policy'}: {name}" for group, state in nets.items()
            for name, value in state.items()
            if isinstance(value, torch.Tensor) and value.is_floating_point()
            and not bool(torch.isfinite(value).all())]


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically: a temp file in the same folder, then rename."""
    bad = non_finite_weights(payload.get("nets", {}))
    if bad:
        raise ValueError(f"refusing to write a checkpoint with non-finite weights ({bad[0]}, "
                         f"{len(bad)} tensors in all)")
    with atomic_open(path) as f:
        torch.save({"format": FORMAT, **payload}, f)
    return Path(path)


def _read(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's message advises weights_only=False: the unsafe choice for a file one did
        # not write. Say what was found instead.
        if "unsupported global" in str(err).lower():
            raise ValueError(f"{str(path)!r} holds pickled Python objects, not plain data; a "
                             "microtraffic checkpoint never does, so it is refused "
                             "(loading it could run code)") from None
        raise ValueError(f"{str(path)!r} is not a microtraffic checkpoint (not a readable "
                         "torch file)") from None
    except Exception:  # noqa: BLE001 -- on arbitrary bytes torch's weights-only unpickler
        # raises whatever its stack machine trips on (IndexError, KeyError, struct.error, ...)
        raise ValueError(f"{str(path)!r} is not a microtraffic checkpoint (corrupt or not a "
                         "torch file)") from None


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a checkpoint written by :func:`save_checkpoint`, unpickling no objects."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {str(path)!r}")
    data = _read(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{str(path)!r} has format {found!r}; expected {FORMAT!r}")
    for key, kind in REQUIRED.items():
        if not isinstance(data.get(key), kind):
            raise ValueError(f"{str(path)!r} is damaged: its {key!r} entry is missing or not a "
                             f"{kind.__name__}")
    missing = [c for c in COUNTERS if c not in data["counters"]]
    if missing:
        raise ValueError(f"{str(path)!r} is damaged: counters {missing} are missing")
    bad = non_finite_weights(data["nets"])
    if bad:
        raise ValueError(f"{str(path)!r} has non-finite weights ({bad[0]}, {len(bad)} tensors "
                         "in all); refusing to use it")
    return data


def load_nets(module: nn.Module, state: Mapping[str, Any], where: str) -> None:
    """``module.load_state_dict(state)`` with a one-line error when they do not fit."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError) as err:
        # torch raises a RuntimeError with the mismatch on its second line; TorchRL's
        # multi-agent nets (parameters in a TensorDict) a ValueError per level, whose first
        # cause says which sizes differ
        root: BaseException = err
        while root.__cause__ is not None:
            root = root.__cause__
        lines = [ln.strip() for ln in str(root).splitlines() if ln.strip()]
        detail = lines[1] if root is err and len(lines) > 1 else (lines[0] if lines else "")
        raise ValueError(f"{where}: the checkpoint's weights do not fit these nets "
                         f"({detail[:300]}); was it trained on an env with other "
                         "observations?") from None


def export_policy(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> Path:
    """A small copy of a checkpoint for inference: nets, counters, config and meta, without
    the optimiser statistics (which triple the size and only matter to resume training)."""
    data = load_checkpoint(source)
    data.pop("format")
    data["optimizers"] = {}
    return save_checkpoint(target, data)
