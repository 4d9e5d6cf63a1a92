"""Batched Levenberg-Marquardt inside joint limits for whole-hand models: every fingertip at once.

For a model with D independent joints and T tips of dimension d (``model(q)`` -> ``(..., T, d)``,
``model.jacobian(q)`` -> ``(..., T, d, D)``, ``model.limits`` ``(D, 2)``), each target minimizes the
weighted fingertip residual sum_t w_t abs(fk_t(q) - p_t)^2 inside the limits. With W^1/2 J the
weighted Jacobian (m = d T rows) and r the weighted residual, a step solves

    (J^T W J + mu s I) delta = -J^T W r,    s = the mean diagonal of J^T W J over the free joints,

restricted to the free joints: a joint at a bound whose descent direction -J^T W r points out of its
range is held (the projected-Newton active set), and the step of the others is projected onto the
limits, so no iterate leaves them. The model splits into units (``structure``: fingers that share
no joint), each with its own damping, step acceptance and convergence: a step of a unit is accepted
when it lowers that unit's weighted residual, mu shrinks, else mu grows; a unit is done when its
worst weighted tip is within the tolerance, or when its projected step falls below
``step_tolerance`` (a constrained least-squares minimum: UNREACHABLE when above the tolerance).
Targets whose units are all done are dropped from the batch (compaction), so the work follows the
hard targets. Restarts then draw new starts inside the limits for the units a start left unsolved,
keeping each unit's best.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..status import Status
from .implicit import attach_least_squares_gradient, needs_gradient
from .result import IKResult
from .spd import solve_spd
from .structure import Structure, random_inside, structure_of

if TYPE_CHECKING:
    from .dls import DLSSettings

__all__ = ["MODEL_INTERFACE", "default_model_initial", "solve_model"]

MODEL_INTERFACE = ("dof", "tip_names", "limits", "jacobian", "joints")
DEFAULT_CHUNK_SIZE = {"cpu": 1 << 13, "cuda": 1 << 18}


@dataclass
class _Problem:
    """Targets of one chunk: goal ``(N, T, d)`` (0 where not finite), sqrt weights ``(N, T)``,
    ``counted`` ``(N, T)`` (weight > 0), and the limits ``(D,)``."""

    goal: Tensor
    root: Tensor
    counted: Tensor
    lower: Tensor
    upper: Tensor

    def rows(self, index: Tensor) -> _Problem:
        return replace(self, goal=self.goal[index], root=self.root[index], counted=self.counted[index])


@dataclass
class _State:
    """Per target ``(N, ...)``: joints, tips, Jacobian, tip distances, and per unit ``(N, C)`` the weighted
    cost, the worst counted tip distance, the damping and the stall flag; iterations ``(N,)``."""

    theta: Tensor
    tips: Tensor
    jacobian: Tensor
    distance: Tensor
    cost: Tensor
    error: Tensor
    damping: Tensor
    stalled: Tensor
    iterations: Tensor

    def rows(self, index: Tensor) -> _State:
        return _State(*(value[index] for value in self.__dict__.values()))

    def put(self, index: Tensor, other: _State) -> None:
        for name, value in self.__dict__.items():
            value[index] = getattr(other, name)


def _tips_and_jacobian(model: Any, theta: Tensor) -> tuple[Tensor, Tensor]:
    both = getattr(model, "tips_and_jacobian", None)
    return both(theta) if both is not None else (model(theta), model.jacobian(theta))


def _by_unit(values: Tensor, unit: Tensor, units: int, reduce: str) -> Tensor:
    """``(N, C)`` sum or max of ``values`` ``(N, k)`` over the entries of each unit."""
    out = values.new_zeros(values.shape[0], units)
    if reduce == "sum":
        return out.index_add_(1, unit, values)
    return out.scatter_reduce_(1, unit.expand_as(values), values, "amax")


def _measure(problem: _Problem, structure: Structure, tips: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Tip distances ``(N, T)``, and per unit the weighted cost and the worst counted distance ``(N, C)``."""
    distance = torch.linalg.vector_norm(tips - problem.goal, dim=-1)
    cost = _by_unit((problem.root * distance).square(), structure.tip_unit, structure.units, "sum")
    error = _by_unit(torch.where(problem.counted, distance, 0.0), structure.tip_unit, structure.units, "max")
    return distance, cost, error


