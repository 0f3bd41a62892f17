"""``microtraffic train | evaluate | plugins``: the command line."""

from __future__ import annotations

import argparse
import ast
import signal
import sys
import warnings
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


# train flags that set an A3CConfig field: flag dest -> (field, default of a fresh run).
# Their argparse default is None, so a resumed run can tell an explicit flag from a default.
HYPER: dict[str, tuple[str, Any]] = {
    "workers": ("num_workers", 2),
    "n_steps": ("n_steps", 5),
    "gamma": ("gamma", 0.99),
    "gae_lambda": ("gae_lambda", None),
    "normalize_advantage": ("normalize_advantage", False),
    "lr": ("lr", 1e-3),
    "lr_schedule": ("lr_schedule", "constant"),
    "optimizer": ("optimizer", "adam"),
    "max_grad_norm": ("max_grad_norm", 0.5),
    "entropy_coeff": ("entropy_coeff", 0.01),
    "entropy_coeff_end": ("entropy_coeff_end", None),
    "average_last": ("average_last", None),
    "critic_coeff": ("critic_coeff", 0.5),
    "reduction": ("reduction", "mean"),
    "update": ("update", "n_steps"),
    "seed": ("seed", 0),
    "return_window": ("return_window", 100),
    "checkpoint_interval": ("checkpoint_interval", 60.0),
    "max_bad_updates": ("max_bad_updates", 10),
    "backend": ("backend", "local"),
    "address": ("ray_address", None),
}
NETS_FLAGS: dict[str, tuple[str, Any]] = {  # flag dest -> (recipe["nets"] key, default)
    "nets": ("factory", "auto"),
    "hidden": ("hidden", [64, 64]),
    "activation": ("activation", "tanh"),
    "independent_params": ("share_params", True),
}
DEFAULT_FRAMES = 100_000
# where `evaluate --pretrained` writes a sweep's report unless told (the folder
# `make pretrained` trains into)
PRETRAINED_REPORT = Path("runs") / "pretrained" / "report"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="microtraffic", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train A3C on a registered env")
    t.add_argument("env", nargs="?", default=None,
                   help="env plugin name, e.g. gym, roundabout, vmas (or use --recipe)")
    t.add_argument("env_kwargs", nargs="*", type=_kv, metavar="KEY=VALUE",
                   help="keyword arguments of the env factory, e.g. id=CartPole-v1 num_envs=8")
    t.add_argument("--recipe", metavar="NAME|PATH",
                   help="a shipped recipe (e.g. roundabout: the main job) or a .toml file: env, "
                        "transforms, nets, A3C options and budget; flags override its values")
    t.add_argument("--env", dest="env_set", type=_kv, action="append", default=[],
                   metavar="KEY=VALUE", help="override one of the env's keyword arguments, "
                                             "e.g. --env num_envs=64 (repeatable)")
    h = t.add_argument_group("A3C options (defaults in brackets; a resumed run keeps its own)")
    h.add_argument("--workers", type=int, help="worker processes, one per core [2]")
    h.add_argument("--n-steps", type=int, help="steps per segment before a push [5]")
    h.add_argument("--gamma", type=float, help="discount per decision [0.99]")
    h.add_argument("--gae-lambda", type=float, metavar="LAMBDA",
                   help="GAE(lambda) advantages instead of n-step returns [off]")
    h.add_argument("--normalize-advantage", action="store_true", default=None,
                   help="standardise each segment's advantages over its valid entries [off]")
    h.add_argument("--lr", type=float, help="learning rate of the shared optimiser [1e-3]")
    h.add_argument("--lr-schedule", choices=["constant", "linear"],
                   help="linear: anneal the learning rate to 0 over the budget [constant]")
    h.add_argument("--optimizer", choices=("adam", "rmsprop"),
                   help="shared optimiser: adam or rmsprop (the A3C paper's) [adam]")
    h.add_argument("--max-grad-norm", type=float,
                   help="clip each push's gradient to this norm [0.5]")
    h.add_argument("--entropy-coeff", type=float, help="weight of the entropy bonus [0.01]")
    h.add_argument("--entropy-coeff-end", type=float, metavar="WEIGHT",
                   help="anneal the entropy weight linearly to this over the budget [constant]")
    h.add_argument("--average-last", type=float, metavar="SHARE",
                   help="end with the global weights averaged over this last share of the "
                        "budget, e.g. 0.1 [off: the last weights]")
    h.add_argument("--critic-coeff", type=float, help="weight of the critic loss [0.5]")
    h.add_argument("--reduction", choices=("mean", "sum"),
                   help="a segment's losses averaged, or summed as Algorithm 4 does [mean]")
    h.add_argument("--preset", choices=("paper",),
                   help="paper: Algorithm 4 to the letter (summed losses, critic weight 1, no "
                        "entropy bonus, no clipping, shared RMSprop, lr 7e-4); explicit flags "
                        "still override")
    h.add_argument("--update", choices=("n_steps", "episode"),
                   help="push every n steps (A3C) or once per episode (Delayed A3C) [n_steps]")
    h.add_argument("--seed", type=int, help="seed of the initial weights, workers and envs [0]")
    h.add_argument("--return-window", type=int,
                   help="episodes in the recent-return average (progress, logs) [100]")
    h.add_argument("--checkpoint-interval", type=float, metavar="SECONDS",
                   help="seconds between periodic checkpoints [60]")
    h.add_argument("--max-bad-updates", type=int,
                   help="non-finite updates of a group in a row before the run stops [10]")
    h.add_argument("--backend", choices=("local", "ray"),
                   help="local: worker processes on this machine; ray: Ray actors with a "
                        "parameter server (pip install 'microtraffic[ray]') [local]")
    h.add_argument("--address", metavar="auto|HOST:PORT",
                   help="the Ray cluster to join (with --backend ray; default: start one here)")
    t.add_argument("--frames", type=int, default=None,
                   help=f"frame budget (lane-steps) [{DEFAULT_FRAMES:,} if no --seconds]")
    t.add_argument("--seconds", type=float, default=None, help="wall-clock budget")
    n = t.add_argument_group("nets")
    n.add_argument("--nets", choices=NETS, help="nets factory [auto]")
    n.add_argument("--hidden", type=_hidden, help="hidden layer sizes, e.g. 64,64 [64,64]")
    n.add_argument("--activation", help="tanh, relu or elu [tanh]")
    n.add_argument("--independent-params", action="store_const", const=True,
                   help="one set of parameters per agent instead of one per group")
    s = t.add_argument_group("driving styles")
    s.add_argument("--style", action="store_true",
                   help="condition drivers on a sampled driving style (the 'style' transform)")
    s.add_argument("--style-range", type=_range, action="append", default=[],
                   metavar="KEY=LOW,HIGH", help="training range of a style key")
    s.add_argument("--style-weight", type=_weight, action="append", default=[],
                   metavar="TERM=WEIGHT", help="weight of a reward term in the style reward")
    t.add_argument("--out", type=Path, default=None, help="output folder [runs/ENV]")
    t.add_argument("--logger", default="csv", choices=("csv", "tensorboard", "wandb", "none"),
                   help="TorchRL logger for the training curves [csv]")
    t.add_argument("--resume", type=Path, default=None,
                   help="checkpoint to continue from: its recipe and options are kept, "
                        "explicit A3C flags override them")
    t.add_argument("--no-progress", action="store_true", help="no progress bar or lines")

    e = sub.add_parser("evaluate", help="evaluate a checkpoint")
    e.add_argument("checkpoint", type=Path, nargs="?", default=None,
                   help="a checkpoint written by microtraffic train")
    e.add_argument("--pretrained", action="store_true",
                   help="evaluate the pretrained roundabout model shipped with the package")
    e.add_argument("--episodes", type=int, default=20, help="episodes (single-agent envs)")
    e.add_argument("--steps", type=int, default=1000, help="world steps (traffic envs)")
    e.add_argument("--num-envs", type=int, default=None, help="lanes for traffic evaluation")
    e.add_argument("--env", type=_kv, action="append", default=[], metavar="KEY=VALUE",
                   help="override a keyword argument of the checkpoint's env, e.g. arms=4 "
                        "radius=20 density=0.5 (another layout or demand); repeatable")
    e.add_argument("--env-name", default=None, metavar="NAME",
                   help="evaluate on another registered env with the same groups and specs "
                        "(e.g. sumo-roundabout from the SUMO plugin): it gets the checkpoint's "
                        "env kwargs that it takes; its own drivers are the baseline")
    e.add_argument("--seed", type=int, default=0, help="seed of the evaluation envs and policy")
    e.add_argument("--stochastic", action="store_true",
                   help="sample actions instead of taking the mode of the policy")
    e.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="style sweep, e.g. aggressiveness=0,0.25,0.5,0.75,1")
    e.add_argument("--report", type=Path, default=None,
                   help="report folder for sweeps (default: report/ beside the checkpoint; "
                        "with --pretrained, runs/pretrained/report under the current folder)")
    e.add_argument("--no-idm", action="store_true",
                   help="skip the baseline drivers (IDM, or the env's own) in sweeps")
    e.add_argument("--no-gif", action="store_true", help="skip the episode GIF")
    e.add_argument("--capacity", action="store_true",
                   help="with --sweep: also the entry capacity against the circulating flow "
                        "from a demand ramp, learned and IDM, beside HCM 2010's curve")

    sub.add_parser("plugins", help="list every installed plugin")
    return parser


