"""The asynchronous machinery: gradient push, concurrency, crashes, checkpoints, bad input."""

from __future__ import annotations

import functools
import multiprocessing
import time

import pytest
import torch
from a3c_helpers import cartpole, dying_cartpole, raising_cartpole, shared_trunk_nets
from tensordict import TensorDict
from torchrl.envs import RewardSum, TransformedEnv

from microtraffic.a3c import (
    A3C,
    A3CConfig,
    ActorCritic,
    WeightCopier,
    WorkerError,
    load_checkpoint,
    push_gradients,
)
from microtraffic.a3c.episodes import EpisodeReturns, LaneEpisodeEnds
from microtraffic.envs import make
from microtraffic.nets import mlp_actor_critic, traffic_actor_critic
from microtraffic.objectives import A3CLoss


def _batch(env, actor, steps=6):
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def test_shared_trunk_receives_policy_and_value_gradients():
    env = cartpole()
    local = ActorCritic(*shared_trunk_nets(env))
    global_ = ActorCritic(*shared_trunk_nets(env))
    WeightCopier(global_, local)()
    trunk_l = local.actor.module[0].module[0].module[0].weight
    trunk_g = global_.actor.module[0].module[0].module[0].weight
    assert local.critic.module[0] is local.actor.module[0].module[0]  # truly shared
    batch = _batch(env, local.actor)
    loss = A3CLoss(local.actor, local.critic, entropy_coeff=0.0)
    out = loss(batch)
    g_pi = torch.autograd.grad(out["loss_objective"], trunk_l, retain_graph=True)[0]
    g_v = torch.autograd.grad(out["loss_critic"], trunk_l, retain_graph=True)[0]
    assert g_pi.abs().sum() > 0 and g_v.abs().sum() > 0
    A3CLoss.total(out).backward()
    push_gradients(local, global_)
    torch.testing.assert_close(trunk_g.grad, g_pi + g_v)
    before = trunk_g.detach().clone()
    torch.optim.SGD(global_.parameters(), lr=0.1).step()
    torch.testing.assert_close(trunk_g.detach(), before - 0.1 * (g_pi + g_v))


def test_weight_copy_is_in_place_and_invisible_to_autograd():
    env = cartpole()
    local, global_ = ActorCritic(*mlp_actor_critic(env)), ActorCritic(*mlp_actor_critic(env))
    ptrs = [p.data_ptr() for p in local.parameters()]
    WeightCopier(global_, local)()
    for lp, gp in zip(local.parameters(), global_.parameters()):
        torch.testing.assert_close(lp, gp)
        assert lp.grad is None and lp.requires_grad
    assert ptrs == [p.data_ptr() for p in local.parameters()]


def _config(**kw):
    base = dict(num_workers=2, n_steps=5, total_frames=4_000, log_interval=0.2, seed=3)
    base.update(kw)
    return A3CConfig(**base)


def test_two_workers_update_the_same_global_nets_concurrently():
    trainer = A3C(cartpole, mlp_actor_critic, _config(), progress=False)
    before = [p.detach().clone() for p in trainer.global_nets[""].parameters()]
    result = trainer.train()
    assert result.frames >= 4_000
    assert all(n > 0 for n in result.worker_updates.values()), result.worker_updates
    assert sum(result.worker_updates.values()) == result.updates
    opt = trainer.optimizers[""]
    steps = {int(opt.state[p]["step"]) for p in trainer.global_nets[""].parameters()}
    assert steps == {result.updates}  # the shared step count holds both workers' steps
    (a0, b0), (a1, b1) = result.worker_spans[0], result.worker_spans[1]
    assert a0 < b1 and a1 < b0  # their update periods overlap: they ran concurrently
    after = list(trainer.global_nets[""].parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after))
    assert not multiprocessing.active_children()


def test_delayed_a3c_pushes_once_per_episode():
    # one lane: every episode end is one push, and nothing else pushes
    trainer = A3C(functools.partial(cartpole, 1), mlp_actor_critic,
                  _config(update="episode", num_workers=1, total_frames=1_500), progress=False)
    result = trainer.train()
    assert result.episodes >= 20
    assert result.updates == result.episodes
    opt = trainer.optimizers[""]
    assert {int(opt.state[p]["step"]) for p in trainer.global_nets[""].parameters()} == {
        result.updates}


