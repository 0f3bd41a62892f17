"""Roundabout drivers trained from scratch on a fixed wall-clock budget, then a style sweep.

Trains multi-agent A3C (features mode, parameter sharing, driving styles, 2 workers, layouts
drawn from a distribution: the shipped ``roundabout`` recipe) for ``--minutes`` (default 30),
evaluates the learned drivers (the mode of the policy) and the IDM baseline on the built-in
roundabout with the same aggressiveness and target-speed sweeps (16 roundabouts x ``--steps``
decisions per value), prints the table, and checks the driver-quality issue's targets:

* after the demo's budget (``--minutes 4``): positive-ending >= 0.995 and crashes <= 0.2 % at
  every value of both sweeps;
* after 30 minutes (the shipped model's budget): crashes <= 0.1 % at every value, throughput
  at least IDM's;
* either way: mean speed rising strictly with target speed and with aggressiveness, accepted
  entry gaps shrinking with aggressiveness, calm drivers (aggressiveness 0) crashing no more
  than aggressive ones (1).

``benchmarks/layout_generalisation.py`` checks the roundabouts outside the training draw.

Usage: ``python benchmarks/roundabout_learning.py [--minutes 30] [--out runs/bench-roundabout]``.
Not a timed test: it prints what it measured and which targets were met or missed.
``--checkpoint CKPT`` evaluates a file instead of training; ``--eval-seeds N`` repeats the
aggressiveness sweep with N evaluation seeds and prints the accepted gap of each and pooled
over them (a step of the dial at the demo's budget moves the gap about as much as two
evaluations of one checkpoint differ: docs/pretrained.md's ladder). Beside the mean gap it
prints the share of accepted gaps shorter than 4 s per value, the close entries a calm driver
pays the most for (the ladder's shares are all counted below 4 s).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch

from microtraffic.cli import main as cli
from microtraffic.eval.metrics import gap_share_below

AGGR = [0.0, 0.25, 0.5, 0.75, 1.0]
SPEEDS = [4.5, 5.5, 6.5, 7.5, 8.5]
# the built-in roundabout, vehicles appearing at their arm's start (whatever the training drew)
EVAL_ENV = ["--env", "draw=False", "--env", "spawn_ahead=0"]
# the ladder's close entries: accepted gaps shorter than this (s)
SHORT_GAP = 4.0


def _strictly(xs: list[float]) -> bool:
    """Every step of the sweep rises."""
    return all(b > a for a, b in zip(xs, xs[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench-roundabout"))
    parser.add_argument("--steps", type=int, default=1500, help="evaluation world steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="evaluate this checkpoint instead of training one (--minutes "
                             "still picks the budget's targets)")
    parser.add_argument("--eval-seeds", type=int, default=1,
                        help="evaluate the aggressiveness sweep this many times (seeds "
                             "SEED+1, SEED+2, ...) and also report the accepted gap pooled "
                             "over them; the targets are checked on the first evaluation")
    args = parser.parse_args()
    if args.eval_seeds < 1:
        parser.error(f"--eval-seeds must be >= 1, got {args.eval_seeds}")
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    checkpoint = args.checkpoint
    if checkpoint is None:
        start = time.perf_counter()
        # the shipped roundabout recipe (main job and pretrained model)
        cli(["train", "--recipe", "roundabout", "--seconds", str(args.minutes * 60),
             "--seed", str(args.seed), "--out", str(args.out), "--no-progress"])
        print(f"trained for {time.perf_counter() - start:.0f} s")
        checkpoint = args.out / "checkpoint.pt"
    elif not checkpoint.is_file():
        parser.error(f"--checkpoint {checkpoint}: no such file")
    report = args.out / "report"
    cli(["evaluate", str(checkpoint), "--steps", str(args.steps),
         "--num-envs", "16", "--seed", str(args.seed + 1), "--report", str(report),
         *EVAL_ENV,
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
    learned = learned_a + learned_v
    low = min(r["positive_ratio"] for r in learned)
    calm, bold = learned_a[0]["crash_ratio"], learned_a[-1]["crash_ratio"]
    checks = []
    if args.minutes <= 4:
        checks += [
            ("positive-ending ratio >= 0.995 at every value", low >= 0.995, f"min {low:.4f}"),
            ("crash ratio <= 0.2 % at every value", crash <= 0.002, f"max {crash:.4f}"),
        ]
    else:
        checks += [
            ("crash ratio <= 0.1 % at every value", crash <= 0.001, f"max {crash:.4f}"),
            ("throughput >= IDM's", thr_l >= thr_i,
             f"learned {thr_l:.2f} veh/min (crash {crash:.3f}) vs IDM {thr_i:.2f} "
             f"(crash {crash_i:.3f})"),
        ]
    checks += [
        ("mean speed rises strictly with aggressiveness",
         _strictly([r["mean_speed"] for r in learned_a]),
         " -> ".join(f"{r['mean_speed']:.2f}" for r in learned_a)),
        ("mean speed rises strictly with target speed",
         _strictly([r["mean_speed"] for r in learned_v]),
         " -> ".join(f"{r['mean_speed']:.2f}" for r in learned_v)),
        ("accepted entry gap shrinks with aggressiveness",
         _strictly([-r["mean_entry_gap"] for r in learned_a]),
         " -> ".join(f"{r['mean_entry_gap']:.2f}" for r in learned_a)),
        ("calm drivers crash no more than aggressive ones", calm <= bold,
         f"{calm:.4f} at aggressiveness 0, {bold:.4f} at 1"),
    ]
    shares = [gap_share_below(r["entry_gap_histogram"], SHORT_GAP) for r in learned_a]
    print(f"\naccepted gaps shorter than {SHORT_GAP:g} s (close entries, which the style "
          "prices by 1 - aggressiveness) over aggressiveness "
          f"{AGGR}: " + " -> ".join(f"{x:.1%}" for x in shares))
    print("\ntargets:")
    for name, ok, detail in checks:
        print(f"  [{'met' if ok else 'MISSED'}] {name}: {detail}")
    if args.eval_seeds > 1:
        _pooled_gaps(args, checkpoint, learned_a)


def _pooled_gaps(args: argparse.Namespace, checkpoint: Path, first: list[dict]) -> None:
    """The accepted gap over aggressiveness in ``--eval-seeds`` evaluations (``first``: the
    first one's metrics.json rows): how far one evaluation's steps are from the evaluation's
    own noise."""
    import json
    import statistics

    evaluations = [first]
    for k in range(2, args.eval_seeds + 1):
        report = args.out / f"report-eval{k}"
        cli(["evaluate", str(checkpoint), "--steps", str(args.steps), "--num-envs", "16",
             "--seed", str(args.seed + k), "--report", str(report), *EVAL_ENV,
             "--no-idm", "--no-gif", "--sweep", "aggressiveness=" + ",".join(map(str, AGGR))])
        rows = json.loads((report / "metrics.json").read_text())["sweeps"]["aggressiveness"]
        evaluations.append(rows["learned"])
    gaps = [[r["mean_entry_gap"] for r in rows] for rows in evaluations]
    print(f"\naccepted entry gap over aggressiveness {AGGR}, {len(gaps)} evaluations "
          f"(seeds {args.seed + 1}-{args.seed + len(gaps)}):")
    for k, row in enumerate(gaps, start=1):
        mark = "shrinks at every step" if _strictly([-g for g in row]) else "does not"
        print(f"  evaluation {k}: " + " -> ".join(f"{g:.2f}" for g in row) + f" ({mark})")
    pooled = [statistics.fmean(col) for col in zip(*gaps)]
    spread = [statistics.stdev(col) for col in zip(*gaps)]
    shrinking = sum(_strictly([-g for g in row]) for row in gaps)
    print("  pooled: " + " -> ".join(f"{g:.2f}" for g in pooled)
          + f" ({'shrinks at every step' if _strictly([-g for g in pooled]) else 'does not'}); "
          f"sd between evaluations {min(spread):.2f}-{max(spread):.2f} s; "
          f"{shrinking} of {len(gaps)} evaluations shrink at every step")
    pooled_hist = [[sum(b) for b in zip(*(r["entry_gap_histogram"] for r in col))]
                   for col in zip(*evaluations)]
    print(f"  shorter than {SHORT_GAP:g} s, pooled: "
          + " -> ".join(f"{gap_share_below(h, SHORT_GAP):.1%}" for h in pooled_hist))


if __name__ == "__main__":
    main()
