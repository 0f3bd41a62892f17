"""Building the tensordicts an env step returns, without TensorDict's per-entry checks.

``TensorDict(...)`` validates every entry (batch shape, device, type) as it is set; an env step
that assembles a few dozen entries it has just computed itself pays that on every call (about
a quarter of the output's cost at 1 lane, in cProfile; ``benchmarks/sim_throughput.py``'s
docstring has what removing it gained).
:func:`built_td` is for exactly those entries. It uses TensorDict's unchecked constructor, the
one TorchRL itself calls on its hot paths, which tensordict offers only as a private
classmethod; the public constructor is the fallback should it go away.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict

__all__ = ["built_td"]

_UNCHECKED = getattr(TensorDict, "_new_unsafe", None)


def built_td(entries: Mapping[str, Any], batch_size: torch.Size,
             device: torch.device | str | None) -> TensorDict:
    """A TensorDict of ``entries`` (tensors or tensordicts whose leading dims are
    ``batch_size``, already on ``device``), built without re-checking them."""
    if _UNCHECKED is None:
        return TensorDict(dict(entries), batch_size=batch_size, device=device)
    return _UNCHECKED(dict(entries), batch_size=batch_size, device=device)
