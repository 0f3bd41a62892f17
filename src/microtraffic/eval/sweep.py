"""Style sweeps: traffic metrics of a policy at fixed values of one style parameter.

For each value of the swept key, the style transform pins that key (``fixed``) and draws the
other style keys from their training ranges, as the thesis's Fig. 4 varies one parameter at a
time. The same sweep can be run for the IDM baseline, whose parameters follow the style
through :meth:`microtraffic.agents.IDMParams.from_style`.

A value outside the range the model was trained on (the style transform's ``ranges``) is
allowed but warned about (:class:`StyleExtrapolationWarning`): the policy never saw it, so its
metrics there are an extrapolation, and the report labels them so. NaN and inf are refused.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from microtraffic.envs import make_with_transforms
from microtraffic.eval.metrics import TrafficMetrics, traffic_metrics

__all__ = ["style_sweep", "baseline_drivers", "check_sweep", "check_sweep_values",
           "parse_sweep", "trained_ranges", "StyleExtrapolationWarning"]


def baseline_drivers(env_name: str) -> tuple[str, dict[str, Any]]:
    """The baseline column of env ``env_name``: ``(label, env kwargs)``.

    microtraffic's own envs: ``("idm", {})``, the IDM + gap-acceptance drivers of
    :class:`~microtraffic.agents.IDMPolicy` in the learner slots. An env plugin whose world
    has rule-based drivers of its own names them on its factory, ``factory.baseline_drivers =
    (label, kwargs)``: with those kwargs the env drives its learner slots itself and ignores
    the actions (the SUMO plugin: ``("sumo", {"drivers": "sumo"})``).
    """
    from microtraffic import plugins

    own = getattr(plugins.load(plugins.ENVS, env_name), "baseline_drivers", None)
    if own is None:
        return "idm", {}
    label, kwargs = own
    return str(label), dict(kwargs)


class _IdleActions(TensorDictModuleBase):
    """Writes the zero action of every group: for envs whose own drivers ignore it."""

    def __init__(self, env: Any) -> None:
        super().__init__()
        self.action_spec = env.full_action_spec
        self.in_keys: list[Any] = []
        self.out_keys = list(self.action_spec.keys(True, True))

    def forward(self, tensordict: Any) -> Any:
        return tensordict.update(self.action_spec.zero())


class StyleExtrapolationWarning(UserWarning):
    """A swept style value outside the range the model was trained on."""


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"aggressiveness=0,0.5,1"`` -> ``("aggressiveness", [0.0, 0.5, 1.0])``."""
    key, sep, raw = text.partition("=")
    try:
        values = [float(v) for v in raw.split(",") if v.strip()]
    except ValueError:
        values = []
    if not sep or not key or not values:
        raise ValueError(f"--sweep {text!r}: expected KEY=V1,V2,... e.g. aggressiveness=0,0.5,1")
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"--sweep {text!r}: {v} is not a finite number; expected finite "
                             "values, e.g. aggressiveness=0,0.5,1")
    return key, values


def _style_kwargs(env_spec: Mapping[str, Any]) -> dict[str, Any] | None:
    for name, kwargs in env_spec.get("transforms", []):
        if name == "style":
            return dict(kwargs)
    return None


def check_sweep(env_spec: Mapping[str, Any], key: str) -> None:
    """Refuse a sweep over a style the model was not trained with."""
    from microtraffic.transforms.style import STYLE_KEYS

    style = _style_kwargs(env_spec)
    if style is None:
        raise ValueError(
            f"cannot sweep {key!r}: the model was trained without the style transform"
        )
    trained = [k for k in STYLE_KEYS if k not in style.get("fixed", {})]
    if key not in trained:
        raise ValueError(
            f"cannot sweep {key!r}: the model was trained with styles {trained}, not {key!r}"
        )


