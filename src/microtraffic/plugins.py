"""Entry-point discovery for every microtraffic plugin group.

Plugins are ordinary installed distributions that declare entry points in one of
:data:`GROUPS`. The built-ins are registered the same way, in our own
``pyproject.toml``, so a third-party package is a first-class citizen.

A plugin whose import fails is recorded (distribution, entry-point name, error)
instead of raised, so one broken package never hides the others; asking for that
plugin by name raises :class:`PluginLoadError` with the original error chained.
"""

from __future__ import annotations

import importlib.metadata as md
from dataclasses import dataclass
from typing import Any

ENVS = "microtraffic.envs"
TRANSFORMS = "microtraffic.transforms"
AGENT_TYPES = "microtraffic.agent_types"
GROUPS: tuple[str, ...] = (ENVS, TRANSFORMS, AGENT_TYPES)


class PluginError(LookupError):
    """Base class of registry errors."""


class UnknownPluginError(PluginError, KeyError):
    """A name that no installed distribution registers in the group."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0])


class PluginLoadError(PluginError, ImportError):
    """A registered plugin whose module or attribute could not be imported."""


@dataclass(frozen=True)
class PluginInfo:
    """One registered plugin, as ``microtraffic plugins`` lists it."""

    group: str
    name: str
    value: str
    distribution: str
    version: str
    error: str | None = None


def _check_group(group: str) -> None:
    if group not in GROUPS:
        raise ValueError(f"unknown plugin group {group!r}; expected one of {list(GROUPS)}")


def entry_points(group: str) -> dict[str, md.EntryPoint]:
    """The entry points of ``group``, by name (first distribution wins on a clash)."""
    _check_group(group)
    found: dict[str, md.EntryPoint] = {}
    for ep in md.entry_points(group=group):
        found.setdefault(ep.name, ep)
    return found


def names(group: str) -> list[str]:
    """Sorted names registered in ``group``."""
    return sorted(entry_points(group))


def _dist(ep: md.EntryPoint) -> tuple[str, str]:
    dist = ep.dist
    if dist is None:
        return "<unknown>", "<unknown>"
    return dist.metadata["Name"] or "<unknown>", dist.version or "<unknown>"


def load(group: str, name: str) -> Any:
    """Import and return the object registered as ``name`` in ``group``."""
    eps = entry_points(group)
    if name not in eps:
        available = ", ".join(sorted(eps)) or "none"
        raise UnknownPluginError(
            f"no plugin named {name!r} in group {group!r}; available: {available}"
        )
    ep = eps[name]
    try:
        return ep.load()
    except Exception as err:  # a plugin may fail in any way at import
        dist, version = _dist(ep)
        raise PluginLoadError(
            f"plugin {name!r} in group {group!r} (distribution {dist} {version}, "
            f"{ep.value}) failed to load: {type(err).__name__}: {err}"
        ) from err


def list_plugins(groups: tuple[str, ...] = GROUPS) -> list[PluginInfo]:
    """Every registered plugin, loaded once to report the ones that fail to import."""
    infos = []
    for group in groups:
        for name, ep in sorted(entry_points(group).items()):
            dist, version = _dist(ep)
            error = None
            try:
                ep.load()
            except Exception as err:
                error = f"{type(err).__name__}: {err}"
            infos.append(PluginInfo(group, name, ep.value, dist, version, error))
    return infos
