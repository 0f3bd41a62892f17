"""Style sweeps: traffic metrics of a policy at fixed values of one style parameter.

For each value of the swept key, the style transform pins that key (``fixed``) and draws the
other style keys from their training ranges, as the thesis's Fig. 4 varies one parameter at a
time. The same sweep can be run for the IDM baseline, whose parameters follow the style
through :meth:`microtraffic.agents.IDMParams.from_style`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from microtraffic.envs import make_with_transforms
from microtraffic.eval.metrics import TrafficMetrics, traffic_metrics

__all__ = ["style_sweep", "check_sweep", "parse_sweep"]


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"aggressiveness=0,0.5,1"`` -> ``("aggressiveness", [0.0, 0.5, 1.0])``."""
    key, sep, raw = text.partition("=")
    try:
        values = [float(v) for v in raw.split(",") if v.strip()]
    except ValueError:
        values = []
    if not sep or not key or not values:
        raise ValueError(f"--sweep {text!r}: expected KEY=V1,V2,... e.g. aggressiveness=0,0.5,1")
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


def _env(env_spec: Mapping[str, Any], key: str, value: float, seed: int, num_envs: int):
    style = _style_kwargs(env_spec) or {}
    style = {**style, "fixed": {**style.get("fixed", {}), key: value}, "seed": seed}
    transforms = [(n, style if n == "style" else kw) for n, kw in env_spec["transforms"]]
    kwargs = {**env_spec["kwargs"], "num_envs": num_envs, "seed": seed}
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
    """Metrics per swept value, for the learned ``actors`` or (``idm=True``) the IDM baseline.

    ``env_spec`` is ``{"name", "kwargs", "transforms"}`` as stored in a checkpoint's meta;
    ``deterministic`` as in :func:`~microtraffic.eval.metrics.traffic_metrics`.
    """
    check_sweep(env_spec, key)
    out = []
    for value in values:
        torch.manual_seed(seed)
        env = _env(env_spec, key, float(value), seed, num_envs)
        if idm:
            from microtraffic.agents import IDMParams, IDMPolicy

            style = {"aggressiveness": 0.5, "target_speed": None, key: float(value)}
            policy: TensorDictModuleBase = IDMPolicy(env.base_env, IDMParams.from_style(**style))
        else:
            if not actors:
                raise ValueError("style_sweep needs actors unless idm=True")
            policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
        out.append((float(value), traffic_metrics(env, policy, steps, deterministic=deterministic)))
    return out
