"""Every A3C option does what it says: seeds, lock-free steps, budgets, export, resume of a
multi-agent run, stochastic evaluation, per-agent parameters, continuous traffic actions."""

from __future__ import annotations

import functools
import re
import time

import pytest
import torch
from a3c_helpers import cartpole
from marl_helpers import two_typologies
from traffic_helpers import styled_roundabout

from microtraffic import recipes
from microtraffic.a3c import A3C, A3CConfig, export_policy, load_checkpoint
from microtraffic.cli import main
from microtraffic.envs import make
from microtraffic.eval import traffic_metrics
from microtraffic.nets import mlp_actor_critic, multiagent_mlp_actor_critic, traffic_actor_critic


def _config(**kw):
    base = dict(num_workers=1, n_steps=5, total_frames=2_000, log_interval=0.2, seed=3)
    base.update(kw)
    return A3CConfig(**base)


def _weights(trainer: A3C) -> dict[str, torch.Tensor]:
    return {f"{g}.{k}": v.clone() for g, net in trainer.global_nets.items()
            for k, v in net.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# -- seeds -------------------------------------------------------------------------------
def test_the_seed_fixes_the_initial_weights_and_leaves_the_callers_rng_alone():
    torch.manual_seed(123)
    expected_next = torch.rand(3)
    torch.manual_seed(123)
    a = A3C(cartpole, mlp_actor_critic, _config(seed=5), progress=False)
    assert torch.equal(torch.rand(3), expected_next)  # the caller's stream is untouched
    b = A3C(cartpole, mlp_actor_critic, _config(seed=5), progress=False)
    c = A3C(cartpole, mlp_actor_critic, _config(seed=6), progress=False)
    assert _same(_weights(a), _weights(b))
    assert not _same(_weights(a), _weights(c))


@pytest.mark.parametrize("factory,nets,frames", [
    (cartpole, mlp_actor_critic, 2_000),
    (functools.partial(styled_roundabout, num_envs=4), traffic_actor_critic, 800),
], ids=["cartpole", "styled-roundabout"])
def test_one_worker_runs_with_the_same_seed_end_bit_identical(factory, nets, frames):
    runs = []
    for seed in (0, 0, 1):
        trainer = A3C(factory, nets, _config(seed=seed, total_frames=frames), progress=False)
        result = trainer.train()
        runs.append((_weights(trainer), result.frames, result.updates, result.returns))
    (w0, f0, u0, r0), (w1, f1, u1, r1), (w2, *_) = runs
    assert (f0, u0, r0) == (f1, u1, r1)
    assert _same(w0, w1)
    assert not _same(w0, w2)  # and the seed matters


# -- lock-free (Hogwild!) steps ------------------------------------------------------------
def test_lock_free_workers_train_the_shared_nets():
    trainer = A3C(cartpole, mlp_actor_critic,
                  _config(num_workers=2, lock_updates=False, total_frames=4_000),
                  progress=False)
    before = _weights(trainer)
    result = trainer.train()
    assert all(n > 0 for n in result.worker_updates.values())
    after = _weights(trainer)
    assert all(not torch.equal(before[k], after[k]) for k in before)
    assert all(bool(torch.isfinite(v).all()) for v in after.values())
    opt = trainer.optimizers[""]
    steps = {int(opt.state[p]["step"]) for p in trainer.global_nets[""].parameters()}
    # unlocked increments of the shared step count may collide, never exceed the pushes
    assert all(0 < s <= result.updates for s in steps)


# -- budgets ---------------------------------------------------------------------------
def test_max_seconds_ends_the_run_on_time():
    trainer = A3C(cartpole, mlp_actor_critic,
                  _config(num_workers=2, total_frames=None, max_seconds=3.0), progress=False)
    start = time.monotonic()
    result = trainer.train()
    wall = time.monotonic() - start
    assert result.frames > 0
    assert 3.0 <= wall < 3.0 + 15  # the budget, plus worker start-up and one last segment


# -- export ----------------------------------------------------------------------------
def test_export_policy_keeps_what_inference_needs(tmp_path):
    trainer = A3C(cartpole, mlp_actor_critic, _config(), output_dir=tmp_path, progress=False,
                  meta={"env": {"name": "gym", "kwargs": {"id": "CartPole-v1"},
                                "transforms": []}, "nets": {"factory": "mlp"}})
    trainer.train()
    small = export_policy(tmp_path / "checkpoint.pt", tmp_path / "policy.pt")
    assert small.stat().st_size < (tmp_path / "checkpoint.pt").stat().st_size / 2
    full, exported = load_checkpoint(tmp_path / "checkpoint.pt"), load_checkpoint(small)
    assert exported["optimizers"] == {} and exported["meta"] == full["meta"]
    assert exported["counters"] == full["counters"]
    for k, v in full["nets"][""].items():
        assert torch.equal(exported["nets"][""][k], v)


# -- resume ----------------------------------------------------------------------------
def test_a_multi_agent_run_resumes_every_group(tmp_path):
    factory = functools.partial(two_typologies, 4)
    first = A3C(factory, multiagent_mlp_actor_critic, _config(total_frames=1_000),
                output_dir=tmp_path, progress=False)
    r1 = first.train()
    second = A3C(factory, multiagent_mlp_actor_critic, _config(total_frames=2_000),
                 output_dir=tmp_path, progress=False)
    second.load(tmp_path / "checkpoint.pt")
    assert _same(_weights(first), _weights(second))
    for g in ("agent_0", "agent_1"):
        p0 = next(second.global_nets[g].parameters())
        assert int(second.optimizers[g].state[p0]["step"]) == r1.updates
    r2 = second.train()
    assert r2.frames >= 2_000 and r2.updates > r1.updates
    for g in ("agent_0", "agent_1"):  # both groups went on from their saved statistics
        p0 = next(second.global_nets[g].parameters())
        assert int(second.optimizers[g].state[p0]["step"]) == r2.updates


# -- evaluation ------------------------------------------------------------------------
def test_evaluate_stochastic_samples_the_policy(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "roundabout", "num_envs=2", "typologies={'car': 4}", "--workers",
                 "1", "--frames", "400", "--out", str(run), "--no-progress"]) == 0
    ckpt = run / "checkpoint.pt"
    printed = {}
    for flag in ([], ["--stochastic"]):
        capsys.readouterr()
        assert main(["evaluate", str(ckpt), "--steps", "150", "--num-envs", "4", "--seed", "2",
                     *flag]) == 0
        printed[bool(flag)] = capsys.readouterr().out
    data = load_checkpoint(ckpt)
    spec = {**data["meta"]["env"], "kwargs": {**data["meta"]["env"]["kwargs"], "num_envs": 4}}
    for stochastic, text in printed.items():
        torch.manual_seed(2)
        env = recipes.env_factory({"env": spec})()
        env.set_seed(2)
        policy = recipes.load_policy(data, env).module
        m = traffic_metrics(env, policy, 150, deterministic=not stochastic)["car"]
        assert f"ended {m.ended}," in text and f"arrived {m.arrived}," in text, text
        assert re.search(rf"mean_speed {m.mean_speed:.3f}", text)
    assert printed[False] != printed[True]


