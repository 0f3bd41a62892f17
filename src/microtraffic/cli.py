"""``microtraffic train | evaluate | plugins``: the command line."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path
from typing import Any

from microtraffic import plugins

NETS = ("auto", "mlp", "multiagent-mlp", "raster")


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


def _range(text: str) -> tuple[str, list[float]]:
    key, sep, raw = text.partition("=")
    try:
        lo, hi = (float(x) for x in raw.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--style-range {text!r}: expected KEY=LOW,HIGH, e.g. aggressiveness=0,1") from None
    return key, [lo, hi]


def _weight(text: str) -> tuple[str, float]:
    key, sep, raw = text.partition("=")
    try:
        value = float(raw)
    except ValueError:
        value = None
    if not sep or not key or value is None:
        raise argparse.ArgumentTypeError(
            f"--style-weight {text!r}: expected TERM=WEIGHT, e.g. danger=1.0") from None
    return key, value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="microtraffic", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train A3C on a registered env")
    t.add_argument("env", help="env plugin name, e.g. gym, roundabout, vmas")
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
    t.add_argument("--return-window", type=int, default=100,
                   help="episodes in the recent-return average (progress bar, logs)")
    t.add_argument("--nets", default="auto", choices=NETS)
    t.add_argument("--hidden", type=_hidden, default=(64, 64))
    t.add_argument("--activation", default="tanh")
    t.add_argument("--independent-params", action="store_true",
                   help="one set of parameters per agent instead of one per group")
    t.add_argument("--style", action="store_true",
                   help="condition drivers on a sampled driving style (the 'style' transform)")
    t.add_argument("--style-range", type=_range, action="append", default=[],
                   metavar="KEY=LOW,HIGH", help="training range of a style key")
    t.add_argument("--style-weight", type=_weight, action="append", default=[],
                   metavar="TERM=WEIGHT", help="weight of a reward term in the style reward")
    t.add_argument("--out", type=Path, default=None, help="output folder (default runs/ENV)")
    t.add_argument("--logger", default="csv", help="csv, tensorboard, wandb or none")
    t.add_argument("--resume", type=Path, default=None, help="checkpoint to continue from")
    t.add_argument("--no-progress", action="store_true")

    e = sub.add_parser("evaluate", help="evaluate a checkpoint")
    e.add_argument("checkpoint", type=Path, nargs="?", default=None)
    e.add_argument("--pretrained", action="store_true",
                   help="evaluate the pretrained roundabout model shipped with the package")
    e.add_argument("--episodes", type=int, default=20, help="episodes (single-agent envs)")
    e.add_argument("--steps", type=int, default=1000, help="world steps (traffic envs)")
    e.add_argument("--num-envs", type=int, default=None, help="lanes for traffic evaluation")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--stochastic", action="store_true",
                   help="sample actions instead of taking the mode of the policy")
    e.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="style sweep, e.g. aggressiveness=0,0.25,0.5,0.75,1")
    e.add_argument("--report", type=Path, default=None, help="report folder for sweeps")
    e.add_argument("--no-idm", action="store_true", help="skip the IDM baseline in sweeps")
    e.add_argument("--no-gif", action="store_true", help="skip the episode GIF")

    sub.add_parser("plugins", help="list every installed plugin")
    return parser


def cmd_train(args: argparse.Namespace) -> int:
    from microtraffic import recipes
    from microtraffic.a3c import A3C, A3CConfig, load_checkpoint

    transforms: list[list[Any]] = []
    if args.style or args.style_range or args.style_weight:
        style: dict[str, Any] = {"ranges": dict(args.style_range)}
        if args.style_weight:
            style["weights"] = dict(args.style_weight)
        transforms.append(["style", style])
    recipe = {
        "env": {"name": args.env, "kwargs": dict(args.env_kwargs), "transforms": transforms},
        "nets": {"factory": args.nets, "hidden": list(args.hidden),
                 "activation": args.activation, "share_params": not args.independent_params},
    }
    if args.resume is not None:
        recipe = load_checkpoint(args.resume)["meta"]
    if args.frames is None and args.seconds is None:
        args.frames = 100_000
    config = A3CConfig(
        num_workers=args.workers, n_steps=args.n_steps, gamma=args.gamma, lr=args.lr,
        optimizer=args.optimizer, max_grad_norm=args.max_grad_norm,
        entropy_coeff=args.entropy_coeff, critic_coeff=args.critic_coeff, update=args.update,
        total_frames=args.frames, max_seconds=args.seconds, seed=args.seed,
        return_window=args.return_window,
    )
    out = args.out if args.out is not None else Path("runs") / args.env
    trainer = A3C(recipes.env_factory(recipe), recipes.nets_factory(recipe), config,
                  output_dir=out, meta=recipe,
                  logger=None if args.logger == "none" else args.logger,
                  progress=not args.no_progress)
    if args.resume is not None:
        trainer.load(args.resume)
    result = trainer.train()
    state = "interrupted" if result.interrupted else "done"
    print(f"{state}: {result.frames} frames, {result.updates} updates, {result.episodes} "
          f"episodes in {result.seconds:.1f} s; recent return {result.recent_return:.3f}")
    print(f"checkpoint: {result.checkpoint}")
    return 130 if result.interrupted else 0


def _load_actors(data: dict[str, Any], env: Any) -> dict[str, Any]:
    from microtraffic import recipes
    from microtraffic.a3c.sync import ActorCritic
    from microtraffic.a3c.worker import as_learner_nets

    nets = as_learner_nets(recipes.nets_factory(data["meta"])(env))
    if set(nets) != set(data["nets"]):
        raise ValueError(f"checkpoint nets {sorted(data['nets'])} do not match the env's "
                         f"groups {sorted(nets)}")
    for key, (actor, critic) in nets.items():
        ActorCritic(actor, critic).load_state_dict(data["nets"][key])
    return {key: actor for key, (actor, _) in nets.items()}


def cmd_evaluate(args: argparse.Namespace) -> int:
    import torch
    from tensordict.nn import TensorDictSequential

    from microtraffic import recipes
    from microtraffic.a3c import load_checkpoint

    if args.pretrained:
        from microtraffic.pretrained import pretrained_path

        args.checkpoint = pretrained_path()
    if args.checkpoint is None:
        raise ValueError("pass a CHECKPOINT or --pretrained")
    data = load_checkpoint(args.checkpoint)
    recipe = data["meta"]
    if "env" not in recipe or "nets" not in recipe:
        raise ValueError(f"{str(args.checkpoint)!r} holds no env/nets recipe to rebuild from")
    torch.manual_seed(args.seed)
    env_kwargs = dict(recipe["env"]["kwargs"])
    if args.num_envs is not None:
        env_kwargs["num_envs"] = args.num_envs
    spec = {**recipe["env"], "kwargs": env_kwargs}
    env = recipes.env_factory({"env": spec})()
    env.set_seed(args.seed)
    actors = _load_actors(data, env)
    if not recipes.is_multiagent(env):
        if args.sweep:
            raise ValueError("--sweep needs a traffic env trained with --style")
        from microtraffic.eval import evaluate_returns

        stats = evaluate_returns(env, actors[""], args.episodes,
                                 deterministic=not args.stochastic)
        print(f"{recipe['env']['name']} {recipe['env']['kwargs']}: {stats}")
        return 0
    policy = TensorDictSequential(*actors.values())
    if not args.sweep:
        from microtraffic.eval import traffic_metrics

        for group, m in traffic_metrics(env, policy, args.steps,
                                        deterministic=not args.stochastic).items():
            print(f"{group}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                           for k, v in m.to_dict().items()))
        return 0
    return _sweep_report(args, data, spec, actors, env)


def _sweep_report(args: argparse.Namespace, data: dict[str, Any], spec: dict[str, Any],
                  actors: dict[str, Any], env: Any) -> int:
    from microtraffic.eval.report import summary_table, write_report
    from microtraffic.eval.sweep import check_sweep, parse_sweep, style_sweep

    sweeps = [parse_sweep(s) for s in args.sweep]
    for key, _ in sweeps:
        check_sweep(spec, key)  # fail before any long run
    group = next(iter(actors))
    num_envs = spec["kwargs"].get("num_envs", 1)
    results: dict[str, dict[str, Any]] = {}
    for key, values in sweeps:
        results[key] = {"learned": style_sweep(spec, list(actors.values()), key, values,
                                               steps=args.steps, num_envs=num_envs,
                                               seed=args.seed,
                                               deterministic=not args.stochastic)}
        if not args.no_idm:
            results[key]["idm"] = style_sweep(spec, None, key, values, steps=args.steps,
                                              num_envs=num_envs, seed=args.seed, idm=True)
    out = args.report or Path(args.checkpoint).parent / "report"
    source = f"pretrained:{Path(args.checkpoint).name}" if args.pretrained else str(args.checkpoint)
    write_report(out, results, group=group, meta={"checkpoint": source,
                                                  "steps": args.steps, "seed": args.seed,
                                                  "actions": "sampled" if args.stochastic
                                                  else "mode",
                                                  "counters": data["counters"]})
    if not args.no_gif:
        _episode_gif(env, list(actors.values()), out / "episode.gif", args.seed)
    print(summary_table(results, group))
    print(f"report: {out}")
    return 0


def _episode_gif(env: Any, actors: list[Any], path: Path, seed: int) -> None:
    import torch
    from tensordict.nn import TensorDictSequential

    from microtraffic.eval.render import record_episode

    policy = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
    torch.manual_seed(seed)
    with torch.no_grad():
        record_episode(env, path, steps=150, policy=policy)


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
