"""The update of ``solve_online``: one forward pass and one weight step of B paper networks at a time.

Two implementations of the same job, chosen by ``solve_online(update=...)``:

``FusedUpdate`` (``update="fused"``, the default)
    no autograd: the network of eqs 6-11, the fingertip of eqs 2-3 and the errors of eqs 13-14, then
    the hand-derived backpropagation of eqs 15-22, the adaptive rate of eqs 27-33 (``rate_step``) and
    the weight step of eqs 23-25, w <- w + eta delta act, written in place. All B networks go
    through each batched tensor op together, activations as columns ``(B, n, 1)``; no Python loop
    over networks and no host synchronisation. The per-update cost is a fixed number of small tensor
    ops, a few times less than autograd plus an optimizer step (``fingerik benchmark --suite learner``).
``AutogradUpdate`` (``update="autograd"``, the reference)
    J = (e1^2 + e2^2) / 2 (eq. 12) through ``PaperMLP`` and the finger's FK, ``loss.backward()`` and
    ``optimizer.step`` (``AdaptiveLR`` or any optimizer from a factory). With ``AdaptiveLR`` the two
    agree to rounding (the tests compare the weights after 100 updates in float64).

Both follow the same protocol: ``forward(desired)`` returns (theta, errors) ``(B, 2)`` for the desired
fingertips ``(B, 2)``; ``update(mask)`` then steps the networks in the bool mask ``(B,)`` from that
forward pass and returns every network's current rate ``(B,)`` (0 where none is set yet).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch
from torch import Tensor

from ..kinematics import fingertip, link_arms, link_rates
from .mlp import PaperMLP
from .rate_rule import RateSettings, RateState, XiBlocks, rate_step

__all__ = ["AutogradUpdate", "FusedUpdate", "MaskedStepOptimizer"]


class MaskedStepOptimizer(Protocol):
    """The optimizer ``AutogradUpdate`` drives (``AdaptiveLR``, or what an optimizer factory builds): one whose
    ``step(closure, active)`` takes a closure returning ``(loss, errors)`` and, with B networks, the ``(B,)``
    bool mask of those that step (None: all)."""

    param_groups: list[dict[str, Any]]

    def zero_grad(self, set_to_none: bool = True) -> None: ...

    def step(self, closure: Callable[[], tuple[Tensor, Tensor]], active: Tensor | None = None) -> object: ...


def _networks_last(weight: Tensor, batched: bool) -> Tensor:
    """A weight ``(B, out, in)`` (single network: ``(out, in)``) as a contiguous ``(out, in, B)`` copy."""
    weight = weight.detach() if batched else weight.detach().unsqueeze(0)
    return weight.permute(1, 2, 0).contiguous()


class FusedUpdate:
    """B paper networks stepped by eqs 15-25 with the adaptive rate, without autograd (module docstring).

    The weights are held as contiguous copies with the networks last, ``(out, in, B)``, so that every
    op runs along contiguous networks and a weight step is one ``addcmul_``; ``write_back`` copies them
    into ``net``.

    Args:
        net: the ``PaperMLP`` to train (single: B = 1, or batched with B networks).
        lengths: ``(B, 3)`` link lengths and coupling ``(B,)`` lambda of the finger each network drives.
        settings: the rule's settings. lr: eta(0), or None for eq. 27 from each network's first errors.
        keys: ``(B,)`` int64 xi keys (``seed_keys``).
    """

    def __init__(
        self,
        net: PaperMLP,
        lengths: Tensor,
        coupling: Tensor,
        settings: RateSettings,
        lr: float | None,
        keys: Tensor,
    ) -> None:
        self.net = net
        self.w_hidden1, self.w_hidden2, self.w_output = (
            _networks_last(w, net.num_networks is not None) for w in net.parameters()
        )  # (M, 3, B), (N, M+1, B), (2, N, B)
        self.weights2 = self.w_hidden2[:, 1:]  # w_kj for j >= 1: (N, M, B)
        self.slope1 = None if bool((net.slope_hidden1 == 1).all()) else net.slope_hidden1[:, None]  # (M, 1)
        self.slope2 = None if bool((net.slope_hidden2 == 1).all()) else net.slope_hidden2[:, None]  # (N, 1)
        dtype, device = self.w_output.dtype, self.w_output.device
        m, size = self.w_hidden1.shape[0], self.w_output.shape[-1]
        ones = torch.ones(size, dtype=dtype, device=device)
        lengths = lengths.detach().to(dtype=dtype, device=device)
        coupling = coupling.detach().to(dtype=dtype, device=device)
        # the rates and arms of kinematics.tip_and_turned_jacobian, networks last: (3, B) and (2, 1, 3, B)
        self.phase_rates = link_rates(coupling).T.contiguous()
        self.link_weights = link_arms(lengths, coupling).permute(2, 1, 0).contiguous()[:, None]
        self.h1 = torch.ones(m + 1, size, dtype=dtype, device=device)  # (h_0 = 1, h_1..h_M) of the last forward pass
        self.h1_row, self.h1_units = self.h1[None], self.h1[1:]  # (1, M+1, B), (M, B): views
        self.trig = torch.empty(2, 3, size, dtype=dtype, device=device)  # (cos, sin) of the three link phases
        self.cos, self.sin = self.trig
        self.turn = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=dtype, device=device)  # turn @ (e1, e2) = (e2, -e1)
        self.chain_base = torch.tensor([[1.0], [0.0]], dtype=dtype, device=device)
        self.chain_slope = torch.tensor([[0.0], [2.0]], dtype=dtype, device=device)
        self.settings = settings
        self.state = RateState.zeros((size,), 2, ones)
        if lr is not None:
            self.state = self.state._replace(eta=torch.full_like(ones, lr))
        self.steps = torch.zeros(size, dtype=torch.int64, device=ones.device)
        self.xi = XiBlocks(keys.to(ones.device))
        self.ones = ones[None]  # z_0 = 1 (eq. 6): (1, B)
        self.desired: Tensor | None = None

    @property
    def rate(self) -> Tensor:
        """``(B,)`` each network's current rate (0 before eq. 27 set it)."""
        return self.state.eta

    def _inputs(self, desired: Tensor) -> None:
        """z = (1, x_f^d, y_f^d) (eq. 6) ``(1, 3, B)``, rebuilt only when the desired tips change."""
        if desired is not self.desired:
            self.desired, self.desired_t = desired, desired.T
            self.z = torch.cat((self.ones, self.desired_t))[None]

    def forward(self, desired: Tensor) -> tuple[Tensor, Tensor]:
        """theta and errors ``(B, 2)`` for the desired fingertips ``(B, 2)``; keeps what ``update`` needs.

        No autograd (and no ``no_grad`` needed): every tensor here is a detached copy."""
        self._inputs(desired)
        hidden1 = (self.w_hidden1 * self.z).sum(1)  # eq. 8: I_j (M, B)
        torch.sigmoid(hidden1 if self.slope1 is None else self.slope1 * hidden1, out=self.h1_units)  # eq. 7
        hidden2 = (self.w_hidden2 * self.h1_row).sum(1)  # eq. 10: I_k with the bias unit h_0 = 1 (N, B)
        h2 = torch.sigmoid(hidden2 if self.slope2 is None else self.slope2 * hidden2)[None]  # eq. 9: (1, N, B)
        u = (self.w_output * h2).sum(1)  # eq. 11: (2, B)
        theta1, u2 = u.unbind()
        theta2 = u2 * u2  # eq. 11
        # kinematics.tip_and_turned_jacobian with the networks last: the link phases theta1 + rates theta2,
        # and sums (2, 2, B) = M^T, rows the tip (eqs 2-3) and sum_i dphase_i/dtheta2 l_i (cos, sin)(phase_i)
        phases = torch.addcmul(theta1, self.phase_rates, theta2)
        torch.cos(phases, out=self.cos)
        torch.sin(phases, out=self.sin)
        sums = (self.link_weights * self.trig).sum(2)
        errors = self.desired_t - sums[0]  # eqs 13-14: (2, B)
        self.saved = (u, h2, sums, errors, errors.T)
        return torch.stack((theta1, theta2), -1), self.saved[-1]

    def update(self, mask: Tensor) -> Tensor:
        """Step the networks in ``mask`` ``(B,)`` from the last forward pass; returns the rates ``(B,)``."""
        u, h2, sums, errors, errors_by_network = self.saved
        xi = self.xi(self.steps)
        self.state, self.steps, moved = rate_step(self.state, self.steps, errors_by_network, xi, self.settings, mask)
        eta = torch.where(moved, self.state.eta, 0.0)
        # eq. 20 with eqs 16-19: (a, b) = (-y_f, x_f), (c, d) = 2 u2 (-sum_i dphase_i l_i sin, sum_i dphase_i l_i cos)
        crossed = (sums * (self.turn @ errors)).sum(1)  # (2, B): e2 (x part) - e1 (y part) of each row
        delta_o = (crossed * torch.addcmul(self.chain_base, u, self.chain_slope) * eta)[:, None]  # eta delta_ol
        delta_h2 = ((self.w_output * delta_o).sum(0) * _sigmoid_slope(h2[0], self.slope2))[:, None]  # eq. 21
        delta_h1 = (self.weights2 * delta_h2).sum(0) * _sigmoid_slope(self.h1_units, self.slope1)  # eq. 22
        self.w_output.addcmul_(delta_o, h2)  # eq. 23: w_lk += eta delta_ol h_k
        self.w_hidden2.addcmul_(delta_h2, self.h1_row)  # eq. 24: w_kj += eta delta_h2k h_j, h_0 = 1
        self.w_hidden1.addcmul_(delta_h1[:, None], self.z)  # eq. 25: w_ji += eta delta_h1j z_i
        return self.state.eta

    @torch.no_grad()
    def write_back(self) -> None:
        """Copy the trained weights into ``net``."""
        weights = (self.w_hidden1, self.w_hidden2, self.w_output)
        for parameter, weight in zip(self.net.parameters(), weights, strict=True):
            parameter.copy_(weight.permute(2, 0, 1).reshape(parameter.shape))


