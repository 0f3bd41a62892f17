"""A3CLoss against hand-computed n-step returns (Algorithm 4, lines 18-23)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.modules import ActorValueOperator, ProbabilisticActor, ValueOperator
from torchrl.objectives import A2CLoss, ValueEstimators
from torchrl.objectives.value import TD1Estimator

from microtraffic.objectives import A3CLoss, split_common
from microtraffic.objectives.a3c_loss import _GROUP_KEYS

GAMMA = 0.9
N_ACT = 3


def _nets(group: str | None = None):
    obs = "observation" if group is None else (group, "observation")
    logits = "logits" if group is None else (group, "logits")
    action = "action" if group is None else (group, "action")
    value = "state_value" if group is None else (group, "state_value")
    torch.manual_seed(0)
    actor = ProbabilisticActor(
        TensorDictModule(nn.Linear(2, N_ACT), in_keys=[obs], out_keys=[logits]),
        in_keys={"logits": logits},
        out_keys=[action],
        distribution_class=Categorical,
        return_log_prob=False,
    )
    critic = ValueOperator(nn.Linear(2, 1), in_keys=[obs], out_keys=[value])
    return actor, critic


def _segment(n_agents: int | None = None):
    """One lane, 5 steps; a termination at step 1, a truncation at step 3."""
    torch.manual_seed(1)
    T = 5
    agent = () if n_agents is None else (n_agents,)
    obs = torch.randn(1, T, *agent, 2)
    next_obs = torch.cat([obs[:, 1:], torch.randn(1, 1, *agent, 2)], 1)
    reward = torch.randn(1, T, *agent, 1)
    terminated = torch.zeros(1, T, *agent, 1, dtype=torch.bool)
    truncated = torch.zeros_like(terminated)
    terminated[:, 1] = True
    truncated[:, 3] = True
    action = torch.randint(N_ACT, (1, T, *agent))
    return obs, next_obs, reward, terminated, truncated, action


def _segment_td() -> TensorDict:
    """The segment of :func:`_segment` as a single-agent rollout tensordict."""
    obs, next_obs, reward, terminated, truncated, action = _segment()
    return TensorDict(
        {"observation": obs, "action": action,
         "next": {"observation": next_obs, "reward": reward,
                  "done": terminated | truncated, "terminated": terminated}},
        batch_size=[1, 5],
    )


def _returns(reward, terminated, truncated, v_next):
    """Algorithm 4 line 18-20, written out step by step for one lane (and each agent)."""
    T = reward.shape[1]
    R = torch.zeros_like(reward)
    running = v_next[:, T - 1]  # line 18: bootstrap the segment's end from V(s_t)
    for i in reversed(range(T)):
        if terminated[:, i].all():
            running = torch.zeros_like(running)  # line 18: 0 if terminal
        elif truncated[:, i].all():
            running = v_next[:, i]  # a truncation bootstraps from V(s_next)
        running = reward[:, i] + GAMMA * running  # line 20
        R[:, i] = running
    return R


@pytest.mark.parametrize("reduction", ["sum", "mean"])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("estimator", ["td1", "gae_lambda_1"])
def test_single_agent_matches_algorithm_4(reduction, masked, estimator):
    """TD(1) takes the loss's own targets; GAE with lambda 1 (the same returns) TorchRL's path."""
    actor, critic = _nets()
    obs, next_obs, reward, terminated, truncated, action = _segment()
    done = terminated | truncated
    td = TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {
                "observation": next_obs,
                "reward": reward,
                "done": done,
                "terminated": terminated,
            },
        },
        batch_size=[1, 5],
    )
    mask = torch.tensor([[True, True, False, True, True]])
    if masked:
        td["valid"] = mask
    loss = A3CLoss(actor, critic, entropy_coeff=0.0, critic_coeff=1.0, reduction=reduction,
                   mask_key="valid" if masked else None)
    if estimator == "td1":
        loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    else:
        loss.make_value_estimator(ValueEstimators.GAE, gamma=GAMMA, lmbda=1.0)
    out = loss(td)

    with torch.no_grad():
        v = critic.module(obs)
        v_next = critic.module(next_obs)
    R = _returns(reward, terminated, truncated, v_next)
    logp = torch.distributions.Categorical(logits=actor.module[0].module(obs)).log_prob(action)
    adv = (R - v).squeeze(-1)
    pg = -(logp * adv)  # line 21, negated for descent
    vl = (R - critic.module(obs)).pow(2).squeeze(-1)  # line 22
    w = mask.float() if masked else torch.ones_like(pg)
    if reduction == "sum":
        exp_pg, exp_vl = (pg * w).sum(), (vl * w).sum()
    else:
        exp_pg, exp_vl = (pg * w).sum() / w.sum(), (vl * w).sum() / w.sum()
    torch.testing.assert_close(out["loss_objective"], exp_pg)
    torch.testing.assert_close(out["loss_critic"], exp_vl)
    assert set(out.keys()) == {"loss_objective", "loss_critic"}


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("estimator", ["td1", "gae_lambda_1"])
def test_normalize_advantage_standardises_over_the_valid_entries_only(masked, estimator):
    """Line 21 with the segment's advantages standardised over the entries the mask keeps (a
    masked entry moves neither their mean nor their spread); line 22 is untouched."""
    actor, critic = _nets()
    _, _, _, terminated, truncated, _ = _segment()
    td = _segment_td()
    td["next", "reward"][0, 2] = 50.0  # the masked step: it would dominate the spread
    mask = torch.tensor([[True, True, False, True, True]])
    if masked:
        td["valid"] = mask
    kw = dict(entropy_coeff=0.0, critic_coeff=1.0, mask_key="valid" if masked else None)
    loss = A3CLoss(actor, critic, normalize_advantage=True, **kw)
    if estimator == "td1":
        loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    else:
        loss.make_value_estimator(ValueEstimators.GAE, gamma=GAMMA, lmbda=1.0)
    out = loss(td)

    obs = td["observation"]
    with torch.no_grad():
        v = critic.module(obs)
        R = _returns(td["next", "reward"], terminated, truncated,
                     critic.module(td["next", "observation"]))
    logits = actor.module[0].module(obs)
    logp = torch.distributions.Categorical(logits=logits).log_prob(td["action"])
    adv = (R - v).squeeze(-1)
    keep = mask if masked else torch.ones_like(mask)
    std = (adv - adv[keep].mean()) / (adv[keep].std() + 1e-8)
    w = keep.float()
    torch.testing.assert_close(out["loss_objective"], (-(logp * std) * w).sum() / w.sum())
    vl = (R - critic.module(obs)).pow(2).squeeze(-1)
    torch.testing.assert_close(out["loss_critic"], (vl * w).sum() / w.sum())
    plain = A3CLoss(actor, critic, **kw)
    plain.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    assert not torch.allclose(plain(td)["loss_objective"], out["loss_objective"])


def test_normalize_advantage_and_a_running_advantage_norm_are_refused_together():
    from torchrl.modules import RunningValueNorm

    actor, critic = _nets()
    with pytest.raises(ValueError, match="normalize_advantage=True and an advantage_norm"):
        A3CLoss(actor, critic, normalize_advantage=True, advantage_norm=RunningValueNorm())


def test_entropy_outputs_and_gradients_reach_both_nets():
    actor, critic = _nets()
    td = _segment_td()
    loss = A3CLoss(actor, critic, entropy_coeff=0.01)
    out = loss(td)
    assert {"loss_objective", "loss_critic", "loss_entropy", "entropy"} <= set(out.keys())
    assert out["entropy"] > 0
    A3CLoss.total(out).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_group_with_team_done_and_agent_mask(reduction):
    """A group key, team-level done flags broadcast to 3 agents, one empty slot masked out."""
    g, n = "car", 3
    actor, critic = _nets(g)
    obs, next_obs, reward, terminated, truncated, action = _segment(n)
    # team-level flags: one per lane and step, as VMAS emits them
    team_term = terminated[..., 0, :]
    team_trunc = truncated[..., 0, :]
    mask = torch.ones(1, 5, n, dtype=torch.bool)
    mask[:, :, 2] = False  # slot 2 holds no vehicle
    obs[:, :, 2] = 1e4  # garbage in an empty slot must not leak into the loss
    next_obs[:, :, 2] = -1e4
    reward[:, :, 2] = 1e4
    td = TensorDict(
        {
            g: {"observation": obs, "action": action, "mask": mask},
            "next": {
                g: {"observation": next_obs, "reward": reward},
                "done": team_term | team_trunc,
                "terminated": team_term,
            },
        },
        batch_size=[1, 5],
    )
    loss = A3CLoss(actor, critic, entropy_coeff=0.0, critic_coeff=1.0, reduction=reduction,
                   group=g)
    loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    out = loss(td)
    assert torch.isfinite(out["loss_objective"]) and torch.isfinite(out["loss_critic"])

    keep = slice(0, 2)
    with torch.no_grad():
        v = critic.module(obs[:, :, keep])
        v_next = critic.module(next_obs[:, :, keep])
    R = _returns(reward[:, :, keep], terminated[:, :, keep], truncated[:, :, keep], v_next)
    logits = actor.module[0].module(obs[:, :, keep])
    logp = torch.distributions.Categorical(logits=logits).log_prob(action[:, :, keep])
    pg = -(logp * (R - v).squeeze(-1))
    vl = (R - critic.module(obs[:, :, keep])).pow(2).squeeze(-1)
    div = 1 if reduction == "sum" else pg.numel()
    torch.testing.assert_close(out["loss_objective"], pg.sum() / div)
    torch.testing.assert_close(out["loss_critic"], vl.sum() / div)
    A3CLoss.total(out).backward()
    grads = [p.grad.clone() for p in critic.parameters()]
    critic.zero_grad()
    vl.sum().div(div).backward()  # the gradient of the valid entries alone
    for got, want in zip(grads, critic.parameters()):
        torch.testing.assert_close(got, want.grad)


def test_bad_arguments_are_named():
    actor, critic = _nets()
    with pytest.raises(ValueError, match="reduction='avg'"):
        A3CLoss(actor, critic, reduction="avg")
    with pytest.raises(ValueError, match="loss_critic_type='huber'"):
        A3CLoss(actor, critic, loss_critic_type="huber")
    with pytest.raises(ValueError, match="entropy_coeff=-1"):
        A3CLoss(actor, critic, entropy_coeff=-1)
    with pytest.raises(TypeError):  # the discount belongs to the value estimator, as in TorchRL
        A3CLoss(actor, critic, gamma=0.9)


def test_configured_the_torchrl_way_keys_after_construction():
    """Construct, then ``set_keys`` and ``make_value_estimator``, as TorchRL's own losses are
    configured: the value estimator is built lazily, so the group's keys reach it."""
    g = "car"
    actor, critic = _nets(g)
    obs, next_obs, reward, terminated, truncated, action = _segment(2)
    td = TensorDict({g: {"observation": obs, "action": action},
                     "next": {g: {"observation": next_obs, "reward": reward,
                                  "done": terminated | truncated, "terminated": terminated}}},
                    batch_size=[1, 5])
    loss = A3CLoss(actor, critic, entropy_coeff=0.0)
    loss.set_keys(**{k: (g, v) for k, v in {
        "action": "action", "reward": "reward", "done": "done", "terminated": "terminated",
        "value": "state_value", "advantage": "advantage", "value_target": "value_target",
        "sample_log_prob": "action_log_prob"}.items()})
    loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    by_keys = loss(td.clone())
    short = A3CLoss(actor, critic, entropy_coeff=0.0, group=g)
    short.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    shorthand = short(td.clone())
    for k in ("loss_objective", "loss_critic"):
        torch.testing.assert_close(by_keys[k], shorthand[k])
    default = A3CLoss(actor, critic, entropy_coeff=0.0, group=g)  # TorchRL's default discount
    assert default.value_estimator.gamma == pytest.approx(0.99)
    assert isinstance(default.value_estimator, TD1Estimator)


