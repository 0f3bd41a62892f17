"""The pretrained roundabout drivers shipped with the package (features mode, with styles).

Produced by ``make pretrained`` (see the Makefile: train, then :func:`export_policy`), and
evaluated in ``docs/pretrained.md``. ``microtraffic evaluate --pretrained`` and the tutorials
use it so nothing needs training first.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

ROUNDABOUT = "roundabout_features.pt"


def pretrained_path(name: str = ROUNDABOUT) -> Path:
    """Path of a shipped model file."""
    path = Path(str(resources.files(__name__) / name))
    if not path.is_file():
        available = sorted(p.name for p in Path(str(resources.files(__name__))).glob("*.pt"))
        raise FileNotFoundError(f"no pretrained model {name!r}; shipped: {available}")
    return path