def test_delayed_a3c_pushes_once_every_lane_has_ended_an_episode():
    done = torch.zeros(3, 4, 1, dtype=torch.bool)  # [lanes, steps, 1]
    rule = LaneEpisodeEnds(torch.Size([3]), [EpisodeReturns("reward")])

    def segment(*ends):
        d = done.clone()
        for lane, step in ends:
            d[lane, step] = True
        return TensorDict({"next": {"done": d, "reward": torch.zeros(3, 4, 1)}}, [3, 4])

    assert not rule.all_ended(segment((0, 1), (1, 3)))  # lane 2 still driving
    assert not rule.all_ended(segment((0, 2)))
    assert rule.all_ended(segment((2, 0)))  # now every lane has ended one: push
    assert not rule.all_ended(segment((0, 0), (1, 0)))  # counting starts afresh
    assert rule.all_ended(segment((2, 3)))


def test_delayed_a3c_trains_multi_agent_traffic():
    # a lane of a traffic world ends an episode whenever one of its vehicles does
    factory = functools.partial(make, "roundabout", num_envs=2, typologies={"car": 4},
                                max_vehicle_steps=30)
    trainer = A3C(factory, traffic_actor_critic, _config(update="episode", num_workers=1,
                                                         total_frames=600), progress=False)
    before = [p.detach().clone() for p in trainer.global_nets["car"].parameters()]
    result = trainer.train()
    segments = result.frames // (5 * 2)
    assert 0 < result.updates < segments  # some segments ended no lane's last episode
    assert result.episodes > result.updates  # several vehicle episodes per push
    after = list(trainer.global_nets["car"].parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after))


@pytest.mark.parametrize("factory,pattern", [
    (dying_cartpole, r"died with exit code -9"),
    (raising_cartpole, r"(?s)worker \d raised:.*RuntimeError: simulated failure inside the env"),
])
def test_a_failing_worker_surfaces_quickly_without_orphans(factory, pattern):
    trainer = A3C(factory, mlp_actor_critic, _config(total_frames=10**9), progress=False)
    start = time.monotonic()
    with pytest.raises(WorkerError, match=pattern):
        trainer.train()
    assert time.monotonic() - start < 30
    assert not multiprocessing.active_children()


def test_checkpoint_resume_continues_counters(tmp_path):
    first = A3C(cartpole, mlp_actor_critic, _config(total_frames=2_000), output_dir=tmp_path,
                meta={"note": "resume"}, progress=False)
    r1 = first.train()
    ckpt = tmp_path / "checkpoint.pt"
    data = torch.load(ckpt, weights_only=True)  # plain data only
    assert data["counters"]["frames"] == r1.frames and data["meta"] == {"note": "resume"}
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert (tmp_path / "logs").is_dir()

    second = A3C(cartpole, mlp_actor_critic, _config(total_frames=r1.frames + 2_000),
                 output_dir=tmp_path, progress=False)
    second.load(ckpt)
    for p, q in zip(first.global_nets[""].parameters(), second.global_nets[""].parameters()):
        torch.testing.assert_close(p, q)
    r2 = second.train()
    assert r2.frames >= r1.frames + 2_000
    assert r2.updates > r1.updates
    p0 = next(second.global_nets[""].parameters())
    assert int(second.optimizers[""].state[p0]["step"]) == r2.updates
    assert load_checkpoint(ckpt)["counters"]["updates"] == r2.updates


