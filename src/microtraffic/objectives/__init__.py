"""Loss modules: the A3C loss of Algorithm 4."""

from microtraffic.objectives.a3c_loss import A3CLoss, split_common

__all__ = ["A3CLoss", "split_common"]