def trained_ranges(env_spec: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """``{style key: (low, high)}`` the model drew its styles from during training.

    The style transform's defaults overridden by the recipe's ``ranges``; keys pinned with
    ``fixed`` were not trained over and are left out. Empty without the style transform.
    """
    from microtraffic.transforms.style import DEFAULT_RANGES, STYLE_KEYS

    style = _style_kwargs(env_spec)
    if style is None:
        return {}
    ranges = {**DEFAULT_RANGES, **dict(style.get("ranges") or {})}
    fixed = style.get("fixed") or {}
    return {k: (float(ranges[k][0]), float(ranges[k][1])) for k in STYLE_KEYS if k not in fixed}


def check_sweep_values(env_spec: Mapping[str, Any], key: str, values: Sequence[float]) -> list[str]:
    """Check a sweep before running it: one message per value outside the trained range.

    Raises ``ValueError`` for a key the model was not trained over (:func:`check_sweep`) and
    for a value that is not a finite number; an empty list means no extrapolation.
    """
    check_sweep(env_spec, key)
    lo, hi = trained_ranges(env_spec)[key]
    messages = []
    for value in values:
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"sweep {key}={value!r}: expected a finite number")
        if not lo <= v <= hi:
            messages.append(f"sweep {key}={v:g} is outside the trained range [{lo:g}, {hi:g}]: "
                            "its metrics are an extrapolation")
    return messages


def _env(env_spec: Mapping[str, Any], key: str, value: float, seed: int, num_envs: int,
         extra: Mapping[str, Any] | None = None):
    style = _style_kwargs(env_spec) or {}
    style = {**style, "fixed": {**style.get("fixed", {}), key: value}, "seed": seed}
    transforms = [(n, style if n == "style" else kw) for n, kw in env_spec["transforms"]]
    kwargs = {**env_spec["kwargs"], "num_envs": num_envs, "seed": seed, **(extra or {})}
    return make_with_transforms(env_spec["name"], transforms=transforms, **kwargs)


def style_sweep(
    env_spec: Mapping[str, Any],
    actors: Sequence[TensorDictModuleBase] | None,
    key: str,
    values: Sequence[float],
    *,
    steps: int = 1000,
    num_envs: int = 16,
    seed: int = 0,
    idm: bool = False,
    deterministic: bool = True,
) -> list[tuple[float, dict[str, TrafficMetrics]]]:
    """Metrics per swept value, for the learned ``actors`` or (``idm=True``) the env's
    baseline drivers (:func:`baseline_drivers`: IDM on microtraffic's own envs).

    ``env_spec`` is ``{"name", "kwargs", "transforms"}`` as stored in a checkpoint's meta;
    ``deterministic`` as in :func:`~microtraffic.eval.metrics.traffic_metrics`. A value outside
    the trained range warns (:class:`StyleExtrapolationWarning`, learned actors only: the IDM
    baseline was not trained); a non-finite one is a ``ValueError`` before anything runs.
    """
    messages = check_sweep_values(env_spec, key, values)
    if not idm:
        for message in messages:
            warnings.warn(message, StyleExtrapolationWarning, stacklevel=2)
    if not idm and not actors:
        raise ValueError("style_sweep needs actors unless idm=True")
    own = baseline_drivers(env_spec["name"])[1] if idm else {}
    out = []
    for value in values:
        torch.manual_seed(seed)
        env = _env(env_spec, key, float(value), seed, num_envs, own)
        try:
            if idm and own:  # the env's own drivers: the actions are ignored
                policy: TensorDictModuleBase = _IdleActions(env)
            elif idm:
                from microtraffic.agents import IDMParams, IDMPolicy

                style = {"aggressiveness": 0.5, "target_speed": None, key: float(value)}
                policy = IDMPolicy(env.base_env, IDMParams.from_style(**style))
            else:
                policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
            metrics = traffic_metrics(env, policy, steps, deterministic=deterministic)
        finally:
            env.close()  # an env may hold a simulator process (one per process for SUMO)
        out.append((float(value), metrics))
    return out
