"""Loss modules: the A3C loss of Algorithm 4."""

from microtraffic.objectives.a3c_loss import A3CLoss

__all__ = ["A3CLoss"]