def _shared_trunk_nets():
    """TorchRL's ActorValueOperator: a trunk, a policy head and a value head."""
    torch.manual_seed(0)
    trunk = TensorDictModule(nn.Sequential(nn.Linear(2, 8), nn.Tanh()), in_keys=["observation"],
                             out_keys=["hidden"])
    policy_head = ProbabilisticActor(
        TensorDictModule(nn.Linear(8, N_ACT), in_keys=["hidden"], out_keys=["logits"]),
        in_keys={"logits": "logits"}, out_keys=["action"], distribution_class=Categorical,
        return_log_prob=True)
    value_head = ValueOperator(nn.Linear(8, 1), in_keys=["hidden"])
    both = ActorValueOperator(trunk, policy_head, value_head)
    return both.get_policy_operator(), both.get_value_operator(), trunk


def test_a_shared_trunk_runs_once_per_segment_with_the_same_losses_and_gradients():
    td = _segment_td()
    results = {}
    for share in (False, True):
        actor, critic, trunk = _shared_trunk_nets()
        calls: list[bool] = []
        trunk.register_forward_hook(lambda *_, calls=calls: calls.append(torch.is_grad_enabled()))
        loss = A3CLoss(actor, critic, entropy_coeff=0.01, share_common=share)
        loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
        out = loss(td.clone())
        A3CLoss.total(out).backward()
        grads = [p.grad.clone() for p in actor.parameters()] + [
            p.grad.clone() for p in critic.module[1].parameters()]
        results[share] = (out, grads, calls)
    (out_a, grads_a, calls_a), (out_b, grads_b, calls_b) = results[False], results[True]
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(out_b[key], out_a[key])
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(gb, ga)
    # A2CLoss: the values of the states and next states (one call under vmap), the critic's
    # loss, the actor's log-probabilities
    assert len(calls_a) >= 3
    assert calls_b == [False, True]  # once on the bootstrap next states without, once with