def _state_at(model: Any, problem: _Problem, structure: Structure, theta: Tensor, damping: float) -> _State:
    tips, jacobian = _tips_and_jacobian(model, theta)
    distance, cost, error = _measure(problem, structure, tips)
    return _State(
        theta,
        tips,
        jacobian,
        distance,
        cost,
        error,
        torch.full_like(cost, damping),
        torch.zeros_like(cost, dtype=torch.bool),
        torch.zeros(theta.shape[0], dtype=torch.int32, device=theta.device),
    )


def _step(problem: _Problem, structure: Structure, state: _State) -> Tensor:
    """The projected damped step's candidate joints ``(N, D)`` (module docstring)."""
    root = problem.root[..., None, None]
    weighted = (root * state.jacobian).flatten(1, 2)  # (N, m, D)
    residual = (problem.root[..., None] * (state.tips - problem.goal)).flatten(1)  # (N, m)
    normal = weighted.mT @ weighted  # (N, D, D)
    gradient = (weighted.mT @ residual[..., None])[..., 0]  # (N, D)
    theta, lower, upper = state.theta, problem.lower, problem.upper
    held = ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
    free = (~held).to(theta.dtype)
    diagonal = normal.diagonal(dim1=-2, dim2=-1) * free
    scale = _by_unit(diagonal, structure.joint_unit, structure.units, "sum") / _by_unit(
        free, structure.joint_unit, structure.units, "sum"
    ).clamp_min(1.0)
    shift = (state.damping * (scale + torch.finfo(theta.dtype).eps))[:, structure.joint_unit]  # (N, D)
    system = normal * (free[:, :, None] * free[:, None, :])
    system.diagonal(dim1=-2, dim2=-1).add_(shift * free + (1.0 - free))
    rhs = -gradient * free
    delta = torch.zeros_like(theta)
    for block in structure.blocks:  # (k, b): k units of b joints each
        count, size = block.shape
        matrices = system[:, block[:, :, None], block[:, None, :]].reshape(-1, size, size)
        delta[:, block] = solve_spd(matrices, rhs[:, block].reshape(-1, size)).reshape(-1, count, size)
    return torch.minimum(torch.maximum(theta + delta, lower), upper)


def _damping_floor(settings: DLSSettings, dtype: torch.dtype) -> float:
    """``damping_min``, raised to 10 eps of the dtype: a redundant hand's J^T W J is singular, and
    J^T W J + mu s I must stay positive definite in rounding (float32: mu >= 1.2e-6)."""
    return max(settings.damping_min, 10.0 * torch.finfo(dtype).eps)


def _iterate(
    model: Any, problem: _Problem, structure: Structure, state: _State, settings: DLSSettings, tolerance: float
) -> _State:
    """Run the loop on every target of ``state`` (updated in place and returned)."""
    active = (state.error > tolerance) & ~state.stalled  # (N, C)
    rows = active.any(1).nonzero()[:, 0]
    work, local, active = state.rows(rows), problem.rows(rows), active[rows]
    for _ in range(settings.max_iterations):
        if rows.numel() == 0:
            break
        candidate = _step(local, structure, work)
        tips, jacobian = _tips_and_jacobian(model, candidate)
        distance, cost, error = _measure(local, structure, tips)
        with torch.no_grad():
            moved = _by_unit((candidate - work.theta).abs(), structure.joint_unit, structure.units, "max")
            accept = active & (cost < work.cost)  # (M, C)
            joint_accept, tip_accept = accept[:, structure.joint_unit], accept[:, structure.tip_unit]
            work.stalled |= active & (moved <= settings.step_tolerance)
            work.theta = torch.where(joint_accept, candidate, work.theta)
            work.tips = torch.where(tip_accept[..., None], tips, work.tips)
            work.jacobian = torch.where(tip_accept[..., None, None], jacobian, work.jacobian)
            work.distance = torch.where(tip_accept, distance, work.distance)
            work.cost = torch.where(accept, cost, work.cost)
            work.error = torch.where(accept, error, work.error)
            factor = torch.where(accept, settings.damping_decrease, torch.where(active, settings.damping_increase, 1.0))
            work.damping = (work.damping * factor).clamp_(_damping_floor(settings, factor.dtype), settings.damping_max)
            work.iterations += active.any(1).to(torch.int32)
            active &= (work.error > tolerance) & ~work.stalled
            going = active.any(1)
        if not bool(going.all()):
            state.put(rows[~going], work.rows(~going))
            rows, work, local, active = rows[going], work.rows(going), local.rows(going), active[going]
    state.put(rows, work)
    return state


