"""The global weights averaged over the end of a run (``A3CConfig.average_last``).

Asynchronous pushes at a learning rate still high enough to learn leave the last weights one
noisy draw around where the policy is heading, and a rare mistake of that one draw (a crash in
a thousand vehicles) decides a driving test. The mean of the weights over the end of the run
can be a steadier policy (Polyak averaging; stochastic weight averaging, Izmailov et al. 2018;
docs/pretrained.md's ladder measures it on the main job).

The mean itself is torch's ``AveragedModel`` (an equal-weight running mean of the parameters).
Written here is only when to sample: the trainer's parent process samples the global nets
:data:`SAMPLES` times, evenly spread over the last share of the budget, through the backend's
consistent snapshot, so both backends average alike. Samples are taken by the budget spent
as the parent sees it between its polls, so with several workers, or a clock budget, which
weights are sampled differs from run to run, as the interleaving of the pushes does.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

__all__ = ["SAMPLES", "WeightAverage"]

SAMPLES = 64  # samples over the averaged share of the budget


class WeightAverage:
    """Equal-weight mean of each group's global net over the last ``share`` of the budget."""

    def __init__(self, nets: Mapping[str, nn.Module], share: float,
                 samples: int = SAMPLES) -> None:
        if not 0.0 < share <= 1.0:
            raise ValueError(f"share={share!r}; expected a share of the budget in (0, 1]")
        self.start = 1.0 - share
        self.spacing = share / samples
        self.next_at = self.start
        self.samples = 0
        self.averages = {k: AveragedModel(net, use_buffers=False) for k, net in nets.items()}

    def due(self, spent: float) -> bool:
        """Whether the next sample is due once ``spent`` of the budget is spent."""
        return spent >= self.next_at

    def sample(self, nets: Mapping[str, nn.Module], spent: float) -> None:
        """Add the nets' current weights to the mean."""
        for key, net in nets.items():
            self.averages[key].update_parameters(net)
        self.samples += 1
        self.next_at = max(self.next_at, spent) + self.spacing

    @torch.no_grad()
    def apply(self, nets: Mapping[str, nn.Module]) -> bool:
        """Write the mean into the nets' parameters in place (their shared memory stays);
        False, and the nets untouched, when no sample was taken (the run stopped before the
        averaged share began)."""
        if self.samples == 0:
            return False
        for key, net in nets.items():
            mean = self.averages[key].module.parameters()
            for target, value in zip(net.parameters(), mean, strict=True):
                target.copy_(value)
        return True
