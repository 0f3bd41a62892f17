"""An MLP whose hidden layers the driving style modulates (FiLM), for style-conditioned policies.

Why: the style transform appends the style (aggressiveness, target speed) to the end of the
observation, where a plain MLP meets it as two inputs among forty. A calm driver differs from
an aggressive one by *how* it answers the same traffic (how short a gap it accepts), which a
plain MLP has to build from sums of inputs. Feature-wise linear modulation (Perez et al., 2018,
"FiLM: Visual Reasoning with a General Conditioning Layer") lets the condition scale and shift
every hidden unit instead: ``h = act((W x + b) * (1 + gamma(s)) + beta(s))``, with ``gamma``
and ``beta`` linear in the style ``s``. Both start at zero, so an untrained net is the plain MLP
over the same observation. TorchRL has no conditioned MLP, so this one is written by hand; it
is applied alike to every agent of a group (parameter sharing, Fig. 2.5c).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["FiLMMLP"]


class FiLMMLP(nn.Module):
    """An MLP over a vector whose last ``n_condition`` entries modulate every hidden layer.

    Args:
        n_in: length of the input vector, the condition included.
        n_out: outputs.
        hidden: hidden layer sizes (at least one).
        activation: the hidden layers' activation class.
        n_condition: how many trailing inputs are the condition (the style's two).
    """

    def __init__(self, n_in: int, n_out: int, hidden: Sequence[int],
                 activation: type[nn.Module] = nn.Tanh, n_condition: int = 2) -> None:
        super().__init__()
        hidden = [int(h) for h in hidden]
        if not hidden or min(hidden) < 1:
            raise ValueError(f"FiLMMLP needs at least one positive hidden size, got {hidden}")
        if not 0 < n_condition < n_in:
            raise ValueError(f"n_condition={n_condition!r}; expected 1 to {n_in - 1} of the "
                             f"{n_in} inputs")
        self.n_condition = n_condition
        sizes = [n_in, *hidden]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes, sizes[1:]))
        self.films = nn.ModuleList(nn.Linear(n_condition, 2 * h) for h in hidden)
        for film in self.films:  # the plain MLP at the start
            nn.init.zeros_(film.weight)
            nn.init.zeros_(film.bias)
        self.act = activation()
        self.out = nn.Linear(hidden[-1], n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        condition = x[..., -self.n_condition:]
        h = x
        for layer, film in zip(self.layers, self.films):
            gamma, beta = film(condition).chunk(2, dim=-1)
            h = self.act(layer(h) * (1.0 + gamma) + beta)
        return self.out(h)
