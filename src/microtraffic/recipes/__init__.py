"""Recipes: a run (env, transforms, nets, A3C options, budget) as plain data.

A recipe is a dict such as ``{"env": {"name": "roundabout", "kwargs": {...}, "transforms":
[["style", {...}]]}, "nets": {"factory": "auto", "hidden": [64, 64], "share_params": true},
"a3c": {"n_steps": 10, ...}, "budget": {"seconds": 240}}``. Shipped recipes are TOML files in
this package (:func:`load_recipe`, ``microtraffic train --recipe NAME``); the CLI, the Makefile,
the benchmarks and the tests read the same file. A checkpoint stores the env and nets part in
its ``meta`` (its A3C options in ``config``), and the functions here turn them back into
picklable factories; :func:`load_policy` turns a checkpoint back into its trained actors (the
CLI, the tutorials and the evaluation all load policies through it).
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase

from microtraffic import envs, nets

NETS_FACTORIES = ("auto", "mlp", "multiagent-mlp", "raster")
SECTIONS = ("env", "nets", "a3c", "budget")
BUDGET_KEYS = ("frames", "seconds")
NETS_KEYS = ("factory", "hidden", "activation", "share_params", "style_film")


def available_recipes() -> list[str]:
    """Names of the recipes shipped with the package."""
    return sorted(p.name[: -len(".toml")] for p in resources.files(__name__).iterdir()
                  if p.name.endswith(".toml"))


def load_recipe(name_or_path: str | os.PathLike[str]) -> dict[str, Any]:
    """A shipped recipe by name (``"roundabout"``) or a TOML file by path, checked.

    Returns ``{"name", "env": {"name", "kwargs", "transforms": [[name, kwargs], ...]}, "nets",
    "a3c", "budget"}``; unknown sections, nets keys, A3C options or budget keys are errors.
    """
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"no recipe file at {str(path)!r}")
        text, label = path.read_text(), str(path)
    else:
        name = str(name_or_path)
        if name not in available_recipes():
            raise ValueError(f"unknown recipe {name!r}; shipped: {available_recipes()} (or pass "
                             "the path of a .toml file)")
        text, label = (resources.files(__name__) / f"{name}.toml").read_text(), name
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"recipe {label!r} is not valid TOML: {err}") from None
    return _checked(raw, label)


def _checked(raw: dict[str, Any], label: str) -> dict[str, Any]:
    from microtraffic.a3c.config import A3CConfig

    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ValueError(f"recipe {label!r}: unknown section(s) {unknown}; expected {SECTIONS}")
    env = dict(raw.get("env", {}))
    if "name" not in env:
        raise ValueError(f"recipe {label!r}: [env] needs a name (an env plugin, e.g. roundabout)")
    transforms = []
    for t in env.get("transforms", []):
        if not isinstance(t, Mapping) or "name" not in t:
            raise ValueError(f"recipe {label!r}: each [[env.transforms]] needs a name, got {t!r}")
        transforms.append([t["name"], dict(t.get("kwargs", {}))])
    bad = sorted(set(raw.get("nets", {})) - set(NETS_KEYS))
    if bad:
        raise ValueError(f"recipe {label!r}: unknown [nets] key(s) {bad}; expected some of "
                         f"{list(NETS_KEYS)}")
    fields = set(A3CConfig.__dataclass_fields__) - {"total_frames", "max_seconds"}
    a3c = dict(raw.get("a3c", {}))
    bad = sorted(set(a3c) - fields)
    if bad:
        raise ValueError(f"recipe {label!r}: unknown [a3c] option(s) {bad}; expected some of "
                         f"{sorted(fields)} (the budget goes in [budget])")
    budget = dict(raw.get("budget", {}))
    bad = sorted(set(budget) - set(BUDGET_KEYS))
    if bad:
        raise ValueError(f"recipe {label!r}: unknown [budget] key(s) {bad}; expected some of "
                         f"{list(BUDGET_KEYS)}")
    return {"name": label,
            "env": {"name": env["name"], "kwargs": dict(env.get("kwargs", {})),
                    "transforms": transforms},
            "nets": dict(raw.get("nets", {})), "a3c": a3c, "budget": budget}


def env_factory(recipe: Mapping[str, Any]) -> Callable[[], EnvBase]:
    spec = recipe["env"]
    return functools.partial(envs.make_with_transforms, spec["name"],
                             transforms=[tuple(t) for t in spec.get("transforms", [])],
                             **spec["kwargs"])


def is_multiagent(env: EnvBase) -> bool:
    return "reward" not in env.reward_keys


def _auto(env: EnvBase, hidden: tuple[int, ...], activation: str, share_params: bool,
          style_film: bool = False) -> Any:
    if is_multiagent(env):
        return nets.traffic_actor_critic(env, share_params=share_params, hidden=hidden,
                                         style_film=style_film)
    if style_film:
        raise ValueError("style_film = true is for multi-agent traffic envs with the style "
                         "transform")
    return nets.mlp_actor_critic(env, hidden=hidden, activation=activation)


def nets_factory(recipe: Mapping[str, Any]) -> Callable[[EnvBase], Any]:
    spec = recipe["nets"]
    name = spec.get("factory", "auto")
    hidden = tuple(spec.get("hidden", (64, 64)))
    activation = spec.get("activation", "tanh")
    share = bool(spec.get("share_params", True))
    film = bool(spec.get("style_film", False))
    if film and name not in ("auto", "multiagent-mlp"):
        raise ValueError(f"style_film = true needs the nets factory 'auto' or "
                         f"'multiagent-mlp', got {name!r}")
    if name == "auto":
        return functools.partial(_auto, hidden=hidden, activation=activation, share_params=share,
                                 style_film=film)
    if name == "mlp":
        return functools.partial(nets.mlp_actor_critic, hidden=hidden, activation=activation)
    if name == "multiagent-mlp":
        return functools.partial(nets.multiagent_mlp_actor_critic, hidden=hidden,
                                 activation=activation, share_params=share, style_film=film)
    if name == "raster":
        return functools.partial(nets.raster_actor_critic, share_params=share)
    raise ValueError(f"unknown nets factory {name!r}; expected one of {list(NETS_FACTORIES)}")


@dataclass
class Policy:
    """A trained policy as its checkpoint describes it."""

    actors: dict[str, TensorDictModuleBase]  # by group; a single-agent env's under ""
    env: EnvBase  # the env the actors were built for
    checkpoint: dict[str, Any]  # the loaded checkpoint (nets, counters, config, meta)

    @property
    def recipe(self) -> dict[str, Any]:
        return self.checkpoint["meta"]

    @property
    def module(self) -> TensorDictModuleBase:
        """One module acting for every group (the single actor of a single-agent env)."""
        actors = list(self.actors.values())
        return actors[0] if len(actors) == 1 else TensorDictSequential(*actors)

    def env_spec(self, **overrides: Any) -> dict[str, Any]:
        """The recipe's env (name, kwargs, transforms), with ``overrides`` of its kwargs
        (merged by :func:`override_kwargs`)."""
        spec = self.recipe["env"]
        return {**spec, "kwargs": override_kwargs(spec["name"], spec["kwargs"], overrides)}


def override_kwargs(env_name: str, kwargs: Mapping[str, Any],
                    overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``kwargs`` of env ``env_name`` with ``overrides``. An override that names one layout
    (the factory's ``layout_kwargs``, e.g. the roundabout's ``arms``) replaces a layout draw
    of ``kwargs`` (``draw``, ``layouts``, ``layout_seed``), unless it sets ``draw`` itself:
    asking for four arms means that roundabout, not four-armed draws. Likewise an override
    of ``obs_mode`` to another mode than ``"features"`` drops the options that only features
    have (the factory's ``feature_kwargs``, e.g. ``leader_braking``) unless it sets them."""
    from microtraffic import plugins

    merged = {**kwargs, **overrides}
    factory = None
    if overrides.get("obs_mode", "features") != "features":
        factory = plugins.load(plugins.ENVS, env_name)
        for key in getattr(factory, "feature_kwargs", ()):
            if key not in overrides:
                merged.pop(key, None)
    if "draw" in overrides or not kwargs.get("draw"):
        return merged
    factory = factory or plugins.load(plugins.ENVS, env_name)
    layout_keys = set(getattr(factory, "layout_kwargs", ()))
    if layout_keys & set(overrides):
        for key in ("draw", "layouts", "layout_seed"):
            if key not in overrides:
                merged.pop(key, None)
    return merged


