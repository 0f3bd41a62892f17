"""``microtraffic train | evaluate | plugins``: the command line."""

from __future__ import annotations

import argparse
import ast
import functools
import sys
from pathlib import Path
from typing import Any

from microtraffic import plugins

NETS = ("mlp",)


def _kv(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw  # a bare word is a string
    return key, value


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hidden {text!r}: expected e.g. 64,64") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden {text!r}: expected positive sizes")
    return sizes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="microtraffic", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train A3C on a registered env")
    t.add_argument("env", help="env plugin name, e.g. gym or roundabout")
    t.add_argument("env_kwargs", nargs="*", type=_kv, metavar="KEY=VALUE",
                   help="keyword arguments of the env factory, e.g. id=CartPole-v1 num_envs=8")
    t.add_argument("--workers", type=int, default=2)
    t.add_argument("--n-steps", type=int, default=5)
    t.add_argument("--gamma", type=float, default=0.99)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--optimizer", default="adam")
    t.add_argument("--max-grad-norm", type=float, default=0.5)
    t.add_argument("--entropy-coeff", type=float, default=0.01)
    t.add_argument("--critic-coeff", type=float, default=0.5)
    t.add_argument("--update", default="n_steps", help="n_steps (A3C) or episode (Delayed A3C)")
    t.add_argument("--frames", type=int, default=None, help="frame budget")
    t.add_argument("--seconds", type=float, default=None, help="wall-clock budget")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--nets", default="mlp", choices=NETS)
    t.add_argument("--hidden", type=_hidden, default=(64, 64))
    t.add_argument("--activation", default="tanh")
    t.add_argument("--out", type=Path, default=None, help="output folder (default runs/ENV)")
    t.add_argument("--logger", default="csv", help="csv, tensorboard, wandb or none")
    t.add_argument("--resume", type=Path, default=None, help="checkpoint to continue from")
    t.add_argument("--no-progress", action="store_true")

    e = sub.add_parser("evaluate", help="evaluate a checkpoint")
    e.add_argument("checkpoint", type=Path)
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--stochastic", action="store_true", help="sample actions instead of the mode")

    sub.add_parser("plugins", help="list every installed plugin")
    return parser


def _nets_factory(meta: dict[str, Any]) -> Any:
    from microtraffic.nets import mlp_actor_critic

    spec = meta["nets"]
    if spec["factory"] != "mlp":
        raise ValueError(f"unknown nets factory {spec['factory']!r}; expected one of {NETS}")
    return functools.partial(mlp_actor_critic, hidden=tuple(spec["hidden"]),
                             activation=spec["activation"])


def _env_factory(meta: dict[str, Any]) -> Any:
    from microtraffic import envs

    return functools.partial(envs.make, meta["env"]["name"], **meta["env"]["kwargs"])


def cmd_train(args: argparse.Namespace) -> int:
    from microtraffic.a3c import A3C, A3CConfig, load_checkpoint

    env_kwargs = dict(args.env_kwargs)
    meta = {
        "env": {"name": args.env, "kwargs": env_kwargs},
        "nets": {"factory": args.nets, "hidden": list(args.hidden),
                 "activation": args.activation},
    }
    if args.resume is not None:
        meta = load_checkpoint(args.resume)["meta"]
    if args.frames is None and args.seconds is None:
        args.frames = 100_000
    config = A3CConfig(
        num_workers=args.workers, n_steps=args.n_steps, gamma=args.gamma, lr=args.lr,
        optimizer=args.optimizer, max_grad_norm=args.max_grad_norm,
        entropy_coeff=args.entropy_coeff, critic_coeff=args.critic_coeff, update=args.update,
        total_frames=args.frames, max_seconds=args.seconds, seed=args.seed,
    )
    out = args.out if args.out is not None else Path("runs") / args.env
    trainer = A3C(_env_factory(meta), _nets_factory(meta), config, output_dir=out, meta=meta,
                  logger=None if args.logger == "none" else args.logger,
                  progress=not args.no_progress)
    if args.resume is not None:
        trainer.load(args.resume)
    result = trainer.train()
    state = "interrupted" if result.interrupted else "done"
    print(f"{state}: {result.frames} frames, {result.updates} updates, {result.episodes} "
          f"episodes in {result.seconds:.1f} s; recent return {result.recent_return:.2f}")
    print(f"checkpoint: {result.checkpoint}")
    return 130 if result.interrupted else 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from microtraffic.a3c import load_checkpoint
    from microtraffic.a3c.sync import ActorCritic
    from microtraffic.eval import evaluate_returns

    data = load_checkpoint(args.checkpoint)
    meta = data["meta"]
    torch.manual_seed(args.seed)
    env = _env_factory(meta)()
    env.set_seed(args.seed)
    actor, critic = _nets_factory(meta)(env)
    ActorCritic(actor, critic).load_state_dict(data["nets"][""])
    stats = evaluate_returns(env, actor, args.episodes, deterministic=not args.stochastic)
    print(f"{meta['env']['name']} {meta['env']['kwargs']}: {stats}")
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    rows = [("GROUP", "NAME", "DISTRIBUTION", "VERSION", "STATUS")]
    for info in plugins.list_plugins():
        rows.append((info.group, info.name, info.distribution, info.version,
                     "ok" if info.error is None else f"BROKEN: {info.error}"))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"train": cmd_train, "evaluate": cmd_evaluate, "plugins": cmd_plugins}
    try:
        return handler[args.command](args)
    except (ValueError, FileNotFoundError, plugins.PluginError) as err:
        print(f"microtraffic {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
