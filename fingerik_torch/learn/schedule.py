"""The target scheduler of ``solve_online``: which target each of B networks works on, and what it accepted.

Sec. 4's protocol, per network: train on the current target until the paper's acceptance measure
max(|e1|, |e2|) is below the tolerance (or the iteration cap is hit), accept the joints of that
forward pass, and go on to the next target from the same weights. Targets that cannot be trained
(non-finite or unreachable) are skipped. Everything is a batched tensor op over networks, without
host synchronisation, except that on the CPU (where a check costs nothing) the bookkeeping of an
acceptance runs only on iterations that have one.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["TargetScheduler"]


def _next_trainable(trainable: Tensor) -> Tensor:
    """``(T+1, B)``: for each t the first t' >= t with ``trainable[t']`` (T where there is none)."""
    count = trainable.shape[0]
    steps = torch.arange(count, device=trainable.device)[:, None]
    first = torch.where(trainable, steps, count).flip(0).cummin(0).values.flip(0)
    return torch.cat((first, torch.full_like(first[:1], count)))


class TargetScheduler:
    """The targets of B networks and their acceptance (module docstring).

    Args:
        targets: ``(T, B, 2)`` desired fingertips in metres, network b working through ``targets[:, b]``.
        trainable: bool ``(T, B)``, the targets to train on (the others are skipped).
        tolerance: accept when max(|e1|, |e2|) < tolerance, metres.
        max_iterations: weight updates allowed per target; at the cap the target is accepted as it is.

    Attributes, per network ``(B,)``: ``current`` the target worked on (T once finished), ``index``
    that target or, once finished, the last one worked on (what a trace records), ``desired``
    ``(B, 2)`` its fingertip (0 where a network never had one), ``active`` whether it still trains.
    """

    def __init__(self, targets: Tensor, trainable: Tensor, tolerance: float, max_iterations: int) -> None:
        self.count, size = trainable.shape
        self.targets = torch.where(trainable[..., None], targets, 0.0)  # finite everywhere
        self.tolerance, self.max_iterations = tolerance, max_iterations
        self.following = _next_trainable(trainable)  # (T+1, B)
        self.networks = torch.arange(size, device=targets.device)
        self.current = self.following[0].clone()
        self.last = self.current.clamp(max=self.count - 1)
        self.started = torch.zeros_like(self.current)  # the iteration at which the current target started
        rows = (self.count + 1, size)  # row T takes the writes of networks that accept nothing
        self.theta = torch.zeros(*rows, 2, dtype=targets.dtype, device=targets.device)
        self.accepted_at = torch.full(rows, -1, dtype=torch.int64, device=targets.device)
        self.started_at = torch.zeros_like(self.accepted_at)
        self.within = torch.zeros(rows, dtype=torch.bool, device=targets.device)
        self.skip_idle = targets.device.type == "cpu"
        self._move()

    def _move(self) -> None:
        self.active = self.current < self.count
        self.index = torch.where(self.active, self.current, self.last)
        self.desired = self.targets[self.index, self.networks]  # (B, 2)

    def any_active(self) -> bool:
        """Whether any network still trains (a host synchronisation: ask it now and then)."""
        return bool(self.active.any())

    def step(self, theta: Tensor, errors: Tensor, iteration: int) -> Tensor:
        """Judge this iteration's forward pass: accept, record and move on where it passed or hit the cap.

        Args:
            theta, errors: ``(B, 2)`` the joints and errors e = desired - FK(theta) of the pass.
            iteration: its number, counted from 0.

        Returns:
            bool ``(B,)``: the networks whose weights should be updated from this pass.
        """
        within = errors.abs().amax(-1) < self.tolerance  # the paper's acceptance measure, Sec. 4
        capped = self.started <= iteration - self.max_iterations  # max_iterations updates spent on it
        accept = self.active & (within | capped)
        update = self.active & ~accept
        if not self.skip_idle or bool(accept.any()):
            self._accept(accept, within, theta, iteration)
        return update

    def _accept(self, accept: Tensor, within: Tensor, theta: Tensor, iteration: int) -> None:
        slot = torch.where(accept, self.current, self.count)  # (B,) the target accepted, or row T
        where = (slot, self.networks)
        self.theta.index_put_(where, theta)
        self.within.index_put_(where, within)
        self.accepted_at.index_put_(where, torch.full_like(slot, iteration))
        self.started_at.index_put_(where, self.started)
        self.last = torch.where(accept, self.current, self.last)
        self.current = torch.where(
            accept, self.following[slot.clamp(max=self.count - 1) + 1, self.networks], self.current
        )
        self.started = torch.where(accept, iteration + 1, self.started)
        self._move()

    def accepted(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per target ``(T, B)``: theta ``(T, B, 2)``, within tolerance, iterations spent (weight updates)
        and the iteration of acceptance (-1 for a target never accepted)."""
        accepted_at = self.accepted_at[:-1]
        iterations = torch.where(accepted_at >= 0, accepted_at - self.started_at[:-1], 0)
        return self.theta[:-1], self.within[:-1], iterations, accepted_at
