"""VehicleReturns: one episode return per vehicle, where TorchRL's RewardSum sums a slot's
successive vehicles (the world never resets when a vehicle ends)."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv

from microtraffic import transforms
from microtraffic.envs import make, make_with_transforms
from microtraffic.transforms.returns import VehicleReturns

G = "car"


pytestmark = pytest.mark.usefixtures("one_thread")


def _lives(td) -> dict[tuple[int, int], list[tuple[int, float]]]:
    """Hand-computed returns of a rollout ``[E, T]``: per (world, slot), every vehicle that
    ended, as (step of its end, sum of its rewards from its spawn to its end). A vehicle's life
    is read from ``is_init`` (it spawned in the previous output) and ``done`` only."""
    E, T, n = td[G, "mask"].shape
    is_init = td[G, "is_init"].squeeze(-1).tolist()  # [E][T][n]: spawned in the last output
    reward = td["next", G, "reward"].squeeze(-1).tolist()
    done = td["next", G, "done"].squeeze(-1).tolist()
    out: dict[tuple[int, int], list[tuple[int, float]]] = {}
    for e in range(E):
        for i in range(n):
            acc = None
            for t in range(T):
                if is_init[e][t][i]:
                    acc = 0.0
                if acc is not None:
                    acc += reward[e][t][i]
                if done[e][t][i]:
                    if acc is not None:  # a vehicle that spawned inside the rollout
                        out.setdefault((e, i), []).append((t, acc))
                    acc = None
    return out


def _shown(td, key: str = "episode_reward") -> dict[tuple[int, int], list[tuple[int, float]]]:
    """What the transform shows at every vehicle end, in the same layout as :func:`_lives`."""
    value = td["next", G, key].squeeze(-1)
    done = td["next", G, "done"].squeeze(-1)
    out: dict[tuple[int, int], list[tuple[int, float]]] = {}
    for e, t, i in done.nonzero().tolist():
        out.setdefault((e, i), []).append((t, float(value[e, t, i])))
    return out


def _assert_same(hand, shown):
    assert set(hand) == set(shown)
    for key in hand:
        assert [t for t, _ in hand[key]] == [t for t, _ in shown[key]], key
        for (_, a), (_, b) in zip(hand[key], shown[key]):
            assert b == pytest.approx(a, abs=1e-4), key


def _env(**kw):
    return TransformedEnv(make("roundabout", num_envs=2, density=0.6, dt=0.4,
                               max_vehicle_steps=60, **kw), VehicleReturns())


def test_episode_reward_is_each_vehicles_sum_over_its_life():
    env = _env(seed=3)
    torch.manual_seed(3)
    td = env.rollout(250, break_when_any_done=False)
    hand, shown = _lives(td), _shown(td)
    _assert_same(hand, shown)
    # several vehicles ended in the same slot, and every ended vehicle started in the rollout
    assert sum(len(v) for v in hand.values()) >= 40
    assert sum(len(v) >= 3 for v in hand.values()) >= 8
    # empty slots read 0, and the spec describes the entry
    acted = td[G, "mask"]
    assert torch.all(td["next", G, "episode_reward"].squeeze(-1)[~acted] == 0)
    assert env.observation_spec[G, "episode_reward"].shape == (2, 8, 1)
    assert env.reset()[G, "episode_reward"].abs().sum() == 0


def test_reward_sum_with_group_resets_adds_up_successive_vehicles():
    """The pattern the docs warn against: TorchRL never resets a group here, so RewardSum's
    value at a vehicle's end is the sum of every vehicle the slot has hosted."""
    env = TransformedEnv(make("roundabout", num_envs=2, density=0.6, dt=0.4,
                              max_vehicle_steps=60, seed=3), VehicleReturns())
    env.append_transform(RewardSum(in_keys=[(G, "reward")], out_keys=[(G, "slot_sum")],
                                   reset_keys=[(G, "_reset")]))
    torch.manual_seed(3)
    td = env.rollout(250, break_when_any_done=False)
    per_vehicle, per_slot = _shown(td), _shown(td, "slot_sum")
    for key, ends in per_vehicle.items():
        running = 0.0
        for (t, r), (t2, s) in zip(ends, per_slot[key]):
            running += r
            assert t == t2 and s == pytest.approx(running, abs=1e-3)
    assert any(len(v) >= 2 for v in per_vehicle.values())


def test_sums_carry_across_collector_batches_and_world_resets():
    """Collector segments of 15 steps and worlds that restart every 70 steps (max_steps): the
    sums travel in the tensordict, so batch boundaries cut nothing and resets restart them."""
    env = _env(seed=5, max_steps=70)
    torch.manual_seed(5)
    collector = Collector(env, None, frames_per_batch=2 * 15, total_frames=2 * 15 * 12)
    td = torch.cat(list(collector), dim=1)  # [E, T]
    collector.shutdown()
    assert td["next", "done"].sum() >= 4  # both worlds restarted at least twice
    hand, shown = _lives(td), _shown(td)
    _assert_same(hand, shown)
    assert sum(len(v) for v in hand.values()) >= 30
    # right after a world's reset, every sum in it reads 0
    after_reset = td["next", "done"][:, :-1].squeeze(-1)  # [E, T - 1]
    assert td[G, "episode_reward"][:, 1:][after_reset].abs().sum() == 0


def test_a_vehicle_spawning_where_one_just_ended_starts_from_zero():
    """The env's contract allows a slot to refill in the step its vehicle ends (the built-in
    worlds wait a step): the ended vehicle's return is shown there, the new one starts at 0."""
    from tensordict import TensorDict

    t = VehicleReturns(groups=[G])

    def step(mask, is_init, prev, reward):
        root = TensorDict({G: {"mask": torch.tensor([[mask]]),
                               "is_init": torch.tensor([[[is_init]]]),
                               "episode_reward": torch.tensor([[[prev]]])}}, [1])
        nxt = TensorDict({G: {"reward": torch.tensor([[[reward]]])}}, [1])
        return float(t._step(root, nxt)[G, "episode_reward"])

    assert step(True, False, 2.0, 0.5) == 2.5  # a vehicle drives on
    assert step(True, True, 2.5, 0.25) == 0.25  # a new vehicle in the slot: a fresh sum
    assert step(False, False, 2.5, 0.0) == 0.0  # an empty slot


def test_vehicle_returns_is_a_transform_plugin_and_sums_the_styled_reward():
    """Through the registry, after the style transform (which rewrites the reward per
    vehicle): the sums are those of the reward the agents are trained on."""
    assert "vehicle_returns" in transforms.available()
    env = make_with_transforms("roundabout", [("style", {}), ("vehicle_returns", {})],
                               num_envs=2, seed=0, dt=0.4)
    torch.manual_seed(0)
    td = env.rollout(150, break_when_any_done=False)
    hand = _lives(td)
    _assert_same(hand, _shown(td))
    assert sum(len(v) for v in hand.values()) >= 15
    with pytest.raises(ValueError, match="in_kye"):
        transforms.make("vehicle_returns", in_kye="reward")


def test_needs_a_group_with_a_mask():
    from microtraffic.envs import make as make_env

    env = TransformedEnv(make_env("gym", id="CartPole-v1", num_envs=1), VehicleReturns())
    with pytest.raises(ValueError, match="no agent group"):
        env.reset()
