"""The paper's multi-layered network (Fig. 3, eqs 6-11), optionally B independent copies at once.

A 2-M-N-2 network maps a desired fingertip (x_f^d, y_f^d) to joint angles (theta1, theta2):

- eq. 6: input z = (z_0, z_1, z_2) = (1, x_f^d, y_f^d), z_0 the bias unit;
- eqs 7-8: I_j = sum_{i=0..2} w_ji z_i and h_j = 1 / (1 + exp(-s_j I_j)), j = 1..M, with the bias
  unit h_0 = 1 (eq. 7 is misprinted in the paper, its exponent reads -z_j(t_j(t)); this is its
  evident reading, the sigmoid of eq. 9 with the slope s_j);
- eqs 9-10: I_k = sum_{j=0..M} w_kj h_j and h_k = 1 / (1 + exp(-s_k I_k)), k = 1..N, no bias unit;
- eq. 11: u_l = sum_{k=1..N} w_lk h_k, theta1 = u1 and theta2 = u2^2 >= 0.

Initialisation (Sec. 4: uniform in [-1, 1]). One network draws P = 3M + N(M+1) + 2N float64 numbers
U in [0, 1) with a single ``torch.rand(P, generator=...)`` call on the generator's device, maps them
to 2U - 1 and fills, in this order and row-major, ``w_hidden1`` (M, 3), ``w_hidden2`` (N, M+1) and
``w_output`` (2, N); the values are then cast to the network's dtype and device, so a seed gives
the same weights on CPU and CUDA (rounded in float32). B networks drawn from one generator make one
such draw per network, network 0 first: they equal B single networks drawn in turn from that
generator. ``PaperMLP.from_seeds(seeds)`` gives network b its own ``torch.Generator().manual_seed(s_b)``,
so network b equals ``PaperMLP(generator=torch.Generator().manual_seed(s_b))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import check_points

__all__ = ["PaperMLP"]

_WEIGHTS = ("w_hidden1", "w_hidden2", "w_output")


def _checked_sizes(hidden: tuple[int, int]) -> tuple[int, int]:
    try:
        sizes = tuple(hidden)
    except TypeError:
        sizes = ()
    if len(sizes) != 2 or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in sizes):
        raise ValueError(f"hidden must be two positive ints (M, N), the neurons of the hidden layers, got {hidden!r}")
    return sizes


def _checked_slopes(slope: float | tuple[float, float]) -> tuple[float, float]:
    pair = (slope, slope) if isinstance(slope, (int, float)) else tuple(slope)
    if len(pair) != 2:
        raise ValueError(f"slope must be a number or a pair (s1, s2) for the two hidden layers, got {slope!r}")
    for value in pair:
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            raise ValueError(f"sigmoid slopes must be finite and > 0, got {slope!r}")
    return float(pair[0]), float(pair[1])


class PaperMLP(nn.Module):
    """The 2-M-N-2 network of eqs 6-11, or B independent ones sharing a leading network dim.

    Args:
        hidden: (M, N), neurons of the first and second hidden layer (Sec. 4: 5 and 3).
        slope: sigmoid slope s of both hidden layers, or a pair (s1, s2): s_j of layer 1 and s_k of
            layer 2 (Sec. 4: 1.0). Held as buffers ``slope_hidden1`` (M,) and ``slope_hidden2`` (N,).
        num_networks: None for one network; B for B independent networks, weights (B, out, in).
        generator: the ``torch.Generator`` the initial weights are drawn from (module docstring);
            None uses torch's global generator.
        dtype, device: of the weights and slopes.

    Parameters (with a leading B when ``num_networks`` is set):
        ``w_hidden1`` (M, 3): w_ji of eq. 8, column i = 0 the bias input z_0 = 1.
        ``w_hidden2`` (N, M+1): w_kj of eq. 10, column j = 0 the bias unit h_0 = 1.
        ``w_output`` (2, N): w_lk of eq. 11, no bias.

    Example:
        >>> net = PaperMLP(generator=torch.Generator().manual_seed(0))
        >>> net(torch.tensor([[0.03, 0.07]], dtype=torch.float64)).shape
        torch.Size([1, 2])
    """

    slope_hidden1: Tensor  # (M,) s_j, eq. 7
    slope_hidden2: Tensor  # (N,) s_k, eq. 9

    def __init__(
        self,
        hidden: tuple[int, int] = (5, 3),
        slope: float | tuple[float, float] = 1.0,
        num_networks: int | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if num_networks is not None and (
            not isinstance(num_networks, int) or isinstance(num_networks, bool) or num_networks < 1
        ):
            raise ValueError(f"num_networks must be None or a positive int, got {num_networks!r}")
        if not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point dtype (float32 or float64), got {dtype}")
        self.hidden_sizes = _checked_sizes(hidden)
        self.num_networks = num_networks
        m, n = self.hidden_sizes
        lead = () if num_networks is None else (num_networks,)
        factory: dict[str, Any] = {"dtype": dtype, "device": device}
        self.w_hidden1 = nn.Parameter(torch.empty(*lead, m, 3, **factory))  # eq. 8: w_ji
        self.w_hidden2 = nn.Parameter(torch.empty(*lead, n, m + 1, **factory))  # eq. 10: w_kj
        self.w_output = nn.Parameter(torch.empty(*lead, 2, n, **factory))  # eq. 11: w_lk
        slope1, slope2 = _checked_slopes(slope)
        self.register_buffer("slope_hidden1", torch.full((m,), slope1, **factory))  # s_j, eq. 7
        self.register_buffer("slope_hidden2", torch.full((n,), slope2, **factory))  # s_k, eq. 9
        self.reset_parameters(generator)

    @classmethod
    def from_seeds(
        cls,
        seeds: Sequence[int],
        hidden: tuple[int, int] = (5, 3),
        slope: float | tuple[float, float] = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> PaperMLP:
        """B = len(seeds) networks; network b holds what ``PaperMLP(generator=torch.Generator().manual_seed(s_b))``
        would hold, so B networks trained side by side can be compared with B single runs."""
        seeds = [int(seed) for seed in seeds]
        if not seeds:
            raise ValueError("from_seeds needs at least one seed, got none")
        net = cls(hidden, slope, len(seeds), torch.Generator(), dtype, device)  # a throwaway first draw
        net._fill([torch.Generator().manual_seed(seed) for seed in seeds])
        return net

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Redraw all weights uniformly in [-1, 1] from ``generator`` (order in the module docstring)."""
        self._fill([generator] * (1 if self.num_networks is None else self.num_networks))

    @torch.no_grad()
    def _fill(self, generators: list[torch.Generator | None]) -> None:
        """Network b draws its weights from ``generators[b]``, network 0 first."""
        weights = (self.w_hidden1, self.w_hidden2, self.w_output)
        shapes = [weight.shape[-2:] for weight in weights]
        sizes = [shape.numel() for shape in shapes]
        draws = []
        for generator in generators:
            device = generator.device if generator is not None else torch.device("cpu")
            flat = 2.0 * torch.rand(sum(sizes), generator=generator, dtype=torch.float64, device=device) - 1.0
            draws.append(flat.split(sizes))  # w_hidden1, w_hidden2, w_output
        for weight, shape, values in zip(weights, shapes, zip(*draws, strict=True), strict=True):
            weight.copy_(torch.stack(values).reshape(weight.shape[:-2] + shape))

    def network(self, index: int) -> PaperMLP:
        """A stand-alone single network holding a copy of network ``index`` of a batched one."""
        if self.num_networks is None:
            raise ValueError("network(index) needs a batched PaperMLP (num_networks set); this one is single")
        single = PaperMLP(self.hidden_sizes, dtype=self.w_output.dtype, device=self.w_output.device)
        state = {name: value[index] if name in _WEIGHTS else value for name, value in self.state_dict().items()}
        single.load_state_dict(state)
        return single

    def check_targets(self, targets: object) -> Tensor:
        """``targets`` checked, ``(..., 2)`` or with B networks ``(B, ..., 2)``, cast to the weights' dtype.

        Raises:
            TypeError: not a floating-point tensor.
            ValueError: wrong trailing shape, wrong leading network dim, or another device.
        """
        targets = check_points(targets, "targets", (2,), "(x_f^d, y_f^d) in metres", self.w_output.device)
        if self.num_networks is not None and (targets.dim() < 2 or targets.shape[0] != self.num_networks):
            raise ValueError(
                f"with num_networks={self.num_networks} targets must have shape ({self.num_networks}, ..., 2), "
                f"network b taking targets[b]; got {tuple(targets.shape)}"
            )
        return targets.to(self.w_output.dtype)

    def rows(self, values: Tensor) -> Tensor:
        """``values`` ``(..., C)`` as rows ``(K, C)``, or with B networks ``(B, ..., C)`` as ``(B, K, C)``."""
        lead = () if self.num_networks is None else (self.num_networks,)
        return values.reshape(*lead, -1, values.shape[-1])

    def hidden(self, targets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The layer outputs for ``targets`` ``(..., 2)`` (B networks: ``(B, ..., 2)``).

        Returns:
            ``h1`` ``(..., M+1)``: (h_0 = 1, h_1..h_M), eq. 7; ``h2`` ``(..., N)``: h_k, eq. 9;
            ``u`` ``(..., 2)``: u_l = sum_k w_lk h_k, eq. 11 before squaring.
        """
        targets = self.check_targets(targets)
        batch = targets.shape[:-1]
        z = self.rows(targets)  # (B?, K, 2)
        ones = torch.ones_like(z[..., :1])
        z = torch.cat((ones, z), dim=-1)  # eq. 6: (B?, K, 3)
        h1 = torch.sigmoid(self.slope_hidden1 * (z @ self.w_hidden1.mT))  # eqs 7-8: (B?, K, M)
        h1 = torch.cat((ones, h1), dim=-1)  # h_0 = 1: (B?, K, M+1)
        h2 = torch.sigmoid(self.slope_hidden2 * (h1 @ self.w_hidden2.mT))  # eqs 9-10: (B?, K, N)
        u = h2 @ self.w_output.mT  # eq. 11: (B?, K, 2)
        return h1.reshape(*batch, h1.shape[-1]), h2.reshape(*batch, h2.shape[-1]), u.reshape(*batch, 2)

    def forward(self, targets: Tensor) -> Tensor:
        """Joint angles ``(..., 2)`` = (theta1, theta2) = (u1, u2^2) for targets ``(..., 2)`` (eq. 11).

        With B networks targets are ``(B, ..., 2)`` and network b answers ``targets[b]``.
        """
        u = self.hidden(targets)[2]
        return torch.stack((u[..., 0], u[..., 1].square()), dim=-1)  # eq. 11

    def extra_repr(self) -> str:
        m, n = self.hidden_sizes
        networks = "" if self.num_networks is None else f", num_networks={self.num_networks}"
        return f"2-{m}-{n}-2{networks}"
