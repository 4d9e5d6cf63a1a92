"""Online inverse kinematics by network learning (Secs 3.1 and 4, Fig. 2).

For each target in turn a ``PaperMLP`` is trained on J = (e1^2 + e2^2) / 2 (eq. 12) with the adaptive
learning rate (Appendix 7.1) until the paper's acceptance measure max(|e1|, |e2|) is below
``tolerance`` (Sec. 4: 0.5 mm); its joint angles are then accepted and the next target starts from
the same weights and the same rate state: the adapted rate, the counters of the rule (the jump of
S_e at a new target is an ordinary Delta_e > 0) and the xi stream carry on; eta(0) of eq. 27 is set
once, on a network's first update.

The multiple-network scheme of Fig. 2 is a leading network dim: targets ``(T, *networks, *event)``
give one network per entry of ``networks`` (for a ``PlanarHand``, whose event is ``(F, 2)``, at least one
network per finger), all held by one batched ``PaperMLP``. Each network runs its own target
sequence; a network that accepts a target spends that iteration without an update and then starts
its next target, one that has finished them all stops updating while the others go on. Only
iterations are looped over, never networks.

``solve_online`` wires three parts, each with one job: the ``TargetScheduler`` (which target each
network works on, acceptance, the iteration cap), the update (``FusedUpdate``: the hand-derived
gradients of eqs 15-22 and the rate rule in a few batched ops, the default; or ``AutogradUpdate``:
autograd and an optimizer, the reference) and the ``TraceRecorder`` (Figs 4-11).
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, TypeGuard

import torch
from torch import Tensor

from ..finger import PlanarFingers
from ..kinematics import fingertip, joint_angles, posture
from ..result import IKResult
from ..status import Status
from .adaptive_lr import AdaptiveLR
from .mlp import PaperMLP
from .rate_rule import SEED_LIMIT, RateSettings, seed_keys
from .schedule import TargetScheduler
from .trace import TraceRecorder
from .update import AutogradUpdate, FusedUpdate, MaskedStepOptimizer

__all__ = ["OnlineResult", "solve_online"]

UPDATES = ("fused", "autograd")
CHECK_EVERY = 32  # off the CPU: iterations between checks whether any network still trains (a host sync)


@dataclass(kw_only=True, repr=False)
class OnlineResult(IKResult):
    """What ``solve_online`` found: an ``IKResult`` with the paper's measures and the learning traces.

    Shapes with T targets, I iterations and the network shape ``(*n)`` (for a hand n ends with F).
    The ``IKResult`` fields, per target ``(T, *n)``, mean what they mean for the batch solvers:
        theta ``(..., 2)``: the accepted (theta1, theta2) in radians; 0 for a skipped target (below).
        joints ``(..., 3)``: theta1..theta3 (eq. 4). error: the fingertip distance abs(FK(theta) - target)
        in metres, recomputed from the accepted joints (+inf for a non-finite target). iterations:
        int32 weight updates spent on the target. status int8 ``Status``: SOLVED (accepted within the
        tolerance), NOT_CONVERGED (the iteration cap was hit: the joints at the cap are recorded and the
        next target starts from those weights), UNREACHABLE or INVALID (a non-finite target): skipped
        without training. ``solved``, ``counts()``, ``raise_if_failed()`` as for every ``IKResult``.
    The extension, per target:
        targets ``(T, *n, 2)``: the desired fingertips (x_f^d, y_f^d) in metres.
        posture ``(...)``: theta_f (eq. 5).
        axis_errors ``(..., 2)``: the paper's errors (e1, e2) = target - FK(theta) (eqs 13-14, desired
        minus actual), +inf for a non-finite target.
        max_axis_error ``(...)``: max(|e1|, |e2|), the paper's acceptance measure (Sec. 4): a target
        is SOLVED when it is below the tolerance (0.5 mm), so a tip up to sqrt(2) * 0.5 = 0.71 mm away
        can pass; ``error`` is the distance itself.
        accepted_at ``(...)``: the iteration (index into the traces) at which the target was
        accepted, the markers of Figs 4-11; -1 for skipped targets.
    Per iteration (``(I, *n, ...)``, empty when ``trace=False``), the forward pass of that iteration:
        trace_target: index of the target the network works on (the last one once it has finished).
        trace_theta ``(..., 2)``, trace_axis_errors ``(..., 2)``: joints and (e1, e2) of that pass.
        trace_lr: the rate of that iteration's update (the current rate where there was none; 0 before
        eq. 27 set it). trace_updated (bool): whether the weights moved after that pass.
    ``trace_desired`` and ``trace_actual`` give the desired and actual fingertips per iteration.
    """

    targets: Tensor
    posture: Tensor
    axis_errors: Tensor
    max_axis_error: Tensor
    accepted_at: Tensor
    trace_target: Tensor
    trace_theta: Tensor
    trace_axis_errors: Tensor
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
        return self.trace_desired - self.trace_axis_errors

    def to_dict(self) -> dict[str, Tensor]:
        """The fields that are set, as a dict of tensors (not copied)."""
        values = {field.name: getattr(self, field.name) for field in fields(self)}
        return {name: value for name, value in values.items() if value is not None}


def _is_integer(value: object) -> TypeGuard[numbers.Integral]:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _network_seeds(seed: int | Sequence[int], count: int) -> list[int]:
    if _is_integer(seed):
        seeds = [int(seed) + b for b in range(count)]
    elif isinstance(seed, Sequence) and not isinstance(seed, str) and all(_is_integer(s) for s in seed):
        seeds = [int(s) for s in seed]
    else:
        raise ValueError(
            f"seed must be an int in [0, 2**64) (networks s, s+1, ...) or one int per network ({count} here), "
            f"got {seed!r}"
        )
    if len(seeds) != count:
        raise ValueError(f"seed must be an int or {count} ints, one per network, got {len(seeds)}")
    if not all(0 <= s < SEED_LIMIT for s in seeds):
        raise ValueError(
            f"seeds must lie in [0, 2**64) (torch.Generator.manual_seed), got {seed!r} for {count} networks"
        )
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


def _check_settings(
    targets: Tensor, event: tuple[int, ...], tolerance: float, max_iterations: int, update: str | None
) -> None:
    if targets.dim() < len(event) + 1 or targets.shape[0] == 0:
        expected = ", ".join(map(str, event))
        raise ValueError(
            f"targets must have shape (T, ..., {expected}) with T >= 1 targets, got {tuple(targets.shape)}"
        )
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a finite number of metres > 0, got {tolerance!r}")
    if not (isinstance(max_iterations, int) and not isinstance(max_iterations, bool) and max_iterations >= 0):
        raise ValueError(f"max_iterations must be an int >= 0, got {max_iterations!r}")
    if update is not None and update not in UPDATES:
        raise ValueError(f"update must be one of {UPDATES} (or None), got {update!r}")


def _make_update(
    net: PaperMLP,
    lengths: Tensor,
    coupling: Tensor,
    seeds: list[int],
    batched: bool,
    update: str | None,
    options: dict[str, Any],
    optimizer: Callable[..., MaskedStepOptimizer] | None,
) -> FusedUpdate | AutogradUpdate:
    """The update part: fused for ``AdaptiveLR`` unless autograd is asked for; autograd for a factory."""
    if {"num_networks", "seed"} & options.keys():
        raise ValueError("optimizer_options must not set num_networks or seed; solve_online sets them")
    if optimizer is not None and options:
        raise ValueError("give optimizer_options (for AdaptiveLR) or an optimizer factory, not both")
    if optimizer is not None and update == "fused":
        raise ValueError("update='fused' runs AdaptiveLR's rule itself; an optimizer factory needs update='autograd'")
    size = len(seeds)
    factory: Callable[..., MaskedStepOptimizer] = optimizer or functools.partial(AdaptiveLR, **options)
    if optimizer is None and update != "autograd":
        AdaptiveLR(net.parameters(), **options)  # the same checks and messages as the reference path
        lr = options.pop("lr", None)
        return FusedUpdate(net, lengths, coupling, RateSettings(**options), lr, seed_keys(seeds, size))
    built = factory(net.parameters(), num_networks=size if batched else None, seed=seeds if batched else seeds[0])
    return AutogradUpdate(net, lengths, coupling, built)


def _check_interval(device: torch.device) -> int:
    """Iterations between checks whether any network still trains: every one on the CPU, where the
    check costs nothing; ``CHECK_EVERY`` elsewhere, where it waits for the device."""
    return 1 if device.type == "cpu" else CHECK_EVERY


def _learn(
    learner: FusedUpdate | AutogradUpdate, schedule: TargetScheduler, recorder: TraceRecorder, check_every: int
) -> None:
    """Fig. 2's loop: forward, judge, update, record, until no network has a target left. Whether any has
    is asked every ``check_every`` iterations (a host synchronisation); the rows past the last
    acceptance are trimmed by the caller."""
    iteration = 0
    while iteration % check_every or schedule.any_active():
        index = schedule.index
        theta, errors = learner.forward(schedule.desired)
        moved = schedule.step(theta, errors, iteration)
        recorder.record(index, theta, errors, learner.update(moved), moved)
        iteration += 1


def solve_online(
    finger: PlanarFingers,
    targets: Tensor,
    net: PaperMLP | None = None,
    *,
    seed: int | Sequence[int] = 0,
    generator: torch.Generator | None = None,
    tolerance: float = 5e-4,
    max_iterations: int = 100_000,
    trace: bool = True,
    strict: bool = False,
    update: str | None = None,
    optimizer_options: dict[str, Any] | None = None,
    optimizer: Callable[..., MaskedStepOptimizer] | None = None,
) -> OnlineResult:
    """Solve the targets in turn by online network learning (module docstring).

    Args:
        finger: a ``CoupledFinger`` (event ``(2,)``) or a ``PlanarHand`` (event ``(F, 2)``).
        targets: ``(T, *networks, *event)`` desired fingertips in metres, solved in order along T.
            ``(T, 2)`` with a finger is one network; ``(T, B, 2)`` B networks; ``(T, F, 2)`` with a
            hand one network per finger; ``(T, B, F, 2)`` B per finger.
        net: the network to train (in place); None builds one (B networks: batched) in the targets'
            dtype: from ``generator`` if given, else network b from ``torch.Generator().manual_seed(s_b)``.
        seed: an int s (networks s, s+1, ...) or one int per network, in [0, 2**64); it seeds the
            networks (without ``generator`` or ``net``) and the xi streams of the rate rule.
        tolerance: accept when the paper's measure max(|e1|, |e2|) < tolerance, metres (Sec. 4: 0.5 mm).
        max_iterations: weight updates allowed per target before it is given up as NOT_CONVERGED.
        trace: record the per-iteration traces (Figs 4-11).
        strict: raise ``ValueError`` if any target is not SOLVED (``IKResult.raise_if_failed``).
        update: ``"fused"`` (the default with ``AdaptiveLR``): the hand-derived gradients of eqs 15-22
            and the rate rule in batched tensor ops, no autograd; ``"autograd"``: ``loss.backward()``
            and ``AdaptiveLR.step`` (the reference; the two agree to rounding). An optimizer factory
            always runs through autograd.
        optimizer_options: keyword arguments of ``AdaptiveLR`` (beta, sigma, P, Q, rule, error_unit,
            max_decrease, lr); ``num_networks`` and ``seed`` are set here.
        optimizer: another optimizer in place of ``AdaptiveLR``: a factory called as
            ``optimizer(params, num_networks=B or None, seed=...)`` whose ``step(closure, active)``
            updates only the networks in the ``(B,)`` mask ``active``; its ``param_groups[0]["lr"]``
            is traced as the rate (the study's masked Adam is one).

    Returns:
        An ``OnlineResult``.
    """
    if not isinstance(finger, PlanarFingers):
        raise TypeError(
            "solve_online needs the paper's finger, a CoupledFinger or a PlanarHand (the network learns theta1, theta2 "
            f"through the closed-form FK of eqs 2-4; load_urdf gives one), got {type(finger).__name__}; solve any "
            "other KinematicModel (a KinematicTree from load_hand) with solve_dls"
        )
    targets = finger.check_targets(targets)
    event = finger.event_shape
    _check_settings(targets, event, tolerance, max_iterations, update)
    count, network_shape = targets.shape[0], targets.shape[1:-1]  # network dims include the hand's fingers
    batched = len(network_shape) > 0
    size = network_shape.numel()
    seeds = _network_seeds(seed, size)
    net = _network(net, seeds, generator, batched, targets)
    flat = targets.reshape(count, size, 2)  # (T, B, 2)
    lengths, coupling = (g.detach() for g in finger.geometry(targets))
    lengths = lengths.expand(*network_shape, 3).reshape(size, 3)
    coupling = coupling.expand(network_shape).reshape(size)
    learner = _make_update(net, lengths, coupling, seeds, batched, update, dict(optimizer_options or {}), optimizer)

    finite = flat.isfinite().all(-1)  # (T, B)
    reachable = finger.is_reachable(targets).reshape(count, size)
    schedule = TargetScheduler(flat, finite & reachable, tolerance, max_iterations)
    recorder = TraceRecorder(trace)
    with torch.inference_mode(isinstance(learner, FusedUpdate)):  # no autograd at all; the results are copies
        _learn(learner, schedule, recorder, _check_interval(targets.device))
    learner.write_back()

    theta_out, within, iterations, accepted_at = schedule.accepted()
    status = torch.where(finite, torch.where(reachable, Status.NOT_CONVERGED, Status.UNREACHABLE), Status.INVALID)
    status = torch.where(within & (accepted_at >= 0), Status.SOLVED, status).to(torch.int8)
    with torch.no_grad():
        axis_errors = torch.where(finite[..., None], flat - fingertip(theta_out, lengths, coupling), math.inf)
    length = int(accepted_at.max()) + 1  # iterations up to the last acceptance (0: none trained)
    like = (schedule.index, flat[0], flat[0], learner.rate, schedule.active)  # one record's shapes and dtypes
    trace_target, trace_theta, trace_errors, trace_lr, trace_updated = recorder.columns(length, like)
    shape, steps_shape = (count, *network_shape), (trace_target.shape[0], *network_shape)
    result = OnlineResult(
        theta=theta_out.reshape(*shape, 2),
        joints=joint_angles(theta_out, coupling).reshape(*shape, 3),  # eq. 4
        error=torch.linalg.vector_norm(axis_errors, dim=-1).reshape(shape),
        iterations=iterations.to(torch.int32).reshape(shape),
        status=status.reshape(shape),
        targets=targets,
        posture=posture(theta_out, coupling).reshape(shape),
        axis_errors=axis_errors.reshape(*shape, 2),
        max_axis_error=axis_errors.abs().amax(-1).reshape(shape),
        accepted_at=accepted_at.reshape(shape),
        trace_target=trace_target.reshape(steps_shape),
        trace_theta=trace_theta.reshape(*steps_shape, 2),
        trace_axis_errors=trace_errors.reshape(*steps_shape, 2),
        trace_lr=trace_lr.reshape(steps_shape),
        trace_updated=trace_updated.reshape(steps_shape),
    )
    return result.raise_if_failed() if strict else result
