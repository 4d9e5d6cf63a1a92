"""Online inverse kinematics by network learning (Secs 3.1 and 4, Fig. 2).

For each target in turn a ``PaperMLP`` is trained by autograd and ``AdaptiveLR`` on
J = (e1^2 + e2^2) / 2 (eq. 12) until max(|e1|, |e2|) < ``tolerance`` (Sec. 4: 0.5 mm); its joint
angles are then accepted and the next target starts from the same weights and the same optimizer
state: the adapted rate, the counters of the rule (the jump of S_e at a new target is an ordinary
Delta_e > 0) and the xi stream carry on; eta(0) of eq. 27 is set once, on the very first step.

The multiple-network scheme of Fig. 2 is a leading network dim: targets ``(T, *networks, *event)``
give one network per entry of ``networks`` (for a ``Hand``, whose event is ``(F, 2)``, at least one
network per finger), all held by one batched ``PaperMLP`` and stepped by one ``AdaptiveLR`` with a
rate per network. Each network runs its own target sequence; a network that accepts a target spends
that iteration without an update and then starts its next target, one that has finished them all
stops updating while the others go on. Only iterations are looped over, never networks.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..finger import CoupledChain
from ..kinematics import fingertip, joint_angles, posture
from ..status import Status
from .adaptive_lr import AdaptiveLR
from .mlp import PaperMLP

__all__ = ["OnlineResult", "solve_online"]


@dataclass
class OnlineResult:
    """What ``solve_online`` found, shapes with T targets, I iterations and the network shape ``(*n)``.

    Per target (``(T, *n, ...)``):
        targets ``(T, *n, 2)``: the desired fingertips (x_f^d, y_f^d) in metres; for a hand n ends with F.
        theta ``(..., 2)``: accepted (theta1, theta2) in radians. joints ``(..., 3)``: theta1..theta3 (eq. 4).
        posture ``(...)``: theta_f (eq. 5). errors ``(..., 2)``: e1, e2 = target - FK(theta), recomputed
        from the accepted joints. iterations ``(...)``: weight updates spent on the target.
        status ``(...)`` int8 ``Status``: SOLVED; NOT_CONVERGED (the iteration cap was hit: the joints
        at the cap are recorded and the next target starts from those weights); UNREACHABLE or
        INVALID (non-finite target): skipped without training, theta, joints and posture 0, errors
        target - FK(0) for an unreachable target and 0 for an invalid one.
        accepted_at ``(...)``: the iteration (index into the traces) at which the target was
        accepted, the markers of Figs 4-11; -1 for skipped targets.
    Per iteration (``(I, *n, ...)``, empty when ``trace=False``), the forward pass of that iteration:
        trace_target: index of the target the network works on (the last one once it has finished).
        trace_theta ``(..., 2)``, trace_errors ``(..., 2)``: joints and errors e1, e2 of that pass.
        trace_lr: the rate of that iteration's update (the current rate where there was none; 0 before
        a network's first step). trace_updated (bool): whether the weights moved after that pass.
    ``trace_desired`` and ``trace_actual`` give the desired and actual fingertips per iteration.
    """

    targets: Tensor
    theta: Tensor
    joints: Tensor
    posture: Tensor
    errors: Tensor
    iterations: Tensor
    status: Tensor
    accepted_at: Tensor
    trace_target: Tensor
    trace_theta: Tensor
    trace_errors: Tensor
    trace_lr: Tensor
    trace_updated: Tensor

    @property
    def trace_desired(self) -> Tensor:
        """``(I, *n, 2)`` desired fingertip of each iteration (0 where that target is not finite)."""
        index = self.trace_target[..., None].expand(*self.trace_target.shape, 2)
        desired = torch.take_along_dim(self.targets, index, dim=0)
        return torch.where(desired.isfinite(), desired, 0.0)

    @property
    def trace_actual(self) -> Tensor:
        """``(I, *n, 2)`` actual fingertip FK(theta) of each iteration."""
        return self.trace_desired - self.trace_errors

    def to_dict(self) -> dict[str, Tensor]:
        """The fields as a dict of tensors."""
        return asdict(self)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """The fields as a dict of numpy arrays (on the CPU)."""
        return {name: value.detach().cpu().numpy() for name, value in self.to_dict().items()}


def _network_seeds(seed: int | Sequence[int], count: int) -> list[int]:
    seeds = [seed + b for b in range(count)] if isinstance(seed, int) else [int(s) for s in seed]
    if len(seeds) != count:
        raise ValueError(f"seed must be an int or {count} ints, one per network, got {len(seeds)}")
    return seeds


def _network(
    net: PaperMLP | None, seeds: list[int], generator: torch.Generator | None, batched: bool, like: Tensor
) -> PaperMLP:
    if net is None:
        if not batched:
            return PaperMLP(
                generator=generator or torch.Generator().manual_seed(seeds[0]), dtype=like.dtype, device=like.device
            )
        if generator is not None:
            return PaperMLP(num_networks=len(seeds), generator=generator, dtype=like.dtype, device=like.device)
        return PaperMLP.from_seeds(seeds, dtype=like.dtype, device=like.device)
    if not isinstance(net, PaperMLP):
        raise TypeError(f"net must be a PaperMLP or None, got {type(net).__name__}")
    expected = len(seeds) if batched else None
    if net.num_networks != expected:
        raise ValueError(
            f"the targets need a PaperMLP with num_networks={expected}, got num_networks={net.num_networks}"
        )
    if net.w_output.dtype != like.dtype or net.w_output.device != like.device:
        raise ValueError(
            f"net holds {net.w_output.dtype} on {net.w_output.device}, targets are {like.dtype} on {like.device}"
        )
    return net


def _next_trainable(trainable: Tensor) -> Tensor:
    """``(T+1, B)``: for each t the first t' >= t with ``trainable[t']`` (T where there is none)."""
    count = trainable.shape[0]
    steps = torch.arange(count, device=trainable.device)[:, None]
    first = torch.where(trainable, steps, count).flip(0).cummin(0).values.flip(0)
    return torch.cat((first, torch.full_like(first[:1], count)))


def _backward(optimizer: torch.optim.Optimizer, errors: Tensor, batched: bool) -> Callable[[], tuple[Tensor, Tensor]]:
    """The closure of the optimizer's ``step`` for errors ``(B, 2)`` of a forward pass already made."""

    def closure() -> tuple[Tensor, Tensor]:
        optimizer.zero_grad(set_to_none=True)
        loss = 0.5 * errors.square().sum()  # eq. 12, summed over independent networks
        loss.backward()
        return loss, errors.detach() if batched else errors.detach()[0]

    return closure


