"""Learnable physical quantities as tiny modules whose ``forward()`` returns the constrained value."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LowerBounded"]


class LowerBounded(nn.Module):
    """A learnable tensor held above ``lower``: value = lower + exp(raw).

    Link lengths use ``lower=0`` and the coupling lambda ``lower=-1``, so gradient descent can
    never produce a non-physical finger.
    """

    def __init__(self, initial: Tensor, lower: float) -> None:
        super().__init__()
        if not bool((initial > lower).all()):
            raise ValueError(f"LowerBounded: initial value must be > {lower}, got {initial.tolist()}")
        self.lower = float(lower)
        self.raw = nn.Parameter(torch.log(initial - lower))

    def forward(self) -> Tensor:
        return self.lower + torch.exp(self.raw)

    def extra_repr(self) -> str:
        return f"lower={self.lower}, shape={tuple(self.raw.shape)}"