def env_spec_of(checkpoint: Mapping[str, Any], **overrides: Any) -> dict[str, Any]:
    """A checkpoint's env spec with ``overrides`` of its kwargs (checked: it has a recipe;
    merged by :func:`override_kwargs`)."""
    recipe = checkpoint.get("meta", {})
    if "env" not in recipe or "nets" not in recipe:
        raise ValueError("the checkpoint holds no env/nets recipe to rebuild from (it was not "
                         "written by microtraffic train or with a recipe in meta)")
    spec = recipe["env"]
    return {**spec, "kwargs": override_kwargs(spec["name"], spec["kwargs"], overrides)}


def load_policy(checkpoint: str | os.PathLike[str] | Mapping[str, Any],
                env: EnvBase | None = None, **env_overrides: Any) -> Policy:
    """The trained actors of ``checkpoint`` (a path or a loaded checkpoint).

    They are built by the recipe's nets factory for ``env``, or for the recipe's env with
    ``env_overrides`` of its kwargs (another layout, density, lane count, ...), then loaded
    with the checkpoint's weights; a checkpoint whose groups or shapes do not fit is a
    ``ValueError``.
    """
    from microtraffic.a3c.checkpoint import load_checkpoint, load_nets
    from microtraffic.a3c.sync import ActorCritic, as_learner_nets

    data = dict(checkpoint) if isinstance(checkpoint, Mapping) else load_checkpoint(checkpoint)
    spec = env_spec_of(data, **env_overrides)
    if env is None:
        env = env_factory({"env": spec})()
    built = as_learner_nets(nets_factory(data["meta"])(env))
    if set(built) != set(data["nets"]):
        raise ValueError(f"checkpoint nets {sorted(data['nets'])} do not match the env's "
                         f"groups {sorted(built)}")
    for key, (actor, critic) in built.items():
        load_nets(ActorCritic(actor, critic), data["nets"][key], f"nets of {key or 'the policy'!r}")
    return Policy({key: actor for key, (actor, _) in built.items()}, env, data)
