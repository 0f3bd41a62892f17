"""Evaluate a microtraffic checkpoint inside SUMO: learned drivers against SUMO's drivers.

:func:`evaluate` loads a checkpoint with :func:`microtraffic.recipes.load_policy` for a SUMO
env wrapped in the checkpoint's own transforms (its style transform included), and runs, on
the same demand (same seed, same arrival stream, same number of slots):

* ``sumo``: SUMO's drivers alone -- the slots driven by SUMO, with the styles the transform
  draws mapped onto vTypes (:mod:`microtraffic_sumo.vtypes`): the baseline column;
* ``learned``: the learned drivers alone;
* ``mixed``: learned drivers among SUMO drivers (``mixed=(learners, sumo_drivers)`` slots).

Each run is measured twice: by microtraffic's :func:`~microtraffic.eval.traffic_metrics`
(positive endings, crashes, speed, entry gaps, throughput, returns of the slot vehicles) and
by SUMO itself (tripinfo, collisions, SSM: :func:`microtraffic_sumo.outputs.summarise`). The
report is microtraffic's (:func:`microtraffic.eval.report.write_report`: ``metrics.json``,
plots, ``summary.txt``), with SUMO's measurements in ``metrics.json``'s ``meta`` and in
``sumo_metrics.json``, and ``transfer.md``, the table of the three runs side by side.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from microtraffic import plugins
from microtraffic.eval.metrics import TrafficMetrics, traffic_metrics
from microtraffic.eval.report import strict_json, summary_table, write_report
from microtraffic.eval.sweep import check_sweep_values, trained_ranges
from microtraffic.recipes import env_spec_of, load_policy
from microtraffic_sumo.outputs import PET_CRITICAL, TTC_CRITICAL, summarise

__all__ = ["evaluate", "DRIVERS", "env_kwargs_for_sumo"]

DRIVERS = ("sumo", "learned", "mixed")
NO_SWEEP = "styles"  # the report's key when styles are drawn from the trained ranges


def _load(checkpoint: str | os.PathLike[str] | Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    from microtraffic.a3c.checkpoint import load_checkpoint

    if isinstance(checkpoint, Mapping):
        return dict(checkpoint), "<checkpoint data>"
    if str(checkpoint) == "pretrained":
        from microtraffic.pretrained import pretrained_path

        path = pretrained_path()
        return load_checkpoint(path), f"pretrained:{path.name}"
    return load_checkpoint(checkpoint), str(checkpoint)


def env_kwargs_for_sumo(env_name: str, kwargs: Mapping[str, Any]) -> tuple[dict[str, Any],
                                                                            list[str]]:
    """A checkpoint's env kwargs that the SUMO env ``env_name`` takes (``num_envs`` is 1
    there), and the names it had to drop (e.g. microtraffic layout or raster options)."""
    factory = plugins.load(plugins.ENVS, env_name)
    accepted = set(plugins.accepted_kwargs(factory) or ())
    kept = {k: v for k, v in kwargs.items() if k in accepted and k != "num_envs"}
    dropped = sorted(k for k in kwargs if k not in kept and k != "num_envs")
    return kept, dropped


def _transforms(spec: Mapping[str, Any], key: str | None, value: float | None,
                seed: int) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for name, kwargs in spec.get("transforms", []):
        kw = dict(kwargs)
        if name == "style":
            kw["seed"] = seed
            if key is not None:
                kw["fixed"] = {**kw.get("fixed", {}), key: float(value)}  # type: ignore[arg-type]
        out.append((name, kw))
    return out


def _run(data: dict[str, Any], env_name: str, kwargs: dict[str, Any], transforms: list,
         steps: int, seed: int, deterministic: bool, outputs: Path
         ) -> tuple[TrafficMetrics, dict[str, Any]]:
    from microtraffic.envs import make_with_transforms

    torch.manual_seed(seed)
    env = make_with_transforms(env_name, transforms, seed=seed, outputs=str(outputs), **kwargs)
    try:
        policy = load_policy(data, env=env)
        group = next(iter(policy.actors))
        metrics = traffic_metrics(env, policy.module, steps, deterministic=deterministic)[group]
        base = env.base_env if hasattr(env, "base_env") else env
        extra = {"untracked": base.untracked, "lost_arrivals": base.lost}
    finally:
        env.close()  # SUMO completes its output files
    sumo = summarise(base.output_files())
    sumo.update(extra)
    return metrics, sumo


def evaluate(
    checkpoint: str | os.PathLike[str] | Mapping[str, Any] = "pretrained",
    steps: int = 1000,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    env_name: str = "sumo-roundabout",
    sweep: Mapping[str, Sequence[float]] | None = None,
    slots: int | None = None,
    mixed: tuple[int, int] = (4, 4),
    drivers: Sequence[str] = DRIVERS,
    seed: int = 0,
    deterministic: bool = True,
    env_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` (a path, loaded data, or ``"pretrained"``) in SUMO for
    ``steps`` decisions per run and write the report into ``out_dir``.

    ``sweep`` (``{"aggressiveness": [0, 0.5, 1]}``) pins one style key per run as
    ``microtraffic evaluate --sweep`` does; without it styles are drawn from the trained
    ranges (one row, keyed ``"styles"``). ``slots`` is the learner slots of the ``sumo`` and
    ``learned`` runs (default: the checkpoint's), ``mixed`` the (learner, SUMO driver) slots
    of the ``mixed`` run. Returns ``{"report": folder, "results": ..., "sumo": ...}``.
    """
    if steps < 1:
        raise ValueError(f"steps={steps!r}; expected a positive integer")
    bad = sorted(set(drivers) - set(DRIVERS))
    if bad or not drivers:
        raise ValueError(f"drivers {list(drivers)!r}: expected some of {list(DRIVERS)}")
    data, source = _load(checkpoint)
    spec = env_spec_of(data)
    if not any(name == "style" for name, _ in spec.get("transforms", [])):
        raise ValueError("the checkpoint was trained without the style transform; SUMO's "
                         "drivers get their vTypes from it")
    kwargs, dropped = env_kwargs_for_sumo(env_name, {**spec["kwargs"], **(env_overrides or {})})
    typologies = dict(kwargs.pop("typologies", None) or {"car": 8})
    group = next(iter(typologies))
    n_slots = int(slots if slots is not None else typologies[group])
    ranges = trained_ranges(spec)
    sweeps: list[tuple[str | None, list[float]]] = []
    for key, values in (sweep or {}).items():
        check_sweep_values(spec, key, values)
        sweeps.append((key, [float(v) for v in values]))
    if not sweeps:
        sweeps = [(None, [0.0])]
    out = Path(out_dir) if out_dir is not None else (
        Path("runs") / "sumo-eval" if source.startswith("pretrained") or source.startswith("<")
        else Path(str(checkpoint)).parent / "report-sumo")
    runs = {"sumo": dict(drivers="sumo", typologies={group: n_slots}, background=0),
            "learned": dict(drivers="learned", typologies={group: n_slots}, background=0),
            "mixed": dict(drivers="learned", typologies={group: int(mixed[0])},
                          background=int(mixed[1]))}
    results: dict[str, dict[str, list[tuple[float, dict[str, TrafficMetrics]]]]] = {}
    sumo: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for key, values in sweeps:
        label = key or NO_SWEEP
        results[label], sumo[label] = {}, {}
        for driver in drivers:
            rows, srows = [], []
            for value in values:
                where = out / "sumo" / f"{label}-{value:g}-{driver}"
                m, s = _run(data, env_name, {**kwargs, **runs[driver]},
                            _transforms(spec, key, value, seed), steps, seed, deterministic,
                            where)
                rows.append((value, {group: m}))
                srows.append({"value": value, **s})
            results[label][driver] = rows
            sumo[label][driver] = srows
    meta = {"checkpoint": source, "env": env_name, "steps": steps, "seed": seed,
            "actions": "mode" if deterministic else "sampled",
            "runs": {d: {k: v for k, v in runs[d].items()} for d in drivers},
            "env_kwargs": kwargs, "dropped_env_kwargs": dropped,
            "styles": "pinned per row" if sweep else "drawn from the trained ranges",
            "sumo": sumo}
    write_report(out, results, group=group, meta=meta,
                 trained_ranges={k: v for k, v in ranges.items() if sweep and k in sweep})
    (out / "sumo_metrics.json").write_text(json.dumps(strict_json(sumo), indent=2, allow_nan=False))
    table = transfer_table(results, sumo, group)
    (out / "transfer.md").write_text(table + "\n")
    return {"report": out, "results": results, "sumo": sumo, "table": table,
            "summary": summary_table(results, group)}