# -- nets and actions ------------------------------------------------------------------
def test_independent_parameters_train_each_agent_apart():
    nets = functools.partial(traffic_actor_critic, share_params=False)
    factory = functools.partial(make, "roundabout", num_envs=2, typologies={"car": 3})
    trainer = A3C(factory, nets, _config(total_frames=600), progress=False)
    before = _weights(trainer)
    trainer.train()
    after = _weights(trainer)
    # per-agent weights are stacked along a leading agent dimension: each agent's slice moved,
    # and by different amounts (each saw only its own experience)
    stacked = [k for k in before if before[k].ndim >= 2 and before[k].shape[0] == 3]
    assert stacked
    for k in stacked:
        moved = (after[k] - before[k]).flatten(1).norm(dim=1)
        assert (moved > 0).all() and not torch.allclose(moved, moved[0].expand(3)), k


def test_continuous_traffic_actions_train_within_the_bounds():
    factory = functools.partial(make, "roundabout", num_envs=2, typologies={"car": 4},
                                action_mode="continuous")
    trainer = A3C(factory, traffic_actor_critic, _config(total_frames=600), progress=False)
    before = _weights(trainer)
    result = trainer.train()
    after = _weights(trainer)
    assert result.updates > 0
    assert all(not torch.equal(before[k], after[k]) for k in before)
    env = factory()
    spec = env.full_action_spec["car", "action"]
    with torch.no_grad():
        td = env.rollout(20, trainer.actors["car"], break_when_any_done=False)
    action = td["car", "action"]
    assert bool(torch.isfinite(action).all())
    assert (action >= spec.space.low.min()).all() and (action <= spec.space.high.max()).all()


# -- Algorithm 4 to the letter -----------------------------------------------------------
def test_the_paper_preset_trains_with_summed_losses_and_shared_rmsprop(tmp_path):
    from microtraffic.optim import SharedRMSprop

    config = A3CConfig.paper(num_workers=2, n_steps=5, total_frames=2_000, seed=3)
    assert (config.reduction, config.critic_coeff, config.entropy_coeff) == ("sum", 1.0, 0.0)
    assert config.max_grad_norm is None and config.optimizer == "rmsprop"
    trainer = A3C(cartpole, mlp_actor_critic, config, progress=False)
    opt = trainer.optimizers[""]
    assert isinstance(opt, SharedRMSprop)
    assert all(opt.state[p]["square_avg"].is_shared() for p in trainer.global_nets[""].parameters())
    before = _weights(trainer)
    result = trainer.train()
    assert all(n > 0 for n in result.worker_updates.values())  # both workers pushed
    for p in trainer.global_nets[""].parameters():  # one set of statistics for both workers
        assert int(opt.state[p]["step"]) == result.updates
        assert opt.state[p]["square_avg"].abs().sum() > 0
    after = _weights(trainer)
    assert all(not torch.equal(before[k], after[k]) for k in before)
    # the CLI preset is the same config; explicit flags still override it
    assert main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1", "--frames",
                 "200", "--preset", "paper", "--n-steps", "7", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    saved = load_checkpoint(tmp_path / "checkpoint.pt")["config"]
    assert {k: saved[k] for k in ("reduction", "critic_coeff", "entropy_coeff", "max_grad_norm",
                                  "optimizer", "lr", "n_steps")} == {
        "reduction": "sum", "critic_coeff": 1.0, "entropy_coeff": 0.0, "max_grad_norm": None,
        "optimizer": "rmsprop", "lr": 7e-4, "n_steps": 7}


