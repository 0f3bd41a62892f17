"""Roundabout drivers trained from scratch on a fixed wall-clock budget, then a style sweep.

Trains multi-agent A3C (features mode, parameter sharing, driving styles, 2 workers: the
shipped ``roundabout`` recipe) on the built-in roundabout for ``--minutes`` (default 30),
evaluates the learned drivers (the mode of the policy) and the IDM baseline on the same
aggressiveness and target-speed sweeps, prints the table, and checks the targets of the issue
that asked for it:

* positive-ending ratio >= 0.99 at every aggressiveness in [0, 1] (the paper: 0.985-1.0);
* crash ratio <= 0.5 %;
* mean speed increasing with aggressiveness and with target speed;
* accepted entry gaps shrinking as aggressiveness grows;
* learned throughput >= the IDM baseline's at an equal or lower crash ratio.

Usage: ``python benchmarks/roundabout_learning.py [--minutes 30] [--out runs/bench-roundabout]``.
Not a timed test: it prints what it measured and which targets were met or missed.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch

from microtraffic.cli import main as cli

AGGR = [0.0, 0.25, 0.5, 0.75, 1.0]
SPEEDS = [4.5, 5.5, 6.5, 7.5, 8.5]


def _increasing(xs: list[float]) -> bool:
    """Rank correlation with the sweep order is positive and the ends are ordered."""
    n = len(xs)
    ranks = sorted(range(n), key=lambda i: xs[i])
    r = [0] * n
    for pos, i in enumerate(ranks):
        r[i] = pos
    mean = (n - 1) / 2
    cov = sum((i - mean) * (r[i] - mean) for i in range(n))
    return cov > 0 and xs[-1] > xs[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench-roundabout"))
    parser.add_argument("--steps", type=int, default=1500, help="evaluation world steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    start = time.perf_counter()
    # the shipped roundabout recipe (main job and pretrained model)
    cli(["train", "--recipe", "roundabout", "--seconds", str(args.minutes * 60),
         "--seed", str(args.seed), "--out", str(args.out), "--no-progress"])
    print(f"trained for {time.perf_counter() - start:.0f} s")
    report = args.out / "report"
    cli(["evaluate", str(args.out / "checkpoint.pt"), "--steps", str(args.steps),
         "--num-envs", "16", "--seed", str(args.seed + 1), "--report", str(report),
         "--sweep", "aggressiveness=" + ",".join(map(str, AGGR)),
         "--sweep", "target_speed=" + ",".join(map(str, SPEEDS))])

    import json

    data = json.loads((report / "metrics.json").read_text())["sweeps"]
    learned_a = data["aggressiveness"]["learned"]
    idm_a = data["aggressiveness"]["idm"]
    learned_v = data["target_speed"]["learned"]
    crash = max(r["crash_ratio"] for r in learned_a + learned_v)
    thr_l = sum(r["throughput_per_min"] for r in learned_a) / len(learned_a)
    thr_i = sum(r["throughput_per_min"] for r in idm_a) / len(idm_a)
    crash_i = max(r["crash_ratio"] for r in idm_a)
    checks = [
        ("positive-ending ratio >= 0.99 at every aggressiveness",
         min(r["positive_ratio"] for r in learned_a) >= 0.99,
         f"min {min(r['positive_ratio'] for r in learned_a):.3f}"),
        ("crash ratio <= 0.5 %", crash <= 0.005, f"max {crash:.4f}"),
        ("mean speed increases with aggressiveness",
         _increasing([r["mean_speed"] for r in learned_a]),
         " -> ".join(f"{r['mean_speed']:.2f}" for r in learned_a)),
        ("mean speed increases with target speed",
         _increasing([r["mean_speed"] for r in learned_v]),
         " -> ".join(f"{r['mean_speed']:.2f}" for r in learned_v)),
        ("accepted entry gap shrinks with aggressiveness",
         _increasing([-r["mean_entry_gap"] for r in learned_a]),
         " -> ".join(f"{r['mean_entry_gap']:.2f}" for r in learned_a)),
        ("throughput >= IDM's at an equal or lower crash ratio",
         thr_l >= thr_i and crash <= crash_i,
         f"learned {thr_l:.2f} veh/min (crash {crash:.3f}) vs IDM {thr_i:.2f} "
         f"(crash {crash_i:.3f})"),
    ]
    print("\ntargets:")
    for name, ok, detail in checks:
        print(f"  [{'met' if ok else 'MISSED'}] {name}: {detail}")


if __name__ == "__main__":
    main()