def _fmt(x: Any, digits: int = 3) -> str:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return "-" if x is None else str(x)
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def transfer_table(results: Mapping[str, Mapping[str, Sequence[tuple[float, Any]]]],
                   sumo: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]],
                   group: str) -> str:
    """A Markdown table: one row per run, microtraffic's metrics of the slot vehicles and
    SUMO's of each class."""
    head = ("| style | value | drivers | vehicles ended | positive-ending | crashes | timeouts "
            "| mean speed (m/s) | travel time (s) | SUMO time loss (s) | SUMO waiting (s) "
            f"| SUMO collisions | conflicts TTC < {TTC_CRITICAL:g} s | PET < {PET_CRITICAL:g} s "
            "|")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for key, drivers in results.items():
        for driver, rows in drivers.items():
            for (value, metrics), s in zip(rows, sumo[key][driver]):
                m = metrics[group]
                cls = "sumo" if driver == "sumo" else "learned"
                ssm = s[cls]["ssm"]
                lines.append(
                    f"| {key} | {value:g} | {driver} | {m.ended} | {_fmt(m.positive_ratio)} "
                    f"| {m.crashed} ({_fmt(100 * m.crash_ratio, 1)} %) | {m.timed_out} "
                    f"| {_fmt(m.mean_speed, 2)} | {_fmt(m.mean_travel_time, 1)} "
                    f"| {_fmt(s[cls]['mean_time_loss'], 1)} "
                    f"| {_fmt(s[cls]['mean_waiting_time'], 1)} | {s['collisions']['total']} "
                    f"| {ssm[f'ttc_below_{TTC_CRITICAL:g}s']} "
                    f"| {ssm[f'pet_below_{PET_CRITICAL:g}s']} |")
    return "\n".join(lines)