def _recipe_from_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The run's recipe: ``--recipe``'s (its env kwargs, nets and A3C options overridden by
    explicit flags) or one built from the flags alone."""
    from microtraffic import recipes

    style_flags = bool(args.style or args.style_range or args.style_weight)
    if args.recipe is not None:
        base = recipes.load_recipe(args.recipe)
        if args.env is not None and args.env != base["env"]["name"]:
            raise ValueError(f"--recipe {args.recipe} trains env {base['env']['name']!r}, not "
                             f"{args.env!r}; drop one of them")
        if style_flags:
            raise ValueError(f"--recipe {args.recipe} sets the transforms; to change them, edit "
                             "a copy of the recipe and pass its path")
    else:
        if args.env is None and args.resume is None:
            raise ValueError("train needs an env name or --recipe NAME")
        transforms: list[list[Any]] = []
        if style_flags:
            style: dict[str, Any] = {"ranges": dict(args.style_range)}
            if args.style_weight:
                style["weights"] = dict(args.style_weight)
            transforms.append(["style", style])
        base = {"env": {"name": args.env, "kwargs": {}, "transforms": transforms},
                "nets": {}, "a3c": {}, "budget": {}}
    nets = {key: default for key, default in NETS_FLAGS.values()} | base["nets"]
    for dest, (key, _) in NETS_FLAGS.items():
        value = getattr(args, dest)
        if value is not None:
            nets[key] = list(value) if dest == "hidden" else (
                not value if dest == "independent_params" else value)
    kwargs = recipes.override_kwargs(base["env"]["name"], base["env"]["kwargs"],
                                     dict(args.env_kwargs) | dict(args.env_set))
    recipe = {"env": {**base["env"], "kwargs": kwargs}, "nets": nets,
              "a3c": base["a3c"], "budget": base["budget"]}
    if args.recipe is not None:
        recipe["recipe"] = base["name"]
    return recipe


def _check_resume_recipe(args: argparse.Namespace, saved: dict[str, Any],
                         asked: dict[str, Any]) -> None:
    """A resumed run trains what the checkpoint trained: say where the command line differs."""
    where = f"--resume {args.resume}"
    env = saved.get("env", {})
    if asked["env"]["name"] not in (None, env.get("name")):
        raise ValueError(f"{where} was trained on env {env.get('name')!r}, not "
                         f"{asked['env']['name']!r}")
    kwargs = env.get("kwargs", {})
    for key, value in asked["env"]["kwargs"].items():
        if key not in kwargs or kwargs[key] != value:
            was = repr(kwargs[key]) if key in kwargs else "not set"
            raise ValueError(f"{where}: env option {key}={value!r} differs from the "
                             f"checkpoint's ({key} {was}); drop it to resume")
    if asked["env"]["transforms"] and asked["env"]["transforms"] != env.get("transforms"):
        raise ValueError(f"{where}: style flags ask for transforms {asked['env']['transforms']}, "
                         f"the checkpoint trained with {env.get('transforms')}; drop them")
    for dest, (key, _) in NETS_FLAGS.items():
        if getattr(args, dest) is not None and asked["nets"][key] != saved["nets"].get(key):
            raise ValueError(f"{where}: --{dest.replace('_', '-')} asks for nets {key}="
                             f"{asked['nets'][key]!r}, the checkpoint has "
                             f"{saved['nets'].get(key)!r}; drop it to resume")


def _config(args: argparse.Namespace, saved: dict[str, Any] | None,
            recipe: dict[str, Any]) -> Any:
    """The run's A3CConfig: a fresh run's from the defaults, the recipe's options and budget,
    and explicit flags, in that order; a resumed run's from the checkpoint, with explicit flags
    overriding (each override is printed)."""
    from microtraffic.a3c import A3CConfig
    from microtraffic.a3c.config import PAPER_PRESET

    explicit = {field: getattr(args, dest) for dest, (field, _) in HYPER.items()
                if getattr(args, dest) is not None}
    if saved is None:
        values = {field: default for field, default in HYPER.values()}
        if args.preset == "paper":
            values |= PAPER_PRESET
        values |= recipe["a3c"] | explicit
        if args.frames is None and args.seconds is None:
            args.frames = recipe["budget"].get("frames")
            args.seconds = recipe["budget"].get("seconds")
            if args.frames is None and args.seconds is None:
                args.frames = DEFAULT_FRAMES
        return A3CConfig(**values, total_frames=args.frames, max_seconds=args.seconds)
    if args.preset is not None:
        raise ValueError("--preset applies to a fresh run; a resumed run keeps its options "
                         "(override single ones with their flags)")
    values = dict(saved) | explicit
    for field, value in explicit.items():
        if saved.get(field) != value:
            print(f"resume: {field} {saved.get(field)!r} -> {value!r} (command line)")
    if args.frames is not None or args.seconds is not None:
        values["total_frames"], values["max_seconds"] = args.frames, args.seconds
    return A3CConfig.from_dict(values)


def cmd_train(args: argparse.Namespace) -> int:
    from microtraffic import recipes
    from microtraffic.a3c import A3C, load_checkpoint

    recipe = _recipe_from_flags(args)
    saved_config = None
    if args.resume is not None:
        data = load_checkpoint(args.resume)
        if "env" not in data["meta"] or "nets" not in data["meta"]:
            raise ValueError(f"--resume {args.resume} holds no env/nets recipe (it was not "
                             "written by microtraffic train); resume it from Python instead")
        _check_resume_recipe(args, data["meta"], recipe)
        recipe, saved_config = data["meta"], data["config"]
    config = _config(args, saved_config, recipe)
    meta = {k: v for k, v in recipe.items() if k not in ("a3c", "budget")}  # config holds those
    out = args.out if args.out is not None else Path("runs") / recipe["env"]["name"]
    trainer = A3C(recipes.env_factory(recipe), recipes.nets_factory(recipe), config,
                  output_dir=out, meta=meta,
                  logger=None if args.logger == "none" else args.logger,
                  progress=not args.no_progress)
    if args.resume is not None:
        trainer.load(args.resume)
    result = trainer.train()
    state = "done"
    if result.stop_signal is not None:
        state = f"stopped by {signal.Signals(result.stop_signal).name}"
    print(f"{state}: {result.frames} frames, {result.updates} updates, {result.episodes} "
          f"episodes in {result.seconds:.1f} s; recent return {result.recent_return:.3f}")
    if result.bad_updates:
        print(f"skipped non-finite updates: {result.bad_updates}")
    if config.average_last is not None:
        print(f"weights: the mean of {result.averaged_samples} samples over the last "
              f"{config.average_last:g} of the budget" if result.averaged_samples else
              "weights: the last push's (the run stopped before the averaged share began)")
    print(f"checkpoint: {result.checkpoint}")
    return 0 if result.stop_signal is None else 128 + result.stop_signal


def cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from microtraffic import recipes
    from microtraffic.a3c import load_checkpoint

    if args.pretrained:
        from microtraffic.pretrained import pretrained_path

        args.checkpoint = pretrained_path()
    if args.checkpoint is None:
        raise ValueError("pass a CHECKPOINT or --pretrained")
    data = load_checkpoint(args.checkpoint)
    overrides = dict(args.env)
    if args.num_envs is not None:
        overrides["num_envs"] = args.num_envs
    spec = recipes.env_spec_of(data, **overrides)
    if args.env_name is not None:
        spec = _other_env(spec, args.env_name, keep=overrides)
    torch.manual_seed(args.seed)
    env = recipes.env_factory({"env": spec})()
    env.set_seed(args.seed)
    policy = recipes.load_policy(data, env)
    if args.capacity and (not args.sweep or spec["name"] != "roundabout"):
        raise ValueError(f"--capacity measures the built-in roundabout's entries beside a "
                         f"--sweep report; got env {spec['name']!r} and "
                         f"{len(args.sweep)} sweep(s)")
    if not recipes.is_multiagent(env):
        if args.sweep:
            raise ValueError("--sweep needs a traffic env trained with --style")
        from microtraffic.eval import evaluate_returns

        stats = evaluate_returns(env, policy.module, args.episodes,
                                 deterministic=not args.stochastic)
        print(f"{spec['name']} {spec['kwargs']}: {stats}")
        return 0
    if not args.sweep:
        from microtraffic.eval import traffic_metrics

        for group, m in traffic_metrics(env, policy.module, args.steps,
                                        deterministic=not args.stochastic).items():
            print(f"{group}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                           for k, v in m.to_dict().items()
                                           if not isinstance(v, list)))  # not the histograms
        return 0
    return _sweep_report(args, data, spec, policy.actors, env)


def _other_env(spec: dict[str, Any], name: str, keep: dict[str, Any]) -> dict[str, Any]:
    """``spec`` moved onto env ``name``: the checkpoint's kwargs that it takes (its default
    lane count unless given), the dropped ones named on stderr."""
    factory = plugins.load(plugins.ENVS, name)
    accepted = plugins.accepted_kwargs(factory)
    kwargs, dropped = {}, []
    for k, v in spec["kwargs"].items():
        if k in keep or (k != "num_envs" and (accepted is None or k in accepted)):
            kwargs[k] = v
        else:
            dropped.append(k)
    if dropped:
        print(f"microtraffic evaluate: {name} does not take the checkpoint's "
              f"{', '.join(sorted(dropped))}; using its defaults", file=sys.stderr)
    return {**spec, "name": name, "kwargs": kwargs}


def _sweep_report(args: argparse.Namespace, data: dict[str, Any], spec: dict[str, Any],
                  actors: dict[str, Any], env: Any) -> int:
    from microtraffic.eval.report import capacity_table, summary_table, write_report
    from microtraffic.eval.sweep import (
        StyleExtrapolationWarning,
        baseline_drivers,
        check_sweep_values,
        parse_sweep,
        style_sweep,
        trained_ranges,
    )

    sweeps = [parse_sweep(s) for s in args.sweep]
    for key, values in sweeps:  # fail (or warn) before any long run
        for message in check_sweep_values(spec, key, values):
            print(f"microtraffic evaluate: warning: {message}", file=sys.stderr)
    ranges = trained_ranges(spec)
    group = next(iter(actors))
    num_envs = spec["kwargs"].get("num_envs", 1)
    baseline = baseline_drivers(spec["name"])[0]
    gif = not args.no_gif and args.env_name is None
    if args.env_name is not None:
        env.close()  # the sweeps build their own (SUMO: one simulation per process)
    results: dict[str, dict[str, Any]] = {}
    for key, values in sweeps:
        with warnings.catch_warnings():  # extrapolation was reported above
            warnings.simplefilter("ignore", StyleExtrapolationWarning)
            learned = style_sweep(spec, list(actors.values()), key, values, steps=args.steps,
                                  num_envs=num_envs, seed=args.seed,
                                  deterministic=not args.stochastic)
        results[key] = {"learned": learned}
        if not args.no_idm:
            results[key][baseline] = style_sweep(spec, None, key, values, steps=args.steps,
                                                 num_envs=num_envs, seed=args.seed, idm=True)
    capacity = None
    if args.capacity:
        from microtraffic.eval.capacity import entry_capacity

        capacity = {"learned": entry_capacity(spec, data, seed=args.seed)}
        if not args.no_idm:
            capacity[baseline] = entry_capacity(spec, None, seed=args.seed)
    # the shipped model lives in the installed package, which is no place to write to
    default = PRETRAINED_REPORT if args.pretrained else Path(args.checkpoint).parent / "report"
    out = args.report or default
    source = f"pretrained:{Path(args.checkpoint).name}" if args.pretrained else str(args.checkpoint)
    write_report(out, results, group=group, meta={"checkpoint": source, "env": spec["name"],
                                                  "steps": args.steps, "seed": args.seed,
                                                  "actions": "sampled" if args.stochastic
                                                  else "mode",
                                                  "counters": data["counters"]},
                 trained_ranges=ranges, capacity=capacity)
    if gif:
        _episode_gif(env, list(actors.values()), out / "episode.gif", args.seed)
    print(summary_table(results, group, ranges))
    if capacity:
        print(capacity_table(capacity))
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
        rows.append((info.group, info.name, info.distribution, info.version, info.status))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"train": cmd_train, "evaluate": cmd_evaluate, "plugins": cmd_plugins}
    from microtraffic.a3c import WorkerError

    try:
        return handler[args.command](args)
    except (ValueError, plugins.PluginError) as err:
        print(f"microtraffic {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a missing file, a full disk, a folder one may not write
        where = f" {err.filename!r}" if getattr(err, "filename", None) else ""
        print(f"microtraffic {args.command}: error:{where} {err.strerror or err}",
              file=sys.stderr)
        return 2
    except WorkerError as err:  # the worker's traceback is the useful part
        print(f"microtraffic {args.command}: a worker failed: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