def _restart(
    model: Any,
    problem: _Problem,
    structure: Structure,
    best: _State,
    settings: DLSSettings,
    tolerance: float,
    restarts: int,
    generator: torch.Generator,
) -> _State:
    """Up to ``restarts - 1`` new starts for the units left unsolved, each unit keeping its best."""
    for _ in range(restarts - 1):
        unsolved = best.error > tolerance  # (N, C)
        rows = unsolved.any(1).nonzero()[:, 0]
        if rows.numel() == 0:
            break
        drawn = random_inside(problem.lower, problem.upper, (rows.numel(),), generator).to(best.theta)
        start = torch.where(unsolved[rows][:, structure.joint_unit], drawn, best.theta[rows])
        local = problem.rows(rows)
        trial = _state_at(model, local, structure, start, settings.damping)
        trial = _iterate(model, local, structure, trial, settings, tolerance)
        old = best.rows(rows)
        # a unit's best: solved first, then the lowest weighted residual
        better = unsolved[rows] & ((trial.error <= tolerance) | (trial.cost < old.cost))
        joint_better, tip_better = better[:, structure.joint_unit], better[:, structure.tip_unit]
        old.theta = torch.where(joint_better, trial.theta, old.theta)
        old.tips = torch.where(tip_better[..., None], trial.tips, old.tips)
        old.distance = torch.where(tip_better, trial.distance, old.distance)
        old.cost, old.error = torch.where(better, trial.cost, old.cost), torch.where(better, trial.error, old.error)
        old.stalled = torch.where(better, trial.stalled, old.stalled)
        old.iterations = old.iterations + trial.iterations
        best.put(rows, old)
    return best


def default_model_initial(model: Any, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """``(*shape, D)``: the middle of each joint's limits, or 0 projected onto them where one is infinite."""
    limits = model.limits.to(dtype)
    lower, upper = limits[:, 0], limits[:, 1]
    middle = torch.where(lower.isfinite() & upper.isfinite(), 0.5 * (lower + upper), torch.zeros_like(lower))
    return torch.minimum(torch.maximum(middle, lower), upper).expand(*shape, -1)


def check_model(model: Any) -> None:
    missing = [name for name in MODEL_INTERFACE if not hasattr(model, name)]
    if missing or not callable(model):
        raise TypeError(
            f"solve_dls needs a CoupledFinger / Hand-like finger or a kinematic model with {list(MODEL_INTERFACE)} "
            f"(e.g. from fingerik_torch.load_hand); {type(model).__name__} lacks {missing or ['__call__']}"
        )


def _check_targets(model: Any, targets: object) -> Tensor:
    tips = len(model.tip_names)
    device = model.limits.device
    expected = f"(..., {tips}, d) = one position per tip {tuple(model.tip_names)} in metres"
    if not isinstance(targets, Tensor):
        raise TypeError(f"targets must be a torch.Tensor of shape {expected}, got {type(targets).__name__}")
    if targets.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"targets must be float32 or float64, got {targets.dtype}")
    if targets.dim() < 2 or targets.shape[-2] != tips:
        raise ValueError(f"targets must have shape {expected}, got {tuple(targets.shape)}")
    if targets.device != device:
        raise ValueError(f"targets are on {targets.device} but the model is on {device}; move one with .to()")
    return targets


def _check_weights(weights: object, targets: Tensor) -> Tensor:
    batch, tips = targets.shape[:-2], targets.shape[-2]
    if weights is None:
        return targets.new_ones(()).expand(*batch, tips)
    if not isinstance(weights, Tensor):
        weights = torch.as_tensor(weights, dtype=targets.dtype, device=targets.device)
    try:
        weights = weights.to(device=targets.device, dtype=targets.dtype).expand(*batch, tips)
    except RuntimeError:
        raise ValueError(
            f"weights must have shape ({tips},) or (..., {tips}) broadcasting to the targets' {(*batch, tips)}, "
            f"got {tuple(weights.shape)}"
        ) from None
    if not bool((weights.isfinite() & (weights >= 0)).all()):
        raise ValueError("weights must be finite and >= 0 (0 ignores a tip)")
    return weights


