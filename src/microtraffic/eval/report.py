"""The evaluation report of a style sweep: ``metrics.json``, Fig.-4-style plots, a summary.

Learned drivers and the IDM baseline are shown side by side for each swept style parameter:
positive-ending ratio and mean speed against the parameter's value, as in the thesis's Fig. 4,
plus crash ratio, accepted entry gap, throughput and the surrogate safety measures
(:mod:`microtraffic.eval.safety`: shares of PETs and minimum TTCs under 1.5 s); ``safety.png``
draws their distributions, pooled over each sweep's values.

``metrics.json`` is strict JSON (a metric that could not be measured, NaN, is ``null``), so
any JSON reader can load it. Given the model's trained style ranges, rows whose value lies
outside them carry ``"extrapolated": true`` and are starred in the summary table.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from microtraffic.atomic import atomic_open
from microtraffic.eval.metrics import TrafficMetrics

Sweep = list[tuple[float, dict[str, TrafficMetrics]]]

PLOTTED = (
    ("positive_ratio", "positive-ending ratio"),
    ("mean_speed", "mean speed (m/s)"),
    ("crash_ratio", "crash ratio"),
    ("mean_entry_gap", "accepted entry gap (s)"),
    ("throughput_per_min", "throughput (veh/min/env)"),
    ("pet_below_1_5s", "PET < 1.5 s (share of passages)"),
    ("ttc_below_1_5s", "min TTC < 1.5 s (share of vehicles)"),
)
TABLE = ("positive_ratio", "crash_ratio", "timeout_ratio", "mean_speed", "mean_travel_time",
         "mean_entry_gap", "throughput_per_min", "mean_return", "pet_below_1_5s",
         "ttc_below_1_5s", "rear_end_share")


Ranges = Mapping[str, Sequence[float]]


def _extrapolated(key: str, value: float, ranges: Ranges | None) -> bool | None:
    """Whether ``value`` lies outside ``key``'s trained range; ``None`` if it is not known."""
    if ranges is None or key not in ranges:
        return None
    lo, hi = ranges[key]
    return not float(lo) <= value <= float(hi)


def _rows(sweep: Sweep, group: str, key: str | None = None,
          ranges: Ranges | None = None) -> list[dict[str, Any]]:
    rows = []
    for v, m in sweep:
        row = {"value": v, **m[group].to_dict()}
        ext = _extrapolated(key, v, ranges) if key is not None else None
        if ext is not None:
            row["extrapolated"] = ext
        rows.append(row)
    return rows


def strict_json(data: Any) -> Any:
    """``data`` with NaN and infinities as ``None``: strict JSON has no such numbers."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, Mapping):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    return data


def _write_json(path: Path, data: Any) -> None:
    with atomic_open(path, "w") as f:
        json.dump(strict_json(data), f, indent=2, allow_nan=False)


def _cell(x: Any, width: int) -> str:
    if isinstance(x, (int, float)) and math.isfinite(x):
        return f"{x:{width}.3f}"
    return f"{'-':>{width}s}"  # not measured (NaN), or not a number at all


def summary_table(results: Mapping[str, Mapping[str, Sweep]], group: str,
                  trained_ranges: Ranges | None = None) -> str:
    """A fixed-width table: one row per (sweep key, value, driver), full column names.

    With ``trained_ranges``, a value outside its key's range is starred (an extrapolation).
    """
    kw = max([len("style"), *map(len, results)])
    dw = max([len("driver"), *(len(d) for drivers in results.values() for d in drivers)])
    widths = [max(len(c), 8) for c in TABLE]
    head = f"{'style':>{kw}s} {'value':>7s} {'driver':>{dw}s} " + " ".join(
        f"{c:>{w}s}" for c, w in zip(TABLE, widths))
    lines = [head, "-" * len(head)]
    starred = []
    for key, drivers in results.items():
        by_driver = {d: _rows(s, group) for d, s in drivers.items()}
        for i in range(len(next(iter(by_driver.values())))):
            for driver, rows in by_driver.items():
                r = rows[i]
                star = "*" if _extrapolated(key, r["value"], trained_ranges) else " "
                cells = " ".join(_cell(r[c], w) for c, w in zip(TABLE, widths))
                lines.append(f"{key:>{kw}s} {r['value']:6.2f}{star} {driver:>{dw}s} {cells}")
                if star == "*" and key not in starred:
                    starred.append(key)
    if starred and trained_ranges is not None:
        spans = ", ".join(f"{k} [{float(trained_ranges[k][0]):g}, {float(trained_ranges[k][1]):g}]"
                          for k in starred)
        lines.append(f"* outside the trained range (extrapolation): {spans}")
    return "\n".join(lines)


def write_report(out_dir: str | Path, results: Mapping[str, Mapping[str, Sweep]], *,
                 group: str, meta: Mapping[str, Any] | None = None,
                 trained_ranges: Ranges | None = None,
                 capacity: Mapping[str, Sequence[Mapping[str, float]]] | None = None) -> Path:
    """Write ``metrics.json``, one PNG per swept key and ``summary.txt`` into ``out_dir``.

    ``results`` maps a swept key to ``{driver name: sweep}`` (drivers e.g. ``learned``,
    ``idm``). ``trained_ranges`` (:func:`microtraffic.eval.sweep.trained_ranges`) labels the
    rows outside them as extrapolation and shades the trained range in the plots.
    ``capacity`` maps a driver to its entry-capacity ramp
    (:func:`microtraffic.eval.capacity.entry_capacity`): stored under ``"capacity"`` and drawn
    beside HCM 2010's curve in ``capacity.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "group": group,
        "meta": dict(meta or {}),
        "sweeps": {key: {d: _rows(s, group, key, trained_ranges) for d, s in drivers.items()}
                   for key, drivers in results.items()},
    }
    if trained_ranges is not None:
        data["trained_ranges"] = {k: [float(trained_ranges[k][0]), float(trained_ranges[k][1])]
                                  for k in results if k in trained_ranges}
    if capacity:
        data["capacity"] = {d: [dict(r) for r in rows] for d, rows in capacity.items()}
    _write_json(out / "metrics.json", data)
    if capacity:
        _capacity_plot(plt, out / "capacity.png", capacity)
    cols = math.ceil(len(PLOTTED) / 2)
    for key, drivers in results.items():
        fig, grid = plt.subplots(2, cols, figsize=(4 * cols, 6.8))
        axes = list(grid.flat)
        for ax in axes[len(PLOTTED):]:
            ax.axis("off")
        for ax, (metric, label) in zip(axes, PLOTTED):
            for driver, sweep in drivers.items():
                rows = _rows(sweep, group)
                ax.plot([r["value"] for r in rows], [r[metric] for r in rows], marker="o",
                        label=driver)
            if trained_ranges is not None and key in trained_ranges and any(
                    _extrapolated(key, v, trained_ranges) for s in drivers.values() for v, _ in s):
                ax.axvspan(*map(float, trained_ranges[key]), color="0.92", zorder=0,
                           label="trained range")
            ax.set_xlabel(key.replace("_", " "))
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle(f"{group}: metrics against {key.replace('_', ' ')}")
        fig.tight_layout()
        fig.savefig(out / f"sweep_{key}.png", dpi=90)
        plt.close(fig)
    _safety_plot(plt, out / "safety.png", results, group)
    (out / "summary.txt").write_text(summary_table(results, group, trained_ranges) + "\n")
    return out