def solve_online(
    finger: CoupledChain,
    targets: Tensor,
    net: PaperMLP | None = None,
    *,
    seed: int | Sequence[int] = 0,
    generator: torch.Generator | None = None,
    tolerance: float = 5e-4,
    max_iterations: int = 100_000,
    trace: bool = True,
    optimizer_options: dict[str, Any] | None = None,
    optimizer: Callable[..., torch.optim.Optimizer] | None = None,
) -> OnlineResult:
    """Solve the targets in turn by online network learning (module docstring).

    Args:
        finger: a ``CoupledFinger`` (event ``(2,)``) or a ``Hand`` (event ``(F, 2)``).
        targets: ``(T, *networks, *event)`` desired fingertips in metres, solved in order along T.
            ``(T, 2)`` with a finger is one network; ``(T, B, 2)`` B networks; ``(T, F, 2)`` with a
            hand one network per finger; ``(T, B, F, 2)`` B per finger.
        net: the network to train (in place); None builds one (B networks: batched) in the targets'
            dtype: from ``generator`` if given, else network b from ``torch.Generator().manual_seed(s_b)``.
        seed: an int s (networks s, s+1, ...) or one int per network; it seeds the networks (without
            ``generator`` or ``net``) and the optimizer's xi streams.
        tolerance: accept when max(|e1|, |e2|) < tolerance, metres (Sec. 4: 0.5 mm).
        max_iterations: weight updates allowed per target before it is given up as NOT_CONVERGED.
        trace: record the per-iteration traces (Figs 4-11).
        optimizer_options: keyword arguments of ``AdaptiveLR`` (beta, sigma, P, Q, rule, error_unit,
            max_decrease, lr); ``num_networks`` and ``seed`` are set here.
        optimizer: another optimizer in place of ``AdaptiveLR``: a factory called as
            ``optimizer(params, num_networks=B or None, seed=...)`` whose ``step(closure, active)``
            updates only the networks in the ``(B,)`` mask ``active`` and whose ``learning_rates``
            lists each group's per-network rates (the study's masked Adam is one).

    Returns:
        An ``OnlineResult``.
    """
    targets = finger.check_targets(targets)
    event = finger.event_shape
    if targets.dim() < len(event) + 1 or targets.shape[0] == 0:
        expected = ", ".join(map(str, event))
        raise ValueError(
            f"targets must have shape (T, ..., {expected}) with T >= 1 targets, got {tuple(targets.shape)}"
        )
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a finite number of metres > 0, got {tolerance!r}")
    if not (isinstance(max_iterations, int) and not isinstance(max_iterations, bool) and max_iterations >= 0):
        raise ValueError(f"max_iterations must be an int >= 0, got {max_iterations!r}")
    options = dict(optimizer_options or {})
    if {"num_networks", "seed"} & options.keys():
        raise ValueError("optimizer_options must not set num_networks or seed; solve_online sets them")
    if optimizer is not None and options:
        raise ValueError("give optimizer_options (for AdaptiveLR) or an optimizer factory, not both")

    count, network_shape = targets.shape[0], targets.shape[1:-1]  # network dims include the hand's fingers
    batched = len(network_shape) > 0
    size = network_shape.numel()
    seeds = _network_seeds(seed, size)
    net = _network(net, seeds, generator, batched, targets)
    factory = optimizer or functools.partial(AdaptiveLR, **options)
    optimizer = factory(net.parameters(), num_networks=size if batched else None, seed=seeds if batched else seeds[0])
    flat = targets.reshape(count, size, 2)  # (T, B, 2)
    lengths, coupling = (g.detach() for g in finger.geometry(targets))
    lengths = lengths.expand(*network_shape, 3).reshape(size, 3)
    coupling = coupling.expand(network_shape).reshape(size)
    finite = flat.isfinite().all(-1)  # (T, B)
    reachable = finger.is_reachable(targets).reshape(count, size)
    trainable = finite & reachable
    following = _next_trainable(trainable)  # (T+1, B)

    networks = torch.arange(size, device=targets.device)
    theta_out = torch.zeros_like(flat)
    iterations = torch.zeros(count, size, dtype=torch.int64, device=targets.device)
    accepted_at = torch.full_like(iterations, -1)
    status = torch.where(finite, torch.where(reachable, Status.NOT_CONVERGED, Status.UNREACHABLE), Status.INVALID)
    status = status.to(torch.int8)
    current = following[0].clone()  # (B,) the target each network works on; T once it has finished
    last = current.clamp(max=count - 1)  # the target a finished network last worked on
    updates = torch.zeros_like(current)  # weight updates on the current target
    rate = torch.zeros(size, dtype=targets.dtype, device=targets.device)
    records: list[tuple[Tensor, ...]] = []
    iteration = 0
    while True:
        active = current < count
        if not bool(active.any()):
            break
        index = torch.where(active, current, last)
        desired = torch.where(trainable[index, networks, None], flat[index, networks], 0.0)  # (B, 2), finite
        theta = net(desired) if batched else net(desired[0]).unsqueeze(0)  # (B, 2)
        errors = desired - fingertip(theta, lengths, coupling)  # eqs 13-14: (B, 2)
        with torch.no_grad():
            within = errors.abs().amax(-1) < tolerance
            accept = active & (within | (updates >= max_iterations))
            update = active & ~accept
        if bool(update.any()):
            optimizer.step(_backward(optimizer, errors, batched), update if batched else None)
            rate = optimizer.learning_rates[0].reshape(size)
            updates += update
        if trace:
            records.append((index, theta.detach(), errors.detach(), rate, update))
        if bool(accept.any()):
            target, network = current[accept], networks[accept]
            theta_out[target, network] = theta.detach()[accept]
            iterations[target, network] = updates[accept]
            accepted_at[target, network] = iteration
            status[target, network] = torch.where(within[accept], Status.SOLVED, Status.NOT_CONVERGED).to(torch.int8)
            last = torch.where(accept, current, last)
            current = torch.where(accept, following[(current + 1).clamp(max=count), networks], current)
            updates = torch.where(accept, 0, updates)
        iteration += 1

    with torch.no_grad():
        errors_out = torch.where(finite[..., None], flat - fingertip(theta_out, lengths, coupling), 0.0)  # from FK
    shape = (count, *network_shape)
    like = (current, flat[0], flat[0], rate, active)  # one record's shapes and dtypes
    columns = zip(*records, strict=True) if records else ([] for _ in like)
    trace_target, trace_theta, trace_errors, trace_lr, trace_updated = (
        torch.stack(column) if records else one.new_empty(0, *one.shape)
        for column, one in zip(columns, like, strict=True)
    )
    steps_shape = (trace_target.shape[0], *network_shape)
    return OnlineResult(
        targets=targets,
        theta=theta_out.reshape(*shape, 2),
        joints=joint_angles(theta_out, coupling).reshape(*shape, 3),  # eq. 4
        posture=posture(theta_out, coupling).reshape(shape),
        errors=errors_out.reshape(*shape, 2),
        iterations=iterations.reshape(shape),
        status=status.reshape(shape),
        accepted_at=accepted_at.reshape(shape),
        trace_target=trace_target.reshape(steps_shape),
        trace_theta=trace_theta.reshape(*steps_shape, 2),
        trace_errors=trace_errors.reshape(*steps_shape, 2),
        trace_lr=trace_lr.reshape(steps_shape),
        trace_updated=trace_updated.reshape(steps_shape),
    )