def _sigmoid_slope(h: Tensor, slope: Tensor | None) -> Tensor:
    """dh/dI = s h (1 - h) of the sigmoids of eqs 7 and 9."""
    derivative = torch.addcmul(h, h, h, value=-1.0)
    return derivative if slope is None else slope * derivative


class AutogradUpdate:
    """The reference update: autograd of J (eq. 12) and ``optimizer.step(closure, active)`` (module docstring).

    Args:
        net: the ``PaperMLP`` (single or batched) the optimizer holds.
        lengths: ``(B, 3)`` link lengths and coupling ``(B,)`` lambda of the finger each network drives.
        optimizer: an optimizer over ``net``'s parameters whose ``step(closure, active)`` takes a closure
            returning ``(loss, errors)`` and, with B networks, the ``(B,)`` mask of those that step.
    """

    def __init__(self, net: PaperMLP, lengths: Tensor, coupling: Tensor, optimizer: MaskedStepOptimizer) -> None:
        self.net, self.lengths, self.coupling, self.optimizer = net, lengths, coupling, optimizer
        self.batched = net.num_networks is not None
        self.size = lengths.shape[0]

    @property
    def rate(self) -> Tensor:
        """``(B,)`` the rate of the first parameter group, per network (0 where none is set yet)."""
        rate = self.optimizer.param_groups[0]["lr"]
        like = self.lengths[:, 0]
        if rate is None:
            return torch.zeros_like(like)
        return torch.as_tensor(rate, dtype=like.dtype, device=like.device).expand(self.size).clone()

    def forward(self, desired: Tensor) -> tuple[Tensor, Tensor]:
        theta = self.net(desired) if self.batched else self.net(desired[0]).unsqueeze(0)  # (B, 2)
        self.errors = desired - fingertip(theta, self.lengths, self.coupling)  # eqs 13-14: (B, 2)
        return theta.detach(), self.errors.detach()

    def update(self, mask: Tensor) -> Tensor:
        if bool(mask.any()):  # an optimizer with a global step count (Adam) must not count idle iterations
            self.optimizer.step(self._closure(), mask if self.batched else None)
        return self.rate

    def _closure(self) -> Callable[[], tuple[Tensor, Tensor]]:
        errors = self.errors

        def closure() -> tuple[Tensor, Tensor]:
            self.optimizer.zero_grad(set_to_none=True)
            loss = 0.5 * errors.square().sum()  # eq. 12, summed over independent networks
            loss.backward()
            return loss, errors.detach() if self.batched else errors.detach()[0]

        return closure

    def write_back(self) -> None:
        """Nothing to do: the optimizer steps ``net``'s parameters in place."""