def capacity_table(capacity: Mapping[str, Sequence[Mapping[str, float]]]) -> str:
    """One line per (driver, demand level) of an entry-capacity ramp."""
    head = (f"{'driver':>8s} {'demand':>7s} {'circulating':>11s} {'capacity':>8s} "
            f"{'HCM 2010':>8s} {'vs HCM %':>8s} {'crashes':>7s} {'rear-end':>8s} "
            f"{'timeouts':>8s}")
    lines = [head, "-" * len(head)]
    for driver, rows in capacity.items():
        for r in rows:
            dev = 100 * (r["capacity"] - r["hcm"]) / r["hcm"]
            lines.append(f"{driver:>8s} {r['demand']:7.0f} {r['circulating']:11.0f} "
                         f"{r['capacity']:8.0f} {r['hcm']:8.0f} {dev:8.1f} "
                         f"{_cell(r['crash_ratio'], 7)} "
                         f"{_cell(r.get('rear_end_share', math.nan), 8)} "
                         f"{_cell(r['timeout_ratio'], 8)}")
    return "\n".join(lines)


def _capacity_plot(plt: Any, path: Path,
                   capacity: Mapping[str, Sequence[Mapping[str, float]]]) -> None:
    from microtraffic.eval.capacity import hcm_capacity

    fig, ax = plt.subplots(figsize=(5.5, 4))
    top = max([r["circulating"] for rows in capacity.values() for r in rows] + [800.0]) * 1.1
    xs = [top * i / 100 for i in range(101)]
    ax.plot(xs, [hcm_capacity(x) for x in xs], "k-", label="HCM 2010: 1130 exp(-0.001 v_c)")
    for driver, rows in capacity.items():
        ax.plot([r["circulating"] for r in rows], [r["capacity"] for r in rows], "o-",
                label=driver)
    ax.set_xlabel("circulating flow v_c (veh/h)")
    ax.set_ylabel("entry capacity (veh/h)")
    ax.set_title("Saturated entry of a single-lane roundabout", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _safety_plot(plt: Any, path: Path, results: Mapping[str, Mapping[str, Sweep]],
                 group: str) -> None:
    """Cumulative distributions of PET and minimum TTC per driver, pooled over each sweep's
    values (one row per swept key), with the 1.5 s conflict line."""
    import numpy as np

    from microtraffic.eval.safety import BIN, THRESHOLD

    keys = list(results)
    fig, axes = plt.subplots(len(keys), 2, figsize=(9, 3.4 * len(keys)), squeeze=False)
    for row, key in zip(axes, keys):
        for ax, (hist, label) in zip(row, (("pet_histogram", "PET at merges and crossings (s)"),
                                           ("min_ttc_histogram", "minimum TTC per vehicle (s)"))):
            for driver, sweep in results[key].items():
                counts = [getattr(m[group], hist) for _, m in sweep]
                counts = [c for c in counts if c]  # empty: not measured (no world)
                if not counts:
                    continue
                total = np.sum(np.array(counts), 0)
                if total.sum() == 0:
                    continue
                edges = np.arange(1, len(total) + 1) * BIN
                ax.step(edges, np.cumsum(total) / total.sum(), where="post", label=driver)
            ax.axvline(THRESHOLD, color="0.5", ls="--", lw=1)
            ax.set_xlabel(label)
            ax.set_ylabel("share at most")
            ax.set_title(f"{key.replace('_', ' ')} sweep, pooled", fontsize=9)
            ax.grid(alpha=0.3)
        row[0].legend()
    fig.suptitle(f"{group}: surrogate safety (dashed: 1.5 s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def sweep_keys(results: Mapping[str, Any]) -> Sequence[str]:
    return list(results)
