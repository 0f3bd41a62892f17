"""The evaluation report of a style sweep: ``metrics.json``, Fig.-4-style plots, a summary.

Learned drivers and the IDM baseline are shown side by side for each swept style parameter:
positive-ending ratio and mean speed against the parameter's value, as in the thesis's Fig. 4,
plus crash ratio, accepted entry gap and throughput.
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
         "mean_entry_gap", "throughput_per_min")


def _rows(sweep: Sweep, group: str) -> list[dict[str, Any]]:
    return [{"value": v, **m[group].to_dict()} for v, m in sweep]


def _write_json(path: Path, data: Any) -> None:
    with atomic_open(path, "w") as f:
        json.dump(data, f, indent=2, allow_nan=True)


def summary_table(results: Mapping[str, Mapping[str, Sweep]], group: str) -> str:
    """A fixed-width table: one row per (sweep key, value, driver)."""
    head = f"{'style':>16s} {'value':>6s} {'driver':>8s} " + " ".join(
        f"{c[:12]:>12s}" for c in TABLE)
    lines = [head, "-" * len(head)]
    for key, drivers in results.items():
        by_driver = {d: _rows(s, group) for d, s in drivers.items()}
        for i in range(len(next(iter(by_driver.values())))):
            for driver, rows in by_driver.items():
                r = rows[i]
                cells = " ".join(
                    f"{r[c]:12.3f}" if not math.isnan(r[c]) else f"{'-':>12s}" for c in TABLE)
                lines.append(f"{key:>16s} {r['value']:6.2f} {driver:>8s} {cells}")
    return "\n".join(lines)


def write_report(out_dir: str | Path, results: Mapping[str, Mapping[str, Sweep]], *,
                 group: str, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``metrics.json``, one PNG per swept key and ``summary.txt`` into ``out_dir``.

    ``results`` maps a swept key to ``{driver name: sweep}`` (drivers e.g. ``learned``,
    ``idm``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "group": group,
        "meta": dict(meta or {}),
        "sweeps": {key: {d: _rows(s, group) for d, s in drivers.items()}
                   for key, drivers in results.items()},
    }
    _write_json(out / "metrics.json", data)
    for key, drivers in results.items():
        fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4 * len(PLOTTED), 3.4))
        for ax, (metric, label) in zip(axes, PLOTTED):
            for driver, sweep in drivers.items():
                rows = _rows(sweep, group)
                ax.plot([r["value"] for r in rows], [r[metric] for r in rows], marker="o",
                        label=driver)
            ax.set_xlabel(key.replace("_", " "))
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle(f"{group}: metrics against {key.replace('_', ' ')}")
        fig.tight_layout()
        fig.savefig(out / f"sweep_{key}.png", dpi=90)
        plt.close(fig)
    (out / "summary.txt").write_text(summary_table(results, group) + "\n")
    return out


def sweep_keys(results: Mapping[str, Any]) -> Sequence[str]:
    return list(results)
