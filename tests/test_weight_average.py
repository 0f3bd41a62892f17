"""The global weights averaged over the end of a run (``A3CConfig.average_last``)."""

from __future__ import annotations

import copy
import importlib.util

import pytest
import torch
from a3c_helpers import cartpole
from torch import nn

from microtraffic.a3c import A3C, A3CConfig, load_checkpoint
from microtraffic.a3c import trainer as trainer_module
from microtraffic.a3c.averaging import SAMPLES, WeightAverage
from microtraffic.cli import main
from microtraffic.nets import mlp_actor_critic


def _nets() -> dict[str, nn.Module]:
    return {"": nn.Linear(3, 2), "truck": nn.Linear(2, 1)}


def test_the_mean_is_that_of_the_sampled_weights_written_in_place():
    nets = _nets()
    for net in nets.values():
        net.share_memory()
    ptrs = [p.data_ptr() for net in nets.values() for p in net.parameters()]
    average = WeightAverage(nets, share=0.5, samples=4)
    assert not average.due(0.49) and average.due(0.5)
    seen = []
    for value, spent in ((1.0, 0.5), (2.0, 0.7), (6.0, 0.9)):
        with torch.no_grad():
            for net in nets.values():
                for p in net.parameters():
                    p.fill_(value)
        seen.append(value)
        average.sample(nets, spent)
    with torch.no_grad():  # the last weights, which the mean replaces
        for net in nets.values():
            for p in net.parameters():
                p.fill_(-5.0)
    assert average.apply(nets)
    for net in nets.values():
        for p in net.parameters():
            torch.testing.assert_close(p.detach(), torch.full_like(p, sum(seen) / 3))
    assert [p.data_ptr() for net in nets.values() for p in net.parameters()] == ptrs
    assert all(p.is_shared() for net in nets.values() for p in net.parameters())


def test_samples_are_spread_evenly_over_the_averaged_share():
    nets = _nets()
    average = WeightAverage(nets, share=0.2)
    taken = []
    for i in range(10_001):  # the parent's polls, a budget spent in small steps
        spent = i / 10_000
        if average.due(spent):
            average.sample(nets, spent)
            taken.append(spent)
    assert taken[0] == pytest.approx(0.8)
    assert len(taken) == pytest.approx(SAMPLES, abs=1)
    gaps = [b - a for a, b in zip(taken, taken[1:])]
    assert max(gaps) - min(gaps) < 2e-4


def test_a_run_that_never_reached_the_share_keeps_its_weights():
    nets = _nets()
    before = [p.detach().clone() for net in nets.values() for p in net.parameters()]
    assert not WeightAverage(nets, share=0.1).apply(nets)
    after = [p.detach() for net in nets.values() for p in net.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(before, after))


@pytest.mark.parametrize("share", [0.0, 1.5, -0.1, True, "0.1"])
def test_a_share_outside_the_budget_is_refused(share):
    with pytest.raises(ValueError, match=rf"average_last={share!r}; expected a share of the "
                                         r"budget in \(0, 1\]"):
        A3CConfig(total_frames=100, average_last=share).validate()


class _Recording(WeightAverage):
    """A WeightAverage that keeps a copy of every sample, to check the trainer's result."""

    def __init__(self, nets, share, samples=SAMPLES):
        super().__init__(nets, share, samples)
        self.copies = []

    def sample(self, nets, spent):
        self.copies.append(copy.deepcopy({k: n.state_dict() for k, n in nets.items()}))
        super().sample(nets, spent)


def _has_ray() -> bool:
    return importlib.util.find_spec("ray") is not None


@pytest.mark.parametrize("backend", [
    "local",
    pytest.param("ray", marks=pytest.mark.skipif(not _has_ray(), reason="ray not installed")),
])
def test_a_run_ends_with_the_mean_of_its_last_share(tmp_path, monkeypatch, backend):
    made = []

    def recording(*args, **kwargs):
        made.append(_Recording(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(trainer_module, "WeightAverage", recording)
    config = A3CConfig(num_workers=1, n_steps=5, total_frames=3_000, seed=1, lr=0.01,
                       average_last=0.5, log_interval=0.2, backend=backend)
    trainer = A3C(cartpole, mlp_actor_critic, config, output_dir=tmp_path, logger=None,
                  progress=False)
    result = trainer.train()
    copies = made[0].copies
    assert result.averaged_samples == len(copies) >= 2
    final = trainer.global_nets[""].state_dict()
    for name, value in final.items():
        mean = torch.stack([c[""][name] for c in copies]).mean(0)
        torch.testing.assert_close(value, mean)
    # the samples differ (the weights moved while they were taken), so the mean is no one of them
    assert not torch.equal(copies[0][""][name], copies[-1][""][name])
    saved = load_checkpoint(tmp_path / "checkpoint.pt")
    assert saved["counters"]["averaged_samples"] == len(copies)
    for name, value in saved["nets"][""].items():
        torch.testing.assert_close(value, final[name])
    # a trainer that loads the file says its weights are a mean when it saves them again
    again = A3C(cartpole, mlp_actor_critic, config, logger=None, progress=False)
    again.load(tmp_path / "checkpoint.pt")
    assert again.state_dict()["counters"]["averaged_samples"] == len(copies)


def test_without_average_last_a_run_ends_with_its_last_weights(tmp_path):
    config = A3CConfig(num_workers=1, n_steps=5, total_frames=500, seed=1)
    result = A3C(cartpole, mlp_actor_critic, config, output_dir=tmp_path, logger=None,
                 progress=False).train()
    assert result.averaged_samples == 0
    assert load_checkpoint(tmp_path / "checkpoint.pt")["counters"]["averaged_samples"] == 0


def test_the_flag_reaches_the_run_and_its_checkpoint(tmp_path, capsys):
    assert main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1", "--frames",
                 "400", "--average-last", "0.5", "--out", str(tmp_path), "--no-progress"]) == 0
    saved = load_checkpoint(tmp_path / "checkpoint.pt")
    assert saved["config"]["average_last"] == 0.5
    assert saved["counters"]["averaged_samples"] >= 1
    assert "weights: the mean of" in capsys.readouterr().out