def test_checkpoint_with_pickled_objects_is_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"format": "microtraffic.a3c/1", "obj": TransformedEnv}, bad)
    with pytest.raises(ValueError, match="holds pickled Python objects"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("kw,pattern", [
    ({"n_steps": 0}, "n_steps=0"),
    ({"num_workers": 0}, "num_workers=0"),
    ({"optimizer": "sgd"}, "unknown optimiser 'sgd'"),
    ({"update": "sometimes"}, "update='sometimes'"),
    ({"lr_schedule": "cosine"}, r"lr_schedule='cosine'; expected one of \['constant', 'linear'\]"),
    ({"total_frames": None, "max_seconds": None}, "no budget"),
    ({"gae_lambda": 1.5}, r"gae_lambda=1.5; expected a value in \[0, 1\] or None"),
    ({"normalize_advantage": "yes"}, "normalize_advantage='yes'; expected true or false"),
    ({"entropy_coeff_end": -0.1}, r"entropy_coeff_end=-0.1; expected a weight >= 0 or None"),
    ({"entropy_coeff": 0.0, "entropy_coeff_end": 0.01},
     r"entropy_coeff=0.0 turns it off; expected entropy_coeff > 0"),
])
def test_bad_config_fails_before_any_process(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        A3C(cartpole, mlp_actor_critic, _config(**kw), progress=False)
    assert not multiprocessing.active_children()


def test_linear_lr_schedule_anneals_to_zero_over_the_nearer_budget():
    constant = A3CConfig(lr=1e-3, total_frames=1_000)
    assert constant.lr_at(900, 1e6) == 1e-3
    frames = A3CConfig(lr=1e-3, lr_schedule="linear", total_frames=1_000)
    assert frames.lr_at(0, 1e6) == pytest.approx(1e-3)  # no time budget: frames only
    assert frames.lr_at(250, 0.0) == pytest.approx(0.75e-3)
    assert frames.lr_at(1_200, 0.0) == 0.0  # never negative past the budget
    both = A3CConfig(lr=1e-3, lr_schedule="linear", total_frames=1_000, max_seconds=100.0)
    assert both.lr_at(100, 60.0) == pytest.approx(0.4e-3)  # the clock is nearer its end
    assert both.lr_at(800, 10.0) == pytest.approx(0.2e-3)  # the frames are


def test_an_entropy_schedule_runs_a_straight_line_over_the_nearer_budget():
    constant = A3CConfig(entropy_coeff=0.1, total_frames=1_000)
    assert constant.entropy_coeff_at(900, 1e6) == 0.1
    frames = A3CConfig(entropy_coeff=0.1, entropy_coeff_end=0.01, total_frames=1_000)
    assert frames.entropy_coeff_at(0, 1e6) == pytest.approx(0.1)  # no time budget: frames only
    assert frames.entropy_coeff_at(500, 0.0) == pytest.approx(0.055)
    assert frames.entropy_coeff_at(2_000, 0.0) == pytest.approx(0.01)  # held past the budget
    both = A3CConfig(entropy_coeff=0.01, entropy_coeff_end=0.05, total_frames=1_000,
                     max_seconds=100.0)
    assert both.entropy_coeff_at(100, 75.0) == pytest.approx(0.04)  # rising works too


class _RecordingLink:
    """A worker's link to nothing: counts frames, records each push's entropy weight."""

    def __init__(self) -> None:
        self.frames, self.pushed = 0, []

    def attach(self, learners):
        pass

    def pull(self, learner):
        pass

    def push(self, ready, lr):
        self.pushed.append((self.frames, float(ready[0].loss.entropy_coeff)))

    def count_frames(self, n):
        self.frames += n
        return self.frames

    def send(self, message):
        pass

    def stopping(self):
        return False


@pytest.mark.usefixtures("one_thread")  # the worker sets one thread for its process
def test_a_worker_anneals_its_losses_entropy_weight_segment_by_segment():
    from microtraffic.a3c.worker import run_segments

    config = _config(num_workers=1, n_steps=5, total_frames=400, entropy_coeff=0.2,
                     entropy_coeff_end=0.0)
    link = _RecordingLink()
    run_segments(0, cartpole, mlp_actor_critic, config, link)
    assert len(link.pushed) >= 5
    lanes = cartpole().batch_size.numel()
    for frames, coeff in link.pushed:  # each segment's weight is set from the frames before it
        assert coeff == pytest.approx(0.2 * (1 - (frames - 5 * lanes) / 400))
    assert link.pushed[0][1] == pytest.approx(0.2) and link.pushed[-1][1] < 0.05


@pytest.mark.usefixtures("one_thread")
def test_a_worker_tells_its_env_the_budget_spent_before_every_segment():
    from microtraffic.a3c.worker import run_segments

    link, told = _RecordingLink(), []

    def env_with_a_curriculum():
        env = cartpole()
        env.set_training_progress = lambda spent: told.append((link.frames, spent))
        return env

    config = _config(num_workers=1, n_steps=5, total_frames=400)
    run_segments(0, env_with_a_curriculum, mlp_actor_critic, config, link)
    assert told[0] == (0, 0.0) and len(told) >= 5
    assert [spent for _, spent in told] == [frames / 400 for frames, _ in told]
    lanes = cartpole().batch_size.numel()
    assert all(b[0] - a[0] == 5 * lanes for a, b in zip(told, told[1:]))  # once per segment


def test_a_push_steps_the_global_nets_at_the_rate_it_is_given():
    from types import SimpleNamespace

    from microtraffic.a3c.links import SharedMemoryLink
    from microtraffic.a3c.messages import Shared
    from microtraffic.optim import make_shared_optimizer

    env = cartpole()
    global_, local = ActorCritic(*mlp_actor_critic(env)), ActorCritic(*mlp_actor_critic(env))
    opt = make_shared_optimizer("adam", global_.parameters(), lr=1e-3)
    ctx = multiprocessing.get_context("spawn")
    shared = Shared({"": global_}, {"": opt}, ctx.Value("q", 0), ctx.Value("q", 0), None, None,
                    None)
    link = SharedMemoryLink(shared)
    learner = SimpleNamespace(name="", local=local)
    link.attach({"": learner})
    for p in local.parameters():
        p.grad = torch.ones_like(p)
    before = [p.detach().clone() for p in global_.parameters()]
    link.push([learner], 0.0)  # the schedule's end: statistics move, the weights do not
    assert all(torch.equal(b, p) for b, p in zip(before, global_.parameters()))
    link.push([learner], 0.01)  # Adam's first steps move every weight by about lr
    moved = [(b - p.detach()).abs().max() for b, p in zip(before, global_.parameters())]
    assert all(0.005 < float(m) < 0.02 for m in moved), moved
    assert {g["lr"] for g in opt.param_groups} == {0.01}
    assert shared.updates.value == 2


def test_a_linear_schedule_trains_to_the_end_of_its_budget():
    trainer = A3C(cartpole, mlp_actor_critic,
                  _config(lr_schedule="linear", num_workers=1, total_frames=1_000),
                  progress=False)
    result = trainer.train()
    assert result.frames >= 1_000 and result.updates > 0
    assert trainer.config.to_dict()["lr_schedule"] == "linear"


def test_unpicklable_factory_fails_before_any_process():
    with pytest.raises(ValueError, match="env_factory .* cannot be pickled"):
        A3C(lambda: cartpole(), mlp_actor_critic, _config(), progress=False)
    assert not multiprocessing.active_children()


def test_reward_sum_reports_episode_returns():
    # CartPole pays 1 per step: an episode's return is its length, counted here independently
    # seeded: an unseeded net may balance the pole for all 80 steps (the suite's earlier
    # tests leave the global RNG wherever they leave it)
    torch.manual_seed(0)
    env = TransformedEnv(cartpole(), RewardSum())
    env.set_seed(0)
    batch = _batch(env, mlp_actor_critic(env)[0], steps=80)
    done = batch["next", "done"].squeeze(-1)  # [lanes, steps]
    assert done.sum() >= 4
    for lane in range(done.shape[0]):
        ends = done[lane].nonzero().flatten().tolist()
        starts = [0] + [e + 1 for e in ends[:-1]]
        for start, end in zip(starts, ends):
            assert batch["next", "episode_reward"][lane, end].item() == end - start + 1


def test_target_return_stops_the_run_early():
    config = _config(total_frames=10**7, target_return=15.0, return_window=5)
    result = A3C(cartpole, mlp_actor_critic, config, progress=False).train()
    assert result.solved_at is not None
    frames, seconds = result.solved_at
    assert frames < 10**6 and seconds <= result.seconds
    assert len(result.returns) == 5 and sum(result.returns) / 5 >= 15.0
