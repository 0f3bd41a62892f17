"""Learned roundabout drivers on layouts they never saw, beside the IDM baseline.

Evaluates a checkpoint (the mode of its policy) and the IDM baseline on the same worlds, at
aggressiveness 0, 0.5 and 1 (target speed drawn from its training range), on three kinds of
layouts:

* the built-in roundabout (3 arms, ring radius 15 m, 40 m arms);
* unseen draws of the training distribution (a model trained with ``draw``: its own; else
  :class:`~microtraffic.sim.layouts.RoundaboutDraw`'s defaults), one row per arm count, drawn
  with a layout seed no training worker used;
* roundabouts outside that distribution: 6 arms, a 35 m ring, short 20 m arms on a 12 m ring.

It then prints the learned drivers' crashes by type (rear-end, at a conflict or other; inside a
junction or not: :mod:`microtraffic.eval.crashes`), since each type points at a different
driving error, and checks the driver-quality issue's target for layouts outside the training draw:
positive-ending >= 0.99 and crashes <= 0.5 % at every value (16 roundabouts x ``--steps``
decisions per value).

Usage: ``python benchmarks/layout_generalisation.py CHECKPOINT`` or ``--pretrained``.
Not a timed test: it prints what it measured and which targets were met or missed.
"""

from __future__ import annotations

import argparse
import os
import platform
import warnings
from pathlib import Path
from typing import Any

import torch

from microtraffic import recipes
from microtraffic.a3c import load_checkpoint
from microtraffic.eval.sweep import StyleExtrapolationWarning, style_sweep

AGGR = [0.0, 0.5, 1.0]
LAYOUT_SEED = 987_654  # no worker draws with it: workers draw from their seeded streams
OUTSIDE = {
    "6 arms, r 30 m": {"arms": 6, "radius": 30.0},
    "3 arms, r 35 m": {"arms": 3, "radius": 35.0},
    "4 arms, r 12 m, 20 m arms": {"arms": 4, "radius": 12.5, "arm_length": 20.0},
}


def layout_sets(kwargs: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """``(kind, label, env overrides)`` of every evaluated set of layouts."""
    from microtraffic.sim.layouts import RoundaboutDraw

    trained = kwargs.get("draw")
    base = {} if trained in (None, False, True) else dict(trained)
    draw = RoundaboutDraw.of(base)
    # vehicles appear at their arm's start, whatever the training's spawn_ahead was
    fixed = {"draw": False, "arms": None, "radius": None, "arm_length": None, "spawn_ahead": 0}
    sets = [("built-in", "3 arms, r 15 m, 40 m arms", {**fixed})]
    lo, hi = int(draw.arms[0]), int(draw.arms[1])
    for arms in range(lo, hi + 1):
        sets.append(("unseen draw", f"{arms} arms", {
            "draw": {**base, "arms": arms}, "layout_seed": LAYOUT_SEED,
            "arms": None, "radius": None, "arm_length": None, "spawn_ahead": 0}))
    for label, layout in OUTSIDE.items():
        sets.append(("outside the draw", label, {**fixed, **layout}))
    return sets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, nargs="?", default=None)
    parser.add_argument("--pretrained", action="store_true")
    parser.add_argument("--steps", type=int, default=600, help="evaluation world steps")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    if args.pretrained:
        from microtraffic.pretrained import pretrained_path

        args.checkpoint = pretrained_path()
    if args.checkpoint is None:
        parser.error("pass a CHECKPOINT or --pretrained")
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    data = load_checkpoint(args.checkpoint)
    spec = recipes.env_spec_of(data)
    env = recipes.env_factory({"env": {**spec, "kwargs": {**spec["kwargs"], "num_envs": 1,
                                                          "draw": False}}})()
    actors = list(recipes.load_policy(data, env).actors.values())
    env.close()
    print(f"checkpoint {args.checkpoint}; trained draw: {spec['kwargs'].get('draw')}")
    print(f"{'layouts':<17} {'':<27} {'driver':<8} "
          + "  ".join(f"a={a:<4} pos / crash" for a in AGGR))
    outside_ok = True
    worst = (1.0, 0.0)
    kinds: list[str] = []  # the learned drivers' crashes by type, per layout set and value
    for kind, label, overrides in layout_sets(spec["kwargs"]):
        kw = {k: v for k, v in {**spec["kwargs"], **overrides}.items() if v is not None}
        sub = {**spec, "kwargs": kw}
        rows = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StyleExtrapolationWarning)
            rows["learned"] = style_sweep(sub, actors, "aggressiveness", AGGR, steps=args.steps,
                                          num_envs=args.num_envs, seed=args.seed)
        rows["idm"] = style_sweep(sub, None, "aggressiveness", AGGR, steps=args.steps,
                                  num_envs=args.num_envs, seed=args.seed, idm=True)
        for driver, results in rows.items():
            cells = []
            for value, metrics in results:
                m = next(iter(metrics.values()))
                cells.append(f"{m.positive_ratio:.3f} / {100 * m.crash_ratio:4.1f} %")
                if driver == "learned" and m.crashed:
                    kinds.append(f"{kind:<17} {label:<27} a={value:<4} {m.crashed:>4} crashed: "
                                 f"{m.crashed_rear_end} rear-end, {m.crashed_at_conflict} at a "
                                 f"conflict, {m.crashed_other} other; {m.crashed_in_junction} "
                                 f"inside a junction")
                if driver == "learned" and kind == "outside the draw":
                    worst = (min(worst[0], m.positive_ratio), max(worst[1], m.crash_ratio))
                    outside_ok &= m.positive_ratio >= 0.99 and m.crash_ratio <= 0.005
            print(f"{kind:<17} {label:<27} {driver:<8} " + "  ".join(f"{c:<19}" for c in cells),
                  flush=True)
    if kinds:
        print("\nthe learned drivers' crashes by type (microtraffic.eval.crashes):")
        print("\n".join(f"  {line}" for line in kinds))
    print("\ntargets:")
    print(f"  [{'met' if outside_ok else 'MISSED'}] outside the training draw: positive-ending "
          f">= 0.99 and crashes <= 0.5 % at every value: worst positive {worst[0]:.3f}, worst "
          f"crashes {100 * worst[1]:.1f} %")


if __name__ == "__main__":
    main()
