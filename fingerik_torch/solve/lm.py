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
``step_tolerance`` or lowers every tip's residual by rounding only (a constrained least-squares minimum:
LOCAL_MINIMUM when above the tolerance). A target is UNREACHABLE only where that is proven: some tip's
target lies beyond its chain's greatest reach (``structure.reach_bounds``). Weights scale the residuals
only: each unit's are divided by their largest, and a unit of several tips damps each joint on its own
scale, so that no weight's size sets the damping or the stall test.

The batch streams through a working set of ``chunk_size`` targets, laid out with the samples last:
targets whose units are all done leave it (compaction) and queued ones join it when it falls to half,
so the work follows the hard targets and a few slow ones never hold the rest; each target has
``max_iterations`` of its own. Restarts then draw new starts inside the limits for the units a start
left unsolved (``_restart``: batched rounds, each unit keeping its best). The tips and the Jacobian
come from one pass where the model offers one (``model.tips_and_entries``, ``protocol.JacobianEntries``:
only the entries that are not structurally zero, samples last, as a ``KinematicTree`` gives them), else
from ``model(q)`` and ``model.jacobian``, or with ``jacobian="differences"`` forward differences of
``model(q)`` grouped by unit (``_differences``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..result import IKResult
from ..status import Status
from .implicit import attach_least_squares_gradient, needs_gradient
from .spd import solve_spd
from .structure import Structure, random_inside, reach_bounds, structure_of

if TYPE_CHECKING:
    from .dls_settings import DLSSettings

__all__ = ["IMPROVEMENT", "MODEL_INTERFACE", "default_model_initial", "limits_in", "model_extent", "solve_model"]

MODEL_INTERFACE = ("dof", "tip_names", "limits", "jacobian", "joints")
DEFAULT_CHUNK_SIZE = {"cpu": 1 << 13, "cuda": 1 << 20}


@dataclass
class _Problem:
    """Targets of one chunk, samples last: goal ``(T, d, N)`` (0 where not finite), sqrt weights
    ``(T, N)``, ``counted`` ``(T, N)`` (weight > 0), and the limits ``(D, 1)``."""

    goal: Tensor
    root: Tensor
    counted: Tensor
    lower: Tensor
    upper: Tensor

    def columns(self, index: Tensor) -> _Problem:
        goal, root, counted = (value.index_select(-1, index) for value in (self.goal, self.root, self.counted))
        return replace(self, goal=goal, root=root, counted=counted)

    def cat(self, other: _Problem) -> _Problem:
        goal, root, counted = (
            torch.cat((getattr(self, name), getattr(other, name)), -1) for name in ("goal", "root", "counted")
        )
        return replace(self, goal=goal, root=root, counted=counted)


@dataclass
class _State:
    """Per target, samples last: joints ``(D, N)``, tip residuals ``(T, d, N)``, each group's Jacobian blocks
    ``(rows, b, k, N)``, tip distances ``(T, N)``; per unit ``(C, N)`` the weighted cost, the worst counted
    tip distance, the damping and the stall flag; iterations ``(N,)``."""

    theta: Tensor
    residual: Tensor
    blocks: list[Tensor]
    distance: Tensor
    cost: Tensor
    error: Tensor
    damping: Tensor
    stalled: Tensor
    iterations: Tensor

    def columns(self, index: Tensor) -> _State:
        values = {name: value for name, value in vars(self).items() if name != "blocks"}
        picked = {name: value.index_select(-1, index) for name, value in values.items()}
        return _State(blocks=[block.index_select(-1, index) for block in self.blocks], **picked)

    def cat(self, other: _State) -> _State:
        values = {
            name: torch.cat((value, getattr(other, name)), -1) for name, value in vars(self).items() if name != "blocks"
        }
        return _State(blocks=[torch.cat(pair, -1) for pair in zip(self.blocks, other.blocks, strict=True)], **values)


@dataclass
class _Outcome:
    """What is kept of each finished target, samples last: joints ``(D, N)``, tip distances ``(T, N)``, per
    unit ``(C, N)`` the weighted cost, the worst counted distance and the stall flag; iterations ``(N,)``."""

    theta: Tensor
    distance: Tensor
    cost: Tensor
    error: Tensor
    stalled: Tensor
    iterations: Tensor

    @staticmethod
    def empty(like: _State, count: int) -> _Outcome:
        return _Outcome(*(getattr(like, name).new_empty(*getattr(like, name).shape[:-1], count) for name in _KEPT))

    def put(self, index: Tensor, state: _State) -> None:
        for name in _KEPT:
            getattr(self, name).index_copy_(-1, index, getattr(state, name))


_KEPT = ("theta", "distance", "cost", "error", "stalled", "iterations")


def _evaluate(model: Any, structure: Structure, theta: Tensor, differences: bool) -> tuple[Tensor, list[Tensor]]:
    """Tips ``(T, d, N)`` and the groups' Jacobian blocks at joints ``(D, N)``: from ``model.tips_and_entries``
    where the model has it (``protocol.JacobianEntries``), else ``model.tips_and_jacobian`` or ``model(q)`` and
    ``model.jacobian``, or with ``differences`` from ``_differences``."""
    q = theta.T
    if differences:
        tips = model(q).permute(1, 2, 0)
        return tips, _differences(model, structure, theta, tips)
    if hasattr(model, "tips_and_entries"):
        tips, entries = model.tips_and_entries(q)
        flat = entries.T  # (E, N): a view for a samples-last model
        if structure.zero_entry:
            flat = torch.cat((flat, flat.new_zeros(1, q.shape[0])))
    else:
        both = getattr(model, "tips_and_jacobian", None)
        tips, jacobian = both(q) if both is not None else (model(q), model.jacobian(q))
        flat = jacobian.permute(1, 2, 3, 0).reshape(-1, q.shape[0])  # (T d D, N): a view for a samples-last model
    blocks = [flat.index_select(0, group.entry_index).view(*group.shape, q.shape[0]) for group in structure.groups]
    return tips.permute(1, 2, 0), blocks


def _differences(model: Any, structure: Structure, theta: Tensor, tips: Tensor) -> list[Tensor]:
    """The groups' Jacobian blocks by forward differences of ``model(q)``, h = sqrt(eps) (1 + abs(q)), grouped
    (Curtis, Powell and Reid 1974): one evaluation moves joint i of every unit and gives column i of each
    unit's block, so a hand whose units have at most b joints costs b evaluations beyond ``tips``."""
    count = theta.shape[-1]
    base = tips.reshape(-1, count)  # (T d, N)
    step = (theta + torch.finfo(theta.dtype).eps ** 0.5 * (1.0 + theta.abs())) - theta  # exactly representable
    blocks = [theta.new_empty(*group.shape, count) for group in structure.groups]
    for color, joints in enumerate(structure.colors):
        moved = theta.index_add(0, joints, step.index_select(0, joints))
        shifted = model(moved.T).permute(1, 2, 0).reshape(-1, count)
        change = shifted - base
        for group, block in zip(structure.groups, blocks, strict=True):
            rows, size, units = group.shape
            if color < size:
                column = group.joints.view(size, units)[color]
                block[:, color] = change.index_select(0, group.residual_index).view(rows, units, count) / step[column]
    return blocks


def _by_unit(values: Tensor, unit: Tensor, units: int, reduce: str) -> Tensor:
    """``(C, N)`` sum or max of ``values`` ``(k, N)`` over the entries of each unit."""
    out = values.new_zeros(units, values.shape[-1])
    if reduce == "sum":
        return out.index_add_(0, unit, values)
    return out.scatter_reduce_(0, unit[:, None].expand_as(values), values, "amax")


def _measure(problem: _Problem, structure: Structure, tips: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Tip residuals ``(T, d, N)`` and distances ``(T, N)``, and per unit the weighted cost and the worst counted
    distance ``(C, N)``."""
    residual = tips - problem.goal
    distance = residual.square().sum(1).sqrt()
    cost, error = (problem.root * distance).square(), torch.where(problem.counted, distance, 0.0)
    if not structure.tip_per_unit:
        cost = _by_unit(cost, structure.tip_unit, structure.units, "sum")
        error = _by_unit(error, structure.tip_unit, structure.units, "max")
    return residual, distance, cost, error


def _state_at(
    model: Any,
    problem: _Problem,
    structure: Structure,
    theta: Tensor,
    settings: DLSSettings,
    shared: bool = False,
) -> _State:
    """The state at joints ``theta`` ``(D, N)``; ``shared``: every column is the same start (the default
    guess), whose tips and Jacobian are computed once."""
    differences = settings.jacobian == "differences"
    if shared:
        tips, blocks = _evaluate(model, structure, theta[:, :1], differences)
        count = theta.shape[-1]
        tips, blocks = (
            tips.expand(*tips.shape[:-1], count).clone(),
            [b.expand(*b.shape[:-1], count).clone() for b in blocks],
        )
    else:
        tips, blocks = _evaluate(model, structure, theta, differences)
    residual, distance, cost, error = _measure(problem, structure, tips)
    return _State(
        theta,
        residual,
        blocks,
        distance,
        cost,
        error,
        torch.full_like(cost, settings.initial_damping(whole_hand=True)),
        torch.zeros_like(cost, dtype=torch.bool),
        torch.zeros(theta.shape[-1], dtype=torch.int32, device=theta.device),
    )


def _group_bounds(problem: _Problem, structure: Structure) -> list[tuple[Tensor, Tensor]]:
    """(lower, upper) ``(b, k, 1)`` of each group's joints."""
    return [
        tuple(bound.index_select(0, group.joints).view(*group.shape[1:], 1) for bound in (problem.lower, problem.upper))
        for group in structure.groups
    ]


def _step(problem: _Problem, structure: Structure, state: _State, bounds: list[tuple[Tensor, Tensor]]) -> Tensor:
    """The projected damped step's candidate joints ``(D, N)`` (module docstring), group by group."""
    count = state.theta.shape[-1]
    residual = state.residual.reshape(-1, count)  # (T d, N)
    candidate = state.theta.clone()
    eps = torch.finfo(candidate.dtype).eps
    for group, jacobian, (lower, upper) in zip(structure.groups, state.blocks, bounds, strict=True):
        rows, size, units = group.shape
        root = problem.root.index_select(0, group.weight_index).view(rows, units, count)
        weighted = jacobian * root[:, None]  # W^1/2 J (rows, b, k, N)
        weighted_residual = residual.index_select(0, group.residual_index).view(rows, units, count) * root
        normal = (weighted[:, :, None] * weighted[:, None, :]).sum(0)  # J^T W J (b, b, k, N)
        gradient = (weighted * weighted_residual[:, None]).sum(0)  # J^T W r (b, k, N)
        theta = state.theta.index_select(0, group.joints).view(size, units, count)
        held = ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
        damping = state.damping.index_select(0, group.units)  # mu (k, N)
        if size == 1:  # one joint per unit: s = J^T W J, and the step in closed form
            normal = normal[0]
            delta = torch.where(held, 0.0, -gradient / torch.addcmul(normal, damping, normal + eps))
        else:
            free = (~held).to(theta.dtype)
            diagonal = normal.diagonal(dim1=0, dim2=1).permute(2, 0, 1)  # (b, k, N)
            scale = (diagonal * free).sum(0) / free.sum(0).clamp_min(1.0)
            if rows > structure.dim:  # mu s: several tips, whose weights may differ: a joint's own diagonal
                shift = damping * (torch.maximum(diagonal, _OWN_SCALE * scale) + eps * scale + eps)  # (b, k, N)
            else:  # mu s, s the mean diagonal (one tip: its weight is 1)
                shift = damping * (scale + eps)
            system = normal * (free[:, None] * free[None, :])
            system.diagonal(dim1=0, dim2=1).add_((shift * free + (1.0 - free)).permute(1, 2, 0))
            delta = solve_spd(system, -gradient * free)
        moved = torch.minimum(torch.maximum(theta + delta, lower), upper)
        candidate.index_copy_(0, group.joints, moved.view(size * units, count))
    return candidate


_OWN_SCALE = 1e-3
"""In a unit of several tips, a joint's damping scale is its own diagonal entry of J^T W J, at least this fraction
of the mean diagonal: a joint that moves only a tip of small weight beside one of large weight still moves."""


def _damping_floor(settings: DLSSettings, dtype: torch.dtype) -> float:
    """``damping_min``, raised to 10 eps of the dtype: a redundant hand's J^T W J is singular, and
    J^T W J + mu s I must stay positive definite in rounding (float32: mu >= 1.2e-6)."""
    return max(settings.damping_min, 10.0 * torch.finfo(dtype).eps)


def _run(
    model: Any,
    problem: _Problem,
    structure: Structure,
    starts: Tensor,
    settings: DLSSettings,
    tolerance: float,
    chunk: int,
    shared: bool,
    fan: int = 1,
) -> _Outcome:
    """The loop on every target of ``problem`` from ``starts`` ``(D, N)``, streamed through a working set of at
    most ``chunk`` targets: whenever it falls to half, the next targets join it, so that the few slow
    targets of a batch never keep a whole chunk iterating. Each target stops on its own (tolerance,
    stall, or ``max_iterations`` of its own). With ``fan`` > 1 the targets are ``fan`` consecutive replicas of
    each target (restarts): a unit solved in one replica stops in the others."""
    floor = _damping_floor(settings, starts.dtype)
    differences = settings.jacobian == "differences"
    rounding = 16.0 * torch.finfo(starts.dtype).eps
    count = starts.shape[-1]
    bounds = _group_bounds(problem, structure)
    outcome: _Outcome | None = None
    columns = torch.zeros(0, dtype=torch.long, device=starts.device)
    work = local = active = None
    queued = 0
    while True:
        if queued < count and columns.numel() <= chunk // 2:
            joining = torch.arange(queued, min(count, queued + chunk - columns.numel()), device=starts.device)
            queued += joining.numel()
            fresh_problem = problem.columns(joining)
            fresh = _state_at(model, fresh_problem, structure, starts[:, joining], settings, shared)
            fresh_active = (fresh.error > tolerance) & ~fresh.stalled & (settings.max_iterations > 0)
            if outcome is None:
                outcome = _Outcome.empty(fresh, count)
            if work is None:
                columns, work, local, active = joining, fresh, fresh_problem, fresh_active
            else:
                columns, work = torch.cat((columns, joining)), work.cat(fresh)
                local = local.cat(fresh_problem)
                active = torch.cat((active, fresh_active), -1)
        else:
            candidate = _step(local, structure, work, bounds)
            tips, blocks = _evaluate(model, structure, candidate, differences)
            residual, distance, cost, error = _measure(local, structure, tips)
            moved = _by_unit((candidate - work.theta).abs(), structure.joint_unit, structure.units, "max")
            accept = active & (cost < work.cost)  # (C, N)
            tip_accept = accept if structure.tip_per_unit else accept.index_select(0, structure.tip_unit)
            # no progress: the projected step is below step_tolerance, or it lowers the cost by rounding only
            # (a least-squares minimum with a large residual, where Gauss-Newton's steps stay finite)
            # (per tip, so that a tip of small weight beside one of large weight still counts)
            gained = (work.distance.square() - distance.square() > rounding * work.distance.square()) & local.counted
            if not structure.tip_per_unit:
                gained = _by_unit(gained.to(cost.dtype), structure.tip_unit, structure.units, "max") > 0
            negligible = accept & (work.cost - cost <= rounding * work.cost) & ~gained
            work.stalled |= active & ((moved <= settings.step_tolerance) | negligible)
            work.theta = torch.where(accept.index_select(0, structure.joint_unit), candidate, work.theta)
            work.residual = torch.where(tip_accept[:, None], residual, work.residual)
            work.blocks = [
                torch.where(accept.index_select(0, group.units), new, old)
                for group, new, old in zip(structure.groups, blocks, work.blocks, strict=True)
            ]
            work.distance = torch.where(tip_accept, distance, work.distance)
            work.cost = torch.where(accept, cost, work.cost)
            work.error = torch.where(accept, error, work.error)
            factor = torch.where(accept, settings.damping_decrease, torch.where(active, settings.damping_increase, 1.0))
            work.damping = (work.damping * factor).clamp_(floor, settings.damping_max)
            work.iterations += active.any(0)
            active &= (work.error > tolerance) & ~work.stalled & (work.iterations < settings.max_iterations)
            if fan > 1:
                owner = columns // fan
                solved = torch.zeros(structure.units, count // fan, dtype=work.error.dtype, device=owner.device)
                solved.index_add_(1, owner, (work.error <= tolerance).to(solved.dtype))
                active &= solved.index_select(1, owner) == 0
        going = active.any(0)
        finished = columns.numel() - int(going.sum())
        # compact when a quarter of the working set is done (a finished target is frozen until then: its
        # units are inactive), before a refill, and at the end
        refill = queued < count and columns.numel() - finished <= chunk // 2
        if finished and (4 * finished >= columns.numel() or refill or finished == columns.numel()):
            done = (~going).nonzero()[:, 0]
            outcome.put(columns[done], work.columns(done))
            kept = going.nonzero()[:, 0]
            columns, work, local, active = columns[kept], work.columns(kept), local.columns(kept), active[:, kept]
        if columns.numel() == 0 and queued == count:
            return outcome


def _restart(
    model: Any,
    problem: _Problem,
    structure: Structure,
    best: _Outcome,
    settings: DLSSettings,
    tolerance: float,
    chunk: int,
    restarts: int,
    generator: torch.Generator,
    proven: Tensor,
    near: float,
) -> _Outcome:
    """Up to ``restarts - 1`` new starts inside the limits for the units left unsolved, each unit keeping its
    best: SOLVED first, then the lowest weighted residual.

    The starts come in rounds, each giving every unit still unsolved 8, 16, ... starts at once (one batched
    run whatever their number). A unit proven unreachable (``proven`` ``(C, N)``) is not restarted, and a unit
    stops once ``settings.restart_patience`` starts in a row have not lowered its best residual (by more than
    ``IMPROVEMENT``): an unreachable target that no bound proves so stops after a few rounds. A unit that
    stalled within ``near`` metres of its targets, but not within a rounding's ``_ROUNDED`` tolerances, is not
    restarted: it rests at the least-squares minimum beside a target just off the workspace (a trapped start
    misses by a link's length, not a hair).
    """
    stale = torch.zeros_like(proven, dtype=torch.int32)  # (C, N) starts in a row without improvement
    capped = replace(settings, max_iterations=min(settings.restart_iterations, settings.max_iterations))
    used, fan = 1, _FIRST_FAN
    while used < restarts and settings.max_iterations:
        unsolved = (best.error > tolerance) & ~proven & (stale < settings.restart_patience)  # (C, N)
        unsolved &= ~(best.stalled & (best.error > _ROUNDED * tolerance) & (best.error <= near))
        columns = unsolved.any(0).nonzero()[:, 0]
        if columns.numel() == 0:
            break
        fan = min(fan, restarts - used)
        count = columns.numel()
        replicas = columns.repeat_interleave(fan)
        drawn = random_inside(problem.lower[:, 0], problem.upper[:, 0], (replicas.numel(),), generator)
        redraw = unsolved[:, replicas].index_select(0, structure.joint_unit)
        kept_theta = best.theta.index_select(-1, replicas)
        start = torch.where(redraw, drawn.T.to(kept_theta), kept_theta)
        trial = _run(model, problem.columns(replicas), structure, start, capped, tolerance, chunk, False, fan)
        pick = _best_replica(trial, structure, tolerance, count, fan)
        old_cost = best.cost.index_select(-1, columns)
        solved = pick.error <= tolerance
        better = unsolved[:, columns] & (solved | (pick.cost < old_cost))
        improved = solved | (pick.cost < (1.0 - IMPROVEMENT) * old_cost)
        stale_columns = stale.index_select(-1, columns)
        stale.index_copy_(-1, columns, torch.where(unsolved[:, columns] & ~improved, stale_columns + fan, 0))
        masks = {
            "theta": better.index_select(0, structure.joint_unit),
            "distance": better.index_select(0, structure.tip_unit),
            "cost": better,
            "error": better,
            "stalled": better,
        }
        for name, mask in masks.items():
            merged = torch.where(mask, getattr(pick, name), getattr(best, name).index_select(-1, columns))
            getattr(best, name).index_copy_(-1, columns, merged)
        best.iterations.index_add_(0, columns, pick.iterations)
        used += fan
        fan *= 2
    return best


IMPROVEMENT = 1e-6
NEAR_MINIMUM = 1e-4
"""A unit that stalls within this fraction of the model's extent of its targets is not restarted (``_restart``)."""
_ROUNDED = 100.0
"""A unit stalled within this many tolerances (float32 rounding under uneven weights) is still restarted."""
_FIRST_FAN = 8
"""Starts per unsolved unit in the first round of restarts: one batched run of a few more columns costs about
as much as one of fewer, and most units are solved by then."""
"""A restart improves a unit when it lowers its best weighted residual by more than this fraction."""


def _best_replica(trial: _Outcome, structure: Structure, tolerance: float, count: int, fan: int) -> _Outcome:
    """Per unit, the best of each target's ``fan`` consecutive replicas in ``trial`` (SOLVED first, then the
    lowest weighted residual); iterations summed over the replicas."""
    units = trial.cost.shape[0]
    score = torch.where(trial.error <= tolerance, -1.0, trial.cost).view(units, count, fan)
    choice = score.argmin(-1, keepdim=True)  # (C, n, 1)

    def gather(values: Tensor, unit: Tensor | None) -> Tensor:
        index = choice if unit is None else choice.index_select(0, unit)
        return values.view(*values.shape[:-1], count, fan).gather(-1, index)[..., 0]

    return _Outcome(
        theta=gather(trial.theta, structure.joint_unit),
        distance=gather(trial.distance, structure.tip_unit),
        cost=gather(trial.cost, None),
        error=gather(trial.error, None),
        stalled=gather(trial.stalled, None),
        iterations=trial.iterations.view(count, fan).sum(-1, dtype=torch.int32),
    )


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


def _check_targets(model: Any, targets: object, dim: int) -> Tensor:
    tips = len(model.tip_names)
    device = model.limits.device
    expected = f"(..., {tips}, {dim}) = one position per tip {tuple(model.tip_names)} in metres"
    if not isinstance(targets, Tensor):
        raise TypeError(f"targets must be a torch.Tensor of shape {expected}, got {type(targets).__name__}")
    if targets.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"targets must be float32 or float64, got {targets.dtype}")
    if targets.dim() < 2 or targets.shape[-2] != tips or targets.shape[-1] != dim:
        raise ValueError(f"targets must have shape {expected}, got {tuple(targets.shape)}")
    if targets.device != device:
        raise ValueError(f"targets are on {targets.device} but the model is on {device}; move one with .to()")
    return targets


def _check_weights(weights: object, targets: Tensor) -> Tensor:
    batch, tips = targets.shape[:-2], targets.shape[-2]
    expected = f"({tips},) or (..., {tips}) broadcasting to the targets' {(*batch, tips)}"
    if weights is None:
        return targets.new_ones(()).expand(*batch, tips)
    if not isinstance(weights, Tensor):
        try:
            weights = torch.as_tensor(weights, dtype=targets.dtype, device=targets.device)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"weights must be a tensor or a sequence of numbers of shape {expected}, got {weights!r}"
            ) from None
    if weights.is_complex():
        raise TypeError(f"weights must be real numbers, got {weights.dtype}")
    try:
        weights = weights.to(device=targets.device, dtype=targets.dtype).expand(*batch, tips)
    except RuntimeError:
        raise ValueError(f"weights must have shape {expected}, got {tuple(weights.shape)}") from None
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


def limits_in(limits: Tensor, dtype: torch.dtype) -> Tensor:
    """``(..., 2)`` (lower, upper) ``limits`` in ``dtype``, rounded inwards: a joint inside them is inside the
    given limits too (a float32 cast rounds to the nearest, which may lie outside)."""
    limits = limits.detach()
    cast = limits.to(dtype)
    if dtype == limits.dtype:
        return cast
    lower, upper = cast.unbind(-1)
    wide_lower, wide_upper = limits.double().unbind(-1)
    lower = torch.where(lower.double() < wide_lower, torch.nextafter(lower, torch.full_like(lower, math.inf)), lower)
    upper = torch.where(upper.double() > wide_upper, torch.nextafter(upper, torch.full_like(upper, -math.inf)), upper)
    return torch.stack((lower, upper), -1)


def model_extent(model: Any) -> float | None:
    """The greatest distance from the root frame's origin that a tip can reach (metres; None where unknown):
    the scale of the model's coordinates, for the default tolerance (``result.default_tolerance``)."""
    bounds = reach_bounds(model)
    if bounds is None or bounds[1].numel() == 0:
        return None
    extent = float((bounds[0].norm(dim=-1) + bounds[1]).max())
    return extent if math.isfinite(extent) else None


_FAR = 1e6
"""A tip's target farther than this many times the model's extent from its chain's center is moved onto that
sphere (along the same ray) for the iteration, so that squares never overflow; it is UNREACHABLE either way."""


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
    structure = structure_of(model)
    targets = _check_targets(model, targets, structure.dim)
    structure = structure.to(targets.device)
    weights = _check_weights(weights, targets)
    batch, dof, tips = targets.shape[:-2], model.dof, targets.shape[-2]
    count = math.prod(batch)
    default = default_model_initial(model, batch, targets.dtype).to(targets.device)
    if initial is None:
        start = default
    else:
        start = _check_initial(model, initial, targets)
        start = torch.where(start.isfinite().all(-1, keepdim=True), start, default)
    with torch.no_grad():
        flat_targets = targets.detach().reshape(count, tips, structure.dim).permute(1, 2, 0)  # (T, d, N)
        flat_weights = weights.reshape(count, tips).T  # (T, N)
        finite_tips = flat_targets.isfinite().all(1)  # (T, N)
        valid = (finite_tips | (flat_weights == 0)).all(0)
        limits = limits_in(model.limits, targets.dtype)
        lower, upper = limits[:, :1], limits[:, 1:]  # (D, 1)
        theta = torch.minimum(torch.maximum(start.reshape(count, dof).T, lower), upper)  # (D, N)
        theta = torch.where(valid, theta, torch.minimum(torch.maximum(torch.zeros_like(lower), lower), upper))
        goal = torch.where(finite_tips[:, None], flat_targets, 0.0)
        beyond, far, goal = _beyond_reach(model, structure, goal, finite_tips & (flat_weights > 0))
        # weights scale the residuals only: each unit's are divided by their largest, so that the damping,
        # the acceptance and the stall test see the same numbers whatever the weights' scale
        largest = _by_unit(flat_weights, structure.tip_unit, structure.units, "max").index_select(0, structure.tip_unit)
        scaled = torch.where(largest > 0, flat_weights / largest, 0.0)
        problem = _Problem(goal, scaled.sqrt(), flat_weights > 0, lower, upper)
        proven = _by_unit(beyond.to(targets.dtype), structure.tip_unit, structure.units, "max") > 0  # (C, N)
        generator = torch.Generator().manual_seed(settings.seed)
        chunk = settings.chunk_size or DEFAULT_CHUNK_SIZE.get(targets.device.type, DEFAULT_CHUNK_SIZE["cpu"])
        distance = torch.full(finite_tips.shape, math.inf, dtype=targets.dtype, device=targets.device)
        stalled = torch.zeros(count, dtype=torch.bool, device=targets.device)
        iterations = torch.zeros(count, dtype=torch.int32, device=targets.device)
        measure = torch.ones(count, dtype=torch.bool, device=targets.device)  # measured after the loop
        columns = valid.nonzero()[:, 0]
        if columns.numel() and structure.groups:
            every = columns.numel() == count  # the usual case: no copy of the targets
            local, start = (problem, theta) if every else (problem.columns(columns), theta[:, columns])
            outcome = _run(model, local, structure, start, settings, tolerance, chunk, initial is None)
            local_proven = proven if every else proven[:, columns]
            near = max(tolerance, NEAR_MINIMUM * (model_extent(model) or 0.0))
            outcome = _restart(
                model, local, structure, outcome, settings, tolerance, chunk, restarts, generator, local_proven, near
            )
            theta[:, columns], iterations[columns] = outcome.theta, outcome.iterations
            distance[:, columns] = outcome.distance
            stalled[columns] = (outcome.stalled & (outcome.error > tolerance)).any(0)
            measure[columns] = far[:, columns].any(0)  # the loop's goal was moved: measure against the target
        again = measure.nonzero()[:, 0]
        if again.numel():  # invalid targets, a model without moving joints, moved goals
            tips_again = model(theta[:, again].T).permute(1, 2, 0)
            distance[:, again] = _distance(tips_again, flat_targets[..., again])
        tip_error = torch.where(finite_tips, distance, math.inf)
        counted = torch.where(flat_weights > 0, tip_error, 0.0)
        error = torch.where(valid, counted.amax(0) if tips else counted.new_zeros(count), math.inf)
        unreachable = proven.any(0) & valid
        status = torch.full((count,), Status.NOT_CONVERGED, dtype=torch.int8, device=targets.device)
        status.masked_fill_(stalled, Status.LOCAL_MINIMUM)
        status.masked_fill_(unreachable, Status.UNREACHABLE)
        status.masked_fill_(error <= tolerance, Status.SOLVED)
        status.masked_fill_(~valid, Status.INVALID)
        theta, tip_error = theta.T, tip_error.T
    theta, status = theta.reshape(*batch, dof), status.reshape(batch)
    if needs_gradient(model, targets):
        theta = attach_least_squares_gradient(model, theta, targets, weights, status)
    return IKResult(
        theta=theta,
        joints=model.joints(theta),
        error=error.reshape(batch),
        iterations=iterations.reshape(batch),
        status=status,
        tip_error=tip_error.reshape(*batch, tips),
    )


def _distance(tips: Tensor, targets: Tensor) -> Tensor:
    """``(T, N)`` abs(tips - targets) over the coordinates (dim 1), without overflow for huge targets."""
    difference = tips - targets
    scale = difference.abs().amax(1, keepdim=True)
    scale = torch.where(scale.isfinite() & (scale > 0), scale, 1.0)
    return (difference / scale).square().sum(1).sqrt() * scale[:, 0]


def _beyond_reach(model: Any, structure: Structure, goal: Tensor, counted: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(T, N)`` the counted tips whose target is proven out of reach (``structure.reach_bounds``; for another
    model, the tips that no joint moves, which reach only their fixed place), ``(T, N)`` the targets farther
    than ``_FAR`` extents from their chain's center, and the goal ``(T, d, N)`` with those moved onto that
    sphere along the same ray."""
    bounds = reach_bounds(model)
    if bounds is None:
        joint_units = int(structure.joint_unit.max()) + 1 if structure.joint_unit.numel() else 0
        fixed = (structure.tip_unit >= joint_units).cpu()
        if not bool(fixed.any()):
            return torch.zeros_like(counted), torch.zeros_like(counted), goal
        zero = torch.zeros(1, model.dof, dtype=goal.dtype, device=goal.device)
        centers = model(zero).detach()[0].double().cpu()
        reach = torch.where(fixed, 0.0, math.inf).double()
    else:
        centers, reach = bounds
    centers, reach = centers.to(goal), reach.to(device=goal.device)
    offset = goal - centers[:, :, None]
    distance = _distance(offset, torch.zeros_like(offset)).double()  # (T, N)
    extent = reach + centers.double().norm(dim=-1)
    margin = 1e-9 * extent + 1e-12  # the rounding of the model's numbers
    beyond = counted & (distance > (reach + margin)[:, None])
    far = beyond & (distance > _FAR * extent.clamp_min(1e-3)[:, None])
    if bool(far.any()):
        shrink = torch.where(far, _FAR * extent.clamp_min(1e-3)[:, None] / distance, 1.0).to(goal)
        goal = centers[:, :, None] + offset * shrink[:, None]
    return beyond, far, goal
