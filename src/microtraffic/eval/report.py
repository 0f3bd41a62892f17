"""The evaluation report of a style sweep: ``metrics.json``, Fig.-4-style plots, a summary.

Learned drivers and the IDM baseline are shown side by side for each swept style parameter:
positive-ending ratio and mean speed against the parameter's value, as in the thesis's Fig. 4,
plus crash ratio, accepted entry gap and throughput.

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
)
TABLE = ("positive_ratio", "crash_ratio", "timeout_ratio", "mean_speed", "mean_travel_time",
         "mean_entry_gap", "throughput_per_min", "mean_return")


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
                 trained_ranges: Ranges | None = None) -> Path:
    """Write ``metrics.json``, one PNG per swept key and ``summary.txt`` into ``out_dir``.

    ``results`` maps a swept key to ``{driver name: sweep}`` (drivers e.g. ``learned``,
    ``idm``). ``trained_ranges`` (:func:`microtraffic.eval.sweep.trained_ranges`) labels the
    rows outside them as extrapolation and shades the trained range in the plots.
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
    _write_json(out / "metrics.json", data)
    for key, drivers in results.items():
        fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4 * len(PLOTTED), 3.4))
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
    (out / "summary.txt").write_text(summary_table(results, group, trained_ranges) + "\n")
    return out


def sweep_keys(results: Mapping[str, Any]) -> Sequence[str]:
    return list(results)