def _check_initial(model: Any, initial: object, targets: Tensor) -> Tensor:
    shape = (*targets.shape[:-2], model.dof)
    if not isinstance(initial, Tensor) or tuple(initial.shape) != shape or initial.device != targets.device:
        got = (tuple(initial.shape), str(initial.device)) if isinstance(initial, Tensor) else type(initial).__name__
        raise ValueError(
            f"initial must be a tensor of shape {shape} on {targets.device}: the joints {tuple(model.joint_names)} "
            f"for each target, got {got}"
        )
    return initial.detach().to(targets.dtype)


def solve_model(
    model: Any,
    targets: object,
    weights: object,
    initial: object,
    restarts: int,
    settings: DLSSettings,
    tolerance: float,
) -> IKResult:
    """``solve_dls`` for a whole-hand model (see ``fingerik_torch.solve.dls.solve_dls``)."""
    check_model(model)
    targets = _check_targets(model, targets)
    weights = _check_weights(weights, targets)
    batch, dof = targets.shape[:-2], model.dof
    default = default_model_initial(model, batch, targets.dtype).to(targets.device)
    if initial is None:
        initial = default
    else:
        initial = _check_initial(model, initial, targets)
        initial = torch.where(initial.isfinite().all(-1, keepdim=True), initial, default)
    structure = structure_of(model).to(targets.device)
    with torch.no_grad():
        flat_targets = targets.detach().reshape(-1, *targets.shape[-2:])
        flat_weights = weights.reshape(-1, weights.shape[-1])
        finite_tips = flat_targets.isfinite().all(-1)  # (N, T)
        valid = (finite_tips | (flat_weights == 0)).all(-1)
        limits = model.limits.to(targets.dtype)
        lower, upper = limits[:, 0], limits[:, 1]
        theta = torch.minimum(torch.maximum(initial.reshape(-1, dof), lower), upper)
        theta = torch.where(valid[:, None], theta, torch.minimum(torch.maximum(torch.zeros_like(lower), lower), upper))
        problem = _Problem(
            torch.where(finite_tips[..., None], flat_targets, 0.0),
            flat_weights.sqrt(),
            flat_weights > 0,
            lower,
            upper,
        )
        generator = torch.Generator().manual_seed(settings.seed)
        count = flat_targets.shape[0]
        chunk = settings.chunk_size or DEFAULT_CHUNK_SIZE.get(targets.device.type, DEFAULT_CHUNK_SIZE["cpu"])
        tip_error = torch.full(finite_tips.shape, math.inf, dtype=targets.dtype, device=targets.device)
        error = torch.full((count,), math.inf, dtype=targets.dtype, device=targets.device)
        stalled = torch.zeros(count, dtype=torch.bool, device=targets.device)
        iterations = torch.zeros(count, dtype=torch.int32, device=targets.device)
        for start in range(0, count, chunk):
            rows = torch.arange(start, min(start + chunk, count), device=targets.device)
            rows = rows[valid[rows]]
            if rows.numel() == 0:
                continue
            local = problem.rows(rows)
            state = _state_at(model, local, structure, theta[rows], settings.damping)
            state = _iterate(model, local, structure, state, settings, tolerance)
            state = _restart(model, local, structure, state, settings, tolerance, restarts, generator)
            theta[rows], iterations[rows] = state.theta, state.iterations
            tip_error[rows] = torch.where(finite_tips[rows], state.distance, math.inf)
            error[rows] = state.error.amax(1) if structure.units else 0.0
            stalled[rows] = (state.stalled & (state.error > tolerance)).any(1)
        invalid = (~valid).nonzero()[:, 0]
        if invalid.numel():
            distance = torch.linalg.vector_norm(model(theta[invalid]) - problem.goal[invalid], dim=-1)
            tip_error[invalid] = torch.where(finite_tips[invalid], distance, math.inf)
        status = torch.full((count,), Status.NOT_CONVERGED, dtype=torch.int8, device=targets.device)
        status.masked_fill_(stalled, Status.UNREACHABLE)
        status.masked_fill_(error <= tolerance, Status.SOLVED)
        status.masked_fill_(~valid, Status.INVALID)
    theta, status = theta.reshape(*batch, dof), status.reshape(batch)
    if needs_gradient(model, targets):
        theta = attach_least_squares_gradient(model, theta, targets, weights, status)
    return IKResult(
        theta=theta,
        joints=model.joints(theta),
        error=error.reshape(batch),
        iterations=iterations.reshape(batch),
        status=status,
        tip_error=tip_error.reshape(*batch, -1),
    )
