"""Entry-point discovery for every microtraffic plugin group.

Plugins are ordinary installed distributions that declare entry points in one of
:data:`GROUPS`. The built-ins are registered the same way, in our own
``pyproject.toml``, so a third-party package is a first-class citizen.

A plugin whose import fails is recorded (distribution, entry-point name, error)
instead of raised, so one broken package never hides the others; asking for that
plugin by name raises :class:`PluginLoadError` with the original error chained.

A name registered by two distributions in one group is a clash: both are listed by
:func:`list_plugins` and :func:`load` refuses the name (:class:`PluginConflictError`)
instead of letting ``sys.path`` order pick one, so a built-in is never replaced
silently.

Factories are called through :func:`build`, which turns a misspelt keyword argument into
a ``ValueError`` listing the accepted ones. A factory that takes ``**kwargs`` and forwards
them can declare what it accepts with an ``accepted_kwargs`` attribute (see
:func:`forwarded_kwargs`); otherwise the ``TypeError`` of the call it forwards to is reworded.
"""

from __future__ import annotations

import difflib
import importlib.metadata as md
import inspect
import re
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

ENVS = "microtraffic.envs"
TRANSFORMS = "microtraffic.transforms"
AGENT_TYPES = "microtraffic.agent_types"
GROUPS: tuple[str, ...] = (ENVS, TRANSFORMS, AGENT_TYPES)

# How messages name a member of each group.
_NOUNS = {ENVS: "env plugin", TRANSFORMS: "transform plugin", AGENT_TYPES: "agent type"}


class PluginError(LookupError):
    """Base class of registry errors."""