def test_split_common_needs_the_same_first_module():
    actor, critic, trunk = _shared_trunk_nets()
    common, actor_head, critic_head = split_common(actor, critic)
    assert common is trunk and "hidden" in actor_head.in_keys and "hidden" in critic_head.in_keys
    other_actor, other_critic = _nets()
    assert split_common(other_actor, other_critic) is None  # separate nets: nothing to share
    assert split_common(actor, _shared_trunk_nets()[1]) is None  # equal, not the same module


def _agents_segment(g: str = "car", lanes: int = 3, steps: int = 6, n: int = 4):
    """A multi-agent segment with per-agent terminations and truncations anywhere, lane 0
    without truncations, and a validity mask with about a fifth of the entries empty."""
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(lanes, steps, n, 2, generator=gen)
    next_obs = torch.randn(lanes, steps, n, 2, generator=gen)
    terminated = torch.rand(lanes, steps, n, 1, generator=gen) < 0.15
    truncated = (torch.rand(lanes, steps, n, 1, generator=gen) < 0.1) & ~terminated
    truncated[0] = False  # lane 0: no truncation, only its last step bootstraps
    mask = torch.rand(lanes, steps, n, generator=gen) > 0.2
    action = torch.randint(N_ACT, (lanes, steps, n), generator=gen)
    td = TensorDict({g: {"observation": obs, "action": action, "mask": mask},
                     "next": {g: {"observation": next_obs,
                                  "reward": torch.randn(lanes, steps, n, 1, generator=gen),
                                  "done": terminated | truncated, "terminated": terminated}}},
                    batch_size=[lanes, steps])
    return td, truncated


