"""The PettingZoo face with other libraries: back into TorchRL through its own
``PettingZooWrapper``, and Stable-Baselines3 PPO on the fixed-slot face through SuperSuit."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import TransformedEnv
from traffic_helpers import constant_driver

from microtraffic.envs import make
from microtraffic.envs.pettingzoo_face import make_pettingzoo
from microtraffic.sim.features import num_features
from microtraffic.transforms import VehicleReturns

pytestmark = pytest.mark.usefixtures("one_thread")


def _wrapper(max_steps: int, seed: int, **kw):
    from torchrl.envs import PettingZooWrapper

    with warnings.catch_warnings():  # TorchRL names the PettingZoo version it was tested with
        warnings.simplefilter("ignore", UserWarning)
        return PettingZooWrapper(make_pettingzoo("roundabout", max_steps=max_steps, seed=seed,
                                                 density=0.6, dt=0.4),
                                 use_mask=True, seed=seed, **kw)


def test_torchrl_pettingzoo_wrapper_round_trip():
    """TorchRL's wrapper reads an observation and an info per possible agent at reset (the face
    answers for the vehicles not yet on the road) and must not end the episode when one agent
    is done (``done_on_any=False``: TorchRL counts the agents not yet on the road as done)."""
    horizon = 60
    env = _wrapper(horizon, seed=5, done_on_any=False)
    agents = env.group_map["car"]
    n = len(agents)
    assert n == 8 * (horizon // 2 + 1)
    assert env.observation_spec["car", "mask"].shape == (n,)  # TorchRL: no trailing 1
    assert env.full_done_spec["car", "done"].shape == (n, 1)
    assert env.observation_spec["car", "observation"].shape == (n, num_features(4))
    assert set(env.observation_spec["car", "info"].keys()) == {
        "speed", "arrived", "crashed", "timed_out", "travel_time", "entry_gap"}

    accelerate = TensorDictModule(lambda obs: torch.full(obs.shape[:-1], 2),
                            in_keys=[("car", "observation")], out_keys=[("car", "action")])
    start = env.reset(seed=5)  # handed on to the face's reset
    td = env.rollout(2 * horizon, accelerate, break_when_any_done=False, auto_reset=False,
                     tensordict=start)
    mask, nxt = td["car", "mask"], td["next", "car"]
    assert mask.shape == (2 * horizon, n) and nxt["done"].shape == (2 * horizon, n, 1)
    # the root is done at the horizon only, and TorchRL then resets the world
    assert td["next", "done"].squeeze(-1).nonzero().flatten().tolist() == [horizon - 1,
                                                                           2 * horizon - 1]

    # the same seed and actions through the PettingZoo face directly
    par = make_pettingzoo("roundabout", max_steps=horizon, density=0.6, dt=0.4)
    par.reset(seed=5)
    index = {a: k for k, a in enumerate(agents)}
    for t in range(horizon):
        live = set(par.agents)
        assert {agents[k] for k in mask[t].nonzero().flatten().tolist()} == live, t
        _, rew, term, trunc, _ = par.step(dict.fromkeys(par.agents, 2))
        for a in live:  # each vehicle that acted: its reward and its own done, per agent
            k = index[a]
            assert float(nxt["reward"][t, k, 0]) == pytest.approx(rew[a], abs=1e-6)
            assert bool(nxt["done"][t, k, 0]) == (term[a] or trunc[a])
    # a vehicle acts in one unbroken run of steps within an episode: never revived
    runs = (mask[:horizon].int().diff(dim=0) == 1).sum(0) + mask[0].int()
    assert runs.max() == 1 and mask[:horizon].any(0).sum() > 8  # more vehicles than slots
    assert (nxt["done"][: horizon - 1].squeeze(-1) & mask[: horizon - 1]).sum() >= 3

    # TorchRL's default (done_on_any=True) ends the episode at the first step
    first = _wrapper(horizon, seed=5).rollout(horizon, accelerate)
    assert first.shape == (1,)


# ---------------------------------------------------------------------- SB3 + SuperSuit
# the recipe of the pretrained model (0.4 s decisions), with the speed term weighted 0.5: what
# ~30k frames of PPO can learn shows, each vehicle holding its cruise speed (8 m/s)
RECIPE = dict(dt=0.4, max_vehicle_steps=150, danger_time=4.0, reward_weights={"speed": 0.5})
CRUISE = 8.0


class _SB3(nn.Module):
    """A trained SB3 model as a TorchRL policy module: the mode of its action distribution."""

    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        flat = observation.reshape(-1, observation.shape[-1]).numpy()
        action, _ = self.model.predict(flat, deterministic=True)
        return torch.as_tensor(action, dtype=torch.long).reshape(observation.shape[:-1])


def _drive(module: nn.Module, seed: int, steps: int = 300) -> dict[str, float]:
    """Mean return of the vehicles that ended, and the mean distance from the cruise speed,
    on 4 worlds of the TorchRL face with a fixed seed (the same traffic for every driver)."""
    env = TransformedEnv(make("roundabout", num_envs=4, seed=seed, **RECIPE), VehicleReturns())
    policy = TensorDictModule(module, in_keys=[("car", "observation")],
                              out_keys=[("car", "action")])
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    nxt = td["next", "car"]
    done = nxt["done"].squeeze(-1)
    speed = nxt["info", "speed"].squeeze(-1)[td["car", "mask"]]
    return {"ended": int(done.sum()),
            "return": float(nxt["episode_reward"].squeeze(-1)[done].mean()),
            "speed error": float((speed - CRUISE).abs().mean())}


@pytest.mark.slow
def test_sb3_ppo_learns_on_the_slot_face_through_supersuit(test_seed):
    ss = pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(test_seed)
    par = make_pettingzoo("roundabout", max_steps=300, seed=test_seed, agent_mode="slots",
                          **RECIPE)
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(par), 4, num_cpus=0,
                                 base_class="stable_baselines3")
    venv.venv.reset(seed=test_seed)  # worlds seeded seed..seed+3 (SB3's own seeding fails here)
    model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=8,
                    learning_rate=1e-3, gamma=0.9, ent_coef=0.0, device="cpu",
                    policy_kwargs={"net_arch": [64, 64]}, verbose=0)
    model.learn(30_000)

    seed = 1000 + test_seed  # unseen traffic
    trivial = {f"always {a}": _drive(constant_driver(a).module, seed) for a in range(3)}
    learned = _drive(_SB3(model), seed)
    best = max(trivial, key=lambda k: trivial[k]["return"])
    # seeds 0-9: see the report in docs/simulator.md ("Stable-Baselines3 through SuperSuit")
    assert learned["ended"] > 100 and trivial[best]["ended"] > 100, (trivial, learned)
    assert learned["return"] >= trivial[best]["return"] + 1.0, (best, trivial, learned)
    assert learned["speed error"] <= min(m["speed error"] for m in trivial.values()) - 1.0, (
        trivial, learned)