class UnknownPluginError(PluginError, KeyError):
    """A name that no installed distribution registers in the group."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0])


class PluginLoadError(PluginError, ImportError):
    """A registered plugin whose module or attribute could not be imported."""


class PluginConflictError(PluginError):
    """A name registered by more than one distribution in the same group."""


@dataclass(frozen=True)
class PluginInfo:
    """One registration of a plugin, as ``microtraffic plugins`` lists it.

    ``clash`` describes the other registrations of the same name in the group (empty when
    the name is unique); such a name cannot be loaded until all but one are uninstalled.
    """

    group: str
    name: str
    value: str
    distribution: str
    version: str
    error: str | None = None
    clash: tuple[str, ...] = ()

    @property
    def status(self) -> str:
        """``ok``, ``BROKEN: <import error>`` or ``CLASH: also registered by ...``."""
        if self.clash:
            return "CLASH: also registered by " + "; ".join(self.clash)
        return "ok" if self.error is None else f"BROKEN: {self.error}"


def _check_group(group: str) -> None:
    if group not in GROUPS:
        raise ValueError(f"unknown plugin group {group!r}; expected one of {list(GROUPS)}")


def _dist(ep: md.EntryPoint) -> tuple[str, str]:
    dist = ep.dist
    if dist is None:
        return "<unknown>", "<unknown>"
    return dist.metadata["Name"] or "<unknown>", dist.version or "<unknown>"


def _normalized(dist_name: str) -> str:
    return re.sub(r"[-_.]+", "-", dist_name).lower()  # PEP 503


def _describe(ep: md.EntryPoint) -> str:
    dist, version = _dist(ep)
    return f"{dist} {version} ({ep.value})"


def registrations(group: str) -> dict[str, tuple[md.EntryPoint, ...]]:
    """Every registration in ``group``, by name; more than one per name is a clash.

    The same distribution and value seen twice (e.g. through two ``sys.path`` entries) counts
    once, so it is not mistaken for a clash.
    """
    _check_group(group)
    found: dict[str, dict[tuple[str, str], md.EntryPoint]] = {}
    for ep in md.entry_points(group=group):
        key = (_normalized(_dist(ep)[0]), ep.value)
        found.setdefault(ep.name, {}).setdefault(key, ep)
    return {
        name: tuple(sorted(eps.values(), key=lambda ep: (_dist(ep)[0], ep.value)))
        for name, eps in found.items()
    }


def names(group: str) -> list[str]:
    """Sorted names registered in ``group`` (a clashing name appears once)."""
    return sorted(registrations(group))


def _label(kind: type | tuple[type, ...]) -> str:
    """``torchrl EnvBase`` for a third-party class, ``Typology`` for one of ours."""
    if isinstance(kind, tuple):
        return " or ".join(_label(k) for k in kind)
    top = kind.__module__.partition(".")[0]
    return kind.__name__ if top in ("microtraffic", "builtins") else f"{top} {kind.__name__}"


def load(group: str, name: str, *, expect: type | tuple[type, ...] | None = None) -> Any:
    """Import and return the object registered as ``name`` in ``group``.

    ``expect`` checks the object's type (for groups that register objects, not factories):
    a mismatch is a ``TypeError`` naming the plugin and what it is.
    """
    regs = registrations(group)
    if name not in regs:
        available = ", ".join(sorted(regs)) or "none"
        raise UnknownPluginError(
            f"no plugin named {name!r} in group {group!r}; available: {available}"
        )
    eps = regs[name]
    if len(eps) > 1:
        raise PluginConflictError(
            f"plugin name {name!r} in group {group!r} is registered by {len(eps)} "
            f"distributions: {'; '.join(_describe(ep) for ep in eps)}; uninstall all but one"
        )
    ep = eps[0]
    try:
        obj = ep.load()
    except Exception as err:  # a plugin may fail in any way at import
        dist, version = _dist(ep)
        raise PluginLoadError(
            f"plugin {name!r} in group {group!r} (distribution {dist} {version}, "
            f"{ep.value}) failed to load: {type(err).__name__}: {err}"
        ) from err
    if expect is not None and not isinstance(obj, expect):
        raise TypeError(
            f"{_NOUNS[group]} {name!r} is a {type(obj).__name__}, expected a {_label(expect)}"
        )
    return obj


def list_plugins(groups: tuple[str, ...] = GROUPS) -> list[PluginInfo]:
    """Every registration, loaded once to report the ones that fail to import."""
    infos = []
    for group in groups:
        for name, eps in sorted(registrations(group).items()):
            for ep in eps:
                dist, version = _dist(ep)
                error = None
                try:
                    ep.load()
                except Exception as err:
                    error = f"{type(err).__name__}: {err}"
                clash = tuple(_describe(other) for other in eps if other is not ep)
                infos.append(PluginInfo(group, name, ep.value, dist, version, error, clash))
    return infos


# ---------------------------------------------------------------- factory keyword arguments


def _keyword_names(fn: Callable[..., Any], *, required: bool = True) -> tuple[list[str], bool]:
    """Names ``fn`` takes by keyword, and whether it also takes ``**kwargs``.

    ``required=False`` leaves out positional-or-keyword parameters without a default: a
    factory forwarding to ``fn`` must pass those itself (``TrafficEnv``'s ``layout``).
    """
    try:
        if isinstance(fn, type) and fn.__init__ is not object.__init__:
            # a metaclass __call__ (torchrl's EnvBase has one) would hide __init__'s names
            params = list(inspect.signature(fn.__init__).parameters.values())[1:]
        else:
            params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):  # some builtins have no signature
        return [], True
    out, var = [], False
    for p in params:
        if p.kind is p.VAR_KEYWORD:
            var = True
        elif p.kind is p.KEYWORD_ONLY or (
            p.kind is p.POSITIONAL_OR_KEYWORD and (required or p.default is not p.empty)
        ):
            out.append(p.name)
    return out, var


def forwarded_kwargs(
    factory: Callable[..., Any], *targets: Callable[..., Any], extra: Iterable[str] = ()
) -> tuple[str, ...]:
    """The keyword arguments of a factory that forwards ``**kwargs`` to ``targets``.

    Its own named parameters, the targets' optional or keyword-only ones, and ``extra`` (names
    it pops from ``**kwargs`` itself). Plugin authors set the result as the factory's
    ``accepted_kwargs`` so that a misspelt name is caught before anything is built::

        make_merge.accepted_kwargs = forwarded_kwargs(make_merge, TrafficEnv)
    """
    names_: list[str] = _keyword_names(factory)[0]
    for target in targets:
        names_ += _keyword_names(target, required=False)[0]
    names_ += list(extra)
    return tuple(sorted(set(names_)))


def accepted_kwargs(factory: Callable[..., Any]) -> tuple[str, ...] | None:
    """The keyword arguments ``factory`` accepts, or ``None`` when it cannot be told in advance.

    A declared ``factory.accepted_kwargs`` (a collection of names) wins; otherwise the
    signature, unless it takes ``**kwargs``.
    """
    declared = getattr(factory, "accepted_kwargs", None)
    if declared is not None:
        if isinstance(declared, str) or not isinstance(declared, Collection):
            raise TypeError(
                f"accepted_kwargs of {getattr(factory, '__qualname__', factory)!r} must be a "
                f"collection of names, got {declared!r}"
            )
        return tuple(sorted(declared))
    own, var = _keyword_names(factory)
    return None if var else tuple(sorted(own))


_UNEXPECTED = re.compile(
    r"(?P<callee>[\w.<>]+)\(\) got an unexpected keyword argument '(?P<key>\w+)'"
)


def _unknown_kwargs(bad: list[str], accepted: list[str], what: str, more: str = "") -> ValueError:
    close = difflib.get_close_matches(bad[0], accepted, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    plural = "s" if len(bad) > 1 else ""
    listed = ", ".join(sorted(set(accepted))) or "none"
    return ValueError(
        f"unknown keyword argument{plural} {', '.join(map(repr, bad))} for {what}{hint}; "
        f"accepted: {listed}{more}"
    )


def _call(factory: Callable[..., Any], kwargs: Mapping[str, Any], what: str) -> Any:
    """``factory(**kwargs)``, with an unknown keyword argument reported as a ``ValueError``."""
    accepted = accepted_kwargs(factory)
    if accepted is not None:
        bad = [k for k in kwargs if k not in accepted]
        if bad:
            raise _unknown_kwargs(bad, list(accepted), what)
        return factory(**kwargs)
    own = _keyword_names(factory)[0]
    try:
        return factory(**kwargs)
    except TypeError as err:
        m = _UNEXPECTED.search(str(err))
        # only the user's own name, forwarded through **kwargs; anything else is a bug in the
        # plugin and keeps its traceback
        if m is None or m["key"] not in kwargs or m["key"] in own:
            raise
        raise _unknown_kwargs([m["key"]], own, what,
                              f", and those of {m['callee']}()") from err


def build(group: str, name: str, kwargs: Mapping[str, Any], *, returns: type) -> Any:
    """Call the factory registered as ``name`` with ``kwargs``; check it gave a ``returns``.

    A keyword argument the factory does not take is a ``ValueError`` naming it and listing
    the accepted ones (:func:`accepted_kwargs`); a wrong result is a ``TypeError``.
    """
    factory = load(group, name)
    what = f"{_NOUNS[group]} {name!r}"
    if not callable(factory):
        raise TypeError(
            f"{what} is a {type(factory).__name__}, expected a callable returning a "
            f"{_label(returns)}"
        )
    obj = _call(factory, kwargs, what)
    if not isinstance(obj, returns):
        raise TypeError(f"{what} returned {type(obj).__name__}, expected a {_label(returns)}")
    return obj