def test_td1_returns_read_the_critic_only_where_the_recursion_bootstraps():
    """The targets and advantages equal TorchRL's ``TD1Estimator`` (which evaluates every next
    state), while the critic sees, of the next states, only the segment's last step and the
    steps where some agent was truncated."""
    g = "car"
    td, truncated = _agents_segment(g)
    actor, critic = _nets(g)
    reference = TD1Estimator(gamma=GAMMA, value_network=critic)
    reference.set_keys(value=(g, "state_value"), reward=(g, "reward"), done=(g, "done"),
                       terminated=(g, "terminated"), advantage=(g, "advantage"),
                       value_target=(g, "value_target"))
    expected = reference(td.clone())

    loss = A3CLoss(actor, critic, group=g)
    loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    seen: list[torch.Tensor] = []
    critic.register_forward_hook(
        lambda module, args, out: seen.append(args[0].get((g, "observation"))))
    got = loss._td1_entries(td.clone())
    for key in ("value_target", "advantage", "state_value"):
        torch.testing.assert_close(got[g, key], expected[g, key])
    rows = truncated.flatten(2).any(-1)
    rows[:, -1] = True
    obs, next_obs = td[g, "observation"], td["next", g, "observation"]
    assert len(seen) == 2  # the bootstraps, then every state
    assert seen[0].shape == (int(rows.sum()), 4, 2) and int(rows.sum()) < 3 * 6
    torch.testing.assert_close(seen[0], next_obs[rows])
    assert seen[1].shape == obs.shape