def test_a_policy_is_evaluated_on_another_layout_by_overriding_env_options(capsys):
    from microtraffic.pretrained import pretrained_path

    policy = recipes.load_policy(pretrained_path(), arms=4, num_envs=2)
    assert policy.env.base_env.world.n_entries == 4  # the recipe's env, on four arms
    assert policy.env_spec(radius=20.0)["kwargs"]["radius"] == 20.0
    assert main(["evaluate", "--pretrained", "--env", "arms=4", "--env", "radius=20.0",
                 "--steps", "60", "--num-envs", "2"]) == 0
    assert capsys.readouterr().out.startswith("car: ended")
    assert main(["evaluate", "--pretrained", "--env", "armz=4", "--steps", "10"]) == 2
    assert "unknown keyword argument 'armz'" in capsys.readouterr().err


# -- GAE(lambda) instead of n-step returns --------------------------------------------------
def _traffic_segment():
    """The traffic nets and one collected 4-lane, 30-step segment of the styled roundabout."""
    from torchrl.collectors import Collector

    torch.manual_seed(0)
    env = styled_roundabout(4, seed=0)
    actor, critic = traffic_actor_critic(env)["car"]
    collector = Collector(env, actor, frames_per_batch=4 * 30, total_frames=-1)
    segment = next(iter(collector))
    collector.shutdown()
    return actor, critic, segment


def test_gae_lambda_one_is_algorithm_4_and_a_smaller_lambda_changes_the_advantages(tmp_path):
    """On a collected traffic segment (a group, its vehicle mask, ends mid-segment), the worker's
    loss with ``gae_lambda=1`` equals Algorithm 4's n-step one; 0.9 is another estimate."""
    from microtraffic.a3c.worker import make_loss

    actor, critic, segment = _traffic_segment()
    assert segment["next", "car", "done"].any()  # vehicles end inside the segment
    losses = {}
    for lam in (None, 1.0, 0.9):
        loss = make_loss(A3CConfig(total_frames=1, gamma=0.98, gae_lambda=lam), actor, critic,
                         "car")
        losses[lam] = {k: v.detach() for k, v in loss(segment.clone()).items()}
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(losses[1.0][key], losses[None][key])
    assert not torch.allclose(losses[0.9]["loss_critic"], losses[None]["loss_critic"])
    # the CLI flag reaches the run's config
    assert main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1", "--frames",
                 "200", "--gae-lambda", "0.95", "--out", str(tmp_path), "--no-progress"]) == 0
    assert load_checkpoint(tmp_path / "checkpoint.pt")["config"]["gae_lambda"] == 0.95


def test_normalize_advantage_reaches_the_loss_of_a_traffic_segment_and_the_run(tmp_path):
    """On a collected traffic segment (its vehicle mask, ends mid-segment) the worker's loss with
    ``normalize_advantage`` changes the policy's loss only; the CLI flag reaches the config."""
    from microtraffic.a3c.worker import make_loss

    actor, critic, segment = _traffic_segment()
    losses = {}
    for norm in (False, True):
        loss = make_loss(A3CConfig(total_frames=1, gamma=0.98, normalize_advantage=norm),
                         actor, critic, "car")
        losses[norm] = {k: v.detach() for k, v in loss(segment.clone()).items()}
    for key in ("loss_critic", "loss_entropy"):
        torch.testing.assert_close(losses[True][key], losses[False][key])
    assert not torch.allclose(losses[True]["loss_objective"], losses[False]["loss_objective"])
    assert main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1", "--frames",
                 "200", "--normalize-advantage", "--out", str(tmp_path), "--no-progress"]) == 0
    assert load_checkpoint(tmp_path / "checkpoint.pt")["config"]["normalize_advantage"] is True


def test_the_entropy_schedule_s_flag_reaches_the_run_and_its_checkpoint(tmp_path):
    assert main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1", "--frames",
                 "200", "--entropy-coeff", "0.05", "--entropy-coeff-end", "0.001", "--out",
                 str(tmp_path), "--no-progress"]) == 0
    config = load_checkpoint(tmp_path / "checkpoint.pt")["config"]
    assert (config["entropy_coeff"], config["entropy_coeff_end"]) == (0.05, 0.001)