@pytest.mark.parametrize("agents", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_the_critic_runs_once_over_the_states_with_the_losses_and_gradients_of_torchrls_a2c(
        agents, reduction):
    """The TD(1) path evaluates ``V(s_i)`` once, with gradients, for both the advantage and the
    critic's loss (and the bootstrap next states without); its losses and gradients equal
    TorchRL's ``A2CLoss`` with its ``TD1Estimator``, which runs the critic on every next state
    and again for its loss. Single-agent, and multi-agent with per-agent terminations,
    truncations and empty slots."""
    g = "car" if agents else None
    td = _agents_segment(g)[0] if agents else _segment_td()
    obs_key = (g, "observation") if agents else "observation"
    results = {}
    for which in ("ours", "torchrl"):
        actor, critic = _nets(g)
        calls: list[tuple[int, bool]] = []
        for net in (actor.module[0], critic):  # the actor's logits module
            net.register_forward_hook(lambda module, args, out, calls=calls: calls.append(
                (args[0].get(obs_key).shape[:-1].numel(), torch.is_grad_enabled())))
        options = dict(entropy_coeff=0.01, critic_coeff=0.5, loss_critic_type="l2",
                       reduction=reduction)
        if which == "ours":
            loss = A3CLoss(actor, critic, group=g, **options)
        else:
            loss = A2CLoss(actor, critic, entropy_bonus=True, functional=False, **options)
            if agents:
                loss.set_keys(**{key: (g, entry) for key, entry in _GROUP_KEYS.items()})
                loss.loss_mask_key = (g, "mask")
        loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
        out = loss(td.clone())
        A3CLoss.total(out).backward()
        grads = [p.grad.clone() for p in (*actor.parameters(), *critic.parameters())]
        results[which] = (out, grads, calls)
    (out_a, grads_a, calls_a), (out_b, grads_b, _) = results["ours"], results["torchrl"]
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(out_a[key], out_b[key])
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(ga, gb)
    # the bootstrap next states without gradients, then every state with them: the critic,
    # then the actor's logits
    states = td.get(obs_key).shape[:-1].numel()
    assert not calls_a[0][1] and calls_a[1:] == [(states, True), (states, True)]
    if not agents:  # the truncation at step 3 and the segment's end
        assert calls_a[0][0] == 2
